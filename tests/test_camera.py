"""Video-file and webcam sources. The webcam is faked at the cv2.VideoCapture boundary only."""
from __future__ import annotations

import json
import threading
import time

import cv2
import numpy as np
import pytest

from planted.stream.options import RunOptions
from planted.nodes.camera import DEFAULT_HFOV_DEG, VideoSource, WebcamSource, load_intrinsics
from planted.nodes.pose import BlazePose
from planted.stream.errors import ConfigError, SourceError
from planted.stream.messages import decode, encode
from planted.stream.paths import SHARED_DATA
from tests.conftest import need

VIDEO = SHARED_DATA / "video"
TAIJI = VIDEO / "hybrik_taiji.mp4"




@pytest.fixture(scope="module")
def pose():
    return BlazePose("full")


def test_video_fast_emits_valid_frames(pose):
    src = VideoSource.from_spec(str(need(TAIJI)), RunOptions(fps=99), fast=True, max_frames=12,
                                estimator=pose)                   # the run's fps: not for a video
    frames = list(src.frames())
    assert [f.frame for f in frames] == list(range(12))
    assert src.fps == pytest.approx(23.976, abs=1e-3)
    assert np.allclose(np.diff([f.t_ns for f in frames]), 1e9 / src.fps, atol=1)
    f = decode(encode(frames[-1]), "test")                              # survives the wire
    assert f.camera.width == 1280 and f.camera.height == 720
    assert f.camera.fx == pytest.approx(640 / np.tan(np.radians(DEFAULT_HFOV_DEG / 2)))
    assert set(f.meta["timings_ms"]) >= {"decode", "region", "inference", "post"}
    assert f.meta["person"] and f["keypoints2d"][:, 2].max() > 0.9
    assert f.hops[0][0].endswith(".capture")
    assert src.counters["frames"] == 12 and src.counters["no_person"] == 0
    # the performer (docs/pose.md): chosen in the first frame, then one track; the gate runs
    # at the container's frame rate
    assert [g.meta["tracking"] for g in frames] == ["new"] + ["tracked"] * 11
    assert {g.meta["track"] for g in frames} == {frames[0].meta["track"]} and f.meta["track"] >= 0
    assert src.counters["tracking_tracked"] == 11 and pose.fps == src.fps


def test_video_is_paced_in_real_time(pose):
    src = VideoSource(str(need(TAIJI)), max_frames=6, estimator=pose)
    src.setup()
    t = time.monotonic()
    n = sum(1 for _ in src.frames())
    assert n == 6
    assert time.monotonic() - t >= 5 / src.fps - 0.01


def test_video_paced_at_another_rate(pose):
    """pace_fps: the file played at 30 fps (a camera-like source): timestamps 1/30 s apart,
    frames paced at that rate; a bad rate is a config error."""
    src = VideoSource(str(need(TAIJI)), max_frames=6, estimator=pose, pace_fps=30.0)
    src.setup()
    t = time.monotonic()
    frames = list(src.frames())
    assert src.fps == 30.0 and len(frames) == 6
    assert np.diff([f.t_ns for f in frames]).tolist() == [33_333_333, 33_333_334, 33_333_333, 33_333_333, 33_333_334]
    assert time.monotonic() - t >= 5 / 30.0 - 0.01
    with pytest.raises(ConfigError, match="pace_fps"):
        VideoSource(str(TAIJI), pace_fps=-1.0)


def test_a_late_paced_video_skips_what_it_had_no_time_for(pose):
    """skip_late: a source that falls more than a period behind grabs past the frames its
    schedule has passed (counted as skipped) instead of reading every one late."""
    class Slow(VideoSource):
        def estimate(self, image):
            time.sleep(0.12)                          # pose takes ~3.6 periods at 30 fps
            return super().estimate(image)
    src = Slow(str(need(TAIJI)), max_frames=30, estimator=pose, pace_fps=30.0, skip_late=True)
    src.setup()
    idx = [f.frame for f in src.frames()]
    assert idx[0] == 0 and idx[-1] <= 29 and len(idx) < 15
    assert src.counters["skipped"] == idx[-1] + 1 - len(idx) > 0 and src.counters["late"] > 0
    assert all(b > a for a, b in zip(idx, idx[1:]))


