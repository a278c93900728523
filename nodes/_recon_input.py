"""ReconNode's input side: reading a frame's arrays (checked, mapped to BODY_25, with rows
for the skeleton's torso joints that nothing observes), the lock
target from contact states / probabilities, and the camera (given, or assumed once per stream)."""
from __future__ import annotations

import numpy as np

from planted.kinematics import skeleton as sk
from planted.nodes._recon_init import MIN_JOINTS
from planted.stream.layout import FOOT_POINT_INDEX, K25, to_body25
from planted.stream.messages import Camera, Frame

# Image sizes tried, smallest first, when a frame carries no intrinsics and no image_width /
# image_height option: the smallest holding the first frame's keypoints, then fixed for the
# whole stream (a switch mid-stream changes the focal length: the reconstruction would jump).
_IMAGE_SIZES = ((640, 480), (1280, 720), (1920, 1080), (720, 1280), (1080, 1920), (2560, 1440), (3840, 2160))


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
