"""Several people in one frame (`--people N`): how they travel, and one node per track.

A frame with several people is ONE message (so the runtime's rules stay as they are: one
message per frame index, loss counted by index jumps, live flow keeping the newest frame per
link, a restart de-duplicating by index). Such a "people frame" carries
    meta["tracks"]   [track id per slot]: the people of this frame, in slot order
    meta["persons"]  [meta dict per slot]: each person's own meta (track, tracking, slot, ...)
    arrays "NAME.I"  person I's array NAME (keypoints2d.0, joints.1, ...)
and, beside them, the frame's own meta (the camera's timings, capture_seq, ...), which every
person's frame gets too when unpacked. A frame without meta["tracks"] (N = 1, the default) is an
ordinary single-person frame and is never touched here. `unpack` gives the people as ordinary
single-person frames, `pack` builds a people frame from them.

`PerTrack` is the runtime's demultiplexer: it wraps a stage (or a sink that writes one output
per person) and keeps one instance of the same node class per track id, built on the track's
first frame and flushed + torn down on the first frame the track is no longer in (the sources
give a track up after max_lost_s, and its id never comes back). The node classes never learn
that they share a process: each instance sees a plain single-person stream.

Outputs of the per-track instances are merged back by frame index, in order: frame f leaves
once every person it held has given its output for f, or has passed f (a node that drops a
frame), or has ended. So a stage with lag (recon `--lag`, replay quality) holds the people
frame as long as its slowest person.
"""
from __future__ import annotations

import collections
import logging
from dataclasses import dataclass, field

from typing import Iterator

from .messages import Frame, empty_keypoints
from .options import option

log = logging.getLogger("planted")

TRACKS, PERSONS = "tracks", "persons"
MAX_PEOPLE = 16                     # --people at most (8 arrays a person: messages.MAX_ARRAYS)


def is_people_frame(f: Frame) -> bool:
    return TRACKS in f.meta


def unpack(f: Frame) -> list[Frame]:
    """A people frame -> one single-person Frame per slot (arrays shared, not copied); an
    ordinary frame -> [f]. Each person's frame keeps the frame's index, clock, camera and hops,
    and the frame's own meta under the person's (meta["topic"] included)."""
    if TRACKS not in f.meta:
        return [f]
    persons = f.meta.get(PERSONS) or [{} for _ in f.meta[TRACKS]]
    arrays: list[dict] = [{} for _ in persons]
    for name, a in f.arrays.items():
        base, _, slot = name.rpartition(".")
        if base and slot.isdigit() and int(slot) < len(arrays):
            arrays[int(slot)][base] = a
    shared = {k: v for k, v in f.meta.items() if k not in (TRACKS, PERSONS)}
    out = []
    for i, m in enumerate(persons):
        meta = {**shared, **m}
        out.append(Frame(f.frame, f.t_ns, f.source, f.layout, f.camera, list(f.hops), arrays[i], meta))
    return out


def pack(base: Frame, persons: list[Frame]) -> Frame:
    """One people frame of `persons` (single-person frames of one frame index), with the
    index, clock, source, layout, camera and hops of `base` (the camera of the first person
    when it has one: a stage may have changed it)."""
    meta = {k: v for k, v in base.meta.items() if k not in (TRACKS, PERSONS, "topic")}
    meta[TRACKS] = [int(p.meta.get("track", -1)) for p in persons]
    # what a person's meta shares with the frame's stays in the frame's alone
    meta[PERSONS] = [{k: v for k, v in p.meta.items() if k != "topic" and not (k in meta and meta[k] == v)}
                     for p in persons]
    arrays = {f"{name}.{i}": a for i, p in enumerate(persons) for name, a in p.arrays.items()}
    camera = next((p.camera for p in persons if p.camera is not None), base.camera)
    return Frame(base.frame, base.t_ns, base.source, base.layout, camera, list(base.hops), arrays, meta)


def recorded(f: Frame) -> list[Frame]:
    """A frame as the JSON-lines and MCAP sinks record it: one frame per person; a people
    frame of nobody as one frame with every keypoint missing (and meta["tracks"] = [])."""
    if TRACKS not in f.meta:
        return [f]
    return unpack(f) or [f.copy(arrays={"keypoints2d": empty_keypoints()})]


def by_frame(frames: Iterator[Frame], n: int, counters) -> Iterator[Frame]:
    """Recorded frames back (consecutive frames of one index are its people, see recorded):
    n = 1 the first person of each frame (the lowest slot; the others counted in
    counters["other_people"]), n > 1 a people frame of up to n."""
    group: list[Frame] = []
    for f in frames:
        if group and f.frame != group[0].frame:
            yield _regroup(group, n, counters)
            group = []
        group.append(f)
    if group:
        yield _regroup(group, n, counters)


def _regroup(group: list[Frame], n: int, counters) -> Frame:
    g = group[0]
    if n == 1:
        if len(group) > 1:
            counters["other_people"] += len(group) - 1           # --people N replays them
        if TRACKS in g.meta and "track" not in g.meta:           # a frame of nobody
            g.meta = {k: v for k, v in g.meta.items() if k not in (TRACKS, PERSONS)}
        return g
    persons = [f for f in group if "track" in f.meta]
    counters["other_people"] += max(0, len(persons) - n)
    return pack(Frame(g.frame, g.t_ns, g.source, g.layout, g.camera), persons[:n])


def replay_people_option():
    """The `people` option of the sources that replay recordings (jsonl:, mcap:)."""
    return option(1, "a recording made with --people N (several lines / messages a frame): 1 replays the "
                     "first person of each frame (the lowest slot), N > 1 all of them, up to N (docs/people.md)",
                  "people")


