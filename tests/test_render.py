"""Offscreen preview rendering (EGL) and the preview/video sinks."""
from __future__ import annotations

import os
import threading
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from planted.stream.options import RunOptions
from planted.render.camera import OrbitCamera, project
from planted.render.pose import camera_to_world, pose_from_frame
from planted.render.scene import FLIP_Y, FootTrails, Scene
from planted.render.sinks import PreviewSink, RenderSink, VideoSink, has_display
from tests.testpose import tpose_frame, walk_frames
from planted.stream.errors import ConfigError
from planted.stream.layout import FOOT_POINT_INDEX, INDEX, K25
from planted.stream.messages import Frame
from tests.conftest import requires

VIDEO = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "video" / "pose2sim_balancing_cam01.mp4"
W, H = 640, 360


@pytest.fixture(scope="module")
def scene():
    s = Scene(W, H)
    yield s
    s.release()


def _pixel(img, xy):
    x, y = int(round(xy[0])), int(round(xy[1]))
    return img[y - 1:y + 2, x - 1:x + 2].reshape(-1, 3).mean(axis=0)   # BGR


@pytest.mark.parametrize("contact", [(True, False, False, True), (False, True, True, False)])
def test_contact_marker_colours_at_projected_pixels(scene, contact):
    # Each foot seen from the front and its outer side (+X+Z for the left foot, -X+Z for the right),
    # where neither the leg nor the small toe hides the toe or heel marker.
    frame = tpose_frame(contact)
    for yaw, points in ((np.pi / 4, (0, 1)), (-np.pi / 4, (2, 3))):
        cam = OrbitCamera(yaw_rad=yaw, pitch_rad=0.25, distance_m=2.0, follow=False)
        cam.target_m[:] = (0.0, 0.3, 0.0)
        img = scene.render(pose_from_frame(frame), cam).copy()
        px = project(frame["joints"][FOOT_POINT_INDEX].astype(float), cam.view_proj(W, H), W, H)
        for k in points:
            p, on = px[k], contact[k]
            assert 0 < p[0] < W and 0 < p[1] < H
            b, g, r = _pixel(img, p)
            if on:
                assert g > 200 and r < 40 and b < 40, f"point {k}: expected green at {p[:2]}, got BGR {b, g, r}"
            else:
                assert r > 200 and g < 40 and b < 40, f"point {k}: expected red at {p[:2]}, got BGR {b, g, r}"


def test_projection_matches_read_back_orientation(scene):
    # The head is above the feet on screen (row 0 = top), left (+X) appears on screen right
    # when looking at the performer's front.
    frame = tpose_frame()
    cam = OrbitCamera(yaw_rad=0.0, pitch_rad=0.1, follow=False)
    px = project(frame["joints"].astype(float), cam.view_proj(W, H), W, H)
    assert px[0, 1] < px[19, 1]                       # Nose above LBigToe
    assert px[7, 0] > px[4, 0]                        # LWrist right of RWrist
    img = scene.render(pose_from_frame(frame), cam)
    assert img.shape == (H, W, 3) and img.dtype == np.uint8
    # The flipped projection is only a y mirror of the plain one.
    assert np.allclose((FLIP_Y @ cam.view_proj(W, H))[1], -cam.view_proj(W, H)[1])


def test_empty_frame_draws_floor_only(scene):
    img = scene.render(pose_from_frame(Frame(frame=0, t_ns=0)), OrbitCamera()).copy()
    assert img.std() > 1                              # the grid is there
    assert (img[..., 1] > 200).sum() == 0             # no green marker
    assert pose_from_frame(Frame(frame=0, t_ns=0)).what == "none"


def test_keypoints3d_fallback_is_y_up_on_the_floor():
    kp = np.zeros((K25, 3), np.float32)
    kp[0] = (0.0, -0.6, 3.0)                           # nose: camera y down => high
    kp[FOOT_POINT_INDEX] = [(0.1, 1.0, 3.0), (0.1, 1.0, 3.1), (-0.1, 1.05, 3.0), (-0.1, 1.0, 3.1)]
    f = Frame(frame=0, t_ns=0, arrays={"keypoints3d": kp})
    v = pose_from_frame(f)
    assert v.what == "keypoints3d"
    assert v.points_m[0, 1] == pytest.approx(1.65)       # lowest foot (camera y 1.05) on y = 0
    assert v.points_m[FOOT_POINT_INDEX, 1].min() == pytest.approx(0.0)
    pts, present = camera_to_world(kp)
    assert present.sum() == 5


