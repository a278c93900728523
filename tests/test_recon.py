"""ReconNode: planted feet on a real walking clip, stage 2 = stage 1 without contacts,
missing data, determinism, lag, FK consistency of the emitted rotations."""
import numpy as np
import pytest

from planted.kinematics import skeleton as sk
from planted.nodes.recon import ReconNode
from planted.stream.layout import FOOT_POINT_INDEX
from planted.stream.messages import Camera, Frame
from tests.conftest import need

CAM = Camera.from_fov(1280, 720, 60.0)


def _mocap():
    from planted.offline import mocap
    need(mocap.MOCAP_ROOT)
    return mocap


@pytest.fixture(scope="module")
def walk():
    """A real Bandai walk seen by a fixed virtual camera, exact 2D and 3D, ground-truth contacts."""
    mocap = _mocap()
    from planted.offline import synth
    clip = next(c for c in mocap.clip_index() if c.key == "b2_walk_normal_001")
    data = mocap.load_clip(clip)
    n = 75
    data = mocap.ClipData(clip, data.fps, data.body25_m[:n], data.feet_m[:n], data.contacts[:n], 0.0)
    take = synth.make_take(data, np.random.default_rng(0), synth.NO_NOISE)
    kp2d = np.concatenate([take.exact_px, np.where(take.visible, 0.9, 0.0)[..., None]], -1).astype(np.float32)
    kp3d = np.where(take.visible[..., None], take.kp3d_cam_m, 0).astype(np.float32)
    return take, kp2d, kp3d


def _frames(take, kp2d, kp3d, contacts=True, camera=True):
    for t in range(len(kp2d)):
        arrays = {"keypoints2d": kp2d[t], "keypoints3d": kp3d[t]}
        if contacts:
            arrays["contact_state"] = take.contacts[t]
        yield Frame(frame=t, t_ns=int(take.t_ns[t]), source="test", camera=take.cam.camera if camera else None,
                    arrays=arrays)


def _run(node, frames):
    out = []
    for f in frames:
        out += node.process(f)
    return out + node.flush()


def test_planted_feet_hold_still_after_stage_2(walk):
    out = _run(ReconNode(), _frames(*walk))
    take = walk[0]
    assert [g.frame for g in out] == list(range(len(take.t_ns)))
    j = np.array([g["joints"] for g in out], np.float64)
    lock = np.array([g.meta["recon"]["locks"] for g in out])
    planted = (lock[1:] >= 1.0) & (lock[:-1] >= 1.0)
    assert planted.sum() > 40                                  # both feet plant several times
    d = np.diff(j[:, FOOT_POINT_INDEX], axis=0)
    step = np.linalg.norm(d[..., [0, 2]], axis=-1)             # horizontal (the skate metric)
    assert step[planted].mean() < 0.001                        # < 1 mm/frame while planted
    # Vertically a planted foot moves only while the young world frame settles onto the floor
    # (young, the floor is refitted on every frame with contacts: on these 75 frames the world
    # frame is settled on 14 planted steps, 20+ with a refit every 10 frames).
    settled = np.array([g.meta["floor"]["world_lag_m"] < 1e-4 and g.meta["floor"]["world_lag_deg"] < 1e-3
                        for g in out])
    settled = settled[1:] & settled[:-1]
    assert (planted & settled[:, None]).sum() > 10
    assert np.linalg.norm(d, axis=-1)[planted & settled[:, None]].mean() < 0.001
    s1 = np.array([g["joints"] for g in _run(ReconNode(stage2=False), _frames(*walk))], np.float64)
    step1 = np.linalg.norm(np.diff(s1[:, FOOT_POINT_INDEX], axis=0)[..., [0, 2]], axis=-1)
    assert step1[planted].mean() > 2 * step[planted].mean()
    assert {g.meta["recon"]["stage"] for g in out} == {1, 2}


