"""`oakd` source: an OAK-D's colour camera + stereo depth aligned to it, BlazePose on the host.

Reads  from the device (depthai v3): Camera CAM_A (BGR, width x height) and StereoDepth from
       CAM_B/CAM_C, depth aligned to CAM_A (`setDepthAlign`), paired by a Sync node; intrinsics
       of CAM_A from the device calibration, at the colour stream's size.
Emits  the camera sources' frames (nodes/camera.py): keypoints2d from BlazePose on the colour
       image; keypoints3d from the depth at each keypoint (`depth_at`: a patch median with
       validity checks, back-projected through K), and BlazePose's own 3D where the depth is
       invalid, shifted to agree with the depth points; meta["depth_points"] counts the rows
       that came from depth. The paper's step 1 with a depth sensor instead of HMR.

No network: DEPTHAI_TELEMETRY=0, and devices are looked up over USB only (DEPTHAI_PROTOCOL=usb)
unless `oakd:NAME` names one (an IP or MXID). Without a device `setup()` raises SourceError.
The host side (`depth_at`, `back_project`, `fuse_depth`, `intrinsics_from_calibration`,
`OakdHost`) needs no device and is what the tests run, fed by a host-only ReplayVideo pipeline.
"""
from __future__ import annotations

import logging
import os
import time
from dataclasses import dataclass
from datetime import timedelta
from typing import Iterator

import numpy as np

from planted.nodes.camera import PoseOptions, PoseSource
from planted.nodes.pose import PoseResult
from planted.stream.errors import SourceError
from planted.stream.messages import Camera, Frame
from planted.stream.options import RunOptions, option

log = logging.getLogger("planted")
MIN_DEPTH_M, MAX_DEPTH_M = 0.3, 8.0     # OAK-D stereo working range; outside it depth is noise


def import_depthai():
    """depthai with its network use off: no telemetry, USB-only device search."""
    os.environ.setdefault("DEPTHAI_TELEMETRY", "0")
    os.environ.setdefault("DEPTHAI_PROTOCOL", "usb")
    import depthai
    return depthai


def depth_at(depth_mm: np.ndarray, uv_px: np.ndarray, *, radius_px: int = 4,
             min_valid: float = 0.3, max_spread_m: float = 0.10) -> tuple[np.ndarray, np.ndarray]:
    """Robust depth at each point. depth_mm: (H, W) uint16, 0 = no measurement; uv_px: (K, 2)
    in depth-image pixels. Returns z_m (K,) and valid (K,) bool.

    The median over the valid pixels of a (2r+1)^2 patch. A point is invalid when it is off the
    image, when fewer than `min_valid` of the patch pixels hold a measurement, when the patch's
    inter-quartile range exceeds `max_spread_m` (the patch straddles an edge: limb against
    background), or when the median is outside the sensor's working range.
    """
    h, w = depth_mm.shape
    k = uv_px.shape[0]
    off = np.arange(-radius_px, radius_px + 1)
    c = np.rint(uv_px).astype(int)
    inside = (c[:, 0] >= 0) & (c[:, 0] < w) & (c[:, 1] >= 0) & (c[:, 1] < h)
    cols = np.clip(c[:, 0:1] + off, 0, w - 1)                          # (K, P)
    rows = np.clip(c[:, 1:2] + off, 0, h - 1)
    patch = depth_mm[rows[:, :, None], cols[:, None, :]].reshape(k, -1).astype(np.float64) / 1000.0
    patch[patch <= 0] = np.nan
    enough = np.isfinite(patch).mean(1) >= min_valid
    z = np.zeros(k)
    spread = np.full(k, np.inf)
    if enough.any():
        q25, q50, q75 = np.nanpercentile(patch[enough], [25, 50, 75], axis=1)
        z[enough], spread[enough] = q50, q75 - q25
    valid = inside & enough & (spread <= max_spread_m) & (z >= MIN_DEPTH_M) & (z <= MAX_DEPTH_M)
    return np.where(valid, z, 0.0), valid


def back_project(uv_px: np.ndarray, z_m: np.ndarray, camera: Camera) -> np.ndarray:
    """(K, 2) pixels + (K,) depth along the optical axis -> (K, 3) camera-frame metres."""
    x = (uv_px[:, 0] - camera.cx) / camera.fx * z_m
    y = (uv_px[:, 1] - camera.cy) / camera.fy * z_m
    return np.column_stack([x, y, z_m])


