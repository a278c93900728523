"""Node processes forked from the supervisor (stream/forked.py, the default) behave as the
fresh interpreters of PLANTED_FORK=0 did: same output, a child of the supervisor, in its own
session; a restarted node is a fresh interpreter (tests/test_faults.py kills and restarts)."""
import json
import os
import sys

from planted.nodes.base import Node
from planted.stream.errors import EXIT_OK
from planted.stream.graphs import from_dict
from planted.stream.runner import run_graph
from tests.test_faults import AFF, SINK, SRC


class Probe(Node):
    """Writes into every frame's meta how its process was started and where it stands."""

    def process(self, frame):
        out = frame.copy()
        out.meta["proc"] = {"ppid": os.getppid(), "sid": os.getsid(0), "pid": os.getpid(),
                            "fresh": sys.argv[0] == "-c"}
        return [out]


def test_forked_and_fresh_node_processes_give_the_same_output(tmp_path, monkeypatch):
    outs = {}
    for fork in ("1", "0"):
        monkeypatch.setenv("PLANTED_FORK", fork)
        out = tmp_path / f"out{fork}.jsonl"
        g = from_dict({"nodes": {
            "src": {"class": SRC, "params": {"n": 40}},
            "a": {"class": AFF, "inputs": ["src"]},
            "probe": {"class": "tests.test_forked:Probe", "inputs": ["a"]},
            "out": {"class": SINK, "inputs": ["probe"], "params": {"path": str(out)}}}})
        r = run_graph(g, mode="processes", fast=True)
        assert r.exit_code == EXIT_OK, r.table()
        lines = [json.loads(line) for line in out.read_text().splitlines()]
        procs = {json.dumps(line["meta"].pop("proc"), sort_keys=True) for line in lines}
        assert len(procs) == 1
        p = json.loads(procs.pop())
        assert p["fresh"] is (fork == "0")           # the path asked for was taken
        assert p["ppid"] == os.getpid()              # a child of the supervisor (this process)
        assert p["sid"] == p["pid"] != os.getsid(0)  # in a session of its own
        outs[fork] = lines
    assert [line["frame"] for line in outs["1"]] == list(range(40))
    assert outs["1"] == outs["0"]
