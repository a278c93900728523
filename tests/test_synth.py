import numpy as np
import pytest

from planted.offline import mocap, synth
from planted.nodes.cleanup import clean_sequence
from planted.stream.layout import INDEX
from planted.stream.messages import Camera
from tests.conftest import requires

needs_data = requires(mocap.MOCAP_ROOT / "bandai" / "index.csv")


@pytest.fixture(scope="module")
def walk():
    clips = {c.key: c for c in mocap.clip_index()}
    return mocap.load_clip(clips["b2_walk_normal_001"])


def test_look_at_projects_target_to_centre_and_y_down():
    cam = synth.VirtualCamera.look_at([0, 1.5, 5], [0, 1.0, 0], Camera.from_fov(640, 480, 60))
    pts = np.array([[[0, 1.0, 0], [0, 2.0, 0], [1.0, 1.0, 0]]])
    k3 = synth.camera_keypoints3d(pts, cam)
    px, vis = synth.project(k3, cam)
    assert vis.all() and k3[0, 0, 2] > 0
    assert np.allclose(px[0, 0], [320, 240], atol=1e-6)
    assert px[0, 1, 1] < 240                       # higher in the world = up in the image
    assert px[0, 2, 0] > 320                       # facing -Z with Y up, world +X is to the right


@needs_data
def test_exact_detections_without_noise(walk):
    rng = np.random.default_rng(0)
    t = synth.make_take(walk, rng, synth.NO_NOISE)
    kp = t.kp2d
    shown = kp[..., 2] > 0
    assert (shown == t.visible).all()
    assert np.abs(kp[..., :2][shown] - t.exact_px[shown]).max() < 1e-3
    assert t.kp3d_cam_m.shape == (len(kp), 25, 3) and t.contacts.shape == (len(kp), 4)


@needs_data
def test_noise_scales_with_person_size_and_confidence_tracks_it(walk):
    errs, confs = [], []
    for seed in range(6):
        t = synth.make_take(walk, np.random.default_rng(seed))
        ok = t.kp2d[..., 2] > 0
        size = np.ptp(t.exact_px[..., 1], axis=1)[:, None].repeat(25, 1)
        e = np.linalg.norm(t.kp2d[..., :2] - t.exact_px, axis=-1)
        errs.append((e / size)[ok])
        confs.append(t.kp2d[..., 2][ok])
        assert (~ok & t.visible).any()                             # dropouts happen
    rel, conf = np.concatenate(errs), np.concatenate(confs)
    assert 0.001 < np.median(rel) < 0.03                            # error in body heights, not px
    assert np.corrcoef(rel, conf)[0, 1] < -0.2                      # confidence falls with error


@needs_data
def test_clean_takes_packs_lanes_like_one_by_one(walk):
    takes = [synth.make_take(walk, np.random.default_rng(s)) for s in range(3)]
    takes[1].kp2d = takes[1].kp2d[:100]
    takes[1].t_ns = takes[1].t_ns[:100]
    packed = synth.clean_takes([t.kp2d for t in takes], [t.t_ns for t in takes], lanes=2)
    for t, p in zip(takes, packed):
        assert np.array_equal(p, clean_sequence(t.kp2d, t.t_ns))


@needs_data
def test_build_set_windows_stay_inside_takes(tmp_path, monkeypatch):
    monkeypatch.setattr(synth, "CACHE", tmp_path)
    clips = [c for c in mocap.clip_index() if c.key in ("b2_walk_normal_001", "b1_bow_active_001")]
    s = synth.build_set(clips, 2, seed=5)
    assert len(s.keys) == 4 and len(s.pos) == sum(s.length)
    st = s.windows(7, 6)
    assert (s.take[st] == s.take[st + 6]).all()
    assert len(st) == sum(n - 6 for n in s.length)
    again = synth.build_set(clips, 2, seed=5)                       # from the cache
    assert np.array_equal(again.kp2d, s.kp2d)
    x, y, v = synth.batch(s, st[:32], 7, 6, True)
    assert x.shape == (32, 7, 10, 3) and y.shape == (32, 4) and v.dtype == bool
    hip = s.kp2d[:, INDEX["LHip"], 2] > 0
    assert hip.mean() > 0.5


