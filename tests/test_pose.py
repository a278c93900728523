"""BlazePose estimator: geometry units on synthetic data, then the real videos in ../shared."""
from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from planted.nodes.pose import (BlazePose, Roi, fit_translation, place_world, ray_rotation, refine_from_heatmap,
                                ssd_anchors)
from planted.stream.layout import INDEX
from planted.stream.messages import Camera
from planted.stream.paths import SHARED_DATA
from tests.conftest import need

VIDEO = SHARED_DATA / "video"


def read_frames(name: str, n: int, step: int = 1) -> list[np.ndarray]:
    path = VIDEO / name
    need(path)
    cap = cv2.VideoCapture(str(path))
    out = []
    while len(out) < n:
        ok, img = cap.read()
        if not ok:
            break
        out.append(img)
        for _ in range(step - 1):
            cap.grab()
    cap.release()
    return out


@pytest.fixture(scope="module")
def pose():
    return BlazePose("full")


def test_anchors_match_the_detector_output():
    a = ssd_anchors()
    assert a.shape == (2254, 2)
    assert (a > 0).all() and (a < 1).all()
    assert np.allclose(a[0], [0.5 / 28, 0.5 / 28]) and np.allclose(a[-1], [6.5 / 7, 6.5 / 7])


@pytest.mark.parametrize("angle_deg", [0, 30, 90, -135, 180])
def test_roi_points_up_to_its_scale_point(angle_deg):
    centre = np.array([400.0, 300.0])
    a = math.radians(angle_deg)
    d = 100 * np.array([math.sin(a), -math.cos(a)])       # "up", turned clockwise by angle
    roi = Roi.from_points(centre, centre + d, 1.25)
    assert roi.size == pytest.approx(250.0)
    assert math.cos(roi.rotation - a) == pytest.approx(1.0)
    m = roi.crop_to_image(256)
    up = m[:, :2] @ np.array([128, 128 - 256 / 2.5]) + m[:, 2]
    assert np.allclose(m[:, :2] @ [128, 128] + m[:, 2], centre)
    assert np.allclose(up, centre + d, atol=1e-6)


def test_heatmap_refinement_moves_to_a_confident_peak_only():
    xy = np.array([[0.50, 0.50], [0.25, 0.75]], np.float32)
    hm = np.full((64, 64, 2), -10.0, np.float32)
    hm[33, 34, 0] = 10.0                                  # row 33, col 34: near landmark 0
    hm[48, 16, 1] = -0.5                                  # weak: sigmoid < 0.5, so no refinement
    out = refine_from_heatmap(xy, hm)
    assert np.allclose(out[0], [34 / 64, 33 / 64], atol=2e-3)
    assert np.allclose(out[1], xy[1])


def test_translation_fit_recovers_a_known_offset():
    rng = np.random.default_rng(0)
    cam = Camera.from_fov(1280, 720, 60)
    world = rng.normal(0, 0.4, (33, 3))
    t_true = np.array([0.3, -0.2, 3.5])
    p = world + t_true
    uv = np.column_stack([cam.fx * p[:, 0] / p[:, 2] + cam.cx, cam.fy * p[:, 1] / p[:, 2] + cam.cy])
    t = fit_translation(world, uv, np.ones(33), cam)
    assert np.allclose(t, t_true, atol=1e-6)
    assert fit_translation(world, uv, np.zeros(33), cam) is None


def test_world_landmarks_are_turned_onto_the_viewing_ray():
    """A person off the image centre, whose 3D is given as seen from straight ahead (what
    BlazePose's crop sees): turned onto the ray, the placed pose is the true one and lies on
    its 2D; translated only, it is off by the ray's angle (20 degrees here)."""
    rng = np.random.default_rng(1)
    cam = Camera.from_fov(1280, 720, 60)
    ahead = rng.normal(0, 0.3, (33, 3))
    t_true = np.array([1.2, -0.3, 3.0])
    true = ahead @ ray_rotation(t_true).T + t_true
    uv = np.column_stack([cam.fx * true[:, 0] / true[:, 2] + cam.cx, cam.fy * true[:, 1] / true[:, 2] + cam.cy])
    placed = place_world(ahead, uv, np.ones(33), cam)
    shifted = ahead + fit_translation(ahead, uv, np.ones(33), cam)
    rel = lambda p: p - p.mean(0)                                          # noqa: E731
    assert np.abs(rel(placed) - rel(true)).max() < 0.01
    assert np.abs(rel(shifted) - rel(true)).max() > 0.1
    assert np.allclose(ray_rotation(t_true) @ [0, 0, 1], t_true / np.linalg.norm(t_true))
    assert np.allclose(ray_rotation([0, 0, 2.0]), np.eye(3))


