"""Keypoint clean-up (the paper's step 2): fill short gaps, then a OneEuro filter per coordinate.

Reads  keypoints2d (K, 3) [x px, y px, confidence], optional keypoints3d (K, 3) metres
       (a missing row is all zeros), and the frame's t_ns.
Emits  the same frame with both arrays cleaned (float32); everything else untouched.

Gap filling. A keypoint is missing when its confidence is 0 (a 3D row: when it is all zeros).
  - Causal (lookahead_frames D = 0): a keypoint missing for at most max_gap_frames N frames
    since its last observation is filled by holding the last value (fill="hold") or by
    constant-velocity extrapolation from its last two observations (fill="extrapolate").
    Beyond N frames it stays missing.
  - With look-ahead D > 0 the node answers D frames late (the output frame is the one D
    frames back; meta["lag_frames"] grows by D; flush() emits the held tail). A gap whose
    end is within the look-ahead is linearly interpolated (by frame index) when it is at most
    N frames long and left missing when it is longer; a gap whose end is not yet visible is
    filled causally as above.
  - Frames are counted by frame index, so frames dropped in transport count as gap frames.
    An observation older than reset_gap_s is never used.
  - A filled keypoint's confidence is filled_conf_scale (0.5) times the confidence of the
    observation it came from (for interpolation: the smaller of the two ends), so it is
    always below what a detection of the same quality would have, and > 0.
Left/right swaps. Before anything else, a body part (legs, arms, face) that the detector read
  mirrored is swapped back, the 2D and the 3D each judged on its own (nodes/_unflip.py; `unflip`).
Filtering. OneEuro (nodes/oneeuro.py) on x, y of every present 2D keypoint and x, y, z of
  every present 3D row, driven by t_ns: a repeated or backwards timestamp holds the
  previous output, a step over reset_gap_s restarts the filters, a missing keypoint
  restarts its own filter when it comes back, a frame without keypoints3d restarts the 3D
  filters. Confidence is not filtered.
Time jumps. A step over reset_gap_s is a new start for everything: no gap is filled,
  interpolated or extrapolated across it, and the look-ahead stops at it. So takes packed
  end to end with such jumps (offline/synth.py) clean exactly as each would alone.

`clean_sequence` runs a whole (..., T, K, 3) sequence offline through the very same
`Cleaner` the node uses (batched over the leading axes), so its output is bit-identical
to streaming the frames through the node.
"""
from __future__ import annotations

import collections
import dataclasses
from dataclasses import dataclass

import numpy as np

from planted.nodes.base import Node
from planted.nodes._unflip import FlipGuard, swap_rows
from planted.nodes.oneeuro import OneEuro
from planted.stream.layout import LAYOUTS
from planted.stream.messages import Frame
from planted.stream.options import option

# Per-layout OneEuro defaults. 2D in pixels (beta per px/s), 3D in metres (beta per m/s).
# A foot at rest must stay still for the contact model, a stepping foot must not lag by more
# than about a frame: min_cutoff 1.5 Hz removes OpenPose's ~1-2 px jitter at rest, beta 0.02
# opens the cutoff to ~10 Hz at 400 px/s (a brisk step at 1080p).
LAYOUT_DEFAULTS = {
    "BODY_25": dict(min_cutoff_hz=1.5, beta=0.02, d_cutoff_hz=1.0,
                    min_cutoff_3d_hz=1.5, beta_3d=5.0, d_cutoff_3d_hz=1.0),
    "BODY_25B": dict(min_cutoff_hz=1.5, beta=0.02, d_cutoff_hz=1.0,
                     min_cutoff_3d_hz=1.5, beta_3d=5.0, d_cutoff_3d_hz=1.0),
    # BlazePose is smoother than OpenPose frame to frame but noisier in depth.
    "BLAZEPOSE_33": dict(min_cutoff_hz=1.0, beta=0.02, d_cutoff_hz=1.0,
                         min_cutoff_3d_hz=1.0, beta_3d=3.0, d_cutoff_3d_hz=1.0),
}


