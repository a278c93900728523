"""The BODY_25 kinematic tree: FK/IK round trip, rest pose conventions."""
import numpy as np

from planted.kinematics import quat, skeleton as sk
from planted.stream.layout import BODY_25, INDEX


def _random_pose(n, seed=0):
    rng = np.random.default_rng(seed)
    lengths = sk.DEFAULT_LENGTHS_M * rng.uniform(0.8, 1.2, sk.J)
    lrot = quat.normalize(rng.normal(size=(n, sk.J, 4)))
    root = rng.normal(size=(n, 3))
    return lengths, lrot, root


def test_tree_covers_body25_and_the_torso_with_midhip_root():
    assert len(sk.PARENTS) == sk.J == len(BODY_25) + 2 and sk.NAMES[:25] == BODY_25
    assert sk.PARENTS[INDEX["MidHip"]] == -1 and (sk.PARENTS == -1).sum() == 1
    assert sorted(sk.ORDER) == list(range(sk.J))
    # the torso: MidHip -> Spine -> Chest -> Neck; hips on the pelvis, shoulders on the chest
    assert [sk.NAMES[sk.PARENTS[sk.INDEX[n]]] for n in ("Spine", "Chest", "Neck", "RShoulder", "LHip")] == \
        ["MidHip", "Spine", "Chest", "Chest", "MidHip"]
    seen = set()
    for j in sk.ORDER:                       # parents come before children in ORDER
        assert sk.PARENTS[j] < 0 or sk.PARENTS[j] in seen
        seen.add(j)


def test_rest_pose_is_tpose_y_up_facing_z_left_is_plus_x():
    p = sk.rest_pose()
    assert p[INDEX["LHip"], 0] > 0 > p[INDEX["RHip"], 0]
    assert p[INDEX["LWrist"], 0] > 0.6 and abs(p[INDEX["LWrist"], 1] - p[INDEX["LShoulder"], 1]) < 1e-9
    assert p[INDEX["Neck"], 1] > 0 > p[INDEX["LAnkle"], 1]
    assert p[INDEX["LBigToe"], 2] > p[INDEX["LHeel"], 2] and p[INDEX["Nose"], 2] > 0


def test_fk_keeps_bone_lengths():
    lengths, lrot, root = _random_pose(50)
    p = sk.fk(lrot, root, lengths)
    assert np.allclose(sk.bone_lengths(p)[:, sk.BONES], lengths[sk.BONES], atol=1e-12)
    assert np.allclose(p[:, sk.ROOT], root)


def test_fk_ik_round_trip_within_1mm():
    lengths, lrot, root = _random_pose(200, seed=1)
    p = sk.fk(lrot, root, lengths)
    lrot2, root7 = sk.ik(p)
    assert np.allclose(np.linalg.norm(lrot2, axis=-1), 1.0)
    p2 = sk.fk(lrot2, root7[..., :3], lengths)
    assert np.abs(p2 - p).max() < 1e-3
    assert np.abs(p2 - p).max() < 1e-9        # in fact exact to float precision
    leaves = [j for j in range(sk.J) if not sk.CHILDREN[j]]
    assert np.allclose(lrot2[:, leaves], [1, 0, 0, 0])


def test_ik_chains_exact_for_any_directions_with_consistent_lengths():
    """Limbs, feet and head chains need no rigidity: any directions are reproduced."""
    lengths, lrot, root = _random_pose(20, seed=2)
    p = sk.fk(lrot, root, lengths)
    rng = np.random.default_rng(3)
    for j in sk.ORDER:                        # re-aim every non-branch-child bone at random
        par = sk.PARENTS[j]
        if par < 0 or par in sk.BRANCHES:
            continue
        d = rng.normal(size=(20, 3))
        d /= np.linalg.norm(d, axis=-1, keepdims=True)
        shift = p[:, par] + d * lengths[j] - p[:, j]
        sub = [j] + [k for k in range(sk.J) if _is_descendant(k, j)]
        p[:, sub] += shift[:, None]
    lrot2, root7 = sk.ik(p)
    assert np.abs(sk.fk(lrot2, root7[..., :3], lengths) - p).max() < 1e-9


def _is_descendant(k, j):
    while sk.PARENTS[k] >= 0:
        k = sk.PARENTS[k]
        if k == j:
            return True
    return False


def test_branch_pairs_hold_under_rotation():
    lengths, lrot, root = _random_pose(10, seed=4)
    p = sk.fk(lrot, root, lengths)
    pairs, d = sk.branch_pairs(lengths)
    got = np.linalg.norm(p[:, pairs[:, 0]] - p[:, pairs[:, 1]], axis=-1)
    assert np.allclose(got, d)


def test_retract_equals_fk_of_ik():
    lengths, lrot, root = _random_pose(30, seed=5)
    p = sk.fk(lrot, root, lengths) + np.random.default_rng(6).normal(0, 0.03, (30, sk.J, 3))
    lr, r7 = sk.ik(p, lengths)
    want = sk.fk(lr, r7[..., :3], lengths)
    assert np.abs(sk.retract(p, lengths) - want).max() < 1e-9
    assert np.allclose(sk.bone_lengths(want)[:, sk.BONES], lengths[sk.BONES])


