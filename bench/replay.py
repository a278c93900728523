"""Replay throughput: a long keypoint recording through the standard graph, losslessly
(`planted run --fast`, processes mode), against baselines run in the same command.

    .venv/bin/python bench/replay.py [--frames 20000] [--live-frames 240] [--recon-frames 1000]

Input: tests/data/taiji_keypoints.jsonl (80 frames of BlazePose 2D + 3D keypoints of the
tai chi video) played forwards then backwards, over and over (no jump where it turns),
with continuous timestamps at the recording's 23.976 fps, written to a temp dir.
Runs, all on that file:
  ceiling    source -> cleanup -> contacts -> jsonl: the standard graph without recon,
             what the rest of the pipeline carries on this machine
  standard   source -> cleanup -> contacts -> recon -> jsonl (= `planted run --fast`)
  recon      ReconNode.process alone in this process on the first --recon-frames frames
             (what the standard graph's slowest node costs: CPU ms per frame)
  live       the first --live-frames frames paced (live flow) against the same frames
             replayed with --fast: drops, and the largest joint difference of any frame
             (the tolerance between a replay and a live run of the same input)
Figures are frames/s of the sink (first to last frame out) and of the whole run (from
the start of run_graph, processes started, to the end). Target: standard >= 300 frames/s.
"""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
from bench._graph import load_line, run_standard  # noqa: E402

INPUT = REPO / "tests" / "data" / "taiji_keypoints.jsonl"
TARGET_FPS = 300.0


def write_take(path: Path, frames: int) -> None:
    """INPUT played back and forth for `frames` frames, timestamps continuous."""
    lines = INPUT.read_text().splitlines()
    header, rows = lines[0], [json.loads(line) for line in lines[1:]]
    fps = float(json.loads(header)["fps"])
    order = list(range(len(rows))) + list(range(len(rows) - 2, 0, -1))
    with path.open("w") as fh:
        fh.write(header + "\n")
        for i in range(frames):
            r = dict(rows[order[i % len(order)]])
            r["frame"], r["t_ns"], r["t"] = i, int(round(i * 1e9 / fps)), i / fps
            fh.write(json.dumps(r) + "\n")


def replay(src: Path, out: Path, stages, fast: bool = True) -> dict:
    run = run_standard(f"jsonl:{src}", [f"jsonl:{out}"], stages=stages, fast=fast)
    sink = run.node("jsonl")
    return {"wall_s": run.wall_s, "sink_fps": float(sink.get("fps") or 0.0), "frames": int(sink.get("in", 0)),
            "exit": run.exit, "drops": run.drops, "lost": run.result.lost, "cpu_s": run.cpu_s()}


def joints(path: Path) -> dict[int, np.ndarray]:
    out = {}
    with path.open() as fh:
        next(fh)
        for line in fh:
            d = json.loads(line)
            if d.get("joints"):
                out[d["frame"]] = np.array(list(d["joints"].values()), np.float64)
    return out


def recon_alone(src: Path, frames: int) -> float:
    """CPU ms per frame of ReconNode.process on the frames the standard graph hands it."""
    from planted.nodes import recon as R
    from planted.stream.graphs import standard_graph
    from planted.stream.runner import run_graph
    got, real = [], R.ReconNode.process

    def capture(self, f):
        if len(got) < frames:
            got.append(f)
        return real(self, f)
    R.ReconNode.process = capture
    try:
        with tempfile.TemporaryDirectory() as tmp:
            cut = Path(tmp) / "cut.jsonl"
            with src.open() as fh, cut.open("w") as o:
                for i, line in enumerate(fh):
                    if i > frames:
                        break
                    o.write(line)
            run_graph(standard_graph(f"jsonl:{cut}", [f"jsonl:{Path(tmp) / 'o.jsonl'}"]), mode="direct", fast=True)
    finally:
        R.ReconNode.process = real
    node = R.ReconNode()
    t0 = time.thread_time()
    for f in got:
        node.process(f)
    return (time.thread_time() - t0) / len(got) * 1e3


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=20000)
    ap.add_argument("--live-frames", type=int, default=240, help="0: skip the live comparison")
    ap.add_argument("--recon-frames", type=int, default=1000)
    a = ap.parse_args(argv)
    from planted.stream.specs import STAGES
    print(load_line(f"replay bench: {a.frames} frames of {INPUT.name} (forwards and backwards)"))
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        take = tmp / "take.jsonl"
        write_take(take, a.frames)
        rows = {}
        rows["ceiling (no recon)"] = replay(take, tmp / "ceiling.jsonl", [s for s in STAGES if s[0] != "recon"])
        rows["standard graph"] = replay(take, tmp / "standard.jsonl", STAGES)
        print(f"\n{'run':22s} {'frames':>7s} {'sink fps':>9s} {'run fps':>8s} {'wall s':>7s}  exit  cpu s per node")
        for name, r in rows.items():
            cpu = "  ".join(f"{n} {v:.1f}" for n, v in r["cpu_s"].items())
            print(f"{name:22s} {r['frames']:7d} {r['sink_fps']:9.1f} {r['frames'] / r['wall_s']:8.1f} "
                  f"{r['wall_s']:7.1f}  {r['exit']:4d}  {cpu}")
        std = rows["standard graph"]
        ms = recon_alone(take, a.recon_frames)
        print(f"\nrecon alone (this process, {a.recon_frames} frames): {ms:.2f} ms CPU per frame "
              f"= at most {1e3 / ms:.0f} frames/s for the standard graph")
        ok = std["sink_fps"] >= TARGET_FPS and std["frames"] == a.frames
        print(f"standard graph: {std['sink_fps']:.1f} frames/s against the target {TARGET_FPS:.0f}: "
              f"{'met' if ok else 'MISSED'}; {std['frames']} of {a.frames} frames, lost {std['lost']}")
        if a.live_frames:
            short = tmp / "short.jsonl"
            write_take(short, a.live_frames)
            live = replay(short, tmp / "live.jsonl", STAGES, fast=False)
            fast = replay(short, tmp / "fast.jsonl", STAGES, fast=True)
            jl, jf = joints(tmp / "live.jsonl"), joints(tmp / "fast.jsonl")
            common = sorted(set(jl) & set(jf))
            diff = max((float(np.abs(jl[i] - jf[i]).max()) for i in common), default=float("nan"))
            print(f"live vs fast, first {a.live_frames} frames: live {len(jl)} frames out (drops {live['drops']}), "
                  f"fast {len(jf)}; largest joint difference over {len(common)} common frames: {diff * 1e3:.4f} mm")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
