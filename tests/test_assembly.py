"""The compiled normal equations (nodes/_assembly.py) equal the numpy assembly to the bit:
on synthetic windows of every term kind, on a term mixing scalar and full slots (as a new
cost term may), and on the window problems a ReconNode really solves on a walk; the terms
built in the kernel (`standard_terms`) equal those `_solver.terms` declares."""
import dataclasses

import numpy as np
import pytest

from planted.nodes import _assembly as _asm, _solver as S
from tests.test_recon import _frames, walk  # noqa: F401  (the module fixture)
from tests.test_solver import _problem


def _same(x, pb, stage, compiled=S.normal_equations):
    a1, g1, c1 = S.normal_equations_numpy(x, pb, stage)
    a2, g2, c2 = compiled(x, pb, stage)
    assert a1.shape == a2.shape and np.array_equal(a1, a2), np.abs(a1 - a2).max()
    assert np.array_equal(g1, g2), np.abs(g1 - g2).max()
    assert c1 == c2
    return a2


def test_the_compiled_terms_follow_the_term_declarations():
    assert S.standard_terms_current(), (
        "nodes/_solver.py's term declarations (TERM_DECLARATIONS) changed: make "
        "nodes/_assembly.standard_terms build the same terms (the tests below check it to the bit), then "
        f"set _assembly.TERMS_FINGERPRINT = {S.terms_fingerprint()!r}; until then Terms are built in numpy")


