"""Floor plane fit and the world frame (Y up, floor at y = 0)."""
import numpy as np

from planted.nodes._floor import FloorEstimate, FootLift, fit_plane, plane_from_pitch


def _floor_points(n, height=1.4, pitch=20.0, seed=0, outliers=0):
    """Points on the floor seen by a camera `height` m up looking down by `pitch` deg."""
    rng = np.random.default_rng(seed)
    nrm, d = plane_from_pitch(height, pitch)
    # Any point p with nrm . p + d = 0: start on the plane below the camera, spread in it.
    a = np.cross(nrm, [1.0, 0, 0])
    a /= np.linalg.norm(a)
    b = np.cross(nrm, a)
    p = -d * nrm + rng.uniform(-1.5, 1.5, (n, 1)) * b + rng.uniform(2, 6, (n, 1)) * a * np.sign(a[2] or 1)
    p += rng.normal(0, 0.005, p.shape)
    if outliers:
        p[:outliers] += nrm * rng.uniform(0.2, 0.5, (outliers, 1))
    return p, nrm, d


def test_fit_plane_is_robust_to_outliers():
    p, nrm, d = _floor_points(300, outliers=30)
    n2, d2 = fit_plane(p, np.array([0.0, -1.0, 0.0]))
    assert np.degrees(np.arccos(np.clip(n2 @ nrm, -1, 1))) < 1.0
    assert abs(d2 - d) < 0.02


def test_fit_plane_keeps_prior_normal_without_spread():
    p = np.array([[0.0, 1.4, 3.0]]) + np.random.default_rng(1).normal(0, 0.03, (40, 3))
    n, d = fit_plane(p, np.array([0.0, -1.0, 0.0]))
    assert np.allclose(n, [0, -1, 0]) and abs(d - 1.4) < 0.02


def test_estimate_converges_reports_and_holds():
    p, nrm, d = _floor_points(600, height=1.6, pitch=15.0, seed=2)
    fl = FloorEstimate(hold_s=5.0)
    assert fl.info()["source"] == "default" and not fl.known
    t = 0
    for k in range(0, 600, 4):
        fl.add(p[k:k + 4], t, "contacts")
        t += 33_000_000
    info = fl.info()
    assert info["source"] == "contacts" and fl.known
    assert abs(info["height_m"] - 1.6) < 0.05 and abs(info["pitch_deg"] - 15.0) < 2.0
    held = fl.info()
    fl.add(p[:50] + 1.0, t + 10_000_000_000, "contacts")   # after hold_s: ignored
    assert fl.info() == held


def test_options_world_frame_puts_floor_at_zero():
    fl = FloorEstimate(camera_height_m=1.5, camera_pitch_deg=30.0)
    assert fl.info()["source"] == "options" and fl.known
    p, _, _ = _floor_points(50, height=1.5, pitch=30.0)
    w = fl.to_world(p)
    assert np.abs(w[:, 1]).max() < 0.02
    assert np.allclose(fl.to_camera(w), p)
    R = fl.rotation()
    assert np.allclose(R @ R.T, np.eye(3)) and np.linalg.det(R) > 0
    cam_in_world = fl.to_world(np.zeros(3))
    assert abs(cam_in_world[1] - 1.5) < 1e-9


def test_world_frame_turns_about_a_planted_foot_without_jumps():
    p, nrm, d = _floor_points(200, height=1.5, pitch=12.0, seed=3)
    fl = FloorEstimate()
    fl.bootstrap(p[:4], np.array([0.0, -1.0, 0.0]))       # level guess; the truth is 12 deg down
    for k in range(0, 200, 4):
        fl.add(p[k:k + 4], k * 33_000_000, "contacts")
    foot = p[0]
    before = fl.to_world(foot)
    moves = []
    for _ in range(600):
        w0 = fl.to_world(foot)
        fl.step(foot)
        moves.append(np.linalg.norm(fl.to_world(foot) - w0))
    assert max(moves) < fl.max_lift_m + 1e-9               # the planted foot: lift only
    assert np.linalg.norm(fl.to_world(foot)[[0, 2]] - before[[0, 2]]) < 1e-9
    assert fl.info()["world_lag_deg"] < 0.1                # the world frame caught up
    assert np.abs(fl.to_world(p)[:, 1]).max() < 0.05       # floor at y = 0


def test_foot_lift_follows_the_feet_in_contact_and_holds_without_them():
    """Feet in contact 22 cm above the fitted floor: the offset moves there in bounded steps
    (max_step_m), then holds through frames without contact; a reset starts from 0."""
    lift = FootLift(rate=1.0, max_step_m=0.05)
    steps = [lift.update(np.array([0.22, 0.21, 0.23])) for _ in range(6)]
    assert np.allclose(steps[:4], [0.05, 0.10, 0.15, 0.20])
    assert abs(steps[-1] - 0.22) < 1e-9
    assert lift.update(np.array([])) == steps[-1] and lift.update(np.array([np.nan])) == steps[-1]
    slow = FootLift(rate=0.5, max_step_m=1.0)
    assert abs(slow.update(np.array([0.4])) - 0.2) < 1e-9
    lift.reset()
    assert lift.value_m == 0.0


def test_young_floor_is_fitted_from_a_few_stances_and_refitted_every_frame():
    """A dash: two or three feet a stance, a stance every few frames, along a straight path. The
    first fit comes from 8 points (min_points; it took 20 and then 10 more contact frames) and,
    young, every frame with contacts refits: the floor's normal contains the path at once
    (the body-up prior is 15 degrees off, a runner's lean)."""
    cam_n, d = plane_from_pitch(1.5, 10.0)
    a = np.cross(cam_n, [0.0, 0, 1])
    a /= np.linalg.norm(a)                                  # the path: across the image, on the floor
    start = -d * cam_n + np.array([0.0, 0.0, 6.0]) - (np.array([0.0, 0.0, 6.0]) @ cam_n) * cam_n
    lean = np.radians(15.0)
    prior = np.cos(lean) * cam_n + np.sin(lean) * a         # the body's up, leaning along the path
    fl = FloorEstimate()
    fl.bootstrap(start[None], prior)
    fits, t = [], 0
    for stance in range(3):
        foot = start + a * 1.2 * stance
        fl.add(np.array([foot, foot + 0.1 * a, foot + 0.02 * a]), t, "contacts")
        fits.append(fl.known)
        t += 10 * 33_000_000
    assert fits == [False, False, True]                     # 9 points: fitted on the third stance
    angle = np.degrees(np.arccos(np.clip(fl.n @ cam_n, -1, 1)))
    assert angle < 0.5 and abs(fl.d - d) < 0.02, (angle, fl.d, d)
    before = fl.refits
    fl.add(np.array([start + a * 3.7]), t + 33_000_000, "contacts")
    assert fl.refits == before + 1                          # young: refitted on the next frame


def test_foot_lift_moves_faster_while_the_floor_is_young():
    """young=True (the floor not settled: before its first fit and 2 s after): the offset moves
    at young_rate, at most young_max_step_m a frame; then at rate, max_step_m."""
    lift = FootLift()
    assert abs(lift.update(np.array([0.04]), young=True) - 0.7 * 0.04) < 1e-9
    lift.reset()
    assert abs(lift.update(np.array([0.2]), young=True) - 0.05) < 1e-9
    lift.reset()
    assert abs(lift.update(np.array([0.2])) - 0.03) < 1e-9
