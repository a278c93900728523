"""OAK-D source, host side: depth lookup, back-projection, intrinsics, a ReplayVideo pipeline.

Nothing here searches for devices or builds a device pipeline (no dai.Pipeline(), no discovery):
depthai is imported with DEPTHAI_TELEMETRY=0 and only host-only pipelines, dai.Pipeline(False),
are built. The device part runs only with PLANTED_OAKD=1 and an OAK-D on USB.
"""
from __future__ import annotations

import os
from datetime import timedelta
from pathlib import Path

import cv2
import numpy as np
import pytest

os.environ["DEPTHAI_TELEMETRY"] = "0"
os.environ.setdefault("DEPTHAI_PROTOCOL", "usb")

from planted.nodes import oakd  # noqa: E402
from planted.nodes.oakd import (OakdHost, OakdSource, back_project, depth_at, fuse_depth,  # noqa: E402
                        intrinsics_from_calibration)
from planted.nodes.pose import BlazePose  # noqa: E402
from planted.stream.errors import SourceError  # noqa: E402
from planted.stream.layout import INDEX  # noqa: E402
from planted.stream.messages import Camera, decode, encode  # noqa: E402
from planted.stream.paths import SHARED_DATA  # noqa: E402
from tests.conftest import need

dai = pytest.importorskip("depthai")
VIDEO = SHARED_DATA / "video"


@pytest.fixture(scope="module")
def pose():
    return BlazePose("full")


def test_depth_lookup_is_robust_and_checked():
    d = np.full((100, 200), 2000, np.uint16)               # a wall at 2 m
    d[40:60, 100:120] = 1000                               # an object at 1 m
    d[::2, :30] = 0                                        # half the pixels missing on the left
    d[:, 30:40] = 0                                        # a hole
    rng = np.random.default_rng(1)
    d[70:90, 150:170] = rng.integers(500, 5000, (20, 20))  # noise patch
    uv = np.array([[10, 50], [110, 50], [35, 50], [160, 80], [99.6, 50], [-5, 50], [190, 95]])
    z, ok = depth_at(d, uv, radius_px=3)
    assert ok.tolist() == [True, True, False, False, False, False, True]
    assert z[0] == pytest.approx(2.0) and z[1] == pytest.approx(1.0)
    assert (z[~ok] == 0).all()
    d2 = np.full((10, 10), 9500, np.uint16)                # beyond the working range
    assert not depth_at(d2, np.array([[5.0, 5.0]]))[1].any()


def test_back_projection_inverts_the_pinhole():
    cam = Camera(640, 480, 500, 510, 320, 240)
    p = np.array([[0.3, -0.2, 2.0], [0.0, 0.0, 1.0], [-1.0, 0.5, 4.0]])
    uv = np.column_stack([cam.fx * p[:, 0] / p[:, 2] + cam.cx, cam.fy * p[:, 1] / p[:, 2] + cam.cy])
    assert np.allclose(back_project(uv, p[:, 2], cam), p)


def test_intrinsics_from_a_calibration_handler(tmp_path):
    calib = dai.CalibrationHandler()
    k = [[1000.0, 0, 640], [0, 1000, 400], [0, 0, 1]]
    calib.setCameraIntrinsics(dai.CameraBoardSocket.CAM_A, k, 1280, 800)
    cam = intrinsics_from_calibration(calib, dai.CameraBoardSocket.CAM_A, 640, 400)
    assert (cam.width, cam.height, cam.fx, cam.fy, cam.cx, cam.cy) == pytest.approx((640, 400, 500, 500, 320, 200))
    path = tmp_path / "calib.json"
    calib.eepromToJsonFile(path)                           # a device's EEPROM dump round-trips
    again = intrinsics_from_calibration(dai.CalibrationHandler(path), dai.CameraBoardSocket.CAM_A, 1280, 800)
    assert again.fx == pytest.approx(1000)


def _short_video(tmp_path: Path, n: int) -> Path:
    src = VIDEO / "hybrik_taiji.mp4"
    need(src)
    cap = cv2.VideoCapture(str(src))
    path = tmp_path / "replay.mp4"
    out = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), 24, (640, 360))
    for _ in range(n):
        ok, img = cap.read()
        out.write(cv2.resize(img, (640, 360), interpolation=cv2.INTER_AREA))
    out.release()
    cap.release()
    return path


