"""Live headroom: a 30 fps camera-like source into the web preview (watched by a real client),
VMC and an MCAP recording, against the same graph without the preview, in one command.

    .venv/bin/python bench/live.py [--fps 30] [--frames 300] [--repeat 1] [--levers]

Source: ../shared/data/video/hybrik_taiji.mp4 (1280x720) played at --fps (the video source's
pace_fps, skip_late), pose models as in a live run; the standard graph source -> cleanup ->
contacts -> recon -> sinks, processes mode, live flow (latest wins: a frame a node cannot
take in time is dropped and counted). Sinks: web:127.0.0.1:PORT (the preview at its
defaults), vmc:127.0.0.1:PORT (a UDP socket in this process receives every datagram),
mcap:FILE. A preview nobody watches is not the target: a reader thread in this process
long-polls /frame.jpg?after=SEQ on one keep-alive connection, as the page does, and checks
each image is a JPEG (its CPU is counted with the run's; it does not decode the images).
Per run:
  drops      frames dropped anywhere in the graph plus frames the source skipped (it plays the
             video like a camera, skip_late: a frame it has no time for is dropped and
             counted, never queued); late: frames it found more than a period overdue
  received   frames whose /VMC/Ext/T reached the UDP receiver
  latency    capture instant -> last VMC datagram sent (the VMC sink's own figure: the
             capture hop, monotonic, is stamped by the source when it reads the image);
             the receiver adds loopback only (its arrival times, relative to the frame
             schedule, give the spread: p99 - p50 of arrival - (first arrival + t))
  CPU        user + system time of the run's processes (supervisor and nodes, this process's
             receiver and reader threads) from 3 s after the start (start-up done) to the
             source's last frame, as % of two cores
  ms/frame   that CPU time per frame the VMC receiver got in the window (less load-dependent
             than the %: a starved source reads fewer frames)
  img/s      images the reader got per second over the same window (the preview as watched)
  behind     frames recon gave one solve, not two, because they reached it late (its `behind`)
and, below the table, where the latency goes: p50 of each step between consecutive hop
stamps (a node's emit to the next node's emit = that hop + the next node's process()), from
the VMC sink's latency_breakdown.
--levers adds: the preview unwatched (no reader: on demand, it renders nothing), the preview
as it was before (1280x720, every frame it can, not niced: on_demand=false nice=0
sched_idle=false), niced only (no SCHED_IDLE), at 1280x720 (on demand, niced), capped at 15
images/s (max_fps), recon's `behind = "stage1"`, the pose on one thread, both as before (the
preview's read-back without the GIL stays), and model `auto` (the lite landmark model for a
second after the source read a frame late) with the preview at 640x360. Defaults: the
preview 960x540, on demand, nice 10 + SCHED_IDLE (docs/preview.md); the pose on 2 threads live.
Targets (issue 14): zero drops, latency p99 <= 50 ms, CPU <= 75 % of two cores.
"""
from __future__ import annotations

import argparse
import collections
import http.client
import os
import re
import socket
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
from bench._graph import load_line, run_standard  # noqa: E402
from bench.latency import Receiver as LoopbackReceiver  # noqa: E402

os.environ.setdefault("DEPTHAI_TELEMETRY", "0")
TICK = os.sysconf("SC_CLK_TCK")
CORES = 2


class Receiver(LoopbackReceiver):
    """bench/latency.py's loopback VMC receiver, read back as frames."""

    def frames(self) -> list[tuple[int, float]]:
        """(arrival ns, t s) per frame, at the datagram carrying /VMC/Ext/T."""
        from planted.nodes.vmc import VmcDecoder
        dec, out = VmcDecoder(), []
        for t_arr, d in self.got:
            out += [(t_arr, vf.t_s) for vf in dec.feed(d)]
        return out


def _node_name(pid: int, root: int) -> str:
    """The node a process runs (a fresh interpreter's plan JSON names it), else 'supervisor'."""
    if pid == root:
        return "supervisor+bench"
    try:
        with open(f"/proc/{pid}/cmdline") as fh:
            m = re.search(r'"name": ?"([^"]+)"', fh.read())
    except OSError:
        return f"pid {pid}"
    return m.group(1) if m else f"pid {pid}"


def tree_threads(root: int) -> dict:
    """(node, thread name) -> CPU clock ticks (user + system) of root and its live children,
    thread by thread (/proc/PID/task); numbered threads (llvmpipe-0, ZMQbg/IO/0) summed."""
    out: dict = collections.Counter()
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            with open(f"/proc/{entry}/stat") as fh:
                st = fh.read().rsplit(")", 1)[1].split()
            pid, ppid = int(entry), int(st[1])
            if pid != root and ppid != root:
                continue
            node = _node_name(pid, root)
            for tid in os.listdir(f"/proc/{entry}/task"):
                with open(f"/proc/{entry}/task/{tid}/stat") as fh:
                    raw = fh.read()
                comm = re.sub(r"[-/:]?\d+$", "", raw.split("(", 1)[1].rsplit(")", 1)[0])
                f = raw.rsplit(")", 1)[1].split()
                out[(node, "main" if tid == entry else comm)] += int(f[11]) + int(f[12])
        except OSError:              # a process or thread that ended while we read
            continue
    return out


