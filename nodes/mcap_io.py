"""`mcap:FILE` as sink (record) and source (replay); the file layout is in stream/recording.py.

McapSink records every frame it gets under its topic: the `topic` parameter if given, else
frame.meta["topic"] (set by the runtime to the topic the frame arrived on), else "frames".
Give it several inputs in a graph file to record several topics into one file.

McapSource replays one topic (parameter `topic`; by default the only topic in the file,
or "source" when there are several) in file order, at the recorded pace or, with fast,
as fast as the graph takes it. A frame that does not decode is rejected and skipped, and
so is a damaged chunk (one rejection each, reading goes on after it); a file cut short, or
with garbage where a record's framing should be, replays up to the damage, then one
rejection says where it stopped.
The continuations a restarted McapSink wrote (OUT.1.mcap, ...) are replayed after the file,
in order; the cut end of a part that has a continuation is only a warning.
"""
from __future__ import annotations

import json
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

from planted.nodes.base import FileSink, Source
from planted.stream.errors import ConfigError, SourceError
from planted.stream.messages import Frame
from planted.stream.options import REQUIRED, RunOptions, option
from planted.stream.people import MAX_PEOPLE, by_frame, recorded, replay_people_option
from planted.stream.recording import (ReadReport, Recorder, iter_records, next_continuation, paced, read_recording,
                                     recording_parts,
                              scan)

log = logging.getLogger("planted")


@dataclass(frozen=True)
class McapSinkOptions:
    path: str = option(REQUIRED, "the .mcap file, its folder made (mcap:FILE)")
    topic: str | None = option(None, "one topic for everything (default: the topic each frame arrived on)")
    chunk_bytes: int = option(0, "0 closes a chunk after every frame (a kill loses nothing taken); "
                                 "32768 compresses ~25 % better but a kill loses the open chunk", "bytes")
    compression: str = option("zstd", "chunk compression", choices=("zstd", "lz4", "none"))


@dataclass(frozen=True)
class McapSourceOptions:
    path: str = option(REQUIRED, "the .mcap file (mcap:FILE); its continuations OUT.k.mcap follow")
    topic: str | None = option(None, "the topic to replay (default: the only one, else 'source')")
    people: int = replay_people_option()


class McapSink(FileSink):
    """path -- the .mcap file (folder made); topic -- one topic for everything;
    chunk_bytes -- chunk size: 0 (default) closes a chunk after every frame, so a killed sink
    loses no frame it took (the runtime counts those it never got); larger (e.g. 32768)
    compresses ~25 % better but a kill loses the open chunk uncounted; compression -- zstd | lz4 | none.

    Restarted by the supervisor, it cannot append (the crashed writer left no footer): it
    records into the next numbered file OUT.k.mcap, which names the part it follows, and
    McapSource / `planted info` read OUT.mcap and its continuations in order."""
    takes_people = True             # writes a people frame itself (stream/people.py)
    kind = "mcap"
    Options = McapSinkOptions

    def __init__(self, path: str, topic: str | None = None, chunk_bytes: int = 0,
                 compression: str = "zstd"):
        super().__init__()
        if compression not in ("zstd", "lz4", "none"):
            raise ConfigError(f"mcap: compression must be zstd, lz4 or none, not {compression!r}")
        self.path, self.topic = Path(path), topic
        self.chunk_bytes, self.compression = int(chunk_bytes), compression
        self._rec: Recorder | None = None

    @classmethod
    def from_spec(cls, arg: str, run: RunOptions = RunOptions(), **params) -> "McapSink":
        if not arg:
            raise ConfigError("mcap: needs a file, e.g. mcap:take.mcap")
        return cls(arg, **params)

    def setup(self) -> None:
        if self._rec is None:
            self._prev = None
            path = self.target()
            self._rec = Recorder(path, self.chunk_bytes, self.compression, continues=self._prev)

    def resume(self) -> Path:
        self._prev, path = recording_parts(self.path)[0][-1], next_continuation(self.path)
        log.warning("mcap: restart %d: %s cannot be appended to (a crashed writer leaves no "
                    "footer); recording on in %s", self.restart_count, self._prev, path)
        return path

    def last_written(self) -> int | None:
        """The frame index of the last message in the parts before this one (-1: none)."""
        if getattr(self, "_prev", None) is None:
            return None
        parts = recording_parts(self.path)[0]
        for part in reversed(parts[:parts.index(self._prev) + 1] if self._prev in parts else [self._prev]):
            last = None
            for _t, _ns, data in iter_records(part, ReadReport(str(part))):
                last = data
            if last is not None:
                try:
                    return int(json.loads(last)["frame"])
                except (ValueError, KeyError, TypeError):
                    return None
        return -1

    def write(self, frame: Frame) -> None:
        self.setup()
        topic = self.topic or frame.meta.get("topic") or "frames"
        # several people (stream/people.py): one message per person, each with its meta.track
        for person in recorded(frame):
            try:
                self._rec.write(person, topic)
            except (TypeError, ValueError) as e:        # meta that JSON cannot hold, NaN
                self.reject(f"{self.path} {topic} #{frame.frame}", f"not recorded: {e}")

    def teardown(self) -> None:
        if self._rec is not None:
            self._rec.close()
            self._rec = None


