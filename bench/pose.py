"""Pose front-end benchmark: per-stage latency against the bare onnxruntime call, same run.

    .venv/bin/python bench/pose.py [--video FILE] [--frames 240] [--model full]

1. baseline: the bare landmark-model `session.run` (and the detector's) on a real crop;
2. VideoSource(fast) -> CleanupNode -> ContactNode in one thread, frame by frame: p50/p99 of
   decode, region, inference, post, cleanup, contacts, and the whole frame; throughput as a
   multiple of the video's real time and of a 30 fps camera (target >= 1.5x);
3. camera-to-message latency, video paced in real time: from the frame's capture instant (its
   due time) to its encoded message (target <= 1.5 frame periods);
4. --people N (default 2; 1 skips it): on an N-person video made from the tai chi take (copies
   of the performer side by side, every other mirrored, 1280x720 at 30 fps, written to a temp
   folder), the pose cost per frame for 1..N people and per person, then the whole standard
   graph (processes mode, one process per stage, a JSON-lines sink) for 1, 2 and N people:
   lossless throughput, and paced at 30 fps with live flow (output fps, frames dropped), all in
   the same command.
Times are wall clock on a shared machine (other jobs run on the same 2 cores): expect noise.
"""
from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]

from planted.nodes.camera import VideoSource  # noqa: E402
from planted.nodes.pose import BlazePose  # noqa: E402
from planted.stream.messages import encode  # noqa: E402
from planted.stream.paths import TAIJI_VIDEO  # noqa: E402

VIDEO = TAIJI_VIDEO


def pct(v) -> tuple[float, float]:
    v = np.asarray(v, float)
    return float(np.percentile(v, 50)), float(np.percentile(v, 99))


def row(name: str, v, note: str = "") -> None:
    p50, p99 = pct(v)
    print(f"| {name:<24} | {p50:8.2f} | {p99:8.2f} | {len(v):6d} | {note}")


