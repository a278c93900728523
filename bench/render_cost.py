"""CPU per preview image, by part: what the web sink spends on one image (render + read-back,
HUD overlay, JPEG), as process CPU time of all threads (llvmpipe's rasteriser threads too).

    .venv/bin/python bench/render_cost.py [--size 960x540] [--frames 150] [--quality 80]

Input: the walk of tests/testpose (skeleton, foot markers, trails), the first 20 frames as
warm-up; against the empty scene (floor grid only) in the same run. CPU time is less
load-dependent than wall time on the shared machine; for an A/B of two trees run this file
from each (docs/speed.md has the recipe: PYTHONPATH=/tmp/base for the old code).
"""
from __future__ import annotations

import argparse
import resource
import sys
from pathlib import Path

import cv2

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))   # tests.testpose
from bench._graph import load_line  # noqa: E402
from planted.render.camera import OrbitCamera  # noqa: E402
from planted.render.overlay import draw_text, overlay_lines  # noqa: E402
from planted.render.pose import pose_from_frame  # noqa: E402
from planted.render.scene import FootTrails, Scene  # noqa: E402
from planted.stream.messages import Frame  # noqa: E402
from tests.testpose import walk_frames  # noqa: E402

WARM_UP = 20


def cpu_s() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def cost_ms(scene: Scene, frames, quality: int) -> dict[str, float]:
    """Mean CPU ms per image of each part, after WARM_UP frames."""
    cam, trails = OrbitCamera(), FootTrails()
    parts = {"render": 0.0, "overlay": 0.0, "jpeg": 0.0}
    for k, f in enumerate(frames):
        if k == WARM_UP:
            parts = dict.fromkeys(parts, 0.0)
        view = pose_from_frame(f)
        if view.present.any():
            trails.push(view.feet_m, view.feet_present, view.contact, f.t_ns)
            cam.frame(view.points_m[view.present], view.points_m[8])
        c0 = cpu_s()
        img = scene.render(view, cam, trails)
        c1 = cpu_s()
        draw_text(img, overlay_lines(f, {"what": view.what, "render_fps": 29.9, "input_fps": 30.0}))
        c2 = cpu_s()
        cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, quality])
        c3 = cpu_s()
        for key, dt in zip(parts, (c1 - c0, c2 - c1, c3 - c2)):
            parts[key] += dt
    n = len(frames) - WARM_UP
    return {k: 1e3 * v / n for k, v in parts.items()}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", default="960x540")
    ap.add_argument("--frames", type=int, default=150)
    ap.add_argument("--quality", type=int, default=80)
    a = ap.parse_args(argv)
    w, h = (int(v) for v in a.size.split("x"))
    print(load_line(f"render cost: {a.size}, {a.frames} frames, JPEG q{a.quality}"))
    scene = Scene(w, h)
    walk = walk_frames(a.frames, speed_mps=0.8)
    empty = [Frame(frame=i, t_ns=f.t_ns) for i, f in enumerate(walk)]
    for name, frames in (("empty scene (baseline)", empty), ("person + markers + trails", walk)):
        c = cost_ms(scene, frames, a.quality)
        print(f"{name:26s} " + "  ".join(f"{k} {v:.2f}" for k, v in c.items())
              + f"  total {sum(c.values()):.2f} ms CPU per image")
    scene.release()
    return 0


if __name__ == "__main__":
    sys.exit(main())
