"""Live headroom: a 30 fps camera-like source into the web preview, VMC and an MCAP recording,
against the same graph without the preview, in one command.

    .venv/bin/python bench/live.py [--fps 30] [--frames 300] [--repeat 1]

Source: ../shared/data/video/hybrik_taiji.mp4 (1280x720) played at --fps (the video source's
pace_fps), pose models as in a live run; the standard graph source -> cleanup -> contacts ->
recon -> sinks, processes mode, live flow (latest wins: a frame a node cannot take in time
is dropped and counted). Sinks: web:0 (the preview, rendered and JPEG-encoded per frame),
vmc:127.0.0.1:PORT (a UDP socket in this process receives every datagram), mcap:FILE.
Per run:
  drops      frames dropped anywhere in the graph plus frames the source skipped (it plays the
             video like a camera, skip_late: a frame it has no time for is dropped and
             counted, never queued); late: frames it found more than a period overdue
  received   frames whose /VMC/Ext/T reached the UDP receiver
  latency    capture instant -> last VMC datagram sent (the VMC sink's own figure: the
             capture hop, monotonic, is stamped by the source when it reads the image);
             the receiver adds loopback only (its arrival times, relative to the frame
             schedule, give the spread: p99 - p50 of arrival - (first arrival + t))
  CPU        user + system time of the run's processes (supervisor and nodes) from 3 s after
             the start (start-up done) to the source's last frame, as % of two cores
--levers adds a run with two of the issue's levers: the landmark model `auto` (the lite
model for a second after the source read a frame late, else full: `--param source.model=auto`;
docs/speed.md gives lite's difference from full) and the preview rendered at 640x360
(`--param web.width=640 --param web.height=360`).
Targets (issue 14): zero drops, latency p99 <= 50 ms, CPU <= 75 % of two cores.
"""
from __future__ import annotations

import argparse
import os
import socket
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
os.environ.setdefault("DEPTHAI_TELEMETRY", "0")
TICK = os.sysconf("SC_CLK_TCK")
CORES = 2


class Receiver(threading.Thread):
    def __init__(self):
        super().__init__(daemon=True)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.1)
        self.port = self.sock.getsockname()[1]
        self.got: list[tuple[int, bytes]] = []
        self.stop = threading.Event()

    def run(self):
        while not self.stop.is_set():
            try:
                self.got.append((time.monotonic_ns(), self.sock.recv(65535)))
            except (socket.timeout, OSError):
                continue

    def frames(self) -> list[tuple[int, float]]:
        """(arrival ns, t s) per frame, at the datagram carrying /VMC/Ext/T."""
        from planted.nodes.vmc import VmcDecoder
        dec, out = VmcDecoder(), []
        for t_arr, d in self.got:
            out += [(t_arr, vf.t_s) for vf in dec.feed(d)]
        return out


def tree_ticks(root: int) -> int:
    """CPU clock ticks (user + system) of root and its live children."""
    total = 0
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            with open(f"/proc/{entry}/stat") as fh:
                st = fh.read().rsplit(")", 1)[1].split()
        except OSError:
            continue
        pid, ppid = int(entry), int(st[1])
        if pid == root or ppid == root:
            total += int(st[11]) + int(st[12])
    return total