def test_the_trunk_is_drawn_through_the_torso_joints():
    """The reconstruction's Spine and Chest: the trunk is drawn MidHip-Spine-Chest-Neck (a bent
    spine shows bent); joints with BODY_25 only keep the straight Neck-MidHip bone."""
    from planted.kinematics import quat, skeleton as sk
    from planted.render.pose import INDEX, bone_segments
    from tests.testpose import pose_frame
    lrot = quat.identity((sk.J,))
    lrot[sk.SPINE] = quat.from_axis_angle(np.array([0.0, 0.0, 1.0]), 0.4)
    bent = pose_frame(lrot, np.zeros(3))
    v = pose_from_frame(bent)
    a, b, _ = bone_segments(v)
    pairs = {(tuple(np.round(p, 6)), tuple(np.round(q, 6))) for p, q in zip(a, b)}
    at = {n: tuple(np.round(v.points_m[INDEX[n]], 6)) for n in ("MidHip", "Spine", "Chest", "Neck")}
    assert {(at["MidHip"], at["Spine"]), (at["Spine"], at["Chest"]), (at["Chest"], at["Neck"])} <= pairs
    assert (at["Neck"], at["MidHip"]) not in pairs
    old = bent.copy()
    old.arrays["joints"], old.meta["joint_names"] = bent.arrays["joints"][:25], list(sk.NAMES[:25])
    a, b, _ = bone_segments(pose_from_frame(old))
    assert len(a) == 24                                                 # the BODY_25 limb list
    assert any(np.allclose(p, bent["joints"][1]) and np.allclose(q, bent["joints"][8]) for p, q in zip(a, b))


def test_trails_show_sliding_and_reset_on_gap():
    t = FootTrails(length=10)
    feet = np.zeros((4, 3))
    for i in range(5):
        t.push(feet + [0.0, 0.0, 0.05 * i], np.ones(4, bool), np.zeros(4, bool), i * 33_000_000)
    a, b, c = t.segments()
    assert len(a) == 16 and np.allclose(np.linalg.norm(b - a, axis=1), 0.05) and (c == 0).all()
    t.push(feet, np.ones(4, bool), None, 5 * 33_000_000)
    assert (t.segments()[2][-4:] == -1).all()          # no contact state: unknown, drawn grey
    t.push(feet, np.ones(4, bool), None, 10 * 10**9)  # 10 s later: a new take
    assert len(t.segments()[0]) == 0


class SlowSink(RenderSink):
    """Counts emits and sleeps in each, to force drops."""

    def __init__(self):
        super().__init__(160, 90)
        self.emitted = []

    def emit(self, img, frame):
        self.emitted.append(frame.frame)
        time.sleep(0.05)


def test_latest_wins_never_blocks_and_counts_drops():
    sink = SlowSink()
    sink.setup()
    frames = walk_frames(40)
    t0 = time.perf_counter()
    for f in frames:
        sink.write(f)
    write_s = time.perf_counter() - t0
    sink.flush()
    sink.teardown()
    assert write_s < 0.5, f"writes took {write_s:.2f} s: the sink blocked the pipeline"
    assert sink.counters["dropped"] > 10
    assert sink.counters["rendered"] + sink.counters["dropped"] == 40
    assert sink.emitted[-1] == 39                      # the newest frame is always shown last


def test_preview_without_display_suggests_web(monkeypatch):
    for var in ("DISPLAY", "WAYLAND_DISPLAY", "SDL_VIDEODRIVER"):
        monkeypatch.delenv(var, raising=False)
    if not has_display():
        with pytest.raises(ConfigError, match="web:8080"):
            PreviewSink.from_spec("")


def test_preview_window_with_sdl_dummy_driver(monkeypatch):
    pytest.importorskip("pygame")
    monkeypatch.setenv("SDL_VIDEODRIVER", "dummy")
    sink = PreviewSink.from_spec("320x180")
    sink.setup()
    for f in walk_frames(5):
        sink.write(f)
    sink.flush()
    screen = sink._screen
    assert screen is not None and screen.get_size() == (320, 180)
    import pygame
    arr = pygame.surfarray.array3d(screen)             # (W, H, 3) RGB
    assert arr.std() > 5
    # A drag in the window orbits the camera.
    yaw = sink.loop.camera.yaw_rad
    pygame.event.post(pygame.event.Event(pygame.MOUSEMOTION, rel=(40, 0), buttons=(1, 0, 0), pos=(10, 10)))
    deadline = time.monotonic() + 3
    while sink.loop.camera.yaw_rad == yaw and time.monotonic() < deadline:
        time.sleep(0.02)
    sink.teardown()
    assert sink.loop.camera.yaw_rad != yaw
    assert sink.counters["rendered"] + sink.counters["dropped"] == 5