def tree_ticks(root: int) -> int:
    """CPU clock ticks (user + system) of root and its live children."""
    return sum(tree_threads(root).values())


class Reader(threading.Thread):
    """A preview client like the page: long-polls /frame.jpg?after=SEQ on one keep-alive
    connection until stopped; counts the JPEG images it got (arrival monotonic s)."""

    def __init__(self, port: int):
        super().__init__(daemon=True)
        self.port, self.stop, self.got, self.bad = port, threading.Event(), [], 0

    def run(self) -> None:
        seq, conn = 0, None
        while not self.stop.is_set():
            try:
                if conn is None:
                    conn = http.client.HTTPConnection("127.0.0.1", self.port, timeout=5)
                conn.request("GET", f"/frame.jpg?after={seq}")
                r = conn.getresponse()
                body = r.read()
                if r.status == 200:
                    seq = int(r.getheader("X-Frame-Seq"))
                    if body[:2] == b"\xff\xd8":
                        self.got.append(time.monotonic())
                    else:
                        self.bad += 1
            except (OSError, http.client.HTTPException):   # not listening yet, or the run ended
                if conn is not None:
                    conn.close()
                conn = None
                time.sleep(0.05)
        if conn is not None:
            conn.close()


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@dataclass(frozen=True)
class Row:
    """One graph of the table. preview: None (no web sink) or the web sink's params ({}: its
    defaults); reader: a client watches it; source, recon: params beyond the bench's own."""
    preview: dict | None
    reader: bool = True
    source: dict = field(default_factory=dict)
    recon: dict = field(default_factory=dict)


def one_run(fps: float, frames: int, tmp: Path, row: Row) -> dict:
    from planted.stream.paths import SHARED_DATA
    video = SHARED_DATA / "video" / "hybrik_taiji.mp4"
    preview = row.preview
    rx = Receiver()
    rx.start()
    web_port = free_port()
    sinks = ([f"web:127.0.0.1:{web_port}"] if preview is not None else []) + \
        [f"vmc:127.0.0.1:{rx.port}", f"mcap:{tmp / 'live.mcap'}"]
    params = {"source": {"pace_fps": fps, "max_frames": frames, "skip_late": True, **row.source},
              "vmc": {"latency_breakdown": True}}
    if row.recon:
        params["recon"] = dict(row.recon)
    if preview is not None:
        params["web"] = dict(preview)
    rd = Reader(web_port) if preview is not None and row.reader else None
    if rd is not None:
        rd.start()
    cpu: dict = {}
    t_start = time.monotonic()

    def sample():                                   # steady state: after start-up, before the end
        t_a = t_start + 3.0
        t_b = t_start + frames / fps - 0.5          # before the last frame (start-up ~1 s: bench/start.py)
        time.sleep(max(0.0, t_a - time.monotonic()))
        ta_thr, ta = tree_threads(os.getpid()), time.monotonic()
        time.sleep(max(0.5, t_b - time.monotonic()))
        tb_thr, tb = tree_threads(os.getpid()), time.monotonic()
        a, b = sum(ta_thr.values()), sum(tb_thr.values())
        cpu["threads"] = {k: 100.0 * (v - ta_thr.get(k, 0)) / TICK / (tb - ta) for k, v in tb_thr.items()}
        # a node that ended between the samples takes its ticks along: no figure then
        cpu["pct"] = 100.0 * (b - a) / TICK / (tb - ta) / CORES if b >= a else float("nan")
        cpu["s"] = (b - a) / TICK
        cpu["window_s"] = tb - ta
        cpu["window"] = (ta, tb)
    th = threading.Thread(target=sample, daemon=True)
    th.start()
    run = run_standard(f"video:{video}", sinks, params, fast=False)
    th.join(5)
    time.sleep(0.2)
    rx.stop.set()
    rx.join(1)
    if rd is not None:
        rd.stop.set()
        rd.join(6)
    got = rx.frames()
    vmc, src = run.counters("vmc"), run.counters("source")
    arr = np.array([a for a, _ in got], np.float64)
    ts = np.array([t for _, t in got], np.float64)
    spread = (arr - arr[0]) * 1e-9 - (ts - ts[0]) if len(got) else np.zeros(1)
    steps = [(k[4:-len("_p50_us")], v / 1e3, vmc.get(k[:-len("_p50_us")] + "_p99_us", 0) / 1e3)
             for k, v in vmc.items() if k.startswith("lat_") and k.endswith("_p50_us")]
    img_s, ms_per_frame = float("nan"), float("nan")
    if "window" in cpu:
        ta, tb = (int(v * 1e9) for v in cpu["window"])     # the receiver's clock: monotonic ns
        n = sum(ta <= t < tb for t, _ in got)
        ms_per_frame = 1e3 * cpu["s"] / n if n and cpu["s"] >= 0 else float("nan")
        if rd is not None:
            img_s = sum(cpu["window"][0] <= t < cpu["window"][1] for t in rd.got) / cpu["window_s"]
    web = run.counters("web")
    return {"drops": run.drops + int(src.get("skipped", 0)), "late": int(src.get("late", 0)),
            "received": len(got),
            "frames": frames, "p50": vmc.get("e2e_latency_p50_us", 0) / 1e3,
            "p99": vmc.get("e2e_latency_p99_us", 0) / 1e3,
            "spread_ms": float(np.percentile(spread, 99) - np.percentile(spread, 50)) * 1e3,
            "cpu": cpu.get("pct", float("nan")), "cpu_window_s": cpu.get("window_s", 0.0),
            "img_s": img_s, "ms_frame": ms_per_frame, "steps": steps, "bad_images": rd.bad if rd is not None else 0,
            "rendered": int(web.get("rendered", 0)), "threads": cpu.get("threads", {}), "exit": run.exit,
            "behind": int(run.counters("recon").get("behind", 0))}


