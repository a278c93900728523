"""Camera front-end sources: `video:FILE` and `webcam:N`, with BlazePose inside the source.

Reads  images from a video file or a cv2.VideoCapture camera (no images travel on the wire).
Emits  one Frame per processed image: keypoints2d (25, 3) [x px, y px, conf] and keypoints3d
       (25, 3) metres, camera frame (nodes/pose.py), `camera` intrinsics, and meta:
       timings_ms {decode, region, inference, post[, detect]}, person (bool), capture_seq,
       latency_ms (capture -> frame ready). This is the paper's step 1 (pose estimation).
Frames with no person are emitted with every confidence 0 and counted (counters["no_person"]).

Intrinsics: a calibration file (`calib=`: JSON or OpenCV YAML/XML, docs/pose.md) or a
horizontal field of view (`hfov_deg=`, default 60 deg, square pixels, centred principal point).
Options: VideoSourceOptions, WebcamOptions below (`planted params video`); an unknown one is
rejected when the graph loads.
"""
from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import cv2
import numpy as np

from planted.nodes.base import Source
from planted.nodes.pose import BlazePose, PoseResult
from planted.nodes.pose_people import MultiPose
from planted.nodes.tracking import max_lost_s_option, max_speed_option, people_option
from planted.stream.errors import ConfigError, SourceError
from planted.stream.messages import Camera, Frame
from planted.stream.options import REQUIRED, RunOptions, option
from planted.stream.people import MAX_PEOPLE, pack

log = logging.getLogger("planted")
DEFAULT_HFOV_DEG = 60.0     # typical laptop/USB webcam (a C920 is ~70); use calib= when it matters


def load_intrinsics(path: str | Path, width: int, height: int) -> Camera:
    """Calibration file (`FILE` or `FILE:NAME`; every format of stream/calibration.py: JSON,
    OpenCV YAML/XML, TOML, Qualisys .qca) -> Camera for width x height (scaled when calibrated
    at another resolution, kept when the image is a crop of it)."""
    from planted.stream.calibration import load
    from planted.stream.errors import CalibrationError
    try:
        return load(path).for_image(width, height).camera
    except CalibrationError as e:
        raise SourceError(str(e)) from None


@dataclass(frozen=True, kw_only=True)
class PoseOptions:
    model: str = option("full", "BlazePose landmark model: full, lite (faster, less accurate), or auto "
                                "(a paced video: lite for a second after a frame it read late, else full)")
    threads: int | str = option("auto", "onnxruntime threads for pose; auto: 2 live (the frame's pose on "
                                        "both cores: a shorter path to the output), 1 with --fast (the "
                                        "other core runs the rest of the graph); same output either way")
    max_frames: int | None = option(None, "stop after this many frames (none: to the end)", "frames")
    person: int = option(0, "which person is the performer at the start: 0 the most prominent "
                            "(largest, most central), 1 the next, ... (docs/pose.md)")
    max_speed: float = max_speed_option()
    max_lost_s: float = max_lost_s_option()
    people: int = people_option()
    detect_every: int = option(5, "--people N: the person detector runs on the full frame at most every this "
                                  "many frames while a slot is free or someone is missing (5: 6 Hz at 30 fps); "
                                  "lower finds newcomers sooner, each run costs about 12 ms", "frames")


@dataclass(frozen=True, kw_only=True)
class IntrinsicsOptions:
    hfov_deg: float = option(DEFAULT_HFOV_DEG, "horizontal field of view when there is no calib file "
                                               "(a C920 is ~70)", "deg")
    calib: str | None = option(None, "calibration file (FILE or FILE:NAME; JSON, OpenCV YAML/XML, TOML, .qca: docs/formats.md); wins over hfov_deg")


@dataclass(frozen=True, kw_only=True)
class VideoSourceOptions(IntrinsicsOptions, PoseOptions):
    path: str = option(REQUIRED, "the video file (video:FILE); paced at its own frame rate unless --fast")
    pace_fps: float = option(0.0, "play the file at this rate instead of its own (0: its own); a camera-like "
                             "source at any rate (bench/live.py: 30)", "frames/s")
    skip_late: bool = option(False, "paced: a frame more than a period late is skipped (grabbed, neither "
                                    "decoded to an image nor estimated) and counted, as a camera drops what "
                                    "it has no time for; off: every frame is read, late")


