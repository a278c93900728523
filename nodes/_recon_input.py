"""ReconNode's input side: reading a frame's arrays (checked, mapped to BODY_25, with rows
for the skeleton's torso joints that nothing observes), the lock
target from contact states / probabilities, and the camera (given, or assumed once per stream)."""
from __future__ import annotations

import numpy as np

from planted.kinematics import skeleton as sk
from planted.nodes._recon_init import MIN_JOINTS
from planted.stream.layout import FOOT_POINT_INDEX, INDEX, K25, to_body25
from planted.stream.messages import Camera, Frame

# Image sizes tried, smallest first, when a frame carries no intrinsics and no image_width /
# image_height option: the smallest holding the first frame's keypoints, then fixed for the
# whole stream (a switch mid-stream changes the focal length: the reconstruction would jump).
_IMAGE_SIZES = ((640, 480), (1280, 720), (1920, 1080), (720, 1280), (1080, 1920), (2560, 1440), (3840, 2160))
# Limbs whose 3D keypoints are kept or dropped together (_gate_3d), BODY_25 rows.
_LIMBS_3D = tuple(np.array([INDEX[side + j] for j in joints]) for side in "LR" for joints in (
    ("Hip", "Knee", "Ankle", "BigToe", "SmallToe", "Heel"), ("Shoulder", "Elbow", "Wrist")))
# ReconNode's limb_3d_gate (_gate_3d) compares a limb's 3D projection with its 2D, as a share
# of the body's 2D height (median over its joints). Real take, BlazePose placed with the
# calibration: 2 % typically, 4 % at the 99th percentile; a leg read mirrored in 3D but not
# in 2D (cam02, frames 45-75): 33 %.
_LIMB_PAIRS = ((_LIMBS_3D[0], _LIMBS_3D[2]), (_LIMBS_3D[1], _LIMBS_3D[3]))     # (left, right) legs, arms
_FACE = np.array([INDEX[n] for n in ("Nose", "LEye", "REye", "LEar", "REar")])


def _dist_px(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """|a - b| per row of (N, 2): np.linalg.norm(a - b, axis=1), the same sums (x^2 + y^2)."""
    d = a - b
    return np.sqrt(d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1])


def _median(v: np.ndarray) -> float:
    """np.median of a short 1D array, the same value (the middle one, or the mean of the
    two middle ones as (a + b) / 2), without np.median's overhead (~10 us a call)."""
    s = np.sort(v)
    n = len(s)
    if n == 0 or np.isnan(s[-1]):
        return np.nan
    h = n // 2
    return s[h] if n % 2 else (s[h - 1] + s[h]) / 2


