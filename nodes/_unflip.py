"""Left/right label swaps of a detector, undone before the clean-up filters (nodes/cleanup.py).

A single-view detector sometimes reads a person mirrored: BlazePose on the real 4-camera take
(cam02) labels the participant's left side as right in 33 of 100 frames, in episodes of 1-25
frames; the swapped 2D lies 14-20 px from the reference, the labelled one 150-290 px. Taken as
it is, every limb jumps across the body and back: OneEuro smears the jump over several
frames, the contact model sees the feet exchange, and the reconstruction needs 5-10 frames to
come back after each episode (PA-MPJPE 200+ mm there). OpenPose does the same to the legs
alone (offline/synth.py models it).

Per body part (legs, arms, face), the new detection is compared with where the accepted
keypoints were heading (constant velocity): when the part read mirrored lies much closer
(summed distance under `ratio` of the labelled one's, the labelled one further than
`min_frac` of the body's size), that part is read swapped. 2D and 3D are judged each on its
own (one guard each, in px and in metres): BlazePose's 3D flips with its 2D, but a 2D
detector's swap says nothing about a 3D source beside it. Motion is continuous at the frame rate, so a real
turn never looks like a swap, and a side-on view (both sides on one line) never passes the
distance test. A part swapped for longer than `max_frames` in a row is the detector's
stable reading again (a first frame read mirrored must not mirror the whole take).
Batched over leading axes, like the Cleaner that uses it.
"""
from __future__ import annotations

import numpy as np

_PARTS = {"legs": ("Hip", "Knee", "Ankle", "Heel", "Toe"),
          "arms": ("Shoulder", "Elbow", "Wrist", "Pinky", "Index", "Thumb"),
          "face": ("Eye", "Ear")}


def mirror_index(names: tuple) -> np.ndarray:
    """(K,) index of each keypoint's mirror image by name (LHip <-> RHip; Nose -> itself)."""
    at = {n: i for i, n in enumerate(names)}
    flip = {"L": "R", "R": "L"}
    return np.array([at.get(flip[n[0]] + n[1:], i) if n[:1] in flip and n[1:2].isupper() else i
                     for i, n in enumerate(names)])


class FlipGuard:
    """Per-part left/right swaps of (..., K, D) keypoints, one array's; see the module docstring.

    names     -- keypoint names of the layout (stream/layout.LAYOUTS)
    ratio     -- swap when the mirrored part is closer than this fraction of the labelled one
    min_frac  -- and the labelled part is further than this share of the body's size (its extent)
    max_frac  -- a part further than this either way fits neither: it is not a reference
    max_frames-- a part swapped this many frames in a row is read as labelled again
    max_age   -- a keypoint last seen longer ago than this (frames) is not compared
    """

    def __init__(self, names: tuple, ratio: float = 0.5, min_frac: float = 0.03, max_frac: float = 0.1,
                 max_frames: int = 60, max_age: int = 5):
        self.mirror = mirror_index(names)
        sided = self.mirror != np.arange(len(names))
        # (P, K) bool: which keypoints belong to each part (both sides)
        self.parts = np.array([[sided[i] and any(w in n for w in words) for i, n in enumerate(names)]
                               for words in _PARTS.values()])
        self.ratio, self.min_frac, self.max_frac = ratio, min_frac, max_frac
        self.max_frames, self.max_age = max_frames, max_age
        self.reset()

    def reset(self) -> None:
        self.last = None               # (..., K, D) last accepted (unswapped) position per keypoint
        self.vel = None                # (..., K, D) its motion per frame (0 unless seen in consecutive frames)
        self.age = None                # (..., K) frames since it was seen
        self.run = None                # (..., P) frames each part has been swapped in a row
        self.swapped = 0               # frame-parts swapped since the start (a count for stats)

    def __call__(self, val: np.ndarray, present: np.ndarray) -> np.ndarray:
        """val (..., K, D) positions (2D px or 3D m), present (..., K) bool -> (..., K) index of
        the row to read for each keypoint (itself, or its mirror where its part is swapped)."""
        ok = present
        if self.last is None or self.last.shape != val.shape:
            self.last = np.zeros(val.shape)
            self.vel = np.zeros(val.shape)
            self.age = np.full(ok.shape, self.max_age + 1)
            self.run = np.zeros(ok.shape[:-1] + (len(self.parts),), int)
        m = self.mirror
        ref = self.age <= self.max_age
        both = ok & ok[..., m] & ref & ref[..., m]                              # (..., K)
        # Judged against a constant-velocity prediction: two legs passing each other between
        # frames (a run seen side-on at 30 fps) are not a swap.
        pred = self.last + self.vel * (self.age + 1)[..., None]
        d_id = np.linalg.norm(val - pred, axis=-1)
        d_sw = np.linalg.norm(val[..., m, :] - pred, axis=-1)
        w = both[..., None, :] & self.parts                                   # (..., P, K)
        s_id = (w * d_id[..., None, :]).sum(-1)
        s_sw = (w * d_sw[..., None, :]).sum(-1)
        n = np.maximum(w.sum(-1), 1)
        lo = np.where(ok[..., None], val, np.inf).min(-2)
        hi = np.where(ok[..., None], val, -np.inf).max(-2)
        size = np.linalg.norm(np.nan_to_num(hi - lo, posinf=0.0, neginf=0.0), axis=-1)    # (...,)
        flip = (w.sum(-1) >= 2) & (s_sw < self.ratio * s_id) & (s_id / n > self.min_frac * size[..., None])
        self.run = np.where(flip, self.run + 1, 0)
        flip &= self.run <= self.max_frames
        self.swapped += int(flip.sum())
        per_k = (flip[..., :, None] & self.parts).any(-2)                        # (..., K)
        idx = np.where(per_k, m, np.arange(len(m)))
        val = np.take_along_axis(val, idx[..., None], -2)
        # A part that fits neither way (a detector's half-way frame between two readings, e.g.
        # both shoulders on one point) does not become the reference: the next frame is
        # judged against the last part that fitted.
        odd = (w.sum(-1) >= 2) & (np.minimum(s_id, s_sw) / n > self.max_frac * size[..., None])
        ok = np.take_along_axis(ok, idx, -1) & ~(odd[..., :, None] & self.parts).any(-2)
        step = np.where((self.age == 0)[..., None], val - self.last, 0.0)
        self.vel = np.where(ok[..., None], step, self.vel)
        self.last = np.where(ok[..., None], val, self.last)
        self.age = np.where(ok, 0, self.age + 1)
        return idx


def swap_rows(a: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """a (..., K, C) read at idx (..., K) along the keypoint axis."""
    return np.take_along_axis(a, idx[..., None], -2)