def test_rotations_reproduce_joints_and_meta(walk):
    out = _run(ReconNode(), _frames(*walk))
    g = out[-1]
    assert g.meta["joint_names"] == list(sk.NAMES) and g["joints"].dtype == np.float32
    assert g["joints"].shape == (sk.J, 3) and g["rotations"].shape == (sk.J, 4) and g["bone_lengths"].shape == (sk.J,)
    assert {"Spine", "Chest"} <= set(g.meta["joint_names"])     # the torso joints are emitted too
    assert set(g.meta["floor"]) >= {"source", "height_m", "pitch_deg"} and g.meta["lag_frames"] == 0
    for g in out[::10]:
        q = g["rotations"].astype(np.float64)
        assert np.allclose(np.linalg.norm(q, axis=-1), 1, atol=1e-5)
        lengths = g["bone_lengths"].astype(np.float64)
        p = sk.fk(q, g["root"][:3].astype(np.float64), lengths)
        assert np.abs(p - g["joints"]).max() < 1e-3
        assert np.allclose(g["root"][3:], g["rotations"][sk.ROOT])


def test_world_frame_has_feet_on_the_floor_and_y_up(walk):
    out = _run(ReconNode(), _frames(*walk))
    j = np.array([g["joints"] for g in out[30:]])
    assert ((j[:, 1, 1] > j[:, 8, 1]) & (j[:, 8, 1] > j[:, FOOT_POINT_INDEX, 1].max(1))).all()   # neck > hip > feet
    lock = np.array([g.meta["recon"]["locks"] for g in out[30:]]) >= 1
    assert np.abs(j[:, FOOT_POINT_INDEX, 1][lock]).mean() < 0.05


def test_no_contacts_means_stage_2_equals_stage_1(walk):
    a = _run(ReconNode(), _frames(*walk, contacts=False))
    b = _run(ReconNode(stage2=False), _frames(*walk, contacts=False))
    assert len(a) == len(b)
    for x, y in zip(a, b):
        assert x["joints"].tobytes() == y["joints"].tobytes()
        assert x.meta["recon"]["stage"] == 1


def test_deterministic_replay(walk):
    a = _run(ReconNode(window=12, lag=2), _frames(*walk))
    b = _run(ReconNode(window=12, lag=2), _frames(*walk))
    assert all(x["joints"].tobytes() == y["joints"].tobytes() and x["rotations"].tobytes() == y["rotations"].tobytes()
               for x, y in zip(a, b))


def test_lag_emits_older_frames_and_flush_emits_the_tail(walk):
    node = ReconNode(lag=3)
    first = []
    for f in list(_frames(*walk))[:10]:
        first += node.process(f)
    assert [g.frame for g in first] == list(range(7))
    tail = node.flush()
    assert [g.frame for g in tail] == [7, 8, 9] and tail[0].meta["lag_frames"] == 3


def test_missing_data_no_person_no_intrinsics_bad_arrays(walk):
    take, kp2d, kp3d = walk
    kp2d, kp3d = kp2d.copy(), kp3d.copy()
    kp2d[:3] = 0
    kp3d[:3] = 0                                   # no person for 3 frames at the start
    kp2d[20:26] = 0
    kp3d[20:26] = 0                                # ... and a 6-frame dropout later
    kp2d[40:50, 10:15] = 0                         # missing leg joints
    frames = list(_frames(take, kp2d, kp3d))
    frames[30].arrays["keypoints2d"] = np.zeros((7, 3), np.float32)     # malformed
    node = ReconNode()
    out = _run(node, frames)
    assert len(out) == len(frames) and node.counters["rejected"] == 1
    assert "joints" not in out[0].arrays and out[0].meta["recon"]["person"] is False
    j = np.array([g["joints"] for g in out[3:]])
    assert np.isfinite(j).all()
    # Never a jump: no step longer than a real frame's (14 cm here) but where the window
    # catches up after the dropout (the body moved up to 49 cm in those 6 frames).
    step = np.linalg.norm(np.diff(j, axis=0), axis=-1).max(1)
    assert step[:16].max() < 0.15 and step[26:].max() < 0.15 and step.max() < 0.35
    assert out[22].meta["recon"]["person"] is False and out[45].meta["recon"]["observed_2d"] < 25
    # No intrinsics: 2D is used through an assumed camera and the message says so.
    g = _run(ReconNode(), _frames(take, walk[1], walk[2], camera=False))[-1]
    assert g.meta["recon"]["intrinsics"] == "assumed" and np.isfinite(g["joints"]).all()


