"""Preview sinks: `preview` (a desktop window) and `video:FILE.mp4` (a rendered file).

Both render on their own thread (render/loop.py): write() hands over the newest frame and
returns at once, so the preview never slows the pipeline; frames it had no time for are
counted in counters["dropped"]. The one exception is `video:` in --fast (lossless replay)
mode, which renders every frame.

Window library: pygame (SDL2 wheels on PyPI for Linux, macOS and Windows, LGPL, dynamically
linked). The scene renders offscreen through EGL either way; the window only blits the
read-back BGR image and reports mouse drags/wheel for the orbit camera, so it needs no GL
context of its own (no second context, no context sharing, no GLX). OpenCV's highgui is
out: the project uses opencv-*-headless. On a machine without a display, `preview` fails
at once with a hint to use `web:PORT` instead.
"""
from __future__ import annotations

import logging
import os
import sys
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from planted.nodes.base import FileSink, Sink
from planted.stream.errors import ConfigError
from planted.stream.options import REQUIRED, RunOptions, option
from planted.stream.people import is_people_frame, unpack

from .loop import RenderLoop
from .scene import track_rgb

log = logging.getLogger("planted")
DEFAULT_FPS = 30.0          # a video sink's rate when the stream cannot tell (one frame, no clock)


def parse_size(text: str, default=(1280, 720)) -> tuple[int, int]:
    if not text:
        return default
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise ConfigError(f"size {text!r} is not WIDTHxHEIGHT, e.g. 1280x720") from None
    if not (16 <= w <= 8192 and 16 <= h <= 8192):
        raise ConfigError(f"size {text!r} out of range 16..8192")
    return w, h


# the two live previews' (window, web) render priority options: the same words for both
_PREVIEW_NICE = ("the render thread's nice value (0..19): above the pipeline's own 0 the preview takes "
                 "only the CPU time the capture leaves over")
_PREVIEW_SCHED_IDLE = ("render at the scheduler's idle priority (Linux SCHED_IDLE): any pipeline thread that "
                       "wakes on the render's core takes it at once; nice alone orders threads only within "
                       "the sink's own process (docs/preview.md)")


@dataclass(frozen=True)
class PreviewOptions:
    width: int = option(1280, "window width (preview:WIDTHxHEIGHT)", "px")
    height: int = option(720, "window height", "px")
    nice: int = option(10, _PREVIEW_NICE)
    sched_idle: bool = option(True, _PREVIEW_SCHED_IDLE)


@dataclass(frozen=True)
class VideoOptions:
    path: str = option(REQUIRED, "the .mp4 (or .avi/.mkv/.mov) file, its folder made (video:FILE)")
    fps: float | None = option(None, "output rate (default: the source's, from the input video or the "
                                     "frame timestamps; the run's --fps does not set it)", "frames/s")
    width: int = option(1280, "render width (the input video, side by side, adds its own)", "px")
    height: int = option(720, "render and output height", "px")
    side_by_side: bool = option(True, "the input video (source video:PATH) left of the render, 2D keypoints on it")
    lossless: bool | None = option(None, "render every frame (default: on with --fast, else latest wins)")
    nice: int = option(0, "the render thread's nice value (0..19); 0: live, the file gets the pipeline's "
                          "priority (the previews yield theirs)")
    sched_idle: bool = option(False, "render at the scheduler's idle priority (Linux SCHED_IDLE), as the "
                                     "previews do; off: the file keeps the pipeline's priority")