def person_tracks(f: Frame) -> list[int]:
    """The track id of each person a frame holds (an ordinary frame: its meta["track"])."""
    if TRACKS in f.meta:
        return list(f.meta[TRACKS])
    return [int(f.meta.get("track", -1))]


@dataclass
class _Pending:
    base: Frame                         # the input frame, arrays dropped
    expect: set                         # track ids still owed an output for this index
    got: dict = field(default_factory=dict)   # track id -> its output Frame


class PerTrack:
    """One `make(track, slot)` node per track id, behind one node interface (nodes/base.py).

    make -- builds an inner node (not set up yet) for a track; slot is the person's
    meta["slot"] (0..N-1, stable while the track lives: VMC ports, colours).
    sink -- the inner nodes are sinks: route only, nothing to merge."""

    def __init__(self, make, sink: bool = False):
        self.make, self.sink = make, sink
        self.name = ""
        self.restart_count = 0
        self.nodes: dict[int, object] = {}
        self._own: collections.Counter = collections.Counter()
        self._ended: collections.Counter = collections.Counter()
        self.pending: dict[int, _Pending] = {}
        self.last_out: dict[int, int] = {}      # track -> highest frame index it emitted
        self._spare = None                      # a stage instance set up before the first person

    # --- the node interface -----------------------------------------------------------
    @property
    def counters(self) -> collections.Counter:
        """Own counts, every live instance's and those of the instances already ended, summed;
        a percentile or maximum (a key with _p50, _p99 or _max) is the largest of them."""
        total = self._own + self._ended
        for n in self.nodes.values():
            self._add(total, n.counters)
        return total

    @staticmethod
    def _add(total: collections.Counter, counts) -> None:
        for k, v in counts.items():
            if "_p50" in k or "_p99" in k or "_max" in k:
                total[k] = max(total.get(k, v), v)
            else:
                total[k] += v

    @counters.setter
    def counters(self, value) -> None:
        self._own = collections.Counter(value)

    def setup(self) -> None:
        """Instances are made as their tracks appear; a stage's first one now, before the
        stream, so the first person does not wait for it (the contact model's session: about
        85 ms for the first of a process, 9 ms after)."""
        if not self.sink:
            self._spare = self._build(-1, 0)

    def reject(self, where: str, why: str) -> None:
        self._own["rejected"] += 1
        log.warning("rejected: %s: %s", where, why)

    def process(self, frame: Frame) -> list[Frame]:
        persons = unpack(frame)
        tracks = person_tracks(frame)
        for t in [t for t in self.nodes if t not in tracks]:
            self._end(t)                        # gone from the frame: the source gave it up
        if not self.sink:
            self.pending[frame.frame] = _Pending(Frame(frame.frame, frame.t_ns, frame.source, frame.layout,
                                                       frame.camera, list(frame.hops), {}, {
                                                           k: v for k, v in frame.meta.items()
                                                           if k not in (TRACKS, PERSONS)}), set(tracks))
        for t, p in zip(tracks, persons):
            node = self.nodes.get(t)
            if node is None:
                node = self._start(t, int(p.meta.get("slot", 0)))
            self._took(t, node.process(p) or [])
        return self._ready(final=False)

    def flush(self) -> list[Frame]:
        for t, node in self.nodes.items():
            self._took(t, node.flush() or [])
        return self._ready(final=True)

    def reset(self) -> None:
        for node in self.nodes.values():
            node.reset()

    def teardown(self) -> None:
        if self._spare is not None:
            self._spare.teardown()
            self._spare = None
        for t in list(self.nodes):
            node = self.nodes.pop(t)
            try:
                node.teardown()
            finally:
                self._add(self._ended, node.counters)

    @property
    def held_back(self) -> int:
        return sum(getattr(n, "held_back", 0) for n in self.nodes.values())

    # --- inside -------------------------------------------------------------------------
    def _start(self, track: int, slot: int):
        node, self._spare = (self._spare, None) if self._spare is not None else (self._build(track, slot), None)
        self.nodes[track] = node
        self._own["tracks"] += 1
        return node

    def _build(self, track: int, slot: int):
        node = self.make(track, slot)
        node.name = self.name
        node.restart_count = self.restart_count
        if hasattr(node, "frames"):
            raise TypeError("PerTrack wraps stages and sinks, not sources")
        node.setup()
        return node

    def _end(self, track: int) -> None:
        node = self.nodes.pop(track)
        try:
            self._took(track, node.flush() or [])
        finally:
            node.teardown()
            self._add(self._ended, node.counters)
        self.last_out.pop(track, None)
        for p in self.pending.values():
            p.expect.discard(track)

    def _took(self, track: int, outs: list[Frame]) -> None:
        for o in outs:
            p = self.pending.get(o.frame)
            if p is None:                       # an index already sent on, or never seen
                self._own["late_person_frames"] += 1
                continue
            p.got[track] = o
            p.expect.discard(track)
            self.last_out[track] = max(self.last_out.get(track, -1), o.frame)

    def _ready(self, final: bool) -> list[Frame]:
        out = []
        for idx in sorted(self.pending):
            p = self.pending[idx]
            owed = {t for t in p.expect if self.last_out.get(t, -1) < idx}
            if owed and not final:
                break                           # in order: later frames wait for this one
            del self.pending[idx]
            persons = sorted(p.got.values(), key=lambda f: (f.meta.get("slot", 0), f.meta.get("track", -1)))
            out.append(pack(p.base, persons))
        return out
