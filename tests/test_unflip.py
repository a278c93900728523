"""Left/right swaps of a detector undone before the clean-up filters (nodes/_unflip.py)."""
import numpy as np

from planted.kinematics import skeleton as sk
from planted.nodes._unflip import FlipGuard, mirror_index
from planted.nodes.cleanup import CleanupNode, clean_sequence
from planted.stream.layout import BLAZEPOSE_33, BODY_25, INDEX
from tests.test_cleanup import frames_of, run_node

DT = 16_666_667                    # 60 fps, as the real take
M = mirror_index(BODY_25)


def person_px(T: int, yaw_deg_per_frame: float = 0.0, yaw0_deg: float = 0.0) -> np.ndarray:
    """(T, 25, 3) a T-pose walking sideways at 3 m, turning about the vertical; 1000 px focal."""
    p = sk.rest_pose()[:25] * [1, -1, 1]             # camera frame: y down
    out = np.zeros((T, 25, 3))
    for t in range(T):
        a = np.radians(yaw0_deg + yaw_deg_per_frame * t)
        rot = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
        x = p @ rot.T + [0.01 * t, 0.0, 3.0]
        out[t, :, :2] = 1000 * x[:, :2] / x[:, 2:] + [640, 360]
        out[t, :, 2] = 0.9
    return out


def test_mirror_index_pairs_sides_by_name():
    assert M[INDEX["LHip"]] == INDEX["RHip"] and M[INDEX["RBigToe"]] == INDEX["LBigToe"]
    assert M[INDEX["Nose"]] == INDEX["Nose"] and M[INDEX["MidHip"]] == INDEX["MidHip"]
    b = mirror_index(BLAZEPOSE_33)
    assert BLAZEPOSE_33[b[BLAZEPOSE_33.index("LEyeInner")]] == "REyeInner"
    assert b[BLAZEPOSE_33.index("MouthLeft")] == BLAZEPOSE_33.index("MouthLeft")    # not an L/R prefix


def test_a_mirrored_episode_is_swapped_back_2d_and_3d():
    truth = person_px(40)
    kp = truth.copy()
    kp3 = person_px(40)[..., :3] * [1e-3, 1e-3, 0] + [0, 0, 3.0]          # a 3D reading beside it (m)
    seen = kp.copy(), kp3.copy()
    kp[10:18], kp3[10:18] = kp[10:18][:, M], kp3[10:18][:, M]               # the whole body read mirrored
    legs = np.isin(np.arange(25), [9, 10, 11, 12, 13, 14, 19, 20, 21, 22, 23, 24])[:, None]
    kp[25:28] = np.where(legs, kp[25:28][:, M], kp[25:28])                      # the 2D legs alone
    node = CleanupNode(smooth=False)
    out = run_node(node, frames_of(kp, kp3, t=np.arange(40) * DT))
    got = np.array([f["keypoints2d"] for f in out])
    assert np.abs(got[..., :2] - truth[..., :2]).max() < 1e-3
    assert np.abs(np.array([f["keypoints3d"] for f in out]) - seen[1]).max() < 1e-5     # 3D legs kept at 25-27
    assert node.counters["lr_swapped"] == 2 * 8 * 3 + 3            # 2D and 3D: 8 frames x 3 parts; 2D legs
    off = run_node(CleanupNode(smooth=False, unflip=False), frames_of(kp, kp3, t=np.arange(40) * DT))
    assert np.abs(np.array([f["keypoints2d"] for f in off])[12, :, :2] - truth[12, :, :2]).max() > 100


def test_a_real_turn_and_a_side_on_view_are_not_swapped():
    g = FlipGuard(BODY_25)
    turn = person_px(120, yaw_deg_per_frame=3.0)            # a full turn in 2 s: sides cross in the image
    for f in turn:
        assert np.array_equal(g(f[:, :2], f[:, 2] > 0), np.arange(25))
    side = person_px(30, yaw0_deg=90.0)                     # seen side-on: each side 2 px from the other
    second = M < np.arange(25)                             # the later-listed joint of each pair
    side[:, second, :2] = side[:, M[second], :2] + 2.0
    side[::2] = side[::2][:, M]                             # a label flicker there is noise, no swap
    g = FlipGuard(BODY_25)
    for f in side:
        g(f[:, :2], f[:, 2] > 0)
    assert g.swapped == 0


def test_a_long_mirrored_reading_is_the_detectors_own_again():
    """A mirrored reading that lasts over max_frames is accepted as labelled (a first frame read
    mirrored must not mirror the rest of the take)."""
    kp = person_px(200)
    kp[5:] = kp[5:][:, M]
    out = clean_sequence(kp, np.arange(200) * DT, smooth=False)
    assert np.abs(out[30, :, :2] - kp[30, :, :2]).max() > 100            # swapped back at first
    assert np.abs(out[150, :, :2] - kp[150, :, :2]).max() < 1e-3         # the detector's own after 1 s