# ---- augmentation (offline/augment.py) -------------------------------------------------------
@needs_data
def test_reverse_and_mirror_keep_labels_exact(walk):
    from planted.offline import augment
    r = augment.relabel(walk.clip, augment.reverse(walk.body25_m), walk.fps)
    assert np.array_equal(r.contacts, walk.contacts[::-1])
    m = augment.relabel(walk.clip, augment.mirror(walk.body25_m), walk.fps)
    assert np.array_equal(m.contacts, walk.contacts[:, augment.MIRROR_FEET])
    # mirrored left ankle is the original right ankle with x negated
    assert np.allclose(m.body25_m[:, INDEX["LAnkle"], 0], -walk.body25_m[:, INDEX["RAnkle"], 0], atol=1e-4)


@needs_data
def test_scale_bones_changes_proportions_and_keeps_planted_feet(walk):
    from planted.offline import augment
    seg = {s: 1.0 for s in augment.SEGMENTS}
    seg.update(thigh=1.07, shin=0.93)
    b = augment.scale_bones(walk.body25_m, walk.contacts, np.random.default_rng(0), size=1.1, seg=seg)
    thigh = lambda x: np.linalg.norm(x[:, INDEX["LHip"]] - x[:, INDEX["LKnee"]], axis=-1).mean()  # noqa: E731
    shin = lambda x: np.linalg.norm(x[:, INDEX["LKnee"]] - x[:, INDEX["LAnkle"]], axis=-1).mean()  # noqa: E731
    assert thigh(b) / thigh(walk.body25_m) == pytest.approx(1.1 * 1.07, rel=1e-3)
    assert shin(b) / shin(walk.body25_m) == pytest.approx(1.1 * 0.93, rel=1e-3)
    new = augment.relabel(walk.clip, b, walk.fps)
    assert (new.contacts == walk.contacts).mean() > 0.9         # same steps, edges move a frame
    sp = mocap.speed_mps(new.feet_m, walk.fps)
    assert np.median(sp[walk.contacts]) < 0.1                   # planted points do not slide


@needs_data
@needs_data
def test_speed_up_shortens_stances_and_keeps_the_path():
    """A run played 1.3x faster: 1/1.3 of the frames, the same path, shorter stances in the
    recomputed labels (a dash's 2-3 frames at 30 fps)."""
    from planted.offline import augment
    clips = {c.key: c for c in mocap.clip_index()}
    run = mocap.load_clip(clips["b2_run_active_058"])
    fast = augment.speed_up(run.body25_m, 1.3)
    assert abs(len(fast) - (len(run.body25_m) - 1) / 1.3 - 1) < 1.0
    assert np.allclose(fast[0], run.body25_m[0]) and np.abs(fast[-1] - run.body25_m[-1]).max() < 0.2   # within a source frame

    def stance(lab):
        x = np.pad(lab.astype(int), ((1, 1), (0, 0)))
        return np.mean([(np.flatnonzero(np.diff(x[:, j]) == -1) - np.flatnonzero(np.diff(x[:, j]) == 1)).mean()
                        for j in range(4)])
    new = augment.relabel(run.clip, fast, run.fps)
    assert stance(new.contacts) < 0.8 * stance(run.contacts)
    assert augment.speed_up(run.body25_m, 1.0).shape == run.body25_m.shape


def test_augmented_set_reads_at_node_stride(walk):
    from planted.offline import augment
    v = augment.resample(walk.body25_m, walk.fps, 60.0)
    assert abs((len(v) - 1) / 60.0 - (len(walk.body25_m) - 1) / walk.fps) < 1 / 60.0
    s = augment.augmented_set([walk.clip], 3, seed=5, cache=False, lanes=4)
    assert len(s.keys) == 3 and len(s.pos) == s.length.sum()
    assert ((s.fps >= 20) & (s.fps < 45.01)).all()              # stride = round(f / 30), as the node
    assert s.kp2d.shape == (len(s.pos), 25, 3) and s.contacts.shape == (len(s.pos), 4)