def test_video_sink_fast_renders_every_frame(tmp_path):
    out = tmp_path / "preview.mp4"
    sink = VideoSink.from_spec(str(out), RunOptions(fast=True, fps=12))
    sink.width, sink.height = 320, 180
    sink.setup()
    for f in walk_frames(20):
        sink.write(f)
    sink.flush()
    sink.teardown()
    cap = cv2.VideoCapture(str(out))
    n = 0
    while cap.read()[0]:
        n += 1
    assert n == 20 and sink.counters["dropped"] == 0
    assert cap.get(cv2.CAP_PROP_FRAME_WIDTH) == 320


def test_video_sink_live_follows_source_clock(tmp_path):
    out = tmp_path / "live.mp4"
    sink = VideoSink(str(out), fps=10, width=160, height=90)
    sink.setup()
    frames = walk_frames(30, fps=30)                   # 1 s of source time
    for f in frames:
        sink.write(f)
        time.sleep(0.002)
    sink.flush()
    sink.teardown()
    cap = cv2.VideoCapture(str(out))
    n = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
    assert 1 <= n <= 11                                # at most one slot per 0.1 s of source time


@requires(VIDEO)
def test_video_sink_side_by_side_with_input_video(tmp_path):
    out = tmp_path / "sbs.mp4"
    sink = VideoSink(str(out), fps=30, width=320, height=180, lossless=True)
    sink.setup()
    for f in walk_frames(3):
        f.source = f"video:{VIDEO}"
        sink.write(f)
    sink.flush()
    sink.teardown()
    cap = cv2.VideoCapture(str(out))
    ok, img = cap.read()
    assert ok and img.shape[0] == 180 and img.shape[1] > 320   # input left, render right


def test_video_spec_errors():
    with pytest.raises(ConfigError, match="video:OUT.mp4"):
        VideoSink.from_spec("")
    with pytest.raises(ConfigError, match=".mp4"):
        VideoSink.from_spec("out.txt")


class FailingSink(RenderSink):
    """emit() fails on odd frames: those are counted, the rest still shown."""

    def __init__(self):
        super().__init__(160, 90, )
        self.shown = []

    def emit(self, img, frame):
        if frame.frame % 2:
            raise ValueError("boom")
        self.shown.append(frame.frame)


def test_a_frame_that_fails_to_render_is_counted_and_skipped():
    sink = FailingSink()
    sink.setup()
    for f in walk_frames(6):
        sink.write(f)
        sink.flush()                                   # one at a time: no drops
    sink.teardown()
    assert sink.shown == [0, 2, 4] and sink.counters["render_errors"] == 3
    assert sink.loop.error is None


@pytest.mark.parametrize("rate", [23.976, 60.0])
def test_video_sink_writes_at_the_source_rate(tmp_path, rate):
    """video:FILE.mp4 follows the source clock (the demo's 23.98 fps clip played 1.25x fast at 30)."""
    out = tmp_path / "rate.mp4"
    sink = VideoSink(str(out), width=160, height=90, lossless=True)
    sink.setup()
    for i, f in enumerate(walk_frames(6)):
        f.frame, f.t_ns = i, round(i * 1e9 / rate)
        sink.write(f)
    sink.flush()
    sink.teardown()
    cap = cv2.VideoCapture(str(out))
    assert cap.get(cv2.CAP_PROP_FPS) == pytest.approx(rate, rel=1e-3)
    assert int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == 6 == sink.counters["video_frames"]


def test_camera_frames_the_person_from_the_first_frame():
    """The preview started with the camera inside the person (huge, cut at the edge) and
    settled with them small: the first body seen now snaps the view onto it, sized to fit."""
    from planted.render.camera import FILL, OrbitCamera, project
    body = walk_frames(1)[0]["joints"].astype(float) + np.array([2.5, 0.0, 3.0])   # far from the origin
    cam = OrbitCamera()
    cam.frame(body, body[8])
    px = project(body, cam.view_proj(1280, 720), 1280, 720)
    assert np.isfinite(px).all() and (px[:, 0] > 0).all() and (px[:, 0] < 1280).all()
    height_share = (px[:, 1].max() - px[:, 1].min()) / 720
    assert 0.6 * FILL < height_share < 1.0, height_share
    cam.zoom(2)                                   # the user's zoom wins over the framing
    d = cam.distance_m
    cam.frame(body, body[8])
    assert cam.distance_m == d


def test_hud_says_no_rate_before_there_is_one():
    from planted.render.overlay import overlay_lines
    f = walk_frames(1)[0]
    assert "0.0 fps" not in overlay_lines(f, {"render_fps": 0.0, "input_fps": 0.0})[1]
    assert "render  30.0 fps" in overlay_lines(f, {"render_fps": 30.0, "input_fps": 0.0})[1]