@dataclass(frozen=True)
class CleanupParams:
    """max_gap_frames    -- longest gap (frames) that is filled; 0 turns filling off
    lookahead_frames  -- D: frames of look-ahead for interpolation (output D frames late)
    fill              -- "hold" or "extrapolate" for gaps whose end is not visible
    filled_conf_scale -- confidence of a filled keypoint relative to its source observation
    min_cutoff_hz, beta, d_cutoff_hz          -- OneEuro for 2D (px); None: layout default
    min_cutoff_3d_hz, beta_3d, d_cutoff_3d_hz -- OneEuro for 3D (m); None: layout default
    reset_gap_s       -- a timestamp step longer than this restarts the filters
    smooth            -- False: gap filling only
    unflip            -- undo a detector's left/right swap of a body part (nodes/_unflip.py)
    layout            -- layout whose defaults apply
    """
    max_gap_frames: int = option(3, "longest gap that is filled; 0 turns filling off", "frames")
    lookahead_frames: int = option(0, "look-ahead D for interpolating a gap's end (output D frames "
                                      "late); 0 live", "frames")
    fill: str = option("hold", "a gap whose end is not visible: hold the last value or extrapolate",
                       choices=("hold", "extrapolate"))
    filled_conf_scale: float = option(0.5, "confidence of a filled keypoint relative to its source, in (0, 1]")
    min_cutoff_hz: float | None = option(None, "OneEuro 2D: jitter at rest; lower is smoother but lags "
                                               "more (none: the layout's default)", "Hz")
    beta: float | None = option(None, "OneEuro 2D: raise until fast moves stop lagging (none: layout default)")
    d_cutoff_hz: float | None = option(None, "OneEuro 2D: cutoff of the speed estimate (none: layout default)", "Hz")
    min_cutoff_3d_hz: float | None = option(None, "OneEuro 3D: jitter at rest (none: layout default)", "Hz")
    beta_3d: float | None = option(None, "OneEuro 3D: speed coefficient (none: layout default)")
    d_cutoff_3d_hz: float | None = option(None, "OneEuro 3D: cutoff of the speed estimate (none: layout default)", "Hz")
    reset_gap_s: float = option(0.5, "a timestamp step longer than this restarts the filters", "s")
    smooth: bool = option(True, "false: gap filling only, no OneEuro")
    unflip: bool = option(True, "swap back a body part the detector read mirrored (left as right), "
                                "judged against the previous frame (nodes/_unflip.py)")
    layout: str = option("BODY_25", "the layout whose defaults apply (default: the first frame's)",
                         choices=tuple(LAYOUT_DEFAULTS))

    def __post_init__(self):
        if self.max_gap_frames < 0 or self.lookahead_frames < 0:
            raise ValueError("max_gap_frames and lookahead_frames must be >= 0")
        if self.fill not in ("hold", "extrapolate"):
            raise ValueError(f"fill must be 'hold' or 'extrapolate', not {self.fill!r}")
        if not 0 < self.filled_conf_scale <= 1:
            raise ValueError("filled_conf_scale must be in (0, 1]")
        if self.layout not in LAYOUT_DEFAULTS:
            raise ValueError(f"no clean-up defaults for layout {self.layout!r}; known: {', '.join(LAYOUT_DEFAULTS)}")
        for k, v in LAYOUT_DEFAULTS[self.layout].items():
            if getattr(self, k) is None:
                object.__setattr__(self, k, v)

    @property
    def reset_gap_ns(self) -> int:
        return int(round(self.reset_gap_s * 1e9))


