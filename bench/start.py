"""Start-up: from the command to the first frame out, against baselines in the same run.

    .venv/bin/python bench/start.py [--repeat 3]

Measured: `planted run --source jsonl:tests/data/taiji_keypoints.jsonl --sink vmc:127.0.0.1:PORT`
(the standard graph, live flow) started as a subprocess, and the same with the video source
(`video:../shared/data/video/hybrik_taiji.mp4`: the pose models load too); the time from starting it to the
first VMC datagram at a UDP socket on 127.0.0.1 (then the run is stopped with SIGINT), in
processes mode (the default: one process per node) and threads mode (one process).
Baselines: the interpreter alone (`python -c pass`) and one interpreter importing every
node's stack once (numpy, scipy, pyzmq, onnxruntime and the standard graph's modules): what
a design that imports once and forks the nodes would start from. Medians of --repeat runs.
Target (issue 14): first frame out <= 2 s.
"""
from __future__ import annotations

import argparse
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
PY = sys.executable
PLANTED = str(Path(PY).with_name("planted"))
TARGET_S = 2.0
STACK = ("import numpy, scipy.linalg, zmq, onnxruntime; import planted.stream.runtime, planted.nodes.jsonl_io, "
         "planted.nodes.cleanup, planted.nodes.contacts, planted.nodes.recon, planted.nodes.vmc")


def timed(cmd: list[str]) -> float:
    t0 = time.perf_counter()
    subprocess.run(cmd, cwd=REPO, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    return time.perf_counter() - t0


KEYPOINTS = "jsonl:tests/data/taiji_keypoints.jsonl"
VIDEO = "video:../shared/data/video/hybrik_taiji.mp4"


def first_datagram(mode: str, source: str = KEYPOINTS, timeout_s: float = 60.0) -> float:
    """Seconds from starting `planted run` to its first VMC datagram (nan: none in time)."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    sock.settimeout(0.05)
    port = sock.getsockname()[1]
    cmd = [PLANTED, "run", "--source", source,
           "--sink", f"vmc:127.0.0.1:{port}", "--mode", mode]
    env = dict(os.environ, DEPTHAI_TELEMETRY="0")
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, cwd=REPO, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    got = float("nan")
    try:
        while time.perf_counter() - t0 < timeout_s and proc.poll() is None:
            try:
                sock.recv(65535)
            except socket.timeout:
                continue
            got = time.perf_counter() - t0
            break
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
        sock.close()
    return got


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=3)
    a = ap.parse_args(argv)
    print(f"start-up bench: load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores (shared: timings are noisy)")
    rows = {"python -c pass": [], "one process importing every node's stack": [],
            "planted run, processes (first datagram)": [], "planted run, threads (first datagram)": [],
            "planted run, video source, processes": []}
    for _ in range(a.repeat):                     # interleaved, so load changes hit every row alike
        names = list(rows)
        rows[names[0]].append(timed([PY, "-c", "pass"]))
        rows[names[1]].append(timed([PY, "-c", STACK]))
        rows[names[2]].append(first_datagram("processes"))
        rows[names[3]].append(first_datagram("threads"))
        rows[names[4]].append(first_datagram("processes", VIDEO))
    for name, v in rows.items():
        print(f"  {name:44s} median {np.nanmedian(v):6.2f} s   runs {' '.join(f'{x:.2f}' for x in v)}")
    ok = True
    for name in ("planted run, processes (first datagram)", "planted run, video source, processes"):
        best = np.nanmedian(rows[name])
        ok &= bool(best <= TARGET_S)
        print(f"first frame out, {name.removeprefix('planted run, ')}: {best:.2f} s against the target "
              f"{TARGET_S:.0f} s: {'met' if best <= TARGET_S else 'MISSED'}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