@pytest.mark.parametrize("size", [(960, 540), (640, 360), (1280, 720)])
def test_hud_leaves_the_framed_head_free(size):
    """The HUD wraps into a column on the left (HUD_WIDTH of the image): a person framed by
    the camera, the centre of the image, keeps their head clear of it at every preview size."""
    from planted.render.loop import RenderLoop
    from planted.render.overlay import FONT, HUD_WIDTH, overlay_lines, wrap
    w, h = size
    f = tpose_frame()
    f.hops = [("source.capture", 0), ("source", 15_000_000), ("cleanup", 17_000_000),
              ("contacts", 18_500_000), ("recon", 25_000_000)]
    loop = RenderLoop(w, h, emit=lambda *_: None)
    scene = Scene(w, h)
    try:
        for _ in range(3):
            loop.camera.frame(f["joints"].astype(float), f["joints"][8].astype(float))
        img = loop.draw(scene, f, True)
    finally:
        scene.release()
    scale = max(0.42, 0.5 * h / 720)
    lines = wrap(overlay_lines(f, {"render_fps": 29.97, "input_fps": 29.97, "dropped": 123, "what": "joints"}),
                 scale, int(HUD_WIDTH * w))
    widths = [cv2.getTextSize(t, FONT, scale, 1)[0][0] for t in lines]
    assert max(widths) <= HUD_WIDTH * w and any("latency" in t for t in lines)
    box_w, box_h = max(widths) + 20, 8 + int(22 * scale / 0.5) * len(lines)
    head = project(f["joints"][[INDEX["Nose"], INDEX["Neck"]]].astype(float), loop.camera.view_proj(w, h), w, h)
    assert ((head[:, 0] > box_w) | (head[:, 1] > box_h)).all(), (head, box_w, box_h)
    assert img[box_h + 4:, :box_w].mean() > 0                  # the scene is drawn beside it


def _stat_of(tid: int) -> list[str]:
    with open(f"/proc/self/task/{tid}/stat") as fh:
        return fh.read().rsplit(")", 1)[1].split()            # from field 3 (state) on


def _nice_of(tid: int) -> int:
    return int(_stat_of(tid)[16])                              # field 19: nice


def _policy_of(tid: int) -> int:
    return int(_stat_of(tid)[38])                              # field 41: scheduling policy


@pytest.mark.parametrize("sched_idle", [False, True])
def test_render_thread_and_its_rasteriser_threads_run_niced(sched_idle):
    """nice=10 (and SCHED_IDLE when asked): the render thread and llvmpipe's threads, started
    by its GL context, yield the cores to the pipeline; the caller's thread keeps its priority."""
    from planted.render.loop import RenderLoop
    before = set(os.listdir("/proc/self/task"))
    base = _nice_of(threading.get_native_id())      # a suite run under `nice` starts above 0
    base_policy = _policy_of(threading.get_native_id())
    loop = RenderLoop(W, H, emit=lambda *_: None, nice=10, sched_idle=sched_idle)
    loop.start()
    try:
        assert loop.ready.wait(20) and loop.error is None
        assert _nice_of(loop.native_id) == max(10, base)
        assert _nice_of(threading.get_native_id()) == base
        with open(f"/proc/self/task/{loop.native_id}/comm") as fh:
            assert fh.read().strip() == "render"             # its own name for per-thread CPU
        started = [int(t) for t in set(os.listdir("/proc/self/task")) - before]
        assert started and all(_nice_of(t) >= max(10, base) for t in started)   # Mesa's disk-cache thread: 19
        idle = [_policy_of(t) == os.SCHED_IDLE for t in started]   # (Mesa's disk cache asks for SCHED_BATCH)
        if sched_idle:
            assert all(idle), [(_policy_of(t), t) for t in started]
        elif base_policy != os.SCHED_IDLE:
            assert not any(idle), [(_policy_of(t), t) for t in started]
        assert _policy_of(threading.get_native_id()) == base_policy
    finally:
        loop.stop()


def test_preview_sinks_render_at_idle_priority_by_default():
    """The web and window previews ask for SCHED_IDLE (their nice alone would order threads
    only within the sink's process, docs/preview.md); the video file keeps the pipeline's."""
    from planted.render.web import WebSink
    assert WebSink(port=0).sched_idle and PreviewSink(640, 360).sched_idle
    assert not VideoSink("x.mp4").sched_idle


def test_render_sink_nice_is_checked():
    with pytest.raises(ConfigError, match="nice must be an integer"):
        PreviewSink(640, 360, nice=25)


def test_read_back_without_the_gil_gives_moderngl_s_bytes(scene):
    """The ctypes read-back (GIL released) and moderngl's read_into return the same image."""
    assert scene._gl is not None, "libGL not loadable: the preview would hold the GIL while rendering"
    cam = OrbitCamera()
    img = scene.render(pose_from_frame(walk_frames(5)[4]), cam).copy()
    ref = np.empty_like(img)
    scene.fbo.read_into(ref, components=3)
    assert img.std() > 5 and np.array_equal(img, ref)