def test_retract_feet_first_keeps_heels_and_is_representable():
    rng = np.random.default_rng(7)
    lengths = sk.DEFAULT_LENGTHS_M
    lrot = quat.normalize(np.array([1.0, 0, 0, 0]) + rng.normal(0, 0.15, (30, sk.J, 4)))
    p = sk.fk(lrot, rng.normal(size=(30, 3)), lengths)
    noisy = p + rng.normal(0, 0.01, p.shape)
    q = sk.retract(noisy, lengths, feet_first=True)
    lr, r7 = sk.ik(q)
    assert np.abs(sk.fk(lr, r7[..., :3], lengths) - q).max() < 1e-6
    for s in "LR":
        hip, ankle, heel = (INDEX[s + n] for n in ("Hip", "Ankle", "Heel"))
        a = noisy[:, heel] + sk._unit(noisy[:, ankle] - noisy[:, heel]) * lengths[heel]
        reach = np.linalg.norm(a - q[:, hip], axis=-1) < lengths[INDEX[s + "Knee"]] + lengths[ankle] - 1e-3
        assert reach.sum() > 10                   # reachable heels stay exactly where they were
        assert np.abs(q[reach, heel] - noisy[reach, heel]).max() < 1e-9


_MIRROR = np.array([sk.INDEX[("R" + n[1:]) if n[0] == "L" else ("L" + n[1:]) if n[0] == "R" else n] for n in sk.NAMES])


def _mirror(p):
    """Swap left and right joints and negate X: the pose's mirror image."""
    q = p[..., _MIRROR, :].copy()
    q[..., 0] *= -1
    return q


def test_ik_and_retract_are_mirror_symmetric():
    """The mirror image of a pose retracts to the mirror image of its retraction: no side is
    fitted first (a branch that fitted LHip/LShoulder exactly put its error on the right)."""
    lengths, lrot, root = _random_pose(30, seed=8)
    lengths = 0.5 * (lengths + lengths[_MIRROR])
    p = sk.fk(lrot, root, lengths) + np.random.default_rng(9).normal(0, 0.03, (30, sk.J, 3))
    for feet_first in (False, True):
        q = sk.retract(p, lengths, feet_first=feet_first)
        qm = sk.retract(_mirror(p), lengths, feet_first=feet_first)
        assert np.abs(_mirror(qm) - q).max() < 1e-9
    lr, r7 = sk.ik(_mirror(p), lengths)
    assert np.abs(_mirror(sk.fk(lr, r7[..., :3], lengths)) - sk.retract(p, lengths)).max() < 1e-9


def test_retract_feet_first_per_leg():
    """A (..., 2) mask: the masked legs reach their heels by IK, the others are a plain retraction."""
    lengths, lrot, root = _random_pose(20, seed=10)
    p = sk.fk(lrot, root, lengths) + np.random.default_rng(11).normal(0, 0.02, (20, sk.J, 3))
    mask = np.zeros((20, 2), bool)
    mask[::2, 0] = True
    mask[1::3, 1] = True
    q = sk.retract(p, lengths, feet_first=mask)
    plain, both = sk.retract(p, lengths), sk.retract(p, lengths, feet_first=True)
    for side, s in enumerate("LR"):
        leg = [INDEX[s + n] for n in ("Knee", "Ankle", "Heel", "BigToe", "SmallToe")]
        m = mask[:, side]
        assert np.abs(q[m][:, leg] - both[m][:, leg]).max() < 1e-12
        assert np.abs(q[~m][:, leg] - plain[~m][:, leg]).max() < 1e-12
    lr, r7 = sk.ik(q)
    assert np.abs(sk.fk(lr, r7[..., :3], lengths) - q).max() < 1e-6


def test_compiled_retract_equals_numpy_bits():
    """kinematics/_retract.py is the numpy retraction operation for operation: same bits, for
    every leg / toe combination, one frame or a window, near-straight and folded legs."""
    rng = np.random.default_rng(7)
    for trial in range(40):
        lengths, lrot, root = _random_pose(6, seed=trial)
        x = sk.fk(lrot, root, lengths) + rng.normal(0, 0.03 if trial % 2 else 0.3, (6, sk.J, 3))
        ff, toe = rng.random((6, 2)) > 0.5, rng.random((6, 2)) > 0.5
        for args in ((x, lengths), (x, lengths, True), (x, lengths, ff, toe), (x[2], lengths, ff[2], toe[2])):
            got, want = sk.retract(*args), sk.retract_numpy(*args)
            assert got.shape == want.shape and np.array_equal(got, want), np.abs(got - want).max()
    assert not np.array_equal(sk.retract(x, lengths, ff, toe), sk.retract(x, lengths))   # the legs really moved


def test_compiled_ik_equals_numpy_ik():
    """kinematics/_ik.py against skeleton.ik_numpy: random poses (noisy, so the branch fits
    are inexact), one frame or a batch, given or measured lengths, and a bone turned exactly
    against its rest direction (the half-turn case)."""
    rng = np.random.default_rng(11)
    cases = []
    for trial in range(30):
        lengths, lrot, root = _random_pose(4, seed=trial)
        x = sk.fk(lrot, root, lengths) + rng.normal(0, 0.01 * (trial % 3), (4, sk.J, 3))
        cases += [(x, lengths), (x[1], lengths), (x,), (x[2],)]
    folded = sk.rest_pose()
    knee, ankle = INDEX["RKnee"], INDEX["RAnkle"]
    folded[[ankle, INDEX["RHeel"], INDEX["RBigToe"], INDEX["RSmallToe"]]] += 2 * (folded[knee] - folded[ankle])
    cases.append((folded,))
    for args in cases:
        (got, groot), (want, wroot) = sk.ik(*args), sk.ik_numpy(*args)
        assert got.shape == want.shape and groot.shape == wroot.shape
        assert np.abs(got - want).max() < 1e-12 and np.abs(groot - wroot).max() < 1e-12
    lrot, root = sk.ik(folded)
    assert np.allclose(sk.fk(lrot, root[:3], sk.bone_lengths(folded)), folded, atol=1e-9)
