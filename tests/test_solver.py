"""The window problem: analytic Jacobians vs finite differences, banded normal equations,
LM descent and determinism."""
import numpy as np
import pytest

from planted.kinematics import quat, skeleton as sk
from planted.nodes import _solver as S

CAM = (600.0, 600.0, 320.0, 240.0)


def _problem(W=8, seed=0, rel3d=False, zv_image=False, huber=1e9):
    rng = np.random.default_rng(seed)
    lrot = quat.normalize(np.array([1.0, 0, 0, 0]) + rng.normal(0, 0.1, (W, sk.J, 4)))
    x = sk.fk(lrot, np.array([0.0, 0.2, 3.0]) + rng.normal(0, 0.01, (W, 3)), sk.DEFAULT_LENGTHS_M)
    x = x * [1, -1, -1] + [0, 0, 6.0]                       # camera frame, facing the camera
    obs = x + rng.normal(0, 0.01, x.shape)
    uv = np.stack([obs[..., 0] / obs[..., 2] * CAM[0] + CAM[2], obs[..., 1] / obs[..., 2] * CAM[1] + CAM[3]], -1)
    pb = S.Problem.empty(
        W, uv_px=uv, conf2d=rng.uniform(0.2, 1, (W, sk.J)) * (rng.random((W, sk.J)) > 0.1), cam=CAM,
        zref_m=x[:, sk.ROOT, 2], obs3d_m=obs, mask3d=rng.random((W, sk.J)) > 0.2, rel3d=rel3d,
        emit_m=obs, emitted=np.arange(W) < W // 2, emit_foot=(rng.random((W, 4)) > 0.5) * 1.0,
        zv=(rng.random((W, 4)) > 0.4) * rng.uniform(0.3, 1, (W, 4)), floor=(rng.random((W, 4)) > 0.5) * 1.0,
        plane=(np.array([0.0, -0.98, -0.2]) / np.linalg.norm([0, -0.98, -0.2]), 1.0), penetration=True,
        zv_image=zv_image, weights=S.Weights(huber=huber))
    return x, pb


@pytest.mark.parametrize("stage", [1, 2])
@pytest.mark.parametrize("rel3d,zv_image", [(False, False), (True, False), (False, True)])
def test_jacobian_matches_finite_differences(stage, rel3d, zv_image):
    x, pb = _problem(rel3d=rel3d, zv_image=zv_image)
    x = x + np.random.default_rng(1).normal(0, 0.005, x.shape)
    J = S.jacobian(x, pb, stage).toarray()
    flat, eps = x.ravel(), 1e-6
    cols = np.arange(0, flat.size, 5)
    fd = np.empty((J.shape[0], len(cols)))
    for n, i in enumerate(cols):
        d = np.zeros_like(flat)
        d[i] = eps
        fd[:, n] = (S.residuals((flat + d).reshape(x.shape), pb, stage)
                    - S.residuals((flat - d).reshape(x.shape), pb, stage)) / (2 * eps)
    assert np.abs(J).max() > 100                               # the terms are really there
    assert np.abs(J[:, cols] - fd).max() < 1e-4 * max(1.0, np.abs(J).max())


def test_banded_normal_equations_equal_dense():
    x, pb = _problem(W=6, zv_image=True)
    J = S.jacobian(x, pb, 2).toarray()
    r = S.residuals(x, pb, 2)
    ab, g, cost = S.normal_equations(x, pb, 2)
    H = J.T @ J
    full = np.zeros_like(H)
    for k in range(ab.shape[0]):
        i = np.arange(H.shape[0] - k)
        full[i + k, i] = ab[k, :H.shape[0] - k]
    assert np.abs(np.tril(H) - full).max() < 1e-6 * np.abs(H).max()
    assert np.allclose(g, J.T @ r)
    assert cost == pytest.approx(0.5 * r @ r)


def test_solve_descends_and_is_deterministic():
    x, pb = _problem(W=10, seed=3, huber=2.5)
    x0 = x + np.random.default_rng(4).normal(0, 0.02, x.shape)
    proj = lambda y: sk.retract(y, sk.DEFAULT_LENGTHS_M)   # noqa: E731
    a, st = S.solve(x0, pb, 2, 4, project=proj)
    b, _ = S.solve(x0, pb, 2, 4, project=proj)
    assert a.tobytes() == b.tobytes()
    assert S.cost(a, pb, 2) < 0.5 * S.cost(x0, pb, 2)
    assert np.isfinite(a).all()


