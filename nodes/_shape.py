"""Per-person bone lengths for the reconstruction node (the paper's constant-shape term).

From the 3D keypoints of the first `shape_s` seconds: per-bone length with the keypoint
noise's inflation taken out (`Lengths._debiased`), left and right averaged (a body is
symmetric; it halves the noise); bones never observed get their default
length times the median ratio of the observed ones. What is measured are BODY_25 distances
(kinematics/skeleton.OBS_PARENTS: the trunk MidHip-Neck, the shoulder width Neck-Shoulder);
the torso's unobserved segments MidHip-Spine-Chest-Neck split the measured trunk by the
stature proportions of skeleton.TORSO_FRACTIONS (skeleton.lengths_from_observed).
Then refined by 2 % per frame towards the running median of the last 300 frames (10 % every 5th frame) until `refine_s`, then held. Without 3D keypoints the
defaults (a 1.7 m adult, kinematics/skeleton.DEFAULT_LENGTHS_M) times `scale` are used.
"""
from __future__ import annotations

import warnings

import numpy as np

from planted.kinematics import skeleton as sk

from ._unflip import mirror_index

_MIRROR = mirror_index(sk.NAMES)
_OBS_PARENT = np.where(sk.OBS_PARENTS < 0, np.arange(sk.J), sk.OBS_PARENTS)


def observed_distances(pos_m: np.ndarray) -> np.ndarray:
    """(..., J, 3) -> (..., J) distance of each joint to its OBS_PARENTS entry (0: none)."""
    return np.linalg.norm(pos_m - pos_m[..., _OBS_PARENT, :], axis=-1)


class Lengths:
    """Per-person bone lengths (J,) from the 3D keypoints' BODY_25 distances, then slow
    refinement. `value` is what was measured times `gain`: the body's size found from a given
    floor (ReconNode._size_from_floor; 1 without one): the 3D keypoints give the body's
    proportions, the floor its size (BlazePose's bodies are ~8 % small on the real take)."""

    def __init__(self, shape_s: float, refine_s: float, scale: float = 1.0):
        self.shape_ns, self.refine_ns = int(shape_s * 1e9), int(refine_s * 1e9)
        self.default = sk.DEFAULT_LENGTHS_M * scale
        self.gain = 1.0
        self.reset()

    @property
    def value(self) -> np.ndarray:
        """(J,) bone lengths, m (read several times per solver step: no new array without a floor's gain)."""
        return self.measured if self.gain == 1.0 else self.measured * self.gain

    def reset(self):
        self.measured = self.default.copy()
        self.samples: list[np.ndarray] = []
        self.updates = 0
        self.t0 = None
        self.state = "default"

    def _robust(self, samples: np.ndarray) -> np.ndarray:
        with np.errstate(all="ignore"):
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", RuntimeWarning)
                med = self._debiased(samples)
                both = np.nanmean(np.stack([med, med[_MIRROR]]), axis=0)   # left/right symmetric
        default = sk.observed_lengths(self.default)
        known = np.isfinite(both) & (sk.OBS_PARENTS >= 0)
        ratio = np.median(both[known] / default[known]) if known.any() else 1.0
        return sk.lengths_from_observed(np.where(known, both, default * ratio))

    @staticmethod
    def _debiased(samples: np.ndarray) -> np.ndarray:
        """(N, J) per-frame bone lengths -> (J,) lengths with the noise inflation taken out.
        Keypoint noise of sigma per axis (of the difference of two joints) makes a measured
        length sqrt(L^2 + 3 sigma^2) on average: a 5 cm eye-to-nose bone under 3 cm noise
        reads 9 cm (seen: eyes 9.1 against 4.8 cm, hips 9.2 against 6.5, while the long
        bones came out 7 % short of the body's scale). sigma^2 is the spread of the long
        bones' (> 20 cm) lengths over time, where the inflation is small; a short bone keeps
        at least half its measured median."""
        med = np.nanmedian(samples, axis=0)
        mad = np.nanmedian(np.abs(samples - med), axis=0) * 1.4826
        long_ = np.isfinite(mad) & (med > 0.2) & (np.sum(np.isfinite(samples), 0) >= 10)
        if not long_.any():
            return med
        var = float(np.median(mad[long_] ** 2))
        lo, hi = np.nanpercentile(samples, [10, 90], axis=0)
        trimmed = np.where((samples >= lo) & (samples <= hi), samples, np.nan)
        sq = np.nanmean(trimmed ** 2, axis=0)
        return np.sqrt(np.maximum(sq - 3 * var, (0.5 * med) ** 2))

    def update(self, kp3d: np.ndarray | None, mask: np.ndarray | None, t_ns: int) -> None:
        if kp3d is None or self.state == "held":
            return
        if self.t0 is None:
            self.t0 = t_ns
        if len(kp3d) < sk.J:                       # BODY_25 rows only: no torso rows
            kp3d, mask = sk.complete_torso(kp3d), np.r_[mask, np.zeros(sk.J - len(mask), bool)]
        ok = mask & mask[_OBS_PARENT] & (sk.OBS_PARENTS >= 0)
        if ok.sum() < 6:
            return
        ln = np.where(ok, observed_distances(kp3d), np.nan)
        self.samples.append(ln)
        self.updates += 1
        del self.samples[:-300]
        age = t_ns - self.t0
        if self.state in ("default", "estimating"):
            self.state = "estimating"
            self.measured = self._robust(np.array(self.samples))
            if age > self.shape_ns and len(self.samples) >= 10:
                self.state = "refining"
        elif self.state == "refining" and self.updates % 5 == 0:          # every 5th frame: 10 %
            self.measured = self.measured + 0.1 * (self._robust(np.array(self.samples)) - self.measured)
            if age > self.refine_ns:
                self.state = "held"