@dataclass(frozen=True)
class WebOptions:
    host: str = option("127.0.0.1", "where to listen (web:[HOST:]PORT); another host than loopback "
                                    "shows the preview to the network")
    port: int = option(8080, "TCP port; 0 picks a free one")
    width: int = option(960, "render width: 960x540 costs about 60 % of 1280x720's CPU per image "
                             "(render + JPEG, docs/preview.md); the page scales it", "px")
    height: int = option(540, "render height", "px")
    quality: int = option(80, "JPEG quality 1..100: lower is lighter on a slow link")
    allow_remote: bool = option(False, "listen on a host beyond loopback (web:HOST:PORT); off: such a host "
                                       "is a config error, so the preview is never shown to the network by accident")
    max_clients: int = option(16, "connections served at once; the next get 503 and are closed")
    on_demand: bool = option(True, "render and encode a frame only for a client waiting for one, as fast "
                                   "as the clients read (none watching: nothing rendered, counted "
                                   "`unwatched`); off: every frame the render thread has time for")
    max_fps: float = option(0.0, "on demand: render at most this many images a second (0: as fast as the "
                                 "clients read); a frame that comes sooner is held, counted `unwatched` if "
                                 "replaced", "images/s")
    nice: int = option(10, _PREVIEW_NICE)
    sched_idle: bool = option(True, _PREVIEW_SCHED_IDLE)


class RenderSink(Sink):
    """Base: owns a RenderLoop. width, height -- image size in px; lossless -- render every
    frame (blocking write) instead of latest-wins."""
    takes_people = True             # draws everyone of a people frame (stream/people.py)
    lossless = False

    def __init__(self, width: int = 1280, height: int = 720, nice: int = 0, sched_idle: bool = False, **params):
        super().__init__(**params)
        self.width, self.height = int(width), int(height)
        if type(nice) is not int or not 0 <= nice <= 19:
            raise ConfigError(f"{type(self).__name__}: nice must be an integer in [0, 19], not {nice!r}")
        self.nice, self.sched_idle = nice, bool(sched_idle)
        self.loop: RenderLoop | None = None
        self._reported = False

    def setup(self) -> None:
        self.loop = RenderLoop(self.width, self.height, self.emit, idle=self.idle,
                               lossless=self.lossless, name=f"render-{type(self).__name__}", nice=self.nice,
                               sched_idle=self.sched_idle)
        self.loop.start()
        if not self.loop.ready.wait(20.0):
            raise ConfigError(f"{type(self).__name__}: render thread did not start in 20 s")
        if self.loop.error is not None:
            raise ConfigError(f"{type(self).__name__}: {self.loop.error}")

    def write(self, frame) -> None:
        self.render(frame)

    def render(self, frame, new_input: bool = True) -> None:
        """Hand `frame` to the render thread (new_input=False: a frame the sink held back,
        already counted in the input rate)."""
        if self.loop is None:
            self.setup()
        if self.loop.error is not None or not self.loop.is_alive():
            self.counters["not_rendered"] += 1
            if not self._reported:
                self._reported = True
                log.error("%s: render thread is down (%s); frames are counted, not shown",
                          type(self).__name__, self.loop.error)
            return
        self.loop.submit(frame, new_input)

    def flush(self) -> list:
        if self.loop is not None:
            self.loop.wait_idle()
        return []

    def teardown(self) -> None:
        if self.loop is None:
            return
        self.loop.wait_idle(5.0)
        self.loop.stop()
        self.counters["rendered"] = self.loop.rendered
        self.counters["dropped"] = self.loop.dropped
        if self.loop.errors:
            self.counters["render_errors"] = self.loop.errors
        self.close()

    # -- subclass hooks (emit and idle run on the render thread) ----------------------
    def emit(self, img: np.ndarray, frame) -> None:
        raise NotImplementedError

    def idle(self) -> bool:
        return False

    def close(self) -> None:
        pass


def has_display() -> bool:
    """True where a desktop window can open (Linux needs X11 or Wayland, or SDL_VIDEODRIVER)."""
    if not sys.platform.startswith("linux"):
        return True
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")
                or os.environ.get("SDL_VIDEODRIVER"))