def test_free_from_holds_early_frames_and_rows_slices():
    x, pb = _problem(W=8, seed=5)
    x0 = x + 0.01
    y, _ = S.solve(x0, pb, 1, 2, free_from=3)
    assert np.array_equal(y[:3], x0[:3]) and not np.allclose(y[3:], x0[3:])
    sub = pb.rows(5)
    assert sub.W == 3 and sub.uv_px.shape == (3, sk.J, 2) and not sub.zv[0].any()
    assert S.residuals(x[5:], sub, 2).size > 0


def test_unseen_joints_are_held_only_in_frames_with_3d():
    """The hold term (an unseen joint keeps its pose relative to the root) needs 3D elsewhere
    on the body: from 2D alone it let the body drift through the floor on the real take."""
    import dataclasses
    x, pb = _problem(W=6, seed=3)
    pb = dataclasses.replace(pb, conf2d=pb.conf2d * (np.arange(sk.J) != 4), emitted=np.zeros(6, bool),
                             mask3d=pb.mask3d & (np.arange(sk.J) != 4))   # joint 4 unseen everywhere
    n_with_3d = sum(t.r.size for t in S.terms(x, pb, 1))
    n_2d_only = sum(t.r.size for t in S.terms(x, dataclasses.replace(pb, mask3d=np.zeros_like(pb.mask3d)), 1))
    n_off = sum(t.r.size for t in S.terms(x, dataclasses.replace(
        pb, weights=dataclasses.replace(pb.weights, sigma_hold_m=0.0)), 1))
    hold_rows = n_with_3d - n_off
    assert hold_rows >= 3 * 5            # joint 4 held in frames 1..5 (x, y, z each)
    n_2d_only_off = sum(t.r.size for t in S.terms(x, dataclasses.replace(
        pb, mask3d=np.zeros_like(pb.mask3d), weights=dataclasses.replace(pb.weights, sigma_hold_m=0.0)), 1))
    assert n_2d_only == n_2d_only_off    # no hold rows without 3D


def test_a_planted_foot_carries_the_body_by_the_observed_root_to_foot_vector():
    """sigma_tie_m: over a locked step the root moves as the 3D keypoints' root-to-foot vector
    changes (here 4 cm towards the camera); without the tie only the per-frame 3D terms carry it."""
    import dataclasses
    x, pb = _problem(W=2, seed=4, rel3d=True)
    obs = x.copy()
    obs[1] = x[0]
    obs[1, sk.ROOT, 2] -= 0.04                           # the root comes 4 cm closer; the foot stays
    zv = np.zeros((2, 4))
    zv[1] = 1.0
    pb = dataclasses.replace(pb, obs3d_m=obs, mask3d=np.ones((2, sk.J), bool), conf2d=np.zeros((2, sk.J)),
                             emitted=np.array([True, False]), emit_m=x, zv=zv, floor=np.zeros((2, 4)),
                             penetration=False)
    x0 = np.stack([x[0], x[0]])
    moved = {}
    for tie in (0.01, 0.0):
        w = dataclasses.replace(pb.weights, sigma_tie_m=tie)
        xs, _ = S.solve(x0, dataclasses.replace(pb, weights=w), 2, 5, free_from=1)
        moved[tie] = xs[1, sk.ROOT, 2] - x0[1, sk.ROOT, 2]
    assert abs(moved[0.01] + 0.04) < 0.002                  # measured 1.4 mm off
    assert abs(moved[0.0] + 0.04) > 0.004                   # without it 6 mm (the legs carry it weakly)
    # A 3D foot that is not the window's foot (here 20 cm off: mislabelled) carries nothing.
    far = obs.copy()
    far[:, S.FOOT] += [0.2, 0.0, 0.0]
    xs, _ = S.solve(x0, dataclasses.replace(pb, obs3d_m=far), 2, 5, free_from=1)
    off = dataclasses.replace(pb, obs3d_m=far, weights=dataclasses.replace(pb.weights, sigma_tie_m=0.0))
    assert np.allclose(xs, S.solve(x0, off, 2, 5, free_from=1)[0])