def test_empty_image_has_no_person(pose):
    pose.reset()
    img = np.full((480, 640, 3), 127, np.uint8)
    r = pose(img, Camera.from_fov(640, 480, 60))
    assert not r.found and r.detected
    assert not r.keypoints2d.any() and not r.keypoints3d.any()
    assert set(r.timings_ms) >= {"region", "post", "detect"}


def test_taiji_video_tracks_an_upright_person(pose):
    frames = read_frames("hybrik_taiji.mp4", 30, step=4)
    cam = Camera.from_fov(frames[0].shape[1], frames[0].shape[0], 60)
    pose.reset()
    runs0 = pose.stats["detector_runs"]
    res = [pose(f, cam) for f in frames]
    assert sum(r.found for r in res) / len(res) >= 0.95
    assert pose.stats["detector_runs"] - runs0 <= 2                   # tracking, not re-detecting
    kp = np.stack([r.keypoints2d for r in res if r.found])           # (F, 25, 3)
    feet = [INDEX[n] for n in ("LHeel", "RHeel", "LBigToe", "RBigToe")]
    assert (kp[:, feet, 2] > 0.5).mean() >= 0.9
    assert (kp[:, [INDEX["LSmallToe"], INDEX["RSmallToe"]], 2] == 0).all()   # BlazePose lacks them
    for heel, knee in (("LHeel", "LKnee"), ("RHeel", "RKnee")):
        assert (kp[:, INDEX[heel], 1] > kp[:, INDEX[knee], 1]).all()  # image y grows downwards
    # Region tracking is stable: the ROI moves a little per step, its size barely changes.
    rois = [r.roi for r in res if r.found]
    c = np.array([[q.cx, q.cy] for q in rois])
    s = np.array([q.size for q in rois])
    assert (np.linalg.norm(np.diff(c, axis=0), axis=1) / s[1:]).max() < 0.1
    assert (np.abs(np.diff(s)) / s[1:]).max() < 0.1


def test_keypoints3d_are_metric_and_reproject(pose):
    frames = read_frames("hybrik_taiji.mp4", 5, step=10)
    cam = Camera.from_fov(frames[0].shape[1], frames[0].shape[0], 60)
    pose.reset()
    for f in frames:
        r = pose(f, cam)
        assert r.found
        k3, k2 = r.keypoints3d, r.keypoints2d
        have = k3[:, 2] > 0
        assert have[[INDEX[n] for n in ("LHeel", "RHeel", "LBigToe", "RBigToe", "MidHip", "Neck")]].all()
        assert not k3[[INDEX["LSmallToe"], INDEX["RSmallToe"]]].any()
        shoulders = np.linalg.norm(k3[INDEX["LShoulder"]] - k3[INDEX["RShoulder"]])
        assert 0.2 < shoulders < 0.5
        uv = k3[have, :2] / k3[have, 2:] * [cam.fx, cam.fy] + [cam.cx, cam.cy]
        err = np.linalg.norm(uv - k2[have, :2], axis=1)[k2[have, 2] > 0.5]
        assert np.median(err) < 0.05 * r.roi.size                     # a few percent of the body


