"""ReconNode's input side (nodes/_recon_input.py): limbs whose 3D keypoints disagree with their
own 2D (a detector reading the person facing the other way in 3D only) are swapped back or
dropped before the solve."""
import numpy as np

from planted.kinematics import skeleton as sk
from planted.nodes._recon_input import _LIMBS_3D
from planted.nodes.recon import ReconNode
from planted.stream.layout import INDEX

CAM = (1500.0, 1500.0, 540.0, 960.0)                  # fx, fy, cx, cy of a portrait 1080 x 1920 image


def _body():
    """(J, 3) a body 3.5 m in front of the camera (y down), facing it, in a wide side step,
    the left foot a little forward, the arms out, and its 2D (J, 2) px, conf (J,), mask (J,)."""
    p = sk.rest_pose() * [1, -1, -1]                 # facing the camera: its left on the image's right
    p[[INDEX[n] for n in ("LKnee", "LAnkle", "LHeel", "LBigToe", "LSmallToe")]] += [0.3, 0.0, -0.1]
    p = p + [0.1, 0.0, 3.5]
    uv = np.c_[CAM[0] * p[:, 0] / p[:, 2] + CAM[2], CAM[1] * p[:, 1] / p[:, 2] + CAM[3]]
    seen = np.arange(sk.J) < 25                       # the torso joints are never observed
    return p, uv, seen.astype(float), seen


def _mirrored(p):
    """The same body read facing the other way: left and right exchanged, depth reflected
    about the root (its 2D stays where it was)."""
    m = p.copy()
    for left, right in ((_LIMBS_3D[0], _LIMBS_3D[2]), (_LIMBS_3D[1], _LIMBS_3D[3])):
        m[np.r_[left, right]] = p[np.r_[right, left]]
        m[np.r_[left, right], 2] = 2 * p[sk.ROOT, 2] - m[np.r_[left, right], 2]
    return m


def test_a_limb_read_mirrored_in_3d_is_swapped_back():
    node = ReconNode()
    p, uv, conf, seen = _body()
    obs, m3 = node._gate_3d(uv, conf, p.copy(), seen, CAM)              # agrees with its 2D: as it is
    assert np.array_equal(obs, p) and np.array_equal(m3, seen)
    obs, m3 = node._gate_3d(uv, conf, _mirrored(p), seen, CAM)
    assert np.allclose(obs[seen], p[seen], atol=1e-9) and np.array_equal(m3, seen)
    assert node.counters["limb_3d_swapped"] == 2 and node.counters["limb_3d_gated"] == 0
    off = ReconNode(limb_3d_gate=0)                                      # the option turns it off
    obs, _ = off._gate_3d(uv, conf, _mirrored(p), seen, CAM)
    assert np.array_equal(obs, _mirrored(p))


def test_a_limb_whose_3d_is_far_from_its_2d_is_dropped():
    node = ReconNode()
    p, uv, conf, seen = _body()
    bad = p.copy()
    arm = [INDEX[n] for n in ("RShoulder", "RElbow", "RWrist")]
    bad[arm] += [0.0, -0.6, 0.0]                      # the right arm's 3D 60 cm off (its 2D is right)
    obs, m3 = node._gate_3d(uv, conf, bad, seen, CAM)
    assert not m3[arm].any() and m3[seen & ~np.isin(np.arange(sk.J), arm)].all()
    assert node.counters["limb_3d_gated"] == 1


def test_the_limb_gates_median_and_distances_are_numpys():
    from planted.nodes._recon_input import _dist_px, _median
    rng = np.random.default_rng(0)
    for n in range(1, 14):
        for _ in range(50):
            v = rng.normal(size=n) * np.exp(rng.normal(size=n) * 3)
            assert _median(v) == np.median(v)
            a, b = rng.normal(size=(n, 2)) * 300, rng.normal(size=(n, 2)) * 300
            assert np.array_equal(_dist_px(a, b), np.linalg.norm(a - b, axis=1))
    assert np.isnan(_median(np.array([1.0, np.nan, 2.0])))


def test_a_limb_pair_swapped_beside_one_kept_is_not_reflected_against_it():
    """The body turned 35 degrees (hips and shoulders have depth across them), its legs' 3D
    labels swapped but not reflected (the clean-up's own 3D guard swapped the arms and not the
    legs: real take cam02): swapped back, the legs face the way the arms do; reflecting them
    about the root would turn the pelvis away from the thorax (the gated 3D 155-165 mm
    PA-MPJPE there, 110-135 not reflected)."""
    p, _, conf, seen = _body()
    c, s = np.cos(np.radians(35)), np.sin(np.radians(35))
    root = p[sk.ROOT].copy()
    p = (p - root) @ np.array([[c, 0, -s], [0, 1, 0], [s, 0, c]]) + root      # turned about the vertical
    uv = np.c_[CAM[0] * p[:, 0] / p[:, 2] + CAM[2], CAM[1] * p[:, 1] / p[:, 2] + CAM[3]]
    legs = np.r_[_LIMBS_3D[0], _LIMBS_3D[2]]
    swapped = p.copy()
    swapped[legs] = p[np.r_[_LIMBS_3D[2], _LIMBS_3D[0]]]
    node = ReconNode()
    obs, m3 = node._gate_3d(uv, conf, swapped, seen, CAM)
    assert node.counters["limb_3d_swapped"] == 1
    assert np.allclose(obs[seen], p[seen], atol=1e-9), np.abs(obs - p)[seen].max()
    # the same legs read facing the other way (reflected too) are reflected back
    facing = swapped.copy()
    facing[legs, 2] = 2 * p[sk.ROOT, 2] - facing[legs, 2]
    obs, _ = ReconNode()._gate_3d(uv, conf, facing, seen, CAM)
    assert np.allclose(obs[seen], p[seen], atol=1e-9)


def test_a_face_read_behind_the_chest_is_turned_to_the_front():
    """The 3D nose 10 cm behind the neck of a body facing the camera (a mirrored reading's face
    beside arms swapped back: real take cam02) is reflected through the neck's frontal plane;
    a face in front of the chest is kept as it is."""
    p, uv, conf, seen = _body()
    face = [INDEX[n] for n in ("Nose", "LEye", "REye", "LEar", "REar")]
    p[face] += [0.0, 0.0, -0.1]                        # the face 10 cm in front (towards the camera)
    uv = np.c_[CAM[0] * p[:, 0] / p[:, 2] + CAM[2], CAM[1] * p[:, 1] / p[:, 2] + CAM[3]]
    node = ReconNode()
    obs, _ = node._gate_3d(uv, conf, p.copy(), seen, CAM)
    assert np.array_equal(obs, p) and node.counters["face_3d_reflected"] == 0
    behind = p.copy()
    neck_z = p[INDEX["Neck"], 2]
    behind[face, 2] = 2 * neck_z - p[face, 2]          # the same face behind the neck
    obs, _ = node._gate_3d(uv, conf, behind, seen, CAM)
    assert node.counters["face_3d_reflected"] == 1
    assert np.allclose(obs[face], p[face], atol=1e-9)