class McapSource(Source):
    """path -- the .mcap file; topic -- which topic to replay; people -- a recording made with
    --people N: 1 replays the first person of each frame, N > 1 people frames of up to N
    (stream/people.py by_frame); fast -- no pacing."""
    Options = McapSourceOptions

    def __init__(self, path: str, topic: str | None = None, people: int = 1, fast: bool = False):
        super().__init__()
        if type(people) is not int or not 1 <= people <= MAX_PEOPLE:
            raise ConfigError(f"mcap: people must be an integer in [1, {MAX_PEOPLE}], not {people!r}")
        self.path, self.topic, self.fast, self.people = Path(path), topic, bool(fast), people
        self.report: ReadReport | None = None

    @classmethod
    def from_spec(cls, arg: str, run: RunOptions = RunOptions(), **params) -> "McapSource":
        if not arg:
            raise ConfigError("mcap: needs a file, e.g. mcap:take.mcap")
        return cls(arg, **params)

    def _parts(self) -> list[Path]:
        """The file and its continuations (a restarted McapSink's OUT.k.mcap), in order."""
        parts, notes = recording_parts(self.path)
        for note in notes:
            log.warning("mcap: %s", note)
        return parts

    def _pick_topic(self, parts: list[Path]) -> str:
        """The topic to replay, found by a first pass over the channels seen in the files."""
        probe = ReadReport(str(self.path))
        for p in parts:
            scan(p, probe)
        topics = list(probe.counts)
        if len(topics) == 1:
            return topics[0]
        if "source" in topics:
            return "source"
        if not topics:
            raise SourceError(f"mcap: {self.path} holds no messages" +
                              (f" ({probe.stopped})" if probe.stopped else ""))
        raise SourceError(f"mcap: {self.path} has several topics ({', '.join(topics)}): pick one with topic=")

    def frames(self) -> Iterator[Frame]:
        if not self.path.is_file():
            raise SourceError(f"mcap: no file {self.path}")
        parts = self._parts()
        topic = self.topic if self.topic is not None else self._pick_topic(parts)
        return paced(by_frame(self._read(topic, parts), self.people, self.counters), self.fast,
                     start_ns=self.start_at_ns)

    def _read(self, topic: str, parts: list[Path]) -> Iterator[Frame]:
        self.reports = [ReadReport(str(p)) for p in parts]
        self.report = self.reports[0]
        for i, (p, rep) in enumerate(zip(parts, self.reports)):
            for _t, f in read_recording(p, rep, topics=[topic], on_bad=self.reject):
                yield f
            if rep.stopped and i + 1 < len(parts):     # the crash that made the next part: expected
                log.warning("mcap: %s: %s; the recorder was restarted, reading on in %s", p, rep.stopped,
                            parts[i + 1])
            elif rep.stopped:
                self.reject(str(p), rep.stopped)
        if not any(topic in r.counts for r in self.reports) and not self.reports[-1].stopped:
            raise SourceError(f"mcap: {self.path} has no topic {topic!r}; topics: "
                              f"{', '.join(self.report.counts) or 'none'}")