class PreviewSink(RenderSink):
    """A desktop window: left-drag orbits, wheel zooms, F toggles follow, R resets the view.
    Closing the window stops the preview only (the run goes on, the rest is counted)."""
    Options = PreviewOptions

    def __init__(self, width: int = 1280, height: int = 720, nice: int = 10, sched_idle: bool = True, **params):
        super().__init__(width, height, nice, sched_idle, **params)
        self._pg = None
        self._screen = None
        self.closed = False

    @classmethod
    def from_spec(cls, arg: str, run: RunOptions = RunOptions(), **params) -> "PreviewSink":
        if not has_display():
            raise ConfigError("preview: no display here (DISPLAY/WAYLAND_DISPLAY unset); on a headless "
                              "machine or over SSH use --sink web:8080 and open http://127.0.0.1:8080")
        w, h = parse_size(arg)
        return cls(**{"width": w, "height": h, **params})

    def _window(self):
        if self._pg is None:
            os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")
            try:
                import pygame
            except ImportError:
                raise ConfigError("preview needs pygame (pip install pygame), or use --sink web:8080") from None
            pygame.display.init()
            self._screen = pygame.display.set_mode((self.width, self.height))
            pygame.display.set_caption("planted preview")
            self._pg = pygame
        return self._pg

    def idle(self) -> bool:
        return self._events() if self._pg is not None else False

    def _events(self) -> bool:
        """Handle window events; True when the camera changed (re-render)."""
        pg, cam, moved = self._pg, self.loop.camera, False
        for ev in pg.event.get():
            if ev.type == pg.QUIT:
                self.closed = True
                log.info("preview window closed; the run continues")
            elif ev.type == pg.MOUSEMOTION and ev.buttons[0]:
                cam.orbit(*ev.rel)
                moved = True
            elif ev.type == pg.MOUSEWHEEL:
                cam.zoom(ev.y)
                moved = True
            elif ev.type == pg.KEYDOWN and ev.key == pg.K_f:
                cam.follow = not cam.follow
            elif ev.type == pg.KEYDOWN and ev.key == pg.K_r:
                from .camera import OrbitCamera
                fresh = OrbitCamera()
                cam.yaw_rad, cam.pitch_rad = fresh.yaw_rad, fresh.pitch_rad
                cam.auto_distance, cam.framed = True, False          # framed on the person again
                moved = True
        return moved and not self.closed

    def emit(self, img: np.ndarray, frame) -> None:
        if self.closed:
            self.counters["after_close"] += 1
            return
        pg = self._window()
        surf = pg.image.frombuffer(img.data, (self.width, self.height), "BGR")
        self._screen.blit(surf, (0, 0))
        pg.display.flip()
        self._events()

    def close(self) -> None:
        if self._pg is not None:
            self._pg.display.quit()


