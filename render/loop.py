"""The render thread behind every preview sink: latest frame wins, drops are counted.

A sink's write() only swaps the newest frame into a one-slot mailbox (never blocks the
pipeline); the thread renders whatever is newest when it is free. Lossless mode (the
video sink with --fast) uses a bounded queue instead, so every frame is rendered and a
slow renderer slows the replay rather than losing frames.
"""
from __future__ import annotations

import logging
import os
import queue
import threading
import time

import numpy as np

from planted.stream.layout import INDEX
from planted.stream.people import is_people_frame, unpack

from .camera import OrbitCamera
from .overlay import draw_text, overlay_lines
from .pose import pose_from_frame
from .scene import FootTrails, Scene, track_rgb

log = logging.getLogger("planted")


class Mailbox:
    """One slot: put() replaces an unrendered frame (counted in `dropped`); take() waits."""

    def __init__(self):
        self._cv = threading.Condition()
        self._item = None
        self.dropped = 0

    def put(self, item) -> None:
        with self._cv:
            if self._item is not None:
                self.dropped += 1
            self._item = item
            self._cv.notify()

    def take(self, timeout_s: float):
        with self._cv:
            if self._item is None:
                self._cv.wait(timeout_s)
            item, self._item = self._item, None
            return item

    def empty(self) -> bool:
        with self._cv:
            return self._item is None


class Lossless:
    """Bounded FIFO with the Mailbox interface: put() blocks while `depth` frames wait."""

    def __init__(self, depth: int = 4):
        self._q: queue.Queue = queue.Queue(depth)
        self.dropped = 0

    def put(self, item) -> None:
        self._q.put(item)

    def take(self, timeout_s: float):
        try:
            return self._q.get(timeout=timeout_s)
        except queue.Empty:
            return None

    def empty(self) -> bool:
        return self._q.empty()


class Ema:
    """An exponential moving average (None until the first value)."""

    def __init__(self, weight: float = 0.1):
        self.weight, self.value = weight, None

    def add(self, v: float) -> None:
        self.value = v if self.value is None else (1 - self.weight) * self.value + self.weight * v


class Rate:
    """Events per second, from an exponential moving average of the intervals between mark()s."""

    def __init__(self, weight: float = 0.1):
        self.dt_s, self.last_s = Ema(weight), None

    def mark(self, now_s: float) -> None:
        if self.last_s is not None:
            self.dt_s.add(now_s - self.last_s)
        self.last_s = now_s

    @property
    def per_s(self) -> float:
        return 1.0 / self.dt_s.value if self.dt_s.value else 0.0


