"""The node contract. Nodes are plain classes; the runtime owns sockets, threads and lifecycle.

A node is built from keyword parameters (the TOML `params` table or a CLI spec), then:
    setup()              once, before the first frame (open files, load models)
    process(frame)       one frame in, zero or more frames out
    flush()              at end of stream: frames still held back (lag, look-ahead)
    teardown()           once, always, even after an error (close files)
A source has no input: `frames()` yields Frames until the stream ends. A sink returns [].

Ports: `reads` and `emits` (below) say which frame arrays a node needs and adds, so a graph
missing a stage (recon with no contacts upstream) is rejected when it loads.

Bad input never raises out of process(): call `self.reject(where, why)`, which logs one
line and counts it; the runtime sums `counters` into its stats and the exit code.
"""
from __future__ import annotations

import collections
import logging
from pathlib import Path
from typing import Iterator

from planted.stream.errors import ConfigError
from planted.stream.messages import Frame
from planted.stream.recording import next_continuation

log = logging.getLogger("planted")


class Node:
    name: str = ""                  # set by the runtime (the graph's node name)
    restart_count: int = 0          # set by the runtime: > 0 in a node restarted after a crash
    fast: bool = False              # set by the runtime: the run is a lossless replay (--fast), not live
    # Ports, checked when a graph loads (planted.stream.graphs): `reads` lists groups of frame
    # arrays, at least one of each group must come from upstream; `emits` the arrays this node
    # adds to the frames it passes on (None: not known before the run, e.g. a recording).
    reads: tuple[tuple[str, ...], ...] = ()
    emits: tuple[str, ...] | None = None

    def __init__(self, **params):
        if params:
            raise TypeError(f"{type(self).__name__} got unknown parameters: {', '.join(params)}")
        self.counters: collections.Counter = collections.Counter()

    def setup(self) -> None:
        pass

    def process(self, frame: Frame) -> list[Frame]:
        return [frame]

    def flush(self) -> list[Frame]:
        return []

    def reset(self) -> None:
        """Forget temporal state (a seek, a restart, a big timestamp gap)."""

    def teardown(self) -> None:
        pass

    def reject(self, where: str, why: str) -> None:
        """Bad input: one line naming what and where, counted, and the stream goes on."""
        self.counters["rejected"] += 1
        log.warning("rejected: %s: %s", where, why)


class Source(Node):
    """A node with no input. `fast` means as fast as possible (lossless replay)."""
    start_at_ns: int = 0      # the runtime's: a live restart resumes at the present, not at frame 0

    def frames(self) -> Iterator[Frame]:
        raise NotImplementedError


class Sink(Node):
    emits = ()
    def process(self, frame: Frame) -> list[Frame]:
        self.write(frame)
        return []

    def write(self, frame: Frame) -> None:
        raise NotImplementedError


class FileSink(Sink):
    """A sink that writes one file, `path`, and never overwrites what a crashed incarnation
    wrote: restarted by the supervisor (restart_count > 0) and finding `path` there, it goes
    on where `resume()` says; by default the next numbered file OUT.k.EXT (OUT.1.mp4, ...),
    leaving OUT as the crash left it. A subclass that can append (jsonl) overrides resume().
    """
    kind = "file"                   # the spec kind, for log lines
    make_folder = True              # False: a missing folder is a ConfigError (a typo, not a new take)

    def target(self) -> Path:
        """The file this incarnation writes (call it in setup)."""
        path = Path(self.path)
        if not path.parent.exists():
            if not self.make_folder:
                raise ConfigError(f"{self.kind}:{path}: folder {path.parent} does not exist")
            path.parent.mkdir(parents=True, exist_ok=True)
        if self.restart_count > 0 and path.is_file():
            return self.resume()
        return path

    def last_written(self) -> int | None:
        """After a restart (setup done): the highest frame index the crashed incarnation's
        output already holds, so the frames upstream re-sends are not written twice; None:
        not known (the runtime then goes by the last heartbeat)."""
        return None

    def resume(self) -> Path:
        out = next_continuation(Path(self.path))
        log.warning("%s: restart %d: %s is left as the crash left it; the rest goes to %s",
                    self.kind, self.restart_count, self.path, out)
        return out
