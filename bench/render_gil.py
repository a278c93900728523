"""How long the preview's render thread keeps the rest of its process from running: the
wake-up lateness of a thread that sleeps 1 ms in a loop while another thread renders the
walk at 1280x720, with the read-back through moderngl (it holds the GIL while llvmpipe
rasterises) against the ctypes path (glFinish + glReadPixels, the GIL released),
alternating second by second in one run.

    .venv/bin/python bench/render_gil.py [--rounds 6] [--size 1280x720]

In the web sink the thread that waits is the node's own, taking frames from its inbox: held
up, it finds several frames waiting and keeps only the newest (the rest are counted drops).
"""
from __future__ import annotations

import argparse
import sys
import threading
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))   # tests.testpose: fabricated poses
from planted.render.camera import OrbitCamera  # noqa: E402
from planted.render.pose import pose_from_frame  # noqa: E402
from planted.render.scene import FootTrails, Scene  # noqa: E402
from tests.testpose import walk_frames  # noqa: E402

PATHS = ("moderngl", "ctypes")


def render_until(stop: threading.Event, path: list, ready: threading.Event, size) -> None:
    """Render the walk until stopped, reading back by path[0] (checked every frame)."""
    scene = Scene(*size)
    gl = scene._gl
    cam, trails = OrbitCamera(), FootTrails()
    frames = walk_frames(100)
    ready.set()
    i = 0
    while not stop.is_set():
        scene._gl = gl if path[0] == "ctypes" else None
        f = frames[i % len(frames)]
        i += 1
        view = pose_from_frame(f)
        trails.push(view.feet_m, view.feet_present, view.contact, f.t_ns)
        cam.frame(view.points_m[view.present], view.points_m[8])
        scene.render(view, cam, trails)
        time.sleep(0.002)                         # a short gap, as between preview frames
    scene.release()


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=6)
    ap.add_argument("--size", default="1280x720")
    a = ap.parse_args(argv)
    size = tuple(int(v) for v in a.size.split("x"))
    path, stop, ready = ["moderngl"], threading.Event(), threading.Event()
    th = threading.Thread(target=render_until, args=(stop, path, ready, size), daemon=True)
    th.start()
    ready.wait(20)
    late_ms: dict = {p: [] for p in PATHS}
    for r in range(a.rounds):                     # interleaved: the machine's load hits both
        path[0] = PATHS[r % 2]
        time.sleep(0.1)
        t_end = time.perf_counter() + 1.0
        while time.perf_counter() < t_end:
            t0 = time.perf_counter()
            time.sleep(0.001)
            late_ms[path[0]].append((time.perf_counter() - t0 - 0.001) * 1e3)
    stop.set()
    th.join(5)
    for p, v in late_ms.items():
        v = np.array(v)
        print(f"{p:9s} read-back: wake-up lateness p50 {np.percentile(v, 50):.2f} p99 "
              f"{np.percentile(v, 99):.2f} max {v.max():.2f} ms over {len(v)} wake-ups")
    return 0


if __name__ == "__main__":
    sys.exit(main())
