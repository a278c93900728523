"""Who is who from frame to frame: person tracks with stable ids, and the performer among them.

A `Track` follows one person in 2D (BODY_25 keypoints, pixels): its root (MidHip, else the
middle of the hips, else the box centre), a constant-velocity motion model of that root, and
its body size (the larger of the keypoints' box diagonal and 3 torso lengths, smoothed).
`gate` is the physical limit: in one frame the root may move at most `max_speed` body sizes
per second (6/s: 10 m/s for a 1.7 m person, a sprint) beyond the prediction, plus 5 % of the
body size of keypoint noise; the allowance grows with the frames the track was missed, up to one
body size; the size may change by at most x1.5 between frames (a nearer or farther person is
someone else). `Tracker` assigns the people of a frame to tracks (greedy on a cost of root
distance in body sizes + 0.5 (1 - box IoU), gated), starts a track for each unmatched person
and ends a track missed for longer than `max_lost_s`.

`Performer` turns that into "the" person: chosen by `prominence` (box diagonal x centrality x
mean confidence; centrality 1 at the image centre, 0.25 at a corner), `person=N` takes the N-th
most prominent instead; kept while its track lives; its state per frame is one of STATES.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from planted.stream.messages import TRACKING_STATES as STATES  # noqa: F401 (the states, named here for readers)
from planted.stream.options import option

# none: no performer chosen yet; new: a performer's first frame (first choice, or another
# person after the last one was lost for longer than max_lost_s: a new track id); tracked: the
# same track as the frame before; lost: the performer is not in this frame (the frame carries
# no person); reacquired: the performer's track is back after lost frames (same id).
_MID_HIP, _R_HIP, _L_HIP, _NECK = 8, 9, 12, 1
MIN_CONF = 0.3
MIN_SIZE_PX = 40.0


def visible(kp: np.ndarray) -> np.ndarray:
    """kp: (25, 3) -> (25,) bool, the keypoints confident enough to track on."""
    return kp[:, 2] >= MIN_CONF


def box(kp: np.ndarray) -> np.ndarray | None:
    """(4,) x0 y0 x1 y1 px of the visible keypoints, or None with fewer than 3."""
    m = visible(kp)
    if m.sum() < 3:
        return None
    return np.r_[kp[m, :2].min(0), kp[m, :2].max(0)]


def root_px(kp: np.ndarray) -> np.ndarray:
    """(2,) the point a track follows: MidHip, else the middle of both hips, else the box centre."""
    if kp[_MID_HIP, 2] >= MIN_CONF:
        return kp[_MID_HIP, :2].astype(np.float64)
    if kp[_R_HIP, 2] >= MIN_CONF and kp[_L_HIP, 2] >= MIN_CONF:
        return 0.5 * (kp[_R_HIP, :2] + kp[_L_HIP, :2]).astype(np.float64)
    b = box(kp)
    return 0.5 * (b[:2] + b[2:])


def size_px(kp: np.ndarray) -> float:
    """Body size: the box diagonal, or 3 torso lengths when larger (a crouch, arms down)."""
    b = box(kp)
    s = float(np.hypot(*(b[2:] - b[:2])))
    if kp[_NECK, 2] >= MIN_CONF and kp[_MID_HIP, 2] >= MIN_CONF:
        s = max(s, 3.0 * float(np.hypot(*(kp[_NECK, :2] - kp[_MID_HIP, :2]))))
    return max(s, MIN_SIZE_PX)


def iou(a: np.ndarray, b: np.ndarray) -> float:
    inter = np.prod(np.clip(np.minimum(a[2:], b[2:]) - np.maximum(a[:2], b[:2]), 0, None))
    union = np.prod(a[2:] - a[:2]) + np.prod(b[2:] - b[:2]) - inter
    return float(inter / union) if union > 0 else 0.0


def prominence(kp: np.ndarray, image_wh: tuple[int, int] | None) -> float:
    """Largest and most central: box diagonal x centrality x mean confidence (0 if untrackable)."""
    b = box(kp)
    if b is None:
        return 0.0
    c = 1.0
    if image_wh is not None:
        half = np.asarray(image_wh, np.float64) / 2
        off = np.hypot(*((0.5 * (b[:2] + b[2:]) - half) / half)) / math.sqrt(2)   # 0 centre, 1 corner
        c = 1.0 - 0.75 * min(float(off), 1.0)
    m = visible(kp)
    return float(np.hypot(*(b[2:] - b[:2]))) * c * float(kp[m, 2].mean())


@dataclass
class Track:
    id: int
    kp: np.ndarray                      # (25, 3) last matched keypoints
    root: np.ndarray                    # (2,) px, last matched root
    size: float                         # px, smoothed body size
    vel: np.ndarray = field(default_factory=lambda: np.zeros(2))   # px / frame
    box: np.ndarray | None = None       # (4,)
    missed: int = 0                     # frames since last matched
    seen: int = 1                       # frames matched
    prominence: float = 0.0             # summed over matched frames

    def predicted(self) -> np.ndarray:
        """(2,) where the root should be this frame (constant velocity through missed frames)."""
        return self.root + self.vel * (self.missed + 1)

    def step_limit(self, max_step: float) -> float:
        """Gate radius in body sizes: max_step per frame elapsed, capped at one body size."""
        return 0.05 + min(max_step * (self.missed + 1), 1.0)

    def distance(self, seen: "Seen") -> float:
        """Root distance from the prediction, in body sizes."""
        return float(np.hypot(*(seen.root - self.predicted()))) / self.size

    def gate(self, seen: "Seen", max_step: float) -> bool:
        """Could this track's person have moved to `seen`? (see the module docstring)"""
        if seen.box is None:
            return False
        ratio = seen.size / self.size
        return 1 / 1.5 <= ratio <= 1.5 and self.distance(seen) <= self.step_limit(max_step)

    def cost(self, seen: "Seen") -> float:
        return self.distance(seen) + 0.5 * (1.0 - (iou(self.box, seen.box) if self.box is not None else 0.0))

    def update(self, kp: np.ndarray, image_wh=None) -> None:
        r = root_px(kp)
        v = (r - self.root) / (self.missed + 1)
        # Smoothed velocity; a track just back from a gap restarts from its measured step.
        self.vel = v if self.seen == 1 else 0.5 * self.vel + 0.5 * v
        self.root, self.kp, self.box = r, kp, box(kp)
        self.size = 0.7 * self.size + 0.3 * size_px(kp)
        self.missed, self.seen = 0, self.seen + 1
        self.prominence += prominence(kp, image_wh)