@dataclass(frozen=True, kw_only=True)
class WebcamOptions(IntrinsicsOptions, PoseOptions):
    index: int = option(0, "the camera number (webcam:N)")
    width: int = option(1280, "requested capture width (the driver picks the nearest mode)", "px")
    height: int = option(720, "requested capture height", "px")
    fps: float = option(30.0, "requested capture rate (default: the run's --fps, else 30)", "frames/s")
    reconnect_s: float = option(0.5, "a lost camera is retried this often", "s")


class PoseSource(Source):
    """Shared part of the camera sources: intrinsics, the estimator, building frames.
    estimator -- a BlazePose to use instead of loading one (tests share one)."""
    emits = ("keypoints2d", "keypoints3d")

    def __init__(self, *, model: str = "full", hfov_deg: float = DEFAULT_HFOV_DEG,
                 calib: str | None = None, threads: int | str = "auto", max_frames: int | None = None,
                 person: int = 0, max_speed: float = 6.0, max_lost_s: float = 1.0,
                 people: int = 1, detect_every: int = 5, estimator: BlazePose | None = None):
        super().__init__()
        if type(person) is not int or person < 0:
            raise ConfigError(f"person must be an integer >= 0, not {person!r}")
        if type(people) is not int or not 1 <= people <= MAX_PEOPLE:
            raise ConfigError(f"people must be an integer in [1, {MAX_PEOPLE}], not {people!r}")
        if type(detect_every) is not int or detect_every < 1:
            raise ConfigError(f"detect_every must be an integer >= 1, not {detect_every!r}")
        if threads != "auto" and (type(threads) is not int or not 1 <= threads <= 64):
            raise ConfigError(f"threads must be auto or an integer in [1, 64], not {threads!r}")
        self.people, self.detect_every = people, detect_every
        self.multi: MultiPose | None = None
        if not (max_speed > 0 and max_lost_s > 0):
            raise ConfigError(f"max_speed and max_lost_s must be positive, not {max_speed!r}, {max_lost_s!r}")
        self.tracking = {"person": person, "max_speed": float(max_speed), "max_lost_s": float(max_lost_s)}
        self.model, self.hfov_deg, self.calib, self.threads = model, float(hfov_deg), calib, threads
        self.max_frames = None if max_frames is None else int(max_frames)
        self.pose = estimator
        self.camera: Camera | None = None
        self.source_id = ""

    def pose_threads(self) -> int:
        """threads "auto": 2 for a live stream, where one frame's pose on both cores shortens
        the path to the output (the pool sleeps between runs: no more CPU per frame, the same
        output bits; docs/speed.md), 1 for a lossless replay, which wants throughput."""
        if self.threads != "auto":
            return int(self.threads)
        return 1 if getattr(self, "fast", False) else 2

    def _intrinsics(self, width: int, height: int) -> Camera:
        if self.calib:
            return load_intrinsics(self.calib, width, height)
        return Camera.from_fov(width, height, self.hfov_deg)

    def setup(self) -> None:
        if self.pose is None:
            self.pose = BlazePose(self.model, threads=self.pose_threads())
        fps = float(getattr(self, "fps", 0.0) or 30.0)     # the gate is per frame
        self.pose.person, self.pose.fps = self.tracking["person"], fps
        self.pose.max_speed, self.pose.max_lost_s = self.tracking["max_speed"], self.tracking["max_lost_s"]
        self.pose.reset()                                   # a new stream: no region, no performer yet
        if self.people > 1:                                 # several people: nodes/pose_people.py
            self.multi = MultiPose(self.pose, self.people, detect_every=self.detect_every, fps=fps,
                                   max_speed=self.tracking["max_speed"], max_lost_s=self.tracking["max_lost_s"])

    def reset(self) -> None:
        if self.pose is not None:
            self.pose.reset()
        if self.multi is not None:
            self.multi.reset()

    def estimate(self, image: np.ndarray) -> PoseResult | tuple:
        """The performer's PoseResult; with people > 1 MultiPose's (people, timings, detected)."""
        h, w = image.shape[:2]
        if self.camera is None or (self.camera.width, self.camera.height) != (w, h):
            self.camera = self._intrinsics(w, h)
        if self.multi is not None:
            return self.multi(image, self.camera)
        return self.pose(image, self.camera)

    def make_frame(self, index: int, t_ns: int, res: PoseResult | tuple, capture_mono_ns: int,
                   decode_ms: float, **meta) -> Frame:
        """The message for one image; counts frames without a person."""
        if isinstance(res, tuple):
            return self._people_frame(index, t_ns, res, capture_mono_ns, decode_ms, **meta)
        if not res.found:
            self.counters["no_person"] += 1
        if res.detected:
            self.counters["detector_runs"] += 1      # first frame, and after each lost track
        self.counters[f"tracking_{res.tracking}"] += 1
        self.counters["frames"] += 1
        timings = {"decode": round(decode_ms, 3), **{k: round(v, 3) for k, v in res.timings_ms.items()}}
        f = Frame(frame=index, t_ns=int(t_ns), source=self.source_id, layout="BODY_25",
                  camera=self.camera,
                  arrays={"keypoints2d": res.keypoints2d, "keypoints3d": res.keypoints3d},
                  meta={"timings_ms": timings, "person": res.found, "detected": res.detected,
                        "presence": round(res.presence, 4), "tracking": res.tracking,
                        "track": res.track, **meta})
        # The first hop is the capture instant, so hop-based latency includes pose estimation.
        f.hops.append(((self.name or "camera") + ".capture", int(capture_mono_ns)))
        f.meta["latency_ms"] = round((time.monotonic_ns() - capture_mono_ns) / 1e6, 3)
        return f

    def _people_frame(self, index: int, t_ns: int, res: tuple, capture_mono_ns: int,
                      decode_ms: float, **meta) -> Frame:
        """--people N: a people frame (stream/people.py), one person per chosen track."""
        people, tm, detected = res
        found = [r for _, _, r, _ in people if r is not None]
        if not found:
            self.counters["no_person"] += 1
        if detected:
            self.counters["detector_runs"] += 1
        self.counters["frames"] += 1
        persons = []
        for slot, track, r, state in people:
            self.counters[f"tracking_{state}"] += 1
            z = np.zeros((25, 3), np.float32)
            persons.append(Frame(index, int(t_ns), arrays={
                "keypoints2d": z if r is None else r.keypoints2d, "keypoints3d": z if r is None else r.keypoints3d},
                meta={"person": r is not None, "presence": 0.0 if r is None else round(r.presence, 4),
                      "tracking": state, "track": track, "slot": slot}))
        timings = {"decode": round(decode_ms, 3), **{k: round(v, 3) for k, v in tm.items()}}
        base = Frame(frame=index, t_ns=int(t_ns), source=self.source_id, layout="BODY_25", camera=self.camera,
                     meta={"timings_ms": timings, "detected": detected, "people_found": len(found), **meta})
        f = pack(base, persons)
        f.hops.append(((self.name or "camera") + ".capture", int(capture_mono_ns)))
        f.meta["latency_ms"] = round((time.monotonic_ns() - capture_mono_ns) / 1e6, 3)
        return f