def test_modes_and_params():
    with pytest.raises(ValueError, match="foot_lock"):
        ReconNode(foot_lock="sometimes")
    with pytest.raises(TypeError, match="bogus"):
        ReconNode(bogus=1)
    with pytest.raises(ValueError, match="lag"):
        ReconNode(window=8, lag=7)
    n = ReconNode(window=20, sigma_acc_m=0.03, w_zv=1.0, zv_space="image", camera_height_m=1.2,
                  camera_pitch_deg=10.0)
    assert n.weights.sigma_acc_m == 0.03 and n.weights.w_zv == 1.0 and n.floor.info()["source"] == "options"


@pytest.mark.parametrize("mode", ["never", "always", "ground"])
def test_foot_lock_modes(walk, mode):
    node = ReconNode(foot_lock=mode)
    out = _run(node, _frames(*walk))
    locks = np.array([g.meta["recon"]["locks"] for g in out])
    if mode == "always":                 # locked unless a walking foot leaves its lock radius
        assert (locks[10:] > 0).mean() > 0.7 and node.counters["lock_released"] > 0
    else:
        assert (locks == 0).all()
    if mode == "never":
        assert {g.meta["recon"]["stage"] for g in out} == {1}


def test_assumed_camera_is_chosen_once_per_stream(walk):
    """No intrinsics: the assumed camera comes from the first frame (or the image size options)
    and never switches mid-stream (a switch would jump the reconstruction)."""
    take, kp2d, kp3d = walk
    frames = list(_frames(take, kp2d, kp3d, camera=False))
    node = ReconNode()
    node.process(frames[0])
    first = node._camera(frames[0])
    assert first[1] == "assumed"
    wide = np.array(kp2d[1], np.float32)
    wide[:, :2] *= 3.0                                      # keypoints far outside that image
    f = Frame(frame=1, t_ns=frames[1].t_ns, source="test", arrays={"keypoints2d": wide, "keypoints3d": kp3d[1]})
    out = node.process(f)
    assert node._camera(f) == first and np.isfinite(out[0]["joints"]).all()
    opt = ReconNode(image_width=1080, image_height=1920)
    (fx, fy, cx, cy), how = opt._camera(frames[0])
    assert (cx, cy, how) == (540.0, 960.0, "assumed")
    with pytest.raises(ValueError):
        ReconNode(image_width=1080)


def test_ground_mode_fits_a_floor_and_keeps_feet_above_it(walk):
    """ground locks nothing, but the contact states still fit the floor, and with a floor
    the no-penetration term holds every foot point above it."""
    out = _run(ReconNode(foot_lock="ground"), _frames(*walk))
    assert {g.meta["floor"]["source"] for g in out[-10:]} == {"contacts"}
    assert 2 in {g.meta["recon"]["stage"] for g in out}
    feet_y_m = np.array([g["joints"][FOOT_POINT_INDEX, 1] for g in out[30:]])
    assert feet_y_m.min() > -0.005
    never = _run(ReconNode(foot_lock="never"), _frames(*walk))
    assert 2 not in {g.meta["recon"]["stage"] for g in never}


