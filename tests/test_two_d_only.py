"""Frames with 2D keypoints only (OpenPose JSON): the terms and rules that keep a pose seen in
3D are not applied there (from 2D alone the body's depth wanders from frame to frame; on the
real take's JSON they cost 20-50 mm of live PA-MPJPE, docs/eval-real.md)."""
import dataclasses

import numpy as np

from planted.kinematics import skeleton as sk
from planted.nodes import _solver as S
from planted.nodes.recon import ReconNode, _Row
from planted.stream.layout import FOOT_POINT_INDEX
from planted.stream.messages import Frame

CAM = (600.0, 600.0, 320.0, 240.0)


def test_stage_two_keeps_stage_ones_legs_only_in_frames_with_3d():
    W = 6
    x = np.tile(sk.rest_pose() * [1, -1, -1] + [0, 0, 4.0], (W, 1, 1))
    mask3d = np.zeros((W, sk.J), bool)
    mask3d[:2, :25] = True                                    # 3D keypoints in frames 0 and 1 only
    pb = S.Problem.empty(W, cam=CAM, mask3d=mask3d, pose1_m=x + 0.01, weights=S.Weights(huber=1e9))
    rows = lambda p: sum(t.r.size for t in S.terms(x, p, 2))   # noqa: E731
    off = dataclasses.replace(pb, weights=dataclasses.replace(pb.weights, sigma_pose1_m=0.0))
    assert rows(pb) - rows(off) == 2 * 12 * 3                 # 12 leg joints, x y z, 2 frames
    no3d = dataclasses.replace(pb, mask3d=np.zeros_like(mask3d))
    assert rows(no3d) == rows(dataclasses.replace(off, mask3d=no3d.mask3d))     # none without 3D


def _rows(node: ReconNode, with_3d: bool) -> np.ndarray:
    """Three window rows whose left toe is found in contact from the second frame while its
    detection stays put (a lock found a frame late by the causal model); returns the lock weights (3, 4)."""
    x = sk.rest_pose() * [1, -1, -1] + [0, 0, 4.0]
    uv = np.c_[CAM[0] * x[:, 0] / x[:, 2] + CAM[2], CAM[1] * x[:, 1] / x[:, 2] + CAM[3]]
    conf = (np.arange(sk.J) < 25).astype(float)
    node.x = np.tile(x, (3, 1, 1))
    lock = np.array([[0, 0, 0, 0], [1, 0, 0, 0], [1, 0, 0, 0]], float)
    node.rows.clear()
    for t in range(3):
        node.rows.append(_Row(Frame(frame=t, t_ns=t, meta={"contacts_variant": "causal"}), uv, conf, x, conf > 0 if with_3d else np.zeros(sk.J, bool),
                              lock[t], lock[t], lock[t], True))
    return lock


def test_a_late_found_lock_is_held_to_the_shown_frame_live_only_with_3d():
    for lag, with_3d, held in ((0, True, True), (0, False, False), (4, False, True)):
        node = ReconNode(lag=lag, lock_onset=True)
        lock = _rows(node, with_3d)
        onset = node._late_onset(lock, CAM)
        assert bool(onset[0, 0]) is held, (lag, with_3d)
        assert not onset[:, 1:].any() and not onset[1].any()
    assert FOOT_POINT_INDEX[0] == sk.INDEX["LBigToe"]                    # the lock above is the left toe