class GapFiller:
    """Per-keypoint gap filling over (..., K, C) values; see the module docstring."""

    def __init__(self, p: CleanupParams):
        self.p = p
        self.reset()

    def reset(self) -> None:
        self.has_last = None

    def _init(self, val: np.ndarray) -> None:
        rows = val.shape[:-1]
        self.has_last = np.zeros(rows, bool)
        self.last_val = np.zeros(val.shape)
        self.last_conf = np.zeros(rows)
        self.last_frame = np.zeros(rows, np.int64)
        self.last_t = np.zeros(rows, np.int64)
        self.has_prev = np.zeros(rows, bool)
        self.prev_val = np.zeros(val.shape)
        self.prev_frame = np.zeros(rows, np.int64)
        self.prev_t = np.zeros(rows, np.int64)

    def fill(self, val, present, conf, frame: int, t_ns, future=()):
        """val (..., K, C) float64, present (..., K) bool, conf (..., K) float64, t_ns (...) int.
        future: up to D later raw observations as (val, present, conf, frame, t_ns) tuples.

        Returns filled (val, present, conf); then records the raw observation.
        """
        if self.has_last is None or self.last_val.shape != val.shape:
            self._init(val)
        p, n = self.p, self.p.max_gap_frames
        t = np.asarray(t_ns, np.int64)[..., None]                    # (..., 1) over K
        out_val = np.where(present[..., None], val, 0.0)
        out_conf = np.where(present, conf, 0.0)
        out_present = present.copy()
        if n > 0 and self.has_last.any():
            missing = ~present & self.has_last & ((t - self.last_t) <= p.reset_gap_ns)
            since = frame - self.last_frame                            # >= 1 frames
            causal = missing & (since <= n)
            fill_val = self.last_val
            if p.fill == "extrapolate":
                span = self.last_frame - self.prev_frame
                recent = (self.last_t - self.prev_t) <= p.reset_gap_ns      # not across a time jump
                use = (self.has_prev & recent & (span > 0) & (span <= n + 1))[..., None]
                vel = (self.last_val - self.prev_val) / np.where(span > 0, span, 1)[..., None]
                fill_val = np.where(use, self.last_val + vel * since[..., None], self.last_val)
            fill_conf = self.last_conf
            if future:
                f_present = np.stack([np.broadcast_to(f[1], present.shape) for f in future])   # (D, ..., K)
                f_t = np.stack([np.broadcast_to(np.asarray(f[4], np.int64)[..., None], present.shape)
                                for f in future])
                # A time jump over reset_gap ends the look-ahead: nothing after it is used.
                steps = np.diff(np.concatenate([np.broadcast_to(t, present.shape)[None], f_t]), axis=0)
                f_present = f_present & np.logical_and.accumulate(steps <= p.reset_gap_ns, axis=0)
                f_val = np.stack([f[0] for f in future])
                f_conf = np.stack([f[2] for f in future])
                f_frame = np.array([f[3] for f in future], np.int64).reshape((-1,) + (1,) * present.ndim)
                seen = f_present.any(0)
                first = f_present.argmax(0)[None]                       # (1, ..., K)
                nxt_val = np.take_along_axis(f_val, first[..., None], 0)[0]
                nxt_conf = np.take_along_axis(f_conf, first, 0)[0]
                nxt_frame = np.take_along_axis(np.broadcast_to(f_frame, f_present.shape), first, 0)[0]
                nxt_t = np.take_along_axis(f_t, first, 0)[0]
                known = missing & seen                                 # the gap's end is visible
                span = nxt_frame - self.last_frame
                interp = known & (span - 1 <= n) & ((nxt_t - self.last_t) <= p.reset_gap_ns)
                w = (since / np.where(span > 0, span, 1))[..., None]
                i_val = self.last_val + (nxt_val - self.last_val) * w
                fill_val = np.where(interp[..., None], i_val, fill_val)
                fill_conf = np.where(interp, np.minimum(self.last_conf, nxt_conf), fill_conf)
                causal = (causal & ~known) | interp
            out_val = np.where(causal[..., None], fill_val, out_val)
            out_conf = np.where(causal, p.filled_conf_scale * fill_conf, out_conf)
            out_present |= causal
        self._observe(val, present, conf, frame, t)
        return out_val, out_present, out_conf

    def _observe(self, val, present, conf, frame, t) -> None:
        pm = present[..., None]
        self.prev_val = np.where(pm & self.has_last[..., None], self.last_val, self.prev_val)
        self.prev_frame = np.where(present & self.has_last, self.last_frame, self.prev_frame)
        self.prev_t = np.where(present & self.has_last, self.last_t, self.prev_t)
        self.has_prev = np.where(present, self.has_last, self.has_prev)
        self.last_val = np.where(pm, val, self.last_val)
        self.last_conf = np.where(present, conf, self.last_conf)
        self.last_frame = np.where(present, frame, self.last_frame)
        self.last_t = np.where(present, np.broadcast_to(t, present.shape), self.last_t)
        self.has_last = self.has_last | present


class _Channel:
    """Gap filler + OneEuro for one array (2D: x, y with confidence; 3D: x, y, z rows)."""

    def __init__(self, p: CleanupParams, filt: tuple[float, float, float] | None):
        self.gaps = GapFiller(p)
        self.filt = None if filt is None else OneEuro(*filt, reset_gap_ns=p.reset_gap_ns)

    def reset(self) -> None:
        self.gaps.reset()
        if self.filt is not None:
            self.filt.reset()

    def __call__(self, val, present, conf, frame, t_ns, future):
        v, pres, c = self.gaps.fill(val, present, conf, frame, t_ns, future)
        if self.filt is not None:     # the filler and OneEuro both give 0 where ~pres
            v = self.filt(v, np.asarray(t_ns, np.int64)[..., None, None], pres[..., None])
        return v, pres, c