def bare_onnx(pose: BlazePose, image: np.ndarray, cam, n: int) -> dict[str, list[float]]:
    """The model calls alone, on a real crop of the video's first person, after warm-up."""
    pose.reset()
    r = pose(image, cam)
    x, _ = pose.crop(image, r.roi)
    names = [o.name for o in pose.landmark.get_outputs()]
    d = np.zeros((1, 224, 224, 3), np.float32)
    out = {"landmark": [], "detector": []}
    for _ in range(10):
        pose.landmark.run(names, {"input_1": x})
    for _ in range(n):
        t = time.perf_counter()
        pose.landmark.run(names, {"input_1": x})
        out["landmark"].append((time.perf_counter() - t) * 1e3)
    for _ in range(max(20, n // 4)):
        t = time.perf_counter()
        pose.detector.run(None, {"input_1": d})
        out["detector"].append((time.perf_counter() - t) * 1e3)
    return out


def load_stages():
    """Clean-up and contacts if they have landed; (name, node) pairs."""
    stages = []
    try:
        from planted.nodes.cleanup import CleanupNode
        stages.append(("cleanup", CleanupNode()))
    except ImportError as e:
        print(f"(no clean-up stage: {e})")
    try:
        from planted.nodes.contacts import ContactNode
        node = ContactNode()
        node.setup()
        stages.append(("contacts", node))
    except Exception as e:           # model not committed yet, or the module is missing
        print(f"(no contacts stage: {type(e).__name__}: {e})")
    return stages


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--video", type=Path, default=VIDEO)
    ap.add_argument("--frames", type=int, default=240)
    ap.add_argument("--paced-frames", type=int, default=120)
    ap.add_argument("--model", default="full")
    ap.add_argument("--people", type=int, default=2, help="section 4 up to N people (1: skip it)")
    ap.add_argument("--people-only", action="store_true", help="section 4 alone")
    a = ap.parse_args()
    pose = BlazePose(a.model)
    if a.people_only:
        return people_section(pose, a.frames, max(2, a.people), a.model)

    src = VideoSource(str(a.video), fast=True, max_frames=a.frames, estimator=pose)
    src.setup()
    fps, (w, h) = src.fps, (int(src.cap.get(3)), int(src.cap.get(4)))
    first = src.cap.read()[1]
    src.cap.set(1, 0)                       # CAP_PROP_POS_FRAMES: back to the start
    from planted.stream.messages import Camera
    bare = bare_onnx(pose, first, Camera.from_fov(w, h, 60), a.frames)

    stages = load_stages()
    pose.reset()
    per = {k: [] for k in ("decode", "region", "inference", "post", "detect")}
    extra = {name: [] for name, _ in stages}
    frame_ms, enc_ms = [], []
    t_all = time.perf_counter()
    t_prev = t_all
    for f in src.frames():
        for k, v in f.meta["timings_ms"].items():
            per[k].append(v)
        out = [f]
        for name, node in stages:
            t = time.perf_counter()
            out = [g for x in out for g in node.process(x)]
            extra[name].append((time.perf_counter() - t) * 1e3)
        t = time.perf_counter()
        for g in out:
            encode(g)
        enc_ms.append((time.perf_counter() - t) * 1e3)
        now = time.perf_counter()
        frame_ms.append((now - t_prev) * 1e3)
        t_prev = now
    wall = time.perf_counter() - t_all
    n = len(frame_ms)
    after = bare_onnx(pose, first, Camera.from_fov(w, h, 60), a.frames)   # load drifts: bracket it

    print(f"\nvideo {a.video.name}: {w}x{h} @ {fps:.3f} fps, {n} frames, model {a.model}, "
          f"1 onnxruntime thread; shared 2-core machine, numbers are noisy\n")
    print(f"| {'stage (ms per frame)':<24} | {'p50':>8} | {'p99':>8} | {'n':>6} | note")
    print(f"|{'-' * 26}|{'-' * 10}|{'-' * 10}|{'-' * 8}|------")
    row("bare ORT landmark run", bare["landmark"], "baseline before the pipeline, same crop each time")
    row("bare ORT landmark run", after["landmark"], "baseline after the pipeline")
    row("bare ORT detector run", bare["detector"] + after["detector"], "baseline, before + after")
    row("decode (cv2 read)", per["decode"])
    row("region (ROI + crop)", per["region"], f"detector ran on {len(per['detect'])} frames")
    if per["detect"]:
        row("  of which detector", per["detect"])
    row("inference", per["inference"], "the landmark run inside the pipeline")
    row("post", per["post"], "refine, project, 3D fit, BODY_25")
    for name, v in extra.items():
        row(name, v)
    row("encode message", enc_ms)
    row("whole frame", frame_ms, "everything above, sequential")
    tput = n / wall
    ok = "meets" if tput >= 45 else "MISSES"
    print(f"\nthroughput {tput:.1f} frames/s = {tput / fps:.2f}x this video's real time, "
          f"{tput / 30:.2f}x a 30 fps camera ({ok} the 1.5x target); whole frame p50 is "
          f"{pct(frame_ms)[0] / pct(bare['landmark'] + after['landmark'])[0]:.2f}x the bare landmark run")

    # Camera-to-message latency, paced like a live camera.
    pose.reset()
    src = VideoSource(str(a.video), fast=False, max_frames=a.paced_frames, estimator=pose)
    src.setup()
    lat = []
    start = None
    for f in src.frames():
        enc = encode(f)
        del enc
        now = time.monotonic_ns()
        cap_ns = f.hops[0][1]
        start = cap_ns - f.t_ns if start is None else start
        lat.append((now - max(start + f.t_ns, 0)) / 1e6)   # from the frame's due instant
    period = 1e3 / fps
    p50, p99 = pct(lat)
    print(f"camera-to-message latency (paced, {len(lat)} frames): p50 {p50:.1f} ms, p99 {p99:.1f} ms "
          f"= {p50 / period:.2f} / {p99 / period:.2f} frame periods at {fps:.2f} fps, "
          f"{p50 / 33.33:.2f} / {p99 / 33.33:.2f} at 30 fps (target <= 1.5); late frames {src.counters['late']}")
    if a.people > 1:
        people_section(pose, a.frames, a.people, a.model)


def people_video(out: Path, frames: int, people: int) -> Path:
    """The tai chi take (1280x720, one performer near the centre) as `people` people: the
    middle 640 columns side by side, every other one mirrored, scaled by 2/people when more
    than two (standing on the bottom edge), in a 1280x720 frame again."""
    import cv2
    cap = cv2.VideoCapture(str(VIDEO))
    path = out / f"{people}_people.mp4"
    # written at 30 fps (the take is 23.976): paced, it plays like a 30 fps camera
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), 30.0, (1280, 720))
    cw, ch = (640, 720) if people <= 2 else (1280 // people, 720 * 2 // people)
    for _ in range(frames):
        ok, img = cap.read()
        if not ok:
            break
        mid = cv2.resize(img[:, 320:960], (cw, ch), interpolation=cv2.INTER_AREA)
        canvas = np.zeros((720, 1280, 3), np.uint8)
        x0 = (1280 - cw * people) // 2
        for k in range(people):
            canvas[720 - ch:, x0 + k * cw:x0 + (k + 1) * cw] = cv2.flip(mid, 1) if k % 2 else mid
        w.write(canvas)
    w.release()
    cap.release()
    return path


def people_section(pose: BlazePose, frames: int, people: int, model: str) -> None:
    """Pose cost for 1..people on videos with that many people, frame by frame in turn (so the
    load of the shared machine falls on every N alike), then the whole graph for 1, 2, people."""
    import tempfile
    from planted.stream import graphs
    from planted.stream.runner import run_graph
    with tempfile.TemporaryDirectory() as tmp:
        counts = range(1, people + 1)
        videos = {n: people_video(Path(tmp), frames, n) for n in counts}
        print(f"\n--people: 1280x720 at 30 fps, N people in view (copies of the tai chi performer, every "
              f"other mirrored), {frames} frames, model {model}; load average {os.getloadavg()[0]:.1f} "
              f"on {os.cpu_count()} cores; the N runs take frames in turn")
        print(f"| {'pose per frame (ms)':<24} | {'p50':>8} | {'p99':>8} | {'n':>6} | note")
        print(f"|{'-' * 26}|{'-' * 10}|{'-' * 10}|{'-' * 8}|------")
        srcs, gens = {}, {}
        for n in counts:
            # one estimator each: the performer path keeps its region in the BlazePose itself
            est = pose if n == 1 else BlazePose(model)
            srcs[n] = VideoSource(str(videos[n]), fast=True, max_frames=frames, estimator=est, people=n)
            srcs[n].setup()
            gens[n] = srcs[n].frames()
        whole = {n: [] for n in counts}
        lm = {n: [] for n in counts}
        while gens:
            for n in list(gens):
                f = next(gens[n], None)
                if f is None:
                    del gens[n]
                    continue
                t = f.meta["timings_ms"]
                whole[n].append(sum(v for k, v in t.items() if k != "decode"))
                lm[n].append(t["inference"] + t["post"])
        base = pct(whole[1])[0]
        for n in counts:
            src = srcs[n]
            found = src.counters["frames"] - src.counters["no_person"]
            runs = src.multi.stats["landmark_runs"] / len(whole[n]) if src.multi else 1.0
            note = (f"{runs:.2f} landmark runs a frame, detector on {src.counters['detector_runs']} frames, "
                    f"someone found in {found}")
            if n > 1:
                note += f"; +{(pct(whole[n])[0] - base) / (n - 1):.1f} ms a person beyond the first"
            row(f"{n} {'person (performer path)' if n == 1 else 'people (MultiPose)'}", whole[n], note)
            row("  of which landmark+post", lm[n], f"{pct(lm[n])[0] / runs:.1f} ms a landmark run (p50)")
        print()
        for n in sorted({1, 2, people}):
            out = Path(tmp) / f"n{n}"
            for fast in (True, False):
                g = graphs.standard_graph(f"video:{videos[n]}", [f"jsonl:{out}/f{int(fast)}.jsonl"],
                                          {"source": {"model": model}}, people=n)
                g.runtime.stats_every_s = 0
                load = os.getloadavg()[0]
                r = run_graph(g, "processes", fast)
                sink, recon = r.nodes["jsonl"], r.nodes["recon"]
                how = "lossless, as fast as it goes" if fast else "paced at 30 fps, live flow"
                ok = "" if fast else ("  (meets >= 30)" if (sink["fps"] or 0) >= 29.5 and r.total("drops") == 0
                                      else "  (MISSES 30 fps)")
                print(f"whole graph, {n} {'person' if n == 1 else 'people'} in view, {how} "
                      f"(load {load:.1f}): camera-to-output {sink['fps']} frames/s at the sink, {sink['in']} "
                      f"frames out, {r.total('drops')} dropped; pose {r.nodes['source']['fps']} frames/s, "
                      f"recon proc p50 {recon['proc'][0]:.1f} ms{ok}")
                if fast:
                    print("  " + cpu_bound(r, sink["in"]))


def cpu_bound(r, frames: int, cores: int = 2) -> str:
    """What the run's CPU time allows on `cores` free cores: each node's thread CPU time a
    frame (less disturbed by other jobs than wall time), bounded by the busiest process (one
    core each at most) and by their sum over the cores. An estimate from measured CPU time,
    not a wall-clock result: it leaves out what the threads outside the nodes' own (decoder
    threads, ZeroMQ's I/O) and the operating system spend."""
    ms = {n: 1e3 * s["cpu_s"] / max(frames, 1) for n, s in r.nodes.items() if s.get("cpu_s") is not None}
    if not ms:
        return "CPU time: not reported"
    top = max(ms, key=ms.get)
    bound = min(1e3 / ms[top], cores * 1e3 / sum(ms.values()))
    return (f"CPU ms a frame: {', '.join(f'{n} {v:.1f}' for n, v in ms.items())}; sum {sum(ms.values()):.1f}, "
            f"busiest {top}: on {cores} free cores at most {bound:.0f} frames/s (estimate from CPU time)")


if __name__ == "__main__":
    main()