@dataclass(frozen=True)
class Seen:
    """One person's keypoints measured once per frame (each is compared with every track)."""
    kp: np.ndarray                      # (25, 3)
    box: np.ndarray | None              # (4,) px, None: untrackable (< 3 keypoints)
    root: np.ndarray | None             # (2,) px
    size: float                         # px

    @classmethod
    def of(cls, kp: np.ndarray) -> "Seen":
        b = box(kp)
        return cls(kp, b, None, 0.0) if b is None else cls(kp, b, root_px(kp), size_px(kp))


class Tracker:
    """Tracks of every person in view. update(people) -> the track id of each person.

    fps -- frames per second (the gate is per frame); max_speed -- body sizes per second;
    max_lost_s -- a track missed this long ends (its person, when back, gets a new id).
    """

    def __init__(self, fps: float = 30.0, max_speed: float = 6.0, max_lost_s: float = 1.0,
                 image_wh: tuple[int, int] | None = None):
        self.max_step = max_speed / fps
        self.max_lost = max(1, round(max_lost_s * fps))
        self.image_wh = image_wh
        self.tracks: dict[int, Track] = {}
        self.next_id = 0
        self.ended: list[Track] = []

    def new_track(self, kp: np.ndarray) -> Track:
        t = Track(self.next_id, kp, root_px(kp), size_px(kp), box=box(kp),
                  prominence=prominence(kp, self.image_wh))
        self.tracks[t.id] = t
        self.next_id += 1
        return t

    def update(self, people: list[np.ndarray]) -> list[int | None]:
        """people: [(25, 3)] of one frame -> [track id or None (untrackable: < 3 keypoints)]."""
        ids: list[int | None] = [None] * len(people)
        seen = [Seen.of(kp) for kp in people]
        ok = [i for i, m in enumerate(seen) if m.box is not None]
        pairs = sorted((t.cost(seen[i]), tid, i) for tid, t in self.tracks.items() for i in ok
                       if t.gate(seen[i], self.max_step))
        used_t, used_p = set(), set()
        for _, tid, i in pairs:                      # greedy: cheapest pair first
            if tid in used_t or i in used_p:
                continue
            used_t.add(tid), used_p.add(i)
            self.tracks[tid].update(people[i], self.image_wh)
            ids[i] = tid
        for tid in list(self.tracks):
            if tid not in used_t:
                t = self.tracks[tid]
                t.missed += 1
                if t.missed > self.max_lost:
                    self.ended.append(self.tracks.pop(tid))
        for i in ok:
            if i not in used_p:
                ids[i] = self.new_track(people[i]).id
        return ids


class Performer:
    """The one person a live single-performer run follows, on top of a Tracker.

    step(people) -> (index into people or None, state, track id or -1). The performer is
    chosen when there is none (start, or its track ended) as the most prominent trackable
    person of the frame; at the very first choice `person` = N takes the N-th most prominent.
    """

    def __init__(self, tracker: Tracker, person: int = 0):
        self.tracker, self.person = tracker, int(person)
        self.track_id = -1
        self.was_lost = False
        self.chosen = 0                              # performers chosen so far

    def step(self, people: list[np.ndarray]) -> tuple[int | None, str, int]:
        ids = self.tracker.update(people)
        if self.track_id in self.tracker.tracks:
            if self.track_id in ids:
                state = "reacquired" if self.was_lost else "tracked"
                self.was_lost = False
                return ids.index(self.track_id), state, self.track_id
            self.was_lost = True
            return None, "lost", self.track_id
        cand = [i for i, t in enumerate(ids) if t is not None]
        if not cand:
            return None, ("lost" if self.track_id >= 0 else "none"), -1
        order = sorted(cand, key=lambda i: prominence(people[i], self.tracker.image_wh), reverse=True)
        k = order[min(self.person, len(order) - 1)] if self.chosen == 0 else order[0]
        self.track_id, self.was_lost = ids[k], False
        self.chosen += 1
        return k, "new", self.track_id