def test_mirrored_clip_gives_the_mirrored_reconstruction(walk):
    """Left and right swapped and the camera's X mirrored (u -> 2 cx - u): the output must be
    the mirror image of the original's and so must its per-joint errors. Seen before: the
    right side carried 1.4-1.6x the left's error (branches fitted a left child exactly)."""
    from planted.offline.augment import MIRROR, MIRROR_FEET
    take, kp2d, kp3d = walk
    rng = np.random.default_rng(11)
    on = kp2d[..., 2:] > 0
    k2 = (kp2d + np.where(on, np.c_[rng.normal(0, 3.0, kp2d.shape[:-1] + (2,)).reshape(-1, 2),
                                    np.zeros(kp2d[..., 0].size)].reshape(kp2d.shape), 0)).astype(np.float32)
    k3 = np.where(kp3d != 0, kp3d + rng.normal(0, 0.02, kp3d.shape), 0).astype(np.float32)
    k2m, k3m = k2[:, MIRROR].copy(), k3[:, MIRROR].copy()
    k2m[..., 0] = np.where(k2m[..., 2] > 0, 2 * take.cam.camera.cx - k2m[..., 0], 0)
    k3m[..., 0] *= -1

    def run(a2, a3, contacts):
        node = ReconNode()
        out = []
        for t in range(len(a2)):
            f = Frame(frame=t, t_ns=int(take.t_ns[t]), source="test", camera=take.cam.camera,
                      arrays={"keypoints2d": a2[t], "keypoints3d": a3[t], "contact_state": contacts[t]})
            out += node.process(f)
        out += node.flush()
        return np.array([node.floor.to_camera(g["joints"].astype(np.float64)) for g in out])
    cam = run(k2, k3, take.contacts)
    back = run(k2m, k3m, take.contacts[:, MIRROR_FEET])[:, np.r_[MIRROR, sk.TORSO]]   # the torso mirrors onto itself
    back[..., 0] *= -1
    assert np.abs(back - cam).max() < 1e-3
    gt = take.kp3d_cam_m
    err = np.linalg.norm(cam[:, sk.BODY25] - gt, axis=-1).mean(0)
    err_m = np.linalg.norm(back[:, sk.BODY25] - gt, axis=-1).mean(0)
    assert np.abs(err - err_m).max() < 5e-4


def test_pelvis_option_steadies_the_hip_axis(walk):
    """sigma_pelvis_m (off by default) holds the hip axis' change per frame: with noisy hips
    the pelvis turns less per frame, nearer the truth's."""
    take, kp2d, kp3d = walk
    rng = np.random.default_rng(1)
    noisy2, noisy3 = kp2d.copy(), kp3d.copy()
    hips = [sk.INDEX["LHip"], sk.INDEX["RHip"]]
    noisy2[:, hips, :2] += rng.normal(0, 3.0, (len(kp2d), 2, 2)).astype(np.float32)
    noisy3[:, hips] += rng.normal(0, 0.01, (len(kp3d), 2, 3)).astype(np.float32)

    def turn_deg(j):                                     # (n, J, 3) -> (n-1,) hip axis turn per frame
        a = j[:, sk.INDEX["LHip"]] - j[:, sk.INDEX["RHip"]]
        a = a / np.linalg.norm(a, axis=-1, keepdims=True)
        return np.degrees(np.arccos(np.clip(np.sum(a[1:] * a[:-1], -1), -1, 1)))

    free, held = ([g["joints"] for g in _run(ReconNode(**p), _frames(take, noisy2, noisy3))]
                  for p in ({}, {"sigma_pelvis_m": 0.02}))
    free, held = (turn_deg(np.array(j, np.float64)[10:]) for j in (free, held))
    assert held.mean() < 0.75 * free.mean(), (held.mean(), free.mean())   # measured 1.6 against 5.8 deg


def _camera_joints(node, frames) -> np.ndarray:
    """(F, 25, 3) the emitted BODY_25 joints back in the camera frame (the eval's view)."""
    from planted.offline.eval_recon import body25_joints
    out = []
    for g in [h for f in frames for h in node.process(f)] + node.flush():
        out.append(node.floor.to_camera(body25_joints(g)))
    return np.array(out)


def _pa_legs_mm(cam: np.ndarray, gt: np.ndarray) -> float:
    from planted.offline.eval_recon import _procrustes
    legs = [sk.INDEX[f"{s}{n}"] for s in "LR" for n in ("Hip", "Knee", "Ankle", "Heel", "BigToe")]
    return float(np.linalg.norm(_procrustes(cam, gt) - gt, axis=-1)[10:, legs].mean() * 1e3)