class VideoSource(PoseSource):
    """`video:FILE`: decoded frame by frame; paced at the container's fps unless fast=True."""
    Options = VideoSourceOptions

    def __init__(self, path: str, *, fast: bool = False, pace_fps: float = 0.0, skip_late: bool = False, **kw):
        super().__init__(**kw)
        if not (isinstance(pace_fps, (int, float)) and 0.0 <= pace_fps <= 1000.0):
            raise ConfigError(f"pace_fps must be 0 (the file's own rate) or a rate up to 1000, not {pace_fps!r}")
        self.pace_fps = float(pace_fps)
        self.skip_late = bool(skip_late)
        self.path = Path(path)
        self.fast = bool(fast)
        self.source_id = f"video:{path}"
        if not str(path):
            raise SourceError("video: needs a file, e.g. --source video:take.mp4")
        if not self.path.is_file():
            raise SourceError(f"video file {self.path} not found")
        self.cap = None
        self.fps = 0.0
        self.frame_count = 0

    @classmethod
    def from_spec(cls, arg: str, run: RunOptions = RunOptions(), **params) -> "VideoSource":
        return cls(arg, **params)

    def setup(self) -> None:
        cap = cv2.VideoCapture(str(self.path))
        if not cap.isOpened():
            cap.release()
            raise SourceError(f"video file {self.path}: cannot be opened (not a video, or a codec "
                              "OpenCV's FFmpeg lacks)")
        ok, first = cap.read()
        if not ok or first is None:
            cap.release()
            raise SourceError(f"video file {self.path}: no frame could be decoded")
        cap.set(cv2.CAP_PROP_POS_FRAMES, 0)
        fps = float(cap.get(cv2.CAP_PROP_FPS) or 0.0)
        if not 1.0 <= fps <= 1000.0:
            raise SourceError(f"video file {self.path}: the container gives no usable frame rate ({fps})")
        self.cap, self.fps = cap, self.pace_fps or fps
        self.frame_count = max(0, int(cap.get(cv2.CAP_PROP_FRAME_COUNT) or 0))   # 0: unknown
        super().setup()

    def frames(self) -> Iterator[Frame]:
        if self.cap is None:
            self.setup()
        period_ns = 1e9 / self.fps
        start = time.monotonic_ns()
        i = 0
        light_until = -1
        auto = getattr(self.pose, "landmark_lite", None) is not None     # model=auto (fixed at setup)
        late_ns = self.start_at_ns     # a live restart: resume at the present
        if late_ns and not self.fast:
            i = round(late_ns / period_ns)
            self.cap.set(cv2.CAP_PROP_POS_FRAMES, i)
            start -= round(i * period_ns)
        try:
            while self.max_frames is None or i < self.max_frames:
                t_ns = round(i * period_ns)                      # constant frame rate from the container
                if not self.fast:                               # real time: wait for the frame's instant
                    wait = start + t_ns - time.monotonic_ns()
                    if wait > 0:
                        time.sleep(wait / 1e9)
                    elif wait < -period_ns:
                        self.counters["late"] += 1
                        light_until = i + round(self.fps)     # model auto: lite for the next second
                        if self.skip_late:              # catch up: a camera drops what it had no time for
                            i = self._skip(i, int(-wait // period_ns))
                            t_ns = round(i * period_ns)
                t0 = time.monotonic_ns()
                ok, image = self.cap.read()
                if not ok:
                    # The container's count can be an estimate: within 1 % of it, a normal end.
                    early = i < self.frame_count - max(1, self.frame_count // 100)
                    got = self._skip_unreadable(i) if early else None
                    if got is None:
                        break
                    i, image = got
                    t_ns = round(i * period_ns)
                decode_ms = (time.monotonic_ns() - t0) / 1e6
                if auto:
                    self.pose.light = i < light_until
                    if self.pose.light:
                        self.counters["lite_frames"] += 1
                res = self.estimate(image)
                yield self.make_frame(i, t_ns, res, t0, decode_ms, capture_seq=i)
                i += 1
        finally:
            self.teardown()

    def _skip(self, i: int, behind: int) -> int:
        """Grab (no image, no pose) the `behind` frames the schedule has passed; the index to read."""
        if self.max_frames is not None:
            behind = min(behind, self.max_frames - 1 - i)
        for _ in range(max(behind, 0)):
            if not self.cap.grab():
                break
            i += 1
            self.counters["skipped"] += 1
        return i

    def _skip_unreadable(self, i: int, tries: int = 3):
        """Frame i could not be decoded before the container's end: try the next `tries` frames.

        Returns (index, image) where decoding resumed (the skipped frames are rejected, counted,
        and leave a gap in the frame indices), or None where the file ends early (truncated).
        """
        for k in range(1, tries + 1):
            ok, image = self.cap.read()
            if ok and image is not None:
                self.reject(f"{self.source_id} frame {i}", f"{k} frame(s) could not be decoded; skipped")
                self.counters["unreadable_frames"] += k
                return i + k, image
        self.reject(f"{self.source_id} frame {i}", f"decoding stopped at frame {i} of "
                    f"{self.frame_count} (truncated or corrupt file)")
        self.counters["unreadable_frames"] += self.frame_count - i
        return None

    def teardown(self) -> None:
        if self.cap is not None:
            self.cap.release()
            self.cap = None


class _Grabber(threading.Thread):
    """Reads the camera as fast as it delivers and keeps only the newest image (latest wins).

    When a read fails the camera is released and reopened every reconnect_s until it is back;
    the consumer just waits meanwhile. Counts: grabbed, lost (disconnects), resumed.
    """

    def __init__(self, open_fn, reconnect_s: float):
        super().__init__(name="webcam-grabber", daemon=True)
        self.open_fn, self.reconnect_s = open_fn, reconnect_s
        self.cond = threading.Condition()
        self.latest: tuple | None = None    # (seq, capture monotonic ns, image, read ms)
        self.seq = 0
        self.stopping = False
        self.connected = True
        self.counts = {"grabbed": 0, "lost": 0, "resumed": 0}
        self.cap = None

    def run(self) -> None:
        while not self.stopping:
            if self.cap is None:
                cap = self.open_fn()
                if cap is None:
                    time.sleep(self.reconnect_s)
                    continue
                self.cap = cap
            t0 = time.monotonic_ns()
            try:
                ok, image = self.cap.read()
            except cv2.error:                  # some backends raise instead of returning False
                ok, image = False, None
            t = time.monotonic_ns()
            if not ok or image is None:
                self.cap.release()
                self.cap = None
                with self.cond:
                    if self.connected:
                        self.counts["lost"] += 1
                        log.warning("camera stopped delivering frames; waiting for it to return")
                    self.connected = False
                time.sleep(self.reconnect_s)
                continue
            with self.cond:
                if not self.connected:           # back only once it delivers again, not on open
                    self.counts["resumed"] += 1
                    self.connected = True
                    log.warning("camera is back; resuming")
                self.seq += 1
                self.counts["grabbed"] += 1
                self.latest = (self.seq, t, image, (t - t0) / 1e6)
                self.cond.notify_all()
        if self.cap is not None:
            self.cap.release()

    def next_after(self, seq: int, timeout_s: float):
        """The newest image with a sequence number > seq, or None after timeout_s."""
        with self.cond:
            self.cond.wait_for(lambda: self.stopping or (self.latest is not None and self.latest[0] > seq),
                               timeout_s)
            if self.latest is not None and self.latest[0] > seq:
                return self.latest
            return None

    def stop(self) -> None:
        with self.cond:
            self.stopping = True
            self.cond.notify_all()


class WebcamSource(PoseSource):
    """`webcam:N`: a cv2.VideoCapture device; pose runs on the newest frame each time.

    width, height, fps: requested from the driver (it may pick the nearest mode; the frames'
    real size is what the intrinsics and messages use). Frames the pipeline had no time for are
    skipped and counted (counters["skipped"]); frame indices stay consecutive.
    """
    Options = WebcamOptions

    def __init__(self, index: int = 0, *, width: int = 1280, height: int = 720, fps: float = 30.0,
                 reconnect_s: float = 0.5, **kw):
        super().__init__(**kw)
        self.index, self.width, self.height, self.fps = int(index), int(width), int(height), float(fps)
        self.reconnect_s = float(reconnect_s)
        self.source_id = f"webcam:{self.index}"
        self.grabber: _Grabber | None = None

    @classmethod
    def from_spec(cls, arg: str, run: RunOptions = RunOptions(), **params) -> "WebcamSource":
        try:
            index = int(arg or 0)
        except ValueError:
            raise SourceError(f"webcam:{arg}: the camera is a number, e.g. webcam:0") from None
        return cls(index, **{**({"fps": run.fps} if run.fps else {}), **params})

    def _open(self):
        cap = cv2.VideoCapture(self.index)
        if not cap.isOpened():
            cap.release()
            return None
        cap.set(cv2.CAP_PROP_FRAME_WIDTH, self.width)
        cap.set(cv2.CAP_PROP_FRAME_HEIGHT, self.height)
        cap.set(cv2.CAP_PROP_FPS, self.fps)
        cap.set(cv2.CAP_PROP_BUFFERSIZE, 1)         # driver-side queue: we want the newest frame
        return cap

    def setup(self) -> None:
        cap = self._open()
        if cap is None:
            raise SourceError(f"webcam:{self.index}: camera {self.index} cannot be opened "
                              "(not connected, in use, or no permission)")
        super().setup()
        self.grabber = _Grabber(self._open, self.reconnect_s)
        self.grabber.cap = cap
        self.grabber.start()

    def frames(self) -> Iterator[Frame]:
        if self.grabber is None:
            self.setup()
        g, last, i = self.grabber, 0, 0
        t0_ns = None
        try:
            while self.max_frames is None or i < self.max_frames:
                item = g.next_after(last, timeout_s=1.0)
                if item is None:
                    if g.stopping:
                        break
                    continue                             # camera gone: wait, it is counted by g
                seq, cap_ns, image, read_ms = item
                self.counters["skipped"] += seq - last - 1
                last = seq
                t0_ns = cap_ns if t0_ns is None else t0_ns
                res = self.estimate(image)
                yield self.make_frame(i, cap_ns - t0_ns, res, cap_ns, read_ms, capture_seq=seq)
                i += 1
        finally:
            self.teardown()

    def teardown(self) -> None:
        g, self.grabber = self.grabber, None
        if g is not None:
            g.stop()
            g.join(timeout=5)
            for k in ("lost", "resumed"):
                self.counters[f"camera_{k}"] += g.counts[k]
            self.counters["grabbed"] += g.counts["grabbed"]