def fuse_depth(res: PoseResult, depth_mm: np.ndarray, camera: Camera, *, min_conf: float = 0.3,
               **depth_opts) -> tuple[np.ndarray, int]:
    """keypoints3d (25, 3) from depth where it is valid, else BlazePose 3D moved onto the depth.

    depth_mm is aligned to the colour image (any size: keypoints are scaled to it). BlazePose 3D
    rows are translated by the median offset between them and the depth rows, so both kinds of
    rows sit in one consistent body. Returns (keypoints3d, number of rows from depth).
    """
    kp2, blaze = res.keypoints2d, res.keypoints3d
    scale = np.array([depth_mm.shape[1] / camera.width, depth_mm.shape[0] / camera.height])
    z, valid = depth_at(depth_mm, kp2[:, :2] * scale, **depth_opts)
    valid &= kp2[:, 2] >= min_conf
    out = blaze.astype(np.float64).copy()
    measured = back_project(kp2[:, :2], z, camera)
    have_blaze = blaze[:, 2] > 0
    both = valid & have_blaze
    if both.sum() >= 3:
        out[have_blaze] += np.median(measured[both] - blaze[both], axis=0)
    out[valid] = measured[valid]
    out[~(valid | have_blaze)] = 0.0
    return out.astype(np.float32), int(valid.sum())


def intrinsics_from_calibration(calib, socket, width: int, height: int) -> Camera:
    """Camera for `socket` (a dai.CameraBoardSocket) at width x height from a CalibrationHandler."""
    try:
        k = np.asarray(calib.getCameraIntrinsics(socket, width, height), float)
    except RuntimeError as e:
        raise SourceError(f"oakd: no calibration for {socket}: {e}") from None
    if k.shape != (3, 3) or k[0, 0] <= 0:
        raise SourceError(f"oakd: calibration for {socket} gives no usable intrinsics")
    return Camera(width, height, float(k[0, 0]), float(k[1, 1]), float(k[0, 2]), float(k[1, 2]))


def intrinsics_from_frame(img) -> Camera | None:
    """The Camera an ImgFrame carries (ImgTransformation: calibration after the ISP's crop and
    scale), or None when it carries none (frames made on the host, replayed files)."""
    try:
        tr = img.getTransformation()
        if not tr.isValid():
            return None
        k = np.asarray(tr.getIntrinsicMatrix(), float)
    except (AttributeError, RuntimeError):
        return None
    w, h = int(img.getWidth()), int(img.getHeight())
    # Host-made frames carry a "valid" identity matrix: accept only a plausible camera.
    if k.shape != (3, 3) or not (0.1 * w < k[0, 0] and 0.1 * w < k[1, 1] and 0 < k[0, 2] < w and 0 < k[1, 2] < h):
        return None
    return Camera(w, h, float(k[0, 0]), float(k[1, 1]), float(k[0, 2]), float(k[1, 2]))


def mono_ns(msg) -> int:
    """A depthai message's host-synced capture time (steady clock = time.monotonic_ns on Linux)."""
    now = time.monotonic_ns()
    try:
        t = int(msg.getTimestamp() / timedelta(microseconds=1)) * 1000
    except Exception:       # a message type without a timestamp
        return now
    return t if 0 < t <= now and now - t < 10**10 else now    # replayed files carry other clocks


class OakdHost:
    """Host-side processing of one colour frame (an ImgFrame) and optional aligned depth."""

    def __init__(self, source: PoseSource):
        self.src = source

    def process(self, index: int, t_ns: int, rgb, depth=None) -> Frame:
        t0 = time.perf_counter()
        image = rgb.getCvFrame()                      # BGR888i -> (H, W, 3) uint8
        depth_mm = None if depth is None else depth.getFrame()   # RAW16 millimetres
        decode_ms = (time.perf_counter() - t0) * 1e3
        cam = self.src.camera
        if cam is None or (cam.width, cam.height) != (image.shape[1], image.shape[0]):
            # The frame's own transformation first; else the source's fallback (fov/calib file).
            self.src.camera = intrinsics_from_frame(rgb) or self.src._intrinsics(image.shape[1], image.shape[0])
        res = self.src.estimate(image)
        n_depth = 0
        # --people N: (people, timings, detected), each person's keypoints fused alike
        people = [r for _, _, r, _ in res[0] if r is not None] if isinstance(res, tuple) else [res]
        tm = res[1] if isinstance(res, tuple) else res.timings_ms
        if depth_mm is not None:
            t1 = time.perf_counter()
            for r in people:
                if r.found:
                    r.keypoints3d, n = fuse_depth(r, depth_mm, self.src.camera)
                    n_depth += n
            tm["post"] = tm.get("post", 0.0) + (time.perf_counter() - t1) * 1e3
        return self.src.make_frame(index, t_ns, res, mono_ns(rgb), decode_ms,
                                   capture_seq=int(rgb.getSequenceNum()), depth_points=n_depth)


@dataclass(frozen=True, kw_only=True)
class OakdOptions(PoseOptions):
    """No hfov_deg / calib: the device's own calibration gives the intrinsics."""
    name: str = option("", "a device id or IP (oakd:NAME); empty: the first one on USB")
    width: int = option(1280, "colour width", "px")
    height: int = option(720, "colour height", "px")
    fps: float = option(30.0, "colour and depth rate (default: the run's --fps, else 30)", "frames/s")
    depth_size: tuple = option((640, 360), "StereoDepth output [w, h]: smaller is cheaper over USB", "px")
    preset: str = option("DEFAULT", "StereoDepth preset (DEFAULT, ROBOTICS, ...)")