class InputMixin:
    """Methods of ReconNode (nodes/recon.py) that read its input."""

    def _observe(self, f: Frame):
        where = f"{f.source or 'frame'} #{f.frame}"
        kp2 = f.get("keypoints2d")
        kp3 = f.get("keypoints3d")
        if f.layout != "BODY_25":
            try:
                kp2 = None if kp2 is None else to_body25(kp2, f.layout)
                kp3 = None if kp3 is None else to_body25(np.c_[kp3, np.any(kp3 != 0, 1)], f.layout)[:, :3]
            except (KeyError, ValueError) as e:
                self.reject(where, f"layout {f.layout!r} unusable ({e}): keypoints ignored")
                kp2 = kp3 = None
        if kp2 is not None and (kp2.shape != (K25, 3) or not np.isfinite(kp2).all()):
            self.reject(where, f"keypoints2d {list(kp2.shape)} not a finite [25, 3]: ignored")
            kp2 = None
        if kp3 is not None and (kp3.shape != (K25, 3) or not np.isfinite(kp3).all()):
            self.reject(where, f"keypoints3d {list(kp3.shape)} not a finite [25, 3]: ignored")
            kp3 = None
        uv = np.zeros((K25, 2))
        conf = np.zeros(K25)
        if kp2 is not None:
            uv, conf = kp2[:, :2].astype(np.float64), np.clip(kp2[:, 2], 0, 1).astype(np.float64)
            if self.calib is not None and self.calib.dist.any() and conf.any():
                uv = np.where(conf[:, None] > 0, self._calib_for(f).undistort_px(uv), uv)
            if conf.any() and self.cam_guess is None:   # the smallest common size holding them
                need = uv[conf > 0].max(0)
                fits = [wh for wh in _IMAGE_SIZES if wh[0] >= need[0] and wh[1] >= need[1]]
                self.cam_guess = np.array(fits[0] if fits else need * 1.05, np.float64)
        obs3 = np.zeros((K25, 3))
        m3 = np.zeros(K25, bool)
        if kp3 is not None and self.kp3d_mode != "off":
            obs3 = kp3.astype(np.float64)
            m3 = np.any(obs3 != 0, axis=1) & (obs3[:, 2] > 0.05)
        cs = f.get("contact_state")
        cp = f.get("contacts")
        # Lock target in [0, 1]: the state, scaled by how sure the contact model is (a
        # probability just over the threshold locks softly; 0.5 + prob_span and up fully).
        if cs is not None and cs.shape == (4,):
            contact = cs.astype(np.float64)
        elif cp is not None and cp.shape == (4,):
            contact = (cp > self.contact_threshold).astype(np.float64)
        else:
            contact = np.zeros(4)
        if cp is not None and cp.shape == (4,) and self.prob_span > 0:
            # An unseen foot point gets p near 0.5 from the contact model while its state
            # holds: then the state alone decides (an occluded planted foot stays planted).
            seen = conf[FOOT_POINT_INDEX] > 0
            contact = np.where(seen, contact * np.clip((cp - 0.5) / self.prob_span, 0.0, 1.0), contact)
        # What the contact model says, whatever the lock mode: the floor is fitted from it
        # (ground mode locks nothing but still needs a floor to keep the feet above).
        evidence = contact
        if self.foot_lock == "always":
            contact = np.ones(4)
        elif self.foot_lock in ("never", "ground"):
            contact = np.zeros(4)
        person = int((conf > 0).sum()) >= MIN_JOINTS or int(m3.sum()) >= MIN_JOINTS
        # Rows for the skeleton's joints: the torso joints (after the BODY_25 ones) are never observed.
        uv, conf, obs3, m3 = (np.concatenate([a, np.zeros((sk.J - K25,) + a.shape[1:], a.dtype)])
                              for a in (uv, conf, obs3, m3))
        return uv, conf, obs3, m3, contact, evidence, person, cs is not None or cp is not None

    def _gate_3d(self, uv, conf, obs3, m3, cam) -> tuple[np.ndarray, np.ndarray]:
        """(obs3, m3) with a limb pair's 3D swapped back where it was read mirrored against
        the 2D (left on the right's 2D and back), then without the limbs whose 3D still
        disagrees with their 2D. The detector
        can read a limb mirrored in 3D and not in 2D (the clean-up judges each on its own):
        BlazePose on the real take's cam02 kept the legs' 3D mirrored for 30 frames while
        the 2D was right, and the window, held to that 3D, needed 10 frames to come back
        (frames of 140 mm PA-MPJPE against the input's 90). uv (J, 2) px, conf (J,),
        obs3 (J, 3) camera frame, m3 (J,) bool, cam (fx, fy, cx, cy)."""
        seen = (conf > 0) & m3
        share = self.limb_3d_gate
        if cam is None or seen.sum() < 4 or share <= 0:
            return obs3, m3
        fx, fy, cx, cy = cam
        z = np.maximum(obs3[:, 2], 0.05)
        proj = np.empty((len(obs3), 2))                                      # (J, 2) px
        proj[:, 0] = fx * obs3[:, 0] / z + cx
        proj[:, 1] = fy * obs3[:, 1] / z + cy
        height_px = np.ptp(uv[conf > 0, 1])
        obs3, out = obs3.copy(), m3.copy()
        swapped = []
        for left, right in _LIMB_PAIRS:
            ok = seen[left] & seen[right]
            if ok.sum() < 2:
                continue
            l, r = left[ok], right[ok]
            kept = _median(_dist_px(proj[np.r_[l, r]], uv[np.r_[l, r]]))
            swap = _median(_dist_px(proj[np.r_[l, r]], uv[np.r_[r, l]]))
            if kept > share * height_px and swap < 0.5 * kept:
                both_sides, mirrored = np.r_[left, right], np.r_[right, left]
                obs3[both_sides] = obs3[mirrored]
                out[both_sides] = m3[mirrored]
                proj[both_sides] = proj[mirrored]
                swapped.append(both_sides)
                self.counters["limb_3d_swapped"] += 1
        if swapped:
            self._reflect_swapped(obs3, out, swapped)
        self._face_forward(obs3, out)
        err = _dist_px(proj, uv)
        for limb in _LIMBS_3D:
            both = seen[limb] & out[limb]
            if both.any() and _median(err[limb[both]]) > share * height_px:
                out[limb] = False
                self.counters["limb_3d_gated"] += 1
        return obs3, out

    @staticmethod
    def _reflect_swapped(obs3, m3, swapped: list) -> None:
        """Limb pairs swapped back by _gate_3d (rows `swapped`, each (2n,) left then right),
        their depth reflected about the root where the body was read facing the other way.
        Both pairs swapped: the 3D read the whole body mirrored, reflected. One pair swapped
        (the other kept, e.g. the clean-up's own 3D guard swapped the arms but not the legs):
        reflected only if that turns its axis (left minus right, the hips' or the shoulders')
        nearer the other pair's, as a pelvis and a thorax face the same way. Reflected
        regardless, a leg pair swapped back beside arms that were not read mirrored faced
        the other way from them (real take cam02, frames 46-64: PA-MPJPE of the gated 3D
        155-165 mm reflected, 110-135 not). obs3 (J, 3), m3 (J,) changed in place."""
        if len(swapped) == len(_LIMB_PAIRS):
            for rows in swapped:
                obs3[rows, 2] = 2 * obs3[sk.ROOT, 2] - obs3[rows, 2]
            return
        rows = swapped[0]
        other = next(np.r_[l, r] for l, r in _LIMB_PAIRS if not np.array_equal(np.r_[l, r], rows))
        (a, b), (c, d) = (rows[0], rows[len(rows) // 2]), (other[0], other[len(other) // 2])
        if not (m3[[a, b, c, d]].all() and m3[sk.ROOT]):
            return
        axis, ref = obs3[a] - obs3[b], obs3[c] - obs3[d]
        flip = np.array([1.0, 1.0, -1.0])
        if (axis * flip) @ ref > axis @ ref:
            obs3[rows, 2] = 2 * obs3[sk.ROOT, 2] - obs3[rows, 2]

    def _face_forward(self, obs3, m3) -> None:
        """A face read behind the chest (the nose more than 5 cm behind the neck along the
        thorax's forward, (LShoulder - RShoulder) x (Neck - MidHip)) is reflected through the
        neck's frontal plane: a head does not look backwards over its shoulders. After a
        mirrored reading whose arms were swapped back and its face not (real take cam02,
        frames 59-64: the nose 310-320 mm off), the window's head turned to face backwards and
        stayed so for 15 frames. obs3 (J, 3), m3 (J,) changed in place."""
        need = [INDEX[n] for n in ("LShoulder", "RShoulder", "Neck", "Nose")] + [sk.ROOT]
        if not m3[need].all():
            return
        fwd = np.cross(obs3[INDEX["LShoulder"]] - obs3[INDEX["RShoulder"]], obs3[INDEX["Neck"]] - obs3[sk.ROOT])
        fwd /= max(np.linalg.norm(fwd), 1e-9)
        neck = obs3[INDEX["Neck"]]
        if (obs3[INDEX["Nose"]] - neck) @ fwd > -0.05:
            return
        face = _FACE[m3[_FACE]]
        obs3[face] -= 2 * ((obs3[face] - neck) @ fwd)[:, None] * fwd
        self.counters["face_3d_reflected"] += 1

    def _calib_for(self, f: Frame):
        """The calibration (recon option `calibration`) for this frame's image size."""
        c = f.camera or self.calib.camera
        return self.calib.for_image(c.width, c.height)

    def _camera(self, f: Frame):
        if self.calib is not None:
            c = self._calib_for(f).camera
            return (c.fx, c.fy, c.cx, c.cy), "calibration"
        if f.camera is not None:
            c = f.camera
            return (c.fx, c.fy, c.cx, c.cy), "frame"
        w, h = (1280, 720) if self.cam_guess is None else self.cam_guess
        c = Camera.from_fov(int(w), int(h), 60.0)
        return (c.fx, c.fy, c.cx, c.cy), "assumed"

    def _rel3d(self, f: Frame) -> bool:
        if self.kp3d_mode == "auto":
            return not (f.source.startswith("oakd") or f.meta.get("keypoints3d_depth", False))
        return self.kp3d_mode == "relative"