def one_run(fps: float, frames: int, preview: bool, tmp: Path, model: str = "full",
            preview_size: tuple[int, int] = (1280, 720)) -> dict:
    from planted.stream.graphs import standard_graph
    from planted.stream.runner import run_graph
    from planted.stream.paths import SHARED_DATA
    video = SHARED_DATA / "video" / "hybrik_taiji.mp4"
    rx = Receiver()
    rx.start()
    sinks = (["web:0"] if preview else []) + [f"vmc:127.0.0.1:{rx.port}", f"mcap:{tmp / 'live.mcap'}"]
    params = {"source": {"pace_fps": fps, "max_frames": frames, "model": model, "skip_late": True}}
    if preview:
        params["web"] = {"width": preview_size[0], "height": preview_size[1]}
    g = standard_graph(f"video:{video}", sinks, params)
    cpu: dict = {}
    t_start = time.monotonic()

    def sample():                                   # steady state: after start-up, before the end
        t_a = t_start + 3.0
        t_b = t_start + frames / fps - 0.5          # before the last frame (start-up ~1 s: bench/start.py)
        time.sleep(max(0.0, t_a - time.monotonic()))
        a, ta = tree_ticks(os.getpid()), time.monotonic()
        time.sleep(max(0.5, t_b - time.monotonic()))
        b, tb = tree_ticks(os.getpid()), time.monotonic()
        # a node that ended between the samples takes its ticks along: no figure then
        cpu["pct"] = 100.0 * (b - a) / TICK / (tb - ta) / CORES if b >= a else float("nan")
        cpu["window_s"] = tb - ta
    th = threading.Thread(target=sample, daemon=True)
    th.start()
    res = run_graph(g, mode="processes", fast=False)
    th.join(5)
    time.sleep(0.2)
    rx.stop.set()
    rx.join(1)
    got = rx.frames()
    vmc = res.nodes.get("vmc", {}).get("counters", {})
    src = res.nodes.get("source", {}).get("counters", {})
    arr = np.array([a for a, _ in got], np.float64)
    ts = np.array([t for _, t in got], np.float64)
    spread = (arr - arr[0]) * 1e-9 - (ts - ts[0]) if len(got) else np.zeros(1)
    return {"drops": res.total("drops") + int(src.get("skipped", 0)), "late": int(src.get("late", 0)),
            "received": len(got),
            "frames": frames, "p50": vmc.get("e2e_latency_p50_us", 0) / 1e3,
            "p99": vmc.get("e2e_latency_p99_us", 0) / 1e3,
            "spread_ms": float(np.percentile(spread, 99) - np.percentile(spread, 50)) * 1e3,
            "cpu": cpu.get("pct", float("nan")), "cpu_window_s": cpu.get("window_s", 0.0),
            "exit": res.exit_code}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--fps", type=float, default=30.0)
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--repeat", type=int, default=1)
    ap.add_argument("--levers", action="store_true",
                    help="a third run: model auto (lite while the source runs late) and the preview at 640x360")
    a = ap.parse_args(argv)
    print(f"live bench: hybrik_taiji.mp4 paced at {a.fps:g} fps, {a.frames} frames; load average "
          f"{os.getloadavg()[0]:.1f} on {os.cpu_count()} cores (shared: timings are noisy)")
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for _ in range(a.repeat):
            for preview in (False, True):
                r = one_run(a.fps, a.frames, preview, Path(tmp))
                r["name"] = "web + vmc + mcap" if preview else "vmc + mcap (no preview)"
                rows.append(r)
            if a.levers:
                r = one_run(a.fps, a.frames, True, Path(tmp), "auto", (640, 360))
                r["name"] = "auto, web 640x360 + ..."
                rows.append(r)
    print(f"\n{'sinks':24s} {'drops':>5s} {'late':>5s} {'recv':>9s} {'p50 ms':>7s} {'p99 ms':>7s} "
          f"{'spread ms':>9s} {'CPU %':>6s}  exit")
    for r in rows:
        print(f"{r['name']:24s} {r['drops']:5d} {r['late']:5d} {r['received']:4d}/{r['frames']:<4d} "
              f"{r['p50']:7.1f} {r['p99']:7.1f} {r['spread_ms']:9.1f} {r['cpu']:6.1f}  {r['exit']}")
    ok = True
    for r in rows:
        if "web" not in r["name"]:
            continue
        met = r["drops"] == 0 and r["p99"] <= 50 and r["cpu"] <= 75
        ok &= met or r["name"].startswith("auto")            # the default graph decides the exit status
        print(f"targets for {r['name']!r} (0 drops, p99 <= 50 ms, CPU <= 75 % of {CORES} cores): "
              f"{'met' if met else 'MISSED'}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