class Cleaner:
    """The clean-up numerics, batched over leading axes; used by CleanupNode and clean_sequence.

    push(kp2d (..., K, 3), kp3d (..., K, 3) or None, t_ns (int or (...)), frame, payload)
    returns finished (kp2d, kp3d or None, payload, n_filled) tuples, D frames behind.
    """

    def __init__(self, p: CleanupParams):
        self.p = p
        f2 = (p.min_cutoff_hz, p.beta, p.d_cutoff_hz) if p.smooth else None
        f3 = (p.min_cutoff_3d_hz, p.beta_3d, p.d_cutoff_3d_hz) if p.smooth else None
        self.c2, self.c3 = _Channel(p, f2), _Channel(p, f3)
        on = p.unflip and p.layout in LAYOUTS
        self.guard = (FlipGuard(LAYOUTS[p.layout]), FlipGuard(LAYOUTS[p.layout])) if on else None   # 2D, 3D
        self.buf: collections.deque = collections.deque()

    def reset(self) -> None:
        self.c2.reset()
        self.c3.reset()
        self.buf.clear()
        if self.guard is not None:
            for g in self.guard:
                g.reset()

    def push(self, kp2d, kp3d, t_ns, frame: int, payload=None) -> list[tuple]:
        kp2d = np.asarray(kp2d, np.float64)
        if self.guard is not None and kp2d.shape[-2] == len(self.guard[0].mirror):
            kp2d = swap_rows(kp2d, self.guard[0](kp2d[..., :2], kp2d[..., 2] > 0))
            if kp3d is not None:
                kp3d = np.asarray(kp3d, np.float64)
                kp3d = swap_rows(kp3d, self.guard[1](kp3d, (kp3d != 0).any(-1)))
        conf = kp2d[..., 2]
        r2 = (kp2d[..., :2], conf > 0, conf)
        if kp3d is None:
            r3 = None
        else:
            kp3d = np.asarray(kp3d, np.float64)
            p3 = (kp3d != 0).any(-1)
            r3 = (kp3d, p3, p3.astype(np.float64))
        self.buf.append((r2, r3, t_ns, int(frame), payload))
        out = []
        while len(self.buf) > self.p.lookahead_frames:
            out.append(self._emit())
        return out

    def flush(self) -> list[tuple]:
        out = []
        while self.buf:
            out.append(self._emit())
        return out

    def _emit(self) -> tuple:
        r2, r3, t_ns, frame, payload = self.buf.popleft()
        fut = list(self.buf)
        v2, p2, c2 = self.c2(*r2, frame, t_ns, [(*f[0], f[3], f[2]) for f in fut])
        kp2 = np.concatenate([v2, c2[..., None]], -1).astype(np.float32)
        filled = int((p2 & ~r2[1]).sum())
        kp3 = None
        if r3 is None:
            # No 3D in this frame: the 3D filler learns nothing (its state would not change)
            # and the 3D filters restart when 3D comes back.
            if self.c3.filt is not None:
                self.c3.filt.reset()
        else:
            none3 = _missing_rows(r3[0].shape)
            fut3 = [(*(none3 if f[1] is None else f[1]), f[3], f[2]) for f in fut]
            kp3 = self.c3(*r3, frame, t_ns, fut3)[0].astype(np.float32)
        return kp2, kp3, payload, filled


def _missing_rows(shape: tuple) -> tuple:
    """(val, present, conf) of an all-missing (..., K, 3) array."""
    return np.zeros(shape), np.zeros(shape[:-1], bool), np.zeros(shape[:-1])