def test_host_pipeline_fed_by_replay_video(tmp_path, pose):
    """ReplayVideo -> output queue -> OakdHost (BlazePose on the host), then depth fusion."""
    path = _short_video(tmp_path, 40)              # longer than we read: the replay outlives the loop
    p = dai.Pipeline(False)                                # host only: no device, no discovery
    replay = p.create(dai.node.ReplayVideo)
    replay.setReplayVideoFile(path)
    replay.setOutFrameType(dai.ImgFrame.Type.BGR888i)
    replay.setLoop(False)
    q = replay.out.createOutputQueue(maxSize=32, blocking=True)
    src = OakdSource(estimator=pose, hfov_deg=60)
    host = OakdHost(src)
    frames, ended = [], "12 frames read"
    p.start()
    try:
        while len(frames) < 12:
            try:
                msg = q.get(timedelta(seconds=20))         # a loaded CI box: generous
            except dai.MessageQueue.QueueException as e:   # the replay ended and closed the queue
                ended = f"queue closed: {e}"
                break
            if msg is None:
                ended = "no message within 20 s"
                break
            frames.append(host.process(len(frames), len(frames) * 41_666_667, msg))
    finally:
        p.stop()
        p.wait()                                           # deps-notes sec. 2: never drop it running
    assert len(frames) >= 10, f"{len(frames)} frames of 40, then {ended}"
    f = decode(encode(frames[-1]), "replay")
    assert f.camera.width == 640 and f.camera.fx == pytest.approx(320 / np.tan(np.radians(30)))
    assert f.meta["person"] and f.meta["depth_points"] == 0           # no depth: BlazePose 3D
    assert f["keypoints3d"][INDEX["LHeel"], 2] > 0

    # The same result with a synthetic aligned depth map: a person-shaped slab 2.5 m away.
    res = src.estimate(cv2.resize(cv2.VideoCapture(str(path)).read()[1], (640, 360)))
    depth = np.zeros((180, 320), np.uint16)                           # half size: lookup scales
    xs, ys = res.keypoints2d[:, 0] / 2, res.keypoints2d[:, 1] / 2
    have = res.keypoints2d[:, 2] > 0.3
    x0, x1 = int(xs[have].min()) - 10, int(xs[have].max()) + 10
    y0, y1 = int(ys[have].min()) - 10, int(ys[have].max()) + 10
    depth[max(y0, 0):y1, max(x0, 0):x1] = 2500
    k3, n = fuse_depth(res, depth, src.camera)
    assert n >= 15
    from_depth = have & (np.abs(k3[:, 2] - 2.5) < 1e-6)
    assert from_depth.sum() == n
    uv = k3[from_depth, :2] / k3[from_depth, 2:] * [src.camera.fx, src.camera.fy] + [src.camera.cx, src.camera.cy]
    assert np.allclose(uv, res.keypoints2d[from_depth, :2], atol=1e-3)   # back-projected exactly
    missing_kp = res.keypoints3d[:, 2] == 0
    assert (k3[missing_kp] == 0).all()                                # BlazePose lacks them: still missing


def test_no_device_is_a_clear_error(monkeypatch):
    """What `--source oakd` meets without a device: depthai's USB search fails, SourceError."""
    class FakeDevice:
        @staticmethod
        def getAllAvailableDevices():
            raise RuntimeError("Couldn't retrieve all connected devices - status 12")

    class FakeDai:
        Device = FakeDevice
    monkeypatch.setattr(oakd, "import_depthai", lambda: FakeDai)
    with pytest.raises(SourceError, match="oakd: no OAK device reachable over USB"):
        OakdSource.from_spec("").setup()
    FakeDevice.getAllAvailableDevices = staticmethod(lambda: [])
    with pytest.raises(SourceError, match="oakd: no OAK device found over USB"):
        OakdSource.from_spec("").setup()


@pytest.mark.skipif(os.environ.get("PLANTED_OAKD") != "1",
                    reason="needs an OAK-D on USB; set PLANTED_OAKD=1 to run the device test")
def test_device_stream(pose):
    src = OakdSource.from_spec("", max_frames=30, estimator=pose)
    frames = list(src.frames())
    assert len(frames) == 30
    assert any(f.meta["depth_points"] > 0 for f in frames if f.meta["person"])
