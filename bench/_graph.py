"""What the graph benches share (bench/live.py, bench/replay.py): one run of the standard
graph in processes mode, timed, with the figures its nodes report, and the load line every
bench prints first (the machine is shared: timings are noisy)."""
from __future__ import annotations

import os
import time
from dataclasses import dataclass


def load_line(what: str) -> str:
    return (f"{what}; load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores "
            "(shared: timings are noisy)")


@dataclass
class GraphRun:
    result: object              # planted.stream.runner's result: .nodes, .total(), .lost, .exit_code
    wall_s: float               # run_graph from the call (processes started) to its return

    def node(self, name: str) -> dict:
        return self.result.nodes.get(name, {})

    def counters(self, name: str) -> dict:
        return self.node(name).get("counters", {})

    def cpu_s(self) -> dict[str, float]:
        """CPU seconds of each node's thread (the runtime's figure)."""
        return {n: float(s.get("cpu_s") or 0.0) for n, s in self.result.nodes.items()}

    @property
    def drops(self) -> int:
        return self.result.total("drops")

    @property
    def exit(self) -> int:
        return self.result.exit_code


def run_standard(source: str, sinks: list[str], params: dict | None = None, stages=None,
                 fast: bool = True) -> GraphRun:
    """source -> the standard stages (default planted.stream.specs.STAGES) -> sinks, processes
    mode; fast: lossless replay (`--fast`), else live flow (latest wins)."""
    from planted.stream.graphs import standard_graph
    from planted.stream.runner import run_graph
    from planted.stream.specs import STAGES
    g = standard_graph(source, sinks, params, stages=STAGES if stages is None else stages)
    t0 = time.perf_counter()
    res = run_graph(g, mode="processes", fast=fast)
    return GraphRun(res, time.perf_counter() - t0)