class VideoSink(FileSink, RenderSink):
    """`video:FILE.mp4`: the rendered preview as a file (mp4v via cv2.VideoWriter).

    fps -- output rate (default: the source's, from the first two frames' timestamps; 30 for
    a one-frame stream); side_by_side -- put the input video
    (when the frame source is `video:PATH`) left of the render, 2D keypoints drawn on it;
    lossless -- render every frame (set by --fast); otherwise latest-wins and the file
    follows the source clock: each output slot shows the newest render at that time.
    Restarted by the supervisor, it writes the rest to the next numbered file (OUT.1.mp4).
    """
    kind = "video"
    Options = VideoOptions

    def __init__(self, path: str, fps: float | None = None, width: int = 1280, height: int = 720,
                 side_by_side: bool = True, lossless: bool | None = None, **params):
        super().__init__(width, height, **params)
        self.path = self.out = Path(path)
        self.fps = None if fps is None else float(fps)        # None: the source's rate
        self._held = None           # (image, t_ns, frame index) until the rate is known
        self.side_by_side = side_by_side
        self.lossless = bool(lossless)
        self._writer = None
        self._size = None
        self._slots = 0
        self._video = None          # (path, cv2.VideoCapture, next frame index)
        self._t0_ns = None

    @classmethod
    def from_spec(cls, arg: str, run: RunOptions = RunOptions(), **params) -> "VideoSink":
        if not arg:
            raise ConfigError("video sink needs a file: video:OUT.mp4")
        path = Path(arg)
        if path.suffix.lower() not in (".mp4", ".avi", ".mkv", ".mov"):
            raise ConfigError(f"video:{arg}: use a .mp4 (or .avi/.mkv/.mov) file name")
        if params.get("lossless") is None:
            params["lossless"] = run.fast
        return cls(str(path), **params)

    def setup(self) -> None:
        # a killed writer leaves no index (moov atom) to append after: a restart never reopens it
        self.out = self.target()
        super().setup()

    def _input_image(self, frame) -> np.ndarray | None:
        src = frame.source or ""
        if not (self.side_by_side and src.startswith("video:")):
            return None
        path = src[len("video:"):]
        if self._video is None or self._video[0] != path:
            cap = cv2.VideoCapture(path)
            if not cap.isOpened():
                self.side_by_side = False
                log.warning("video sink: cannot open input %s for side by side; render only", path)
                return None
            self._video = [path, cap, 0]
        _, cap, nxt = self._video
        if frame.frame != nxt:
            cap.set(cv2.CAP_PROP_POS_FRAMES, frame.frame)
        ok, img = cap.read()
        self._video[2] = frame.frame + 1
        if not ok:
            return None
        for person in unpack(frame):                 # everyone, in their track's colour (--people N)
            kp = person.get("keypoints2d")
            if kp is None:
                continue
            bgr = (0, 220, 255) if not is_people_frame(frame) else \
                tuple(int(255 * v) for v in track_rgb(person.meta.get("track", 0))[0][::-1])
            for x, y, c in kp:
                if c > 0:
                    cv2.circle(img, (int(x), int(y)), 4, bgr, -1, cv2.LINE_AA)
        h = self.height
        return cv2.resize(img, (max(1, round(img.shape[1] * h / img.shape[0])), h))

    def emit(self, img: np.ndarray, frame) -> None:
        left = self._input_image(frame)
        out = img if left is None else np.hstack([left, img])
        if self._writer is None:
            rate = self.fps or self._source_rate(frame)
            if rate is None:                 # the first frame: the second one tells the rate
                self._held = (out.copy(), frame.t_ns, frame.frame)    # the render buffer is reused
                return
            self._open(out, rate)
        self._put(out, frame.t_ns)

    def _source_rate(self, frame) -> float | None:
        """The source's frame rate from the first two frames' timestamps and indices (a
        live run may have dropped some in between), None until there are two."""
        if self._held is None:
            return None
        _, t0_ns, f0 = self._held
        if frame.t_ns > t0_ns and frame.frame > f0:
            return 1e9 * (frame.frame - f0) / (frame.t_ns - t0_ns)
        return DEFAULT_FPS

    def _open(self, out: np.ndarray, rate: float) -> None:
        self.fps = float(rate)
        self._size = (out.shape[1], out.shape[0])
        self._writer = cv2.VideoWriter(str(self.out), cv2.VideoWriter_fourcc(*"mp4v"), self.fps, self._size)
        if not self._writer.isOpened():
            raise ConfigError(f"video:{self.out}: cv2.VideoWriter cannot open it")
        if self._held is not None:
            held, t_ns, _ = self._held
            self._held = None
            self._put(held, t_ns)

    def _put(self, out: np.ndarray, t_ns: int) -> None:
        if (out.shape[1], out.shape[0]) != self._size:
            out = cv2.resize(out, self._size)
        if self.lossless:
            self._writer.write(out)
            self._slots += 1
            return
        # Live: fill the output slots up to this frame's source time with the newest render.
        if self._t0_ns is None:
            self._t0_ns = t_ns
        due = int((t_ns - self._t0_ns) * 1e-9 * self.fps) + 1
        n = min(max(0, due - self._slots), int(self.fps * 10))    # a 10 s gap at most
        for _ in range(n):
            self._writer.write(out)
        self._slots += n

    def close(self) -> None:
        if self._writer is None and self._held is not None:      # a one-frame stream
            self._open(self._held[0], DEFAULT_FPS)
        if self._writer is not None:
            self._writer.release()
            self.counters["video_frames"] = self._slots
        if self._video is not None:
            self._video[1].release()