def clean_sequence(kp2d: np.ndarray, t_ns: np.ndarray, kp3d: np.ndarray | None = None,
                   frames: np.ndarray | None = None, **params):
    """Clean whole sequences offline with exactly the node's numerics.

    kp2d  -- (..., T, K, 3) [x px, y px, confidence]
    t_ns  -- (T,) or (..., T) int timestamps
    kp3d  -- optional (..., T, K, 3) metres, missing rows all zeros
    frames-- (T,) frame indices (default 0..T-1)
    params-- CleanupParams fields
    Returns kp2d (..., T, K, 3) float32, or (kp2d, kp3d) when kp3d is given.
    """
    p = params.pop("params", None) or CleanupParams(**params)
    kp2d = np.asarray(kp2d)
    T = kp2d.shape[-3]
    t_ns = np.asarray(t_ns, np.int64)
    frames = np.arange(T) if frames is None else np.asarray(frames)
    c = Cleaner(p)
    out2 = np.zeros(kp2d.shape, np.float32)
    out3 = None if kp3d is None else np.zeros(np.shape(kp3d), np.float32)
    done = []
    for i in range(T):
        k3 = None if kp3d is None else kp3d[..., i, :, :]
        done += c.push(kp2d[..., i, :, :], k3, t_ns[..., i], frames[i], i)
    done += c.flush()
    for k2, k3, i, _ in done:
        out2[..., i, :, :] = k2
        if out3 is not None:
            out3[..., i, :, :] = k3
    return out2 if out3 is None else (out2, out3)


class CleanupNode(Node):
    """Gap filling + OneEuro on keypoints2d/keypoints3d; parameters as CleanupParams.

    Layout defaults come from the first frame's layout unless `layout` is given.
    """
    Options = CleanupParams
    reads, emits = (("keypoints2d",),), ()          # fills and smooths what is there

    def __init__(self, **params):
        super().__init__()
        names = {f.name for f in dataclasses.fields(CleanupParams)}
        unknown = set(params) - names
        if unknown:
            raise TypeError(f"CleanupNode got unknown parameters: {', '.join(sorted(unknown))}")
        self.params = params
        self.p = CleanupParams(**params) if "layout" in params else None
        self.cleaner = None if self.p is None else Cleaner(self.p)

    def _cleaner_for(self, layout: str) -> tuple[Cleaner, list[Frame]]:
        """The cleaner for this layout, and the frames an old one still held (flushed)."""
        lay = layout if layout in LAYOUT_DEFAULTS else "BODY_25"
        held = []
        if self.cleaner is None or (self.p.layout != lay and "layout" not in self.params):
            if self.cleaner is not None:
                held = self._finish(self.cleaner.flush())
            self.p = CleanupParams(**{**self.params, "layout": lay})
            self.cleaner = Cleaner(self.p)
        return self.cleaner, held

    def process(self, frame: Frame) -> list[Frame]:
        c, held = self._cleaner_for(frame.layout)
        kp2 = frame.get("keypoints2d")
        kp3 = frame.get("keypoints3d")
        where = f"{frame.source or 'frame'} #{frame.frame}"
        if kp2 is None or kp2.ndim != 2 or kp2.shape[1] != 3:
            if kp2 is not None:
                self.reject(where, f"keypoints2d has shape {list(kp2.shape)}, want [K, 3]: treated as missing")
            k = 25 if kp3 is None else kp3.shape[0]
            kp2 = np.zeros((k, 3), np.float32)
        if kp3 is not None and kp3.shape != kp2.shape:
            self.reject(where, f"keypoints3d shape {list(kp3.shape)} does not match keypoints2d: dropped")
            kp3 = None
        if c.buf and c.buf[-1][0][0].shape[0] != kp2.shape[0]:     # K changed: start over
            held += self._finish(c.flush())
            c.reset()
        n0 = sum(g.swapped for g in c.guard) if c.guard is not None else 0
        done = c.push(kp2, kp3, frame.t_ns, frame.frame, frame)
        if c.guard is not None:       # body parts read mirrored (2D, 3D), swapped back
            self.counters["lr_swapped"] += sum(g.swapped for g in c.guard) - n0
        return held + self._finish(done)

    def flush(self) -> list[Frame]:
        return [] if self.cleaner is None else self._finish(self.cleaner.flush())

    def reset(self) -> None:
        if self.cleaner is not None:
            self.cleaner.reset()

    def _finish(self, done: list[tuple]) -> list[Frame]:
        out = []
        for kp2, kp3, f, filled in done:
            g = f.copy()
            g.arrays["keypoints2d"] = kp2
            if kp3 is not None:
                g.arrays["keypoints3d"] = kp3
            if self.p.lookahead_frames:
                g.meta["lag_frames"] = int(g.meta.get("lag_frames", 0)) + self.p.lookahead_frames
            self.counters["filled"] += filled
            out.append(g)
        return out