def _every_term(W, seed, rel3d, zv_image):
    """A window where every term has rows: the pelvis term on, a frame without 3D (trunk),
    unseen joints (hold), stage 1's pose (pose1), foot points below the floor."""
    x, pb = _problem(W=W, seed=seed, rel3d=rel3d, zv_image=zv_image, huber=2.5)
    rng = np.random.default_rng(seed)
    x = x + rng.normal(0, 0.01, x.shape)
    mask3d, conf2d = pb.mask3d.copy(), pb.conf2d.copy()
    mask3d[W // 2] = False                                   # no 3D: the trunk term
    conf2d[1:, 10:14] = 0.0
    mask3d[1:, 10:14] = False                                # unseen: the hold term
    n, d = pb.plane
    d = -float(np.median(x[:, S.PEN_JOINTS] @ n))            # half the foot points below the floor
    pb = dataclasses.replace(pb, mask3d=mask3d, conf2d=conf2d, plane=(n, d),
                             pose1_m=x + rng.normal(0, 0.02, x.shape),
                             weights=dataclasses.replace(pb.weights, sigma_pelvis_m=0.02))
    return x, pb


@pytest.mark.parametrize("stage", [1, 2])
@pytest.mark.parametrize("rel3d,zv_image", [(False, False), (True, False), (True, True)])
def test_the_terms_built_in_the_kernel_equal_the_declared_ones(stage, rel3d, zv_image):
    for W, seed in ((3, 0), (6, 1), (8, 2)):
        x, pb = _every_term(W, seed, rel3d, zv_image)
        S.normal_equations_terms(x, pb, stage)              # caches the constant terms' J^T J
        a1, g1, c1 = S.normal_equations_terms(x, pb, stage)
        out = S._normal_equations_standard(x, pb, stage)
        assert out is not None                               # the kernel built them, no fallback
        a2, g2, c2 = out
        assert np.array_equal(a1, a2), np.abs(a1 - a2).max()
        assert np.array_equal(g1, g2), np.abs(g1 - g2).max()
        assert c1 == c2
        _same(x, pb, stage)
        kinds = {len(tm.slots) for tm in S.terms(x, pb, stage)}
        assert kinds >= {1, 2, 3, 4}                         # scalar, pair, torso and the 4-slot terms


def test_the_kernels_cost_is_numpys_pairwise_sum():
    rng = np.random.default_rng(0)
    for n in list(range(0, 300)) + [511, 512, 513, 1000, 4097]:
        a = rng.normal(size=n) * np.exp(rng.normal(size=n) * 4)
        assert _asm._pairwise(a) == np.sum(a), n


@pytest.mark.parametrize("stage", [1, 2])
@pytest.mark.parametrize("rel3d,zv_image,huber", [(False, False, 1e9), (True, False, 2.5), (False, True, 2.5)])
def test_compiled_assembly_equals_numpy_bits(stage, rel3d, zv_image, huber):
    assert S.COMPILED                              # the default path is the compiled one
    for W in (3, 6, 8):
        x, pb = _problem(W=W, rel3d=rel3d, zv_image=zv_image, huber=huber)
        x = x + np.random.default_rng(W).normal(0, 0.01, x.shape)
        ab = _same(x, pb, stage)
        assert np.abs(ab).max() > 100              # a real band, not zeros on both sides


def test_a_term_mixing_scalar_and_full_slots(monkeypatch):
    """A new term's slots may pair a scalar slot with a full one, repeat a base array, have
    no rows (nothing active in this window) or more than four slots."""
    x, pb = _problem(W=5)
    rng = np.random.default_rng(3)
    base = S._base(np.array([2, 3, 4, 4]), np.array([0, 5, 9, 20]))
    extra = [S.Term(rng.normal(size=(4, 3)), [(base, rng.normal(size=4)), (base - S.NV, rng.normal(size=(4, 3, 3)))]),
             S.Term(rng.normal(size=(4, 2)), [(base, rng.normal(size=(4, 2, 3))), (base, rng.normal(size=(4, 2, 3)))]),
             S.Term(rng.normal(size=(4, 3)), [(base, S._eye(0.7, 4)), (base - 2 * S.NV, S._eye(-0.7, 4))]),
             S.Term(np.zeros((0, 3)), [(base[:0], S._eye(0.5, 0)), (base[:0], np.zeros((0, 3, 3)))]),   # no rows
             S.Term(rng.normal(size=(4, 3)), [(base - k * S.NV // 3, rng.normal(size=4)) for k in range(6)])]   # > 4 slots
    real = S.terms
    monkeypatch.setattr(S, "terms", lambda x, pb, stage: real(x, pb, stage) + extra)
    _same(x, pb, 2)


def test_a_term_wider_than_the_band_is_refused(monkeypatch):
    x, pb = _problem(W=5)
    far = S._base(np.array([4]), np.array([0]))
    bad = S.Term(np.ones((1, 3)), [(far, S._eye(1.0, 1)), (far - 3 * S.NV, S._eye(-1.0, 1))])
    real = S.terms
    monkeypatch.setattr(S, "terms", lambda x, pb, stage: real(x, pb, stage) + [bad])
    with pytest.raises(AssertionError, match="further apart than the band"):
        S.normal_equations(x, pb, 2)


def test_recon_windows_assemble_to_the_same_bits(walk, monkeypatch):  # noqa: F811
    from planted.nodes.recon import ReconNode
    seen = []
    real = S.normal_equations

    def check(x, pb, stage):
        seen.append(stage)
        _same(x, pb, stage)
        return real(x, pb, stage)
    monkeypatch.setattr(S, "normal_equations", check)
    node = ReconNode()
    for f in list(_frames(*walk))[:30]:
        node.process(f)
    assert len(seen) > 40 and set(seen) == {1, 2}


def test_changed_declarations_fall_back_to_terms_built_in_numpy(monkeypatch):
    x, pb = _every_term(6, 3, True, False)
    calls = []
    real = S.normal_equations_terms
    monkeypatch.setattr(S, "normal_equations_terms", lambda *a: calls.append(1) or real(*a))
    monkeypatch.setattr(_asm, "TERMS_FINGERPRINT", "written for other terms")
    monkeypatch.setattr(S, "_CHECKED", [None, False])
    _same(x, pb, 2)
    assert calls and not S.standard_terms_current()