class OakdSource(PoseSource):
    """`oakd[:NAME]`: live OAK-D. width x height @ fps colour; depth aligned to it.

    depth_size: StereoDepth output (smaller is cheaper over USB; keypoints are scaled to it).
    preset: StereoDepth preset (DEFAULT, ROBOTICS, ...). The newest synced pair is processed;
    older ones are dropped on the device side (counters["skipped"] from sequence numbers).
    """
    Options = OakdOptions

    def __init__(self, name: str = "", *, width: int = 1280, height: int = 720, fps: float = 30.0,
                 depth_size: tuple = (640, 360), preset: str = "DEFAULT", **kw):
        super().__init__(**kw)
        self.device_name, self.width, self.height, self.fps = name, int(width), int(height), float(fps)
        self.depth_size, self.preset = tuple(depth_size), preset
        self.source_id = f"oakd:{name}" if name else "oakd"
        self.pipeline = None
        self.queue = None
        self._calib = self._socket = None

    def _intrinsics(self, width: int, height: int) -> Camera:
        if self._calib is not None:
            return intrinsics_from_calibration(self._calib, self._socket, width, height)
        return super()._intrinsics(width, height)

    @classmethod
    def from_spec(cls, arg: str, run: RunOptions = RunOptions(), **params) -> "OakdSource":
        return cls(arg, **{**({"fps": run.fps} if run.fps else {}), **params})

    def _device(self, dai):
        try:
            if self.device_name:
                return dai.Device(dai.DeviceInfo(self.device_name))
            found = dai.Device.getAllAvailableDevices()
        except RuntimeError as e:
            raise SourceError(f"{self.source_id}: no OAK device reachable over USB ({e})") from None
        if not found:
            raise SourceError(f"{self.source_id}: no OAK device found over USB "
                              "(plugged in? udev rules? a network device needs oakd:IP)")
        try:
            return dai.Device(found[0])
        except RuntimeError as e:
            raise SourceError(f"{self.source_id}: cannot open {found[0].getDeviceId()}: {e}") from None

    def setup(self) -> None:
        dai = import_depthai()
        device = self._device(dai)
        super().setup()
        p = dai.Pipeline(device)
        cam = p.create(dai.node.Camera).build(dai.CameraBoardSocket.CAM_A)
        rgb = cam.requestOutput((self.width, self.height), dai.ImgFrame.Type.BGR888i, fps=self.fps)
        preset = getattr(dai.node.StereoDepth.PresetMode, self.preset)
        stereo = p.create(dai.node.StereoDepth).build(True, preset, fps=self.fps)
        stereo.setDepthAlign(dai.CameraBoardSocket.CAM_A)         # depth in the colour camera's view
        stereo.setOutputSize(*self.depth_size)
        stereo.setLeftRightCheck(True)                            # drops occlusion-edge depth
        sync = p.create(dai.node.Sync)
        sync.setSyncThreshold(timedelta(seconds=0.5 / self.fps))
        rgb.link(sync.inputs["rgb"])
        stereo.depth.link(sync.inputs["depth"])
        self.queue = sync.out.createOutputQueue(maxSize=1, blocking=False)   # newest pair only
        # Checked now; the first frame's ImgTransformation (which knows the ISP crop) wins over it.
        self._calib, self._socket = device.readCalibration(), dai.CameraBoardSocket.CAM_A
        intrinsics_from_calibration(self._calib, self._socket, self.width, self.height)
        self.camera = None
        self.pipeline = p
        p.start()

    def frames(self) -> Iterator[Frame]:
        if self.pipeline is None:
            self.setup()
        host, i, last_seq, t0 = OakdHost(self), 0, None, None
        try:
            while self.pipeline.isRunning() and (self.max_frames is None or i < self.max_frames):
                group = self.queue.get(timedelta(seconds=1))
                if group is None:
                    self.counters["waits"] += 1                   # device slow or stalled: keep waiting
                    continue
                rgb, depth = group["rgb"], group["depth"]
                seq = int(rgb.getSequenceNum())
                if last_seq is not None and seq > last_seq + 1:
                    self.counters["skipped"] += seq - last_seq - 1
                last_seq = seq
                cap = mono_ns(rgb)
                t0 = cap if t0 is None else t0
                yield host.process(i, cap - t0, rgb, depth)
                i += 1
        finally:
            self.teardown()

    def teardown(self) -> None:
        p, self.pipeline = self.pipeline, None
        if p is not None:
            p.stop()
            p.wait()            # join host threads before the pipeline is dropped (deps-notes, sec. 2)