def plan_performer(ids_per_frame: list[list[int | None]], totals: dict[int, float],
                   person: int = 0) -> list[int]:
    """Offline choice (a source that can read the whole take first): the wanted track id per
    frame, -1 for none. The performer is the track with the most prominence summed over the
    take (`person` = N: the N-th most); when it ends, the most prominent track still going
    after that; and so on. So a bystander alone in the first frames is never taken for the
    main person, who comes later: those frames are "none"."""
    first, last = {}, {}
    for f, ids in enumerate(ids_per_frame):
        for t in ids:
            if t is not None:
                first.setdefault(t, f)
                last[t] = f
    want = [-1] * len(ids_per_frame)
    order = sorted(totals, key=lambda t: totals[t], reverse=True)
    if not order:
        return want
    cur = order[min(person, len(order) - 1)]
    start = 0
    while True:
        for f in range(max(start, first[cur]), last[cur] + 1):
            want[f] = cur
        after = [t for t in order if last[t] > last[cur]]
        if not after:
            return want
        start, cur = last[cur] + 1, after[0]


def plan_states(ids_per_frame: list[list[int | None]], want: list[int]) -> list[str]:
    """The STATES of a planned performer, frame by frame."""
    out, shown, was_lost = [], -1, False         # shown: the last performer track seen
    for ids, w in zip(ids_per_frame, want):
        if w < 0 or w not in ids:
            out.append("lost" if shown >= 0 else "none")
            was_lost = True
        elif w != shown:
            out.append("new")
            shown, was_lost = w, False
        else:
            out.append("reacquired" if was_lost else "tracked")
            was_lost = False
    return out


def max_speed_option():
    """The `max_speed` option of every source that tracks people (a fresh field per class)."""
    return option(6.0, "tracking: the fastest a person moves, in body sizes per second "
                       "(6: 10 m/s for 1.7 m); a faster jump is another person", "sizes/s")


def max_lost_s_option():
    """The `max_lost_s` option of every source that tracks people."""
    return option(1.0, "tracking: a person missed this long ends their track (the performer is "
                       "given up; back later: a new id)", "s")


class Crowd:
    """Up to `n` people at once (`--people N`), on top of a Tracker: each chosen track holds a
    slot 0..n-1 until its track ends; a free slot goes to the most prominent person of the frame
    not yet chosen (`rank`: track id -> a score that wins over the frame's prominence, e.g. the
    take's summed prominence when the whole take is known). A chosen track that misses a frame is
    `lost` in it (no keypoints), `reacquired` when back; a track given up is never chosen again.

    step(people) -> [(slot, track id, index into people or None, state)] in slot order.
    """

    def __init__(self, tracker: Tracker, n: int, rank: dict | None = None):
        self.tracker, self.n, self.rank = tracker, int(n), rank
        self.slots: dict[int, int] = {}              # track id -> slot
        self.missed: set[int] = set()                # chosen tracks lost in the last frame
        self.given_up: set[int] = set()

    def step(self, people: list[np.ndarray]) -> list[tuple[int, int, int | None, str]]:
        ids = self.tracker.update(people)
        return self.assign(ids, people, set(self.tracker.tracks))

    def assign(self, ids: list[int | None], people: list[np.ndarray],
               alive: set[int]) -> list[tuple[int, int, int | None, str]]:
        """ids: the track of each person of the frame; alive: the tracks not ended yet."""
        for t in [t for t in self.slots if t not in alive]:
            del self.slots[t]
            self.missed.discard(t)
            self.given_up.add(t)
        new = set()
        free = sorted(set(range(self.n)) - set(self.slots.values()))
        if free:
            cand = [i for i, t in enumerate(ids) if t is not None and t not in self.slots
                    and t not in self.given_up]
            wh = self.tracker.image_wh
            cand.sort(key=lambda i: (self.rank.get(ids[i], 0.0) if self.rank else 0.0,
                                     prominence(people[i], wh)), reverse=True)
            for i in cand[:len(free)]:
                self.slots[ids[i]] = free.pop(0)
                new.add(ids[i])
        out = []
        for t, slot in sorted(self.slots.items(), key=lambda ts: ts[1]):
            if t in new:
                out.append((slot, t, ids.index(t), "new"))
            elif t in ids:
                out.append((slot, t, ids.index(t), "reacquired" if t in self.missed else "tracked"))
                self.missed.discard(t)
            else:
                out.append((slot, t, None, "lost"))
                self.missed.add(t)
        return out


def people_option():
    """The `people` option of every source that can find several people."""
    return option(1, "how many people to capture at once (--people N): each gets its own track, "
                     "clean-up, contacts and reconstruction (docs/people.md); 1: the performer alone",
                  "people")
