"""ReconNode's initialisation of a new window row: constant-velocity extrapolation slid onto
the 2D detections, or (first frame) the 3D keypoints' shape placed on the 2D detections by a
translation fit / a T-pose at the depth the 2D bone lengths suggest; and the body's 'up'
(the floor's normal prior before a fit)."""
from __future__ import annotations

import numpy as np

from planted.kinematics import skeleton as sk
from planted.stream.layout import INDEX

MIN_JOINTS = 4                     # fewer observed joints than this: no person in the frame


def body_up(x: np.ndarray) -> np.ndarray:
    """(3,) unit 'up' of a pose (J, 3): the spine and the hips-over-ankles direction
    averaged (a bow tilts the spine, a stride the legs; their mean stays nearer the vertical)."""
    spine = x[INDEX["Neck"]] - x[sk.ROOT]
    legs = x[sk.ROOT] - 0.5 * (x[INDEX["LAnkle"]] + x[INDEX["RAnkle"]])
    u = spine / max(np.linalg.norm(spine), 1e-9) + legs / max(np.linalg.norm(legs), 1e-9)
    return u / max(np.linalg.norm(u), 1e-9)


def translation_from_2d(pose: np.ndarray, uv: np.ndarray, conf: np.ndarray, cam) -> np.ndarray | None:
    """(3,) camera-frame translation that puts a pose (J, 3), shaped but not placed, onto its
    2D detections uv (J, 2) px, conf (J,): the linear least squares of the projection
    equations x_j + t_x = a_j (z_j + t_z) (a_j = (u_j - c_x) / f_x, likewise y), reweighted
    once by the depth so the residuals are image errors. None if too few joints or behind
    the camera."""
    ok = conf > 0
    if ok.sum() < MIN_JOINTS:
        return None
    fx, fy, cx, cy = cam
    p, w = pose[ok], np.sqrt(conf[ok])
    a, b = (uv[ok, 0] - cx) / fx, (uv[ok, 1] - cy) / fy
    one, zero = np.ones_like(a), np.zeros_like(a)
    A = np.concatenate([np.c_[one, zero, -a], np.c_[zero, one, -b]])      # (2N, 3)
    y = np.concatenate([a * p[:, 2] - p[:, 0], b * p[:, 2] - p[:, 1]])
    scale = np.ones(len(a))
    for _ in range(2):
        ww = np.tile(w * scale, 2)
        t, *_ = np.linalg.lstsq(A * ww[:, None], y * ww, rcond=None)
        z = p[:, 2] + t[2]
        if (z < 0.3).any():
            return None
        scale = 1.0 / z
    return t


class InitMixin:
    """Methods of ReconNode (nodes/recon.py) that start a new row of the window."""

    def _rest_cam(self, uv, conf) -> np.ndarray:
        """(J, 3) T-pose in the camera frame (y down), root at 0, facing the camera unless the
        2D hips say the person shows their back (their left hip on the image left)."""
        p = sk.rest_pose(self.lengths.value)
        l, r = INDEX["LHip"], INDEX["RHip"]
        back = conf[l] > 0 and conf[r] > 0 and uv[l, 0] < uv[r, 0]
        return p * ([-1, -1, 1] if back else [1, -1, -1])     # 180 deg about Z or about X

    def _init_row(self, uv, conf, obs3, m3, cam, rel3d) -> np.ndarray:
        """Starting pose (J, 3) of the newest frame: the previous frames extrapolated at
        constant velocity, moved onto the observation; the first frame from the 3D keypoints
        where present, else a T-pose at the depth the 2D bone lengths suggest."""
        prev = None
        if self.x is not None:
            prev = self.x[-1] if len(self.x) < 2 else 2 * self.x[-1] - self.x[-2]
        if prev is None:
            pose = self._rest_cam(uv, conf)
            if m3.sum() >= MIN_JOINTS:                     # the 3D shape where observed
                ref = obs3[sk.ROOT] if m3[sk.ROOT] else obs3[m3].mean(0) - pose[m3].mean(0)
                pose = sk.complete_torso(np.where(m3[:, None], obs3 - ref, pose))
            if m3.sum() >= MIN_JOINTS and (not rel3d or cam is None or conf.sum() == 0):
                ref = obs3[sk.ROOT] if m3[sk.ROOT] else obs3[m3].mean(0) - pose[m3].mean(0)
                return self._project(pose[None] + ref)[0]
            shape = self._project(pose[None])[0]
            if m3.sum() >= MIN_JOINTS and cam is not None:
                # The 3D shape placed on its 2D detections. The bone-length depth below was ~8 %
                # off (a walk at 5.5 m: 45 cm), stage 1 needs ~10 frames to pull it in, and
                # locks from the third frame held the body at that depth for seconds (the
                # legs absorbed it: PA-MPJPE 11.3 against stage 1's 3.5 mm on exact data).
                t = translation_from_2d(shape - shape[sk.ROOT], uv, conf, cam)
                if t is not None:
                    return shape - shape[sk.ROOT] + t
            depth = self._depth_from_2d(uv, conf, cam)
            prev = shape + [0.0, 0.0, depth or 3.0]
        ok = conf > 0
        if cam is not None and ok.sum() >= 2:
            # Slide along the image plane so the observed joints line up (depth unchanged).
            fx, fy, cx, cy = cam
            z = max(prev[sk.ROOT, 2], 0.3)
            ray = np.c_[(uv[ok, 0] - cx) / fx, (uv[ok, 1] - cy) / fy]
            cur = prev[ok, :2] / np.maximum(prev[ok, 2:3], 0.05)
            shift = np.median(ray - cur, axis=0) * z
            return prev + [shift[0], shift[1], 0.0]
        if m3.sum() >= MIN_JOINTS and not rel3d:
            return prev + np.median(obs3[m3] - prev[m3], axis=0)
        return prev.copy()

    def _depth_from_2d(self, uv, conf, cam) -> float | None:
        """Depth of the body from the pixel length of the torso and legs vs the bone lengths."""
        if cam is None:
            return None
        L = sk.observed_lengths(self.lengths.value)     # BODY_25 distances (the trunk, ...)
        ok = conf > 0
        px, m = [], []
        for j in sk.BODY25:
            p = sk.OBS_PARENTS[j]
            if p >= 0 and ok[j] and ok[p] and L[j] > 0.2:
                px.append(np.linalg.norm(uv[j] - uv[p]))
                m.append(L[j])
        if len(px) < 3:
            return None
        f = 0.5 * (cam[0] + cam[1])
        return float(np.clip(f * np.sum(m) / max(np.sum(px), 1e-6) * 0.9, 0.5, 30.0))