def test_model_auto_runs_lite_for_a_second_after_a_late_frame():
    """model auto: full on time; once the paced source reads a frame late, the lite landmark
    model for the next second (counted as lite_frames); `light` picks the lite session."""
    auto = BlazePose("auto")
    class Slow(VideoSource):
        def estimate(self, image):
            if self.counters["frames"] == 2:
                time.sleep(0.3)                       # one slow frame: the next one is late
            return super().estimate(image)
    # paced at 10 fps: a first frame with the detector (60+ ms on a busy box) stays on time
    src = Slow(str(need(TAIJI)), max_frames=8, estimator=auto, pace_fps=10.0)
    src.setup()
    frames = list(src.frames())
    assert src.counters["late"] >= 1 and 1 <= src.counters["lite_frames"] <= 7   # frame 0 is never late
    image = cv2.VideoCapture(str(TAIJI)).read()[1]
    cam = frames[0].camera
    auto.reset()
    auto.light = False
    full = auto(image, cam).keypoints2d
    auto.reset()
    auto.light = True
    lite = auto(image, cam).keypoints2d
    assert not np.array_equal(full, lite) and np.abs(full[:, :2] - lite[:, :2]).mean() < 30


def test_missing_and_corrupt_video_raise_source_error(tmp_path):
    with pytest.raises(SourceError, match="not found"):
        VideoSource.from_spec(str(tmp_path / "nope.mp4"))
    bad = tmp_path / "bad.mp4"
    bad.write_bytes(b"\x00\x00\x00\x18ftypmp42" + bytes(range(256)) * 40)
    with pytest.raises(SourceError, match="bad.mp4: (cannot be opened|no frame)"):
        VideoSource.from_spec(str(bad)).setup()


def test_frames_without_a_person_are_emitted_and_counted(tmp_path, pose):
    path = tmp_path / "empty.avi"
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 30, (320, 240))
    for i in range(4):
        w.write(np.full((240, 320, 3), 60 + 20 * i, np.uint8))
    w.release()
    src = VideoSource(str(path), fast=True, estimator=pose, hfov_deg=90)
    frames = list(src.frames())
    assert len(frames) == 4 and src.counters["no_person"] == 4
    assert all(not f["keypoints2d"].any() and not f.meta["person"] for f in frames)
    assert all(f.meta["tracking"] == "none" and f.meta["track"] == -1 for f in frames)
    assert frames[0].camera.fx == pytest.approx(160.0)


def test_calibration_files(tmp_path):
    j = tmp_path / "cam.json"
    j.write_text(json.dumps({"width": 1920, "height": 1080, "fx": 1400, "fy": 1410, "cx": 960, "cy": 540}))
    cam = load_intrinsics(j, 1280, 720)                                 # scaled to the stream size
    assert (cam.fx, cam.fy, cam.cx, cam.cy) == pytest.approx((1400 * 2 / 3, 940, 640, 360))
    y = tmp_path / "cam.yaml"
    fs = cv2.FileStorage(str(y), cv2.FILE_STORAGE_WRITE)
    fs.write("image_width", 640)
    fs.write("image_height", 480)
    fs.write("camera_matrix", np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]]))
    fs.release()
    assert load_intrinsics(y, 640, 480).fx == 500
    bad = tmp_path / "bad.json"
    bad.write_text('{"width": 640}')
    with pytest.raises(SourceError, match="bad.json"):
        load_intrinsics(bad, 640, 480)