def test_first_frame_starts_at_the_depth_its_2d_gives(walk):
    """The first frame's 3D shape is placed on its 2D by a translation fit: the bone-length
    guess was 45 cm short at 5 m, and the locks (from the third frame) held the body there,
    so two-stage was 3x stage 1's error on exact data (11.3 against 3.5 mm)."""
    take, kp2d, kp3d = walk
    gt = take.kp3d_cam_m.astype(np.float64)
    two = _camera_joints(ReconNode(), _frames(take, kp2d, kp3d))
    one = _camera_joints(ReconNode(stage2=False), _frames(take, kp2d, kp3d))
    root = sk.ROOT
    assert abs(two[0, root, 2] - gt[0, root, 2]) < 0.05, two[0, root] - gt[0, root]
    assert np.abs(two[:, root, 2] - gt[:, root, 2]).max() < 0.1       # was 0.45 for most of the clip
    assert _pa_legs_mm(two, gt) < 1.2 * _pa_legs_mm(one, gt)            # measured 2.6 against 3.2


def test_locked_legs_keep_stage_1_pose_while_the_depth_jitters(walk):
    """sigma_pose1_m: stage 2 keeps the legs' root-relative pose near stage 1's, so a lock is
    met by moving the body, not by bending the locked leg. The walk's image scale jitters
    (3 %, AR(1) 0.5): the body's depth from the 2D wanders frame to frame, as at lag 0."""
    take, kp2d, kp3d = walk
    gt = take.kp3d_cam_m.astype(np.float64)
    rng = np.random.default_rng(5)
    eps = np.zeros(len(kp2d))
    step = rng.normal(0, 0.03 * np.sqrt(1 - 0.25), len(kp2d))
    for t in range(1, len(kp2d)):
        eps[t] = 0.5 * eps[t - 1] + step[t]
    root = kp2d[:, [sk.ROOT], :2]
    jit = kp2d.copy()
    jit[..., :2] = root + (kp2d[..., :2] - root) * (1 + eps)[:, None, None]
    err = {name: _pa_legs_mm(_camera_joints(ReconNode(**p), _frames(take, jit, kp3d)), gt)
           for name, p in (("stage1", {"stage2": False}), ("off", {"sigma_pose1_m": 0.0}), ("on", {}))}
    # measured: stage 1 5.7, off 8.4, on 6.5 mm (the gap to stage 1 2.7 -> 0.8)
    assert err["on"] - err["stage1"] < 0.5 * (err["off"] - err["stage1"]), err


def test_onset_hold_only_in_fast_motion(walk):
    """onset_speed_mps: the lock-onset hold (made for a dash's 2-frame stances) is off for a
    person standing still (it cost the idle takes 5 mm PA-MPJPE) and on for fast motion."""
    take, kp2d, kp3d = walk
    frames = list(_frames(take, kp2d, kp3d))
    standing = [Frame(frame=i, t_ns=int(take.t_ns[i]), source="test", camera=frames[0].camera,
                      arrays=dict(frames[0].arrays)) for i in range(12)]
    fast = [Frame(frame=i, t_ns=int(take.t_ns[i]), source="test", camera=f.camera, arrays=f.arrays)
            for i, f in enumerate(frames[::3][:12])]          # the walk at 3x its speed: ~4 m/s
    for seq, want in ((standing, False), (fast, True)):
        node = ReconNode()
        for f in seq:
            node.process(f)
        assert node._fast_enough_for_onset() is want
        always = ReconNode(onset_speed_mps=0.0)
        for f in seq:
            always.process(f)
        assert always._fast_enough_for_onset()


def test_with_a_lag_the_world_frame_runs_on_the_emitted_frames_clock(walk):
    """The floor fits add emitted frames, so their young phase runs on the emitted frames' clock;
    the world frame that follows them must too (by the newest frame's it left its young phase
    `lag` frames early and then trailed the last young fits by degrees at 1e-3 rad a frame), and
    it turns about the planted foot of the frame emitted last."""
    node = ReconNode(lag=5, window=12)
    seen = []
    step = node.floor.step
    node.floor.step = lambda pivot=None, t_ns=None: (seen.append(t_ns), step(pivot, t_ns))[1]
    out = _run(node, _frames(*walk))
    take = walk[0]
    assert [g.frame for g in out] == list(range(len(take.t_ns)))
    # frame k's step: before it is solved, for the frame emitted after it (k - lag)
    assert seen == [int(take.t_ns[max(k - 5, 0)]) for k in range(len(take.t_ns))]