def test_rotated_image_gives_the_same_landmarks(pose):
    """The crop is rotation-aligned: a person lying sideways is found and mapped back right."""
    img = read_frames("pose2sim_balancing_cam01.mp4", 1)[0]
    h, w = img.shape[:2]
    cam = Camera.from_fov(w, h, 60)
    pose.reset()
    up = pose(img, cam)
    rot = cv2.rotate(img, cv2.ROTATE_90_CLOCKWISE)                   # (x, y) -> (h - 1 - y, x)
    pose.reset()
    side = pose(rot, Camera.from_fov(h, w, 60))
    assert up.found and side.found
    back = np.column_stack([side.keypoints2d[:, 1], h - 1 - side.keypoints2d[:, 0]])
    ok = (up.keypoints2d[:, 2] > 0.5) & (side.keypoints2d[:, 2] > 0.5)
    assert ok.sum() >= 15
    assert np.median(np.linalg.norm(back[ok] - up.keypoints2d[ok, :2], axis=1)) < 0.03 * up.roi.size


@pytest.mark.parametrize("name, min_rate", [("hybrik_taiji.mp4", 1.0), ("pose2sim_balancing_cam01.mp4", 1.0),
                                            ("sports2d_demo.mp4", 0.8)])
def test_detection_rate_on_real_videos(pose, name, min_rate):
    """15 frames spread over each video (bystanders in pose2sim, several people in sports2d)."""
    frames = read_frames(name, 15, step=6)
    cam = Camera.from_fov(frames[0].shape[1], frames[0].shape[0], 60)
    pose.reset()
    res = [pose(f, cam) for f in frames]
    assert sum(r.found for r in res) / len(res) >= min_rate
    for r in res:
        if r.found:      # a found person has confident hips and feet, all inside the image
            k = r.keypoints2d
            assert (k[[INDEX["LHip"], INDEX["RHip"]], 2] > 0.5).all()
            h, w = frames[0].shape[:2]
            have = k[:, 2] > 0
            assert ((k[have, 0] >= 0) & (k[have, 0] < w) & (k[have, 1] >= 0) & (k[have, 1] < h)).all()


def _run_from(pose, name: str, start: int, n: int, person: int) -> list:
    path = VIDEO / name
    need(path)
    cap = cv2.VideoCapture(str(path))
    cap.set(cv2.CAP_PROP_POS_FRAMES, start)
    pose.reset()
    pose.person, out = person, []
    try:
        for _ in range(n):
            ok, img = cap.read()
            assert ok
            out.append(pose(img, Camera.from_fov(img.shape[1], img.shape[0], 60)))
    finally:
        pose.person = 0
        cap.release()
    return out


def test_sports2d_performer_is_lost_not_switched(pose):
    """sports2d from frame 175: the walker (the most prominent person then) leaves at the left
    edge around frame 200. Before tracking the region went on to someone at the right (a 3.2 m
    jump at 202); now those frames are "lost", with no person, the track id never changes and
    the hip never jumps. (The jumper -> walker switch at 169 needs the take from its start:
    `planted eval tracking`, docs/pose.md.)"""
    res = _run_from(pose, "sports2d_demo.mp4", 175, 40, 0)
    states = [r.tracking for r in res]
    assert states[0] == "new" and set(states[1:20]) == {"tracked"}
    assert set(states[27:]) == {"lost"}
    hip = [r.keypoints2d[INDEX["MidHip"]] for r in res if r.found]
    assert all(np.hypot(*(b[:2] - a[:2])) < 100 for a, b in zip(hip, hip[1:]) if a[2] > 0 and b[2] > 0)
    for r in res:
        assert r.track == res[0].track
        if r.tracking == "lost":
            assert not r.found and not r.keypoints2d[:, 2].any()


def test_pose_sessions_with_two_threads_do_not_spin():
    """Pool threads that spin between runs burnt ~70 % more CPU per frame (docs/speed.md);
    with threads = 2 the output is the same bits as with 1 (checked on the taiji video)."""
    from planted.nodes.contacts import open_session
    from planted.nodes.pose import DETECTOR_MODEL, MODELS
    sess = open_session(MODELS / DETECTOR_MODEL, threads=2)
    opts = sess.get_session_options()
    assert opts.intra_op_num_threads == 2
    assert opts.get_session_config_entry("session.intra_op.allow_spinning") == "0"