class FakeCapture:
    """Stands in for cv2.VideoCapture(index): serves real frames at ~100 fps, and can vanish.

    `plan` is shared by every instance: reads left before the camera drops, and how many
    reopen attempts fail before it comes back (a USB camera unplugged and plugged back).
    """
    plan = {"reads_before_drop": 10**9, "failed_opens": 0, "opens": 0}
    images: list = []

    def __init__(self, index, *args):
        p = FakeCapture.plan
        p["opens"] += 1
        self.opened = index == 0 and not (p["opens"] > 1 and p["failed_opens"] > 0)
        if p["opens"] > 1 and p["failed_opens"] > 0:
            p["failed_opens"] -= 1
        self.i = 0
        self.props = {}

    def isOpened(self):
        return self.opened

    def set(self, prop, value):
        self.props[prop] = value
        return True

    def read(self):
        time.sleep(0.01)
        p = FakeCapture.plan
        if not self.opened or p["reads_before_drop"] <= 0:
            return False, None
        p["reads_before_drop"] -= 1
        self.i += 1
        return True, FakeCapture.images[self.i % len(FakeCapture.images)]

    def release(self):
        self.opened = False


@pytest.fixture
def fake_cam(monkeypatch):
    cap = cv2.VideoCapture(str(need(TAIJI)))
    FakeCapture.images = [cap.read()[1] for _ in range(5)]
    cap.release()
    FakeCapture.plan = {"reads_before_drop": 10**9, "failed_opens": 0, "opens": 0}
    monkeypatch.setattr(cv2, "VideoCapture", FakeCapture)
    return FakeCapture


def test_webcam_newest_frame_and_consecutive_indices(fake_cam, pose):
    src = WebcamSource.from_spec("0", max_frames=8, estimator=pose, width=640, height=480)
    frames = list(src.frames())
    assert [f.frame for f in frames] == list(range(8))
    seqs = [f.meta["capture_seq"] for f in frames]
    assert all(b > a for a, b in zip(seqs, seqs[1:]))
    assert src.counters["skipped"] == seqs[-1] - 8                      # every capture accounted for
    assert frames[0].source == "webcam:0" and frames[-1].meta["person"]
    assert all(f.meta["latency_ms"] < 1000 for f in frames)
    assert src.grabber is None                                          # the thread was stopped


def test_webcam_that_disappears_is_waited_for(fake_cam, pose):
    fake_cam.plan.update(reads_before_drop=3, failed_opens=3)
    src = WebcamSource(0, max_frames=6, estimator=pose, reconnect_s=0.02)
    src.setup()
    got = []

    def restore():        # the camera returns after a while
        time.sleep(0.3)
        fake_cam.plan["reads_before_drop"] = 10**9
    threading.Thread(target=restore, daemon=True).start()
    for f in src.frames():
        got.append(f)
    assert len(got) == 6
    assert src.counters["camera_lost"] == 1 and src.counters["camera_resumed"] == 1


def test_webcam_missing_is_a_clear_error(fake_cam):
    with pytest.raises(SourceError, match="webcam:3: camera 3 cannot be opened"):
        WebcamSource.from_spec("3").setup()
    with pytest.raises(SourceError, match="a number"):
        WebcamSource.from_spec("front")


def test_truncated_video_is_rejected_and_counted(tmp_path, pose):
    cap = cv2.VideoCapture(str(need(TAIJI)))
    path = tmp_path / "cut.avi"
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 30, (320, 240))
    for _ in range(20):
        w.write(cv2.resize(cap.read()[1], (320, 240)))
    w.release()
    data = path.read_bytes()
    path.write_bytes(data[: int(len(data) * 0.6)])        # the tail of the file is lost
    src = VideoSource(str(path), fast=True, estimator=pose)
    frames = list(src.frames())
    assert 5 <= len(frames) < 20
    assert src.counters["rejected"] == 1
    assert src.counters["unreadable_frames"] == 20 - len(frames)


def test_pose_threads_auto_is_two_live_and_one_for_a_replay(tmp_path):
    from planted.stream.errors import ConfigError
    clip = tmp_path / "clip.mp4"
    clip.write_bytes(b"")                   # never opened here: only the thread count is asked
    assert VideoSource(str(clip)).pose_threads() == 2
    assert VideoSource(str(clip), fast=True).pose_threads() == 1
    assert VideoSource(str(clip), fast=True, threads=3).pose_threads() == 3
    with pytest.raises(ConfigError, match="threads must be auto or an integer"):
        VideoSource(str(clip), threads="two")