class RenderLoop(threading.Thread):
    """Renders frames on its own thread (the GL context lives and dies here).

    emit(img (H, W, 3) uint8 BGR, frame) -- called after each render, on this thread
    idle()          -- called every `idle_s` without a new frame; return True to re-render
                       the last frame (e.g. the camera moved in the window)
    """

    def __init__(self, width: int, height: int, emit, idle=None, lossless: bool = False,
                 camera: OrbitCamera | None = None, idle_s: float = 0.03, name: str = "render",
                 nice: int = 0, sched_idle: bool = False):
        super().__init__(name=name, daemon=True)
        self.nice = int(nice)
        self.sched_idle = bool(sched_idle)
        self.width, self.height = width, height
        self.emit, self.idle = emit, idle
        self.box = Lossless() if lossless else Mailbox()
        self.camera = camera or OrbitCamera()
        self.trails = FootTrails()
        self.idle_s = idle_s
        self.ready = threading.Event()
        self.stopping = threading.Event()
        self.error: BaseException | None = None
        self.rendered = 0
        self.submitted = 0
        self.errors = 0                 # frames that failed to render (logged once)
        self._rendering = False         # a frame is being drawn now (the render thread's flag)
        self._last = None
        self._render_s = Ema()          # time per render
        self._renders = Rate()          # images rendered per second
        self._inputs = Rate()           # frames the sink got per second, rendered or not

    # -- called from the pipeline's thread --------------------------------------------
    def arrived(self) -> None:
        """The sink got a frame (counted in the input rate, whether it is rendered or not:
        the web sink on demand renders only what a client asks for)."""
        self._inputs.mark(time.monotonic())

    def submit(self, frame, new_input: bool = True) -> None:
        """Render `frame` (latest wins); new_input=False: the sink counted it with arrived()."""
        if new_input:
            self.arrived()
        self.submitted += 1
        self.box.put(frame)

    @property
    def busy(self) -> bool:
        """A frame is being rendered or waits in the mailbox: a frame submitted now would
        wait (or, latest wins, replace the waiting one). False: it would start at once."""
        return self._rendering or not self.box.empty()

    def wait_idle(self, timeout_s: float = 10.0) -> bool:
        """Block until every submitted frame was rendered or dropped (end of stream)."""
        end = time.monotonic() + timeout_s
        while time.monotonic() < end and self.is_alive():
            if not self.busy:
                return True
            time.sleep(0.005)
        return not self.is_alive() or not self.busy

    def stop(self, timeout_s: float = 5.0) -> None:
        self.stopping.set()
        if self.is_alive():
            self.join(timeout_s)

    @property
    def dropped(self) -> int:
        return self.box.dropped

    # -- the render thread ------------------------------------------------------------
    def stats(self) -> dict:
        """render_fps: images rendered per second (on demand: as fast as the clients take
        them); input_fps: frames the sink gets per second; render_ms: time per image."""
        return {"render_fps": self._renders.per_s, "input_fps": self._inputs.per_s,
                "render_ms": 1e3 * self._render_s.value if self._render_s.value else 0.0,
                "dropped": self.dropped, "rendered": self.rendered}

    def draw(self, scene: Scene, frame, new: bool) -> np.ndarray:
        if is_people_frame(frame):
            return self.draw_people(scene, frame, new)
        view = pose_from_frame(frame)
        if new:
            if view.present.any():
                self.trails.push(view.feet_m, view.feet_present, view.contact, frame.t_ns)
                mid = INDEX["MidHip"]
                pelvis = view.points_m[mid] if view.present[mid] else view.points_m[view.present].mean(0)
                self.camera.frame(view.points_m[view.present], pelvis)
        img = scene.render(view, self.camera, self.trails)
        st = self.stats()
        st["what"] = view.what
        return draw_text(img, overlay_lines(frame, st))

    def draw_people(self, scene: Scene, frame, new: bool) -> np.ndarray:
        """--people N (stream/people.py): everyone, a colour per track; the camera frames them
        all; foot trails follow the person in slot 0."""
        persons = unpack(frame)
        views = [(pose_from_frame(p), track_rgb(p.meta.get("track", 0))) for p in persons]
        if new:
            pts = [v.points_m[v.present] for v, _ in views if v.present.any()]
            if pts:
                allp = np.concatenate(pts)
                self.camera.frame(allp, allp.mean(0))
            first = views[0][0] if views else None
            if first is not None and first.present.any() and persons[0].meta.get("slot", 0) == 0:
                self.trails.push(first.feet_m, first.feet_present, first.contact, frame.t_ns)
        img = scene.render(None, self.camera, self.trails, more=views)
        st = self.stats()
        st["what"] = ",".join(sorted({v.what for v, _ in views})) or "none"
        return draw_text(img, overlay_lines(frame, st))

    def lower_priority(self) -> None:
        """This thread's nice value raised to self.nice (Linux: nice is per thread) and, with
        sched_idle, its policy SCHED_IDLE. Called before the GL context exists, so llvmpipe's
        rasteriser threads, which it starts, inherit both.

        Why both: nice orders threads only within their task group, and with the kernel's
        autogroups (on by default) each node process, in its own session, is its own group
        (sched(7)), so a niced render thread competes with recon and the VMC sink at full
        weight. A SCHED_IDLE thread is preempted by any other thread that wakes on its core
        (a frame reaching recon or the VMC sink), and the scheduler counts a core that runs
        only SCHED_IDLE threads as free when it places a waking one."""
        if not hasattr(os, "setpriority"):
            return
        tid = threading.get_native_id()
        try:
            if self.nice > 0 and os.getpriority(os.PRIO_PROCESS, tid) < self.nice:
                os.setpriority(os.PRIO_PROCESS, tid, self.nice)
            if self.sched_idle and hasattr(os, "SCHED_IDLE"):
                os.sched_setscheduler(tid, os.SCHED_IDLE, os.sched_param(0))
        except OSError as e:            # a sandbox without the call: render at the process's priority
            log.debug("render thread: cannot lower its priority (%s)", e)

    @staticmethod
    def name_native_thread(name: str = "render") -> None:
        """The OS's name of this thread (Linux: /proc/.../task/TID/comm, 15 bytes), so per-thread
        CPU (top -H, bench/live.py --threads) tells the render from the sink's other threads."""
        try:
            import ctypes
            ctypes.CDLL(None).prctl(15, name.encode()[:15], 0, 0, 0)      # PR_SET_NAME
        except (OSError, AttributeError, TypeError):     # not Linux: the name stays the process's
            pass

    def run(self) -> None:
        self.name_native_thread()
        self.lower_priority()
        try:
            scene = Scene(self.width, self.height)
        except BaseException as e:
            self.error = e
            self.ready.set()
            return
        self.ready.set()
        failures = 0
        try:
            while not self.stopping.is_set():
                frame = self.box.take(self.idle_s)
                new = frame is not None
                if not new:
                    if self.idle is None or not self.idle() or self._last is None:
                        continue
                    frame = self._last
                self._rendering = True
                t0 = time.perf_counter()
                try:
                    img = self.draw(scene, frame, new)
                    self.emit(img, frame)
                    failures = 0
                except Exception as e:   # one bad frame: count it, log the first, go on
                    self.errors += 1
                    failures += 1
                    if self.errors == 1:
                        log.warning("preview: frame #%s not rendered: %s: %s", frame.frame, type(e).__name__, e)
                    self._rendering = False
                    if failures >= 10:
                        raise
                    continue
                dt = time.perf_counter() - t0
                self._render_s.add(dt)
                self._renders.mark(time.monotonic())
                if new:
                    self.rendered += 1
                self._last = frame
                self._rendering = False
        except BaseException as e:     # reported by the sink; the pipeline keeps running
            self.error = e
            self._rendering = False
            log.error("preview render thread stopped: %s: %s", type(e).__name__, e)
        finally:
            scene.release()