ROWS = {
    "vmc + mcap (no preview)": Row(None, reader=False),
    "web + vmc + mcap": Row({}),                             # the target graph, defaults, watched
}
OLD_WEB = {"on_demand": False, "nice": 0, "sched_idle": False, "width": 1280, "height": 720}
LEVERS = {
    "web unwatched": Row({}, reader=False),
    "web as before": Row(OLD_WEB),
    "web niced only": Row({"sched_idle": False}),           # nice 10 without SCHED_IDLE
    "web 1280x720": Row({"width": 1280, "height": 720}),
    "web max 15 fps": Row({"max_fps": 15.0}),
    "recon behind stage1": Row({}, recon={"behind": "stage1"}),
    "pose 1 thread, web": Row({}, source={"threads": 1}),
    "before (web, 1 thread)": Row(OLD_WEB, source={"threads": 1}),
    "auto, web 640x360": Row({"width": 640, "height": 360}, source={"model": "auto"}),
}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--fps", type=float, default=30.0)
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--repeat", type=int, default=1)
    ap.add_argument("--levers", action="store_true",
                    help="more rows: the preview unwatched, as before, at 1280x720, model auto + 640x360")
    ap.add_argument("--only", action="append", default=[], metavar="ROW",
                    help="run only these rows (names as printed; the no-preview baseline always runs)")
    ap.add_argument("--threads", type=int, default=0, metavar="N",
                    help="print the N threads (per node process) that took the most CPU in each run")
    a = ap.parse_args(argv)
    print(load_line(f"live bench: hybrik_taiji.mp4 paced at {a.fps:g} fps, {a.frames} frames"))
    table = {**ROWS, **(LEVERS if a.levers else {})}
    if a.only:
        unknown = set(a.only) - set(table)
        if unknown:
            ap.error(f"--only: no row {', '.join(sorted(unknown))}; rows: {', '.join(table)}")
        table = {k: v for k, v in table.items() if k in a.only or v.preview is None}
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for _ in range(a.repeat):                     # interleaved: every row once per round
            for name, row in table.items():
                r = one_run(a.fps, a.frames, Path(tmp), row)
                r["name"], r["load"] = name, os.getloadavg()[0]
                rows.append(r)
    print(f"\n{'sinks':24s} {'drops':>5s} {'late':>5s} {'recv':>9s} {'p50 ms':>7s} {'p99 ms':>7s} "
          f"{'spread ms':>9s} {'CPU %':>6s} {'ms/frame':>8s} {'img/s':>6s} {'behind':>6s} {'load':>5s}  exit")
    for r in rows:
        print(f"{r['name']:24s} {r['drops']:5d} {r['late']:5d} {r['received']:4d}/{r['frames']:<4d} "
              f"{r['p50']:7.1f} {r['p99']:7.1f} {r['spread_ms']:9.1f} {r['cpu']:6.1f} {r['ms_frame']:8.1f} {r['img_s']:6.1f} "
              f"{r['behind']:6d} {r['load']:5.1f}  {r['exit']}")
    print("\nwhere the latency goes (p50 / p99 ms of each step, capture -> VMC datagram):")
    for r in rows:
        print(f"  {r['name']:24s} " + "  ".join(f"{k} {a:.1f}/{b:.1f}" for k, a, b in r["steps"]))
    if a.threads:
        print("\nwhere the CPU goes (% of one core, per node process and thread, the steady window):")
        for r in rows:
            top = sorted(r["threads"].items(), key=lambda kv: -kv[1])[:a.threads]
            print(f"  {r['name']:24s} " + ", ".join(f"{n}/{t} {v:.1f}" for (n, t), v in top if v >= 0.05))
    ok = True
    for r in rows:
        if r["name"] != "web + vmc + mcap":
            continue
        if r["bad_images"]:
            print(f"the reader got {r['bad_images']} responses that were not JPEG images")
        met = r["drops"] == 0 and r["p99"] <= 50 and r["cpu"] <= 75 and r["img_s"] > 0
        ok &= met                                     # the default graph decides the exit status
        print(f"targets for {r['name']!r} (0 drops, p99 <= 50 ms, CPU <= 75 % of {CORES} cores, "
              f"watched): {'met' if met else 'MISSED'}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
