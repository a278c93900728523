"""The runtime: the same nodes in modes direct/threads/processes, fast (lossless) and live (latest wins)."""
import json

import pytest

from planted.stream.errors import EXIT_LOST, EXIT_OK, EXIT_REJECTED
from planted.stream.graphs import from_dict
from planted.stream.runner import run_graph
from planted.stream.errors import NodeFailed

SRC, AFF, SINK, CRASH = (f"tests._graph_nodes:{c}" for c in ("CountSource", "Affine", "JsonSink", "Crash"))
MODES = ["direct", "threads", "processes"]


def replay_graph(tmp, n=120, src_params=None, mid=None, runtime=None, sink_params=None):
    """src -> a -> b (lag 2, so flush matters) -> two sinks (fan-out)."""
    nodes = {
        "src": {"class": SRC, "params": {"n": n, **(src_params or {})}},
        "a": {"class": AFF, "inputs": ["src"], "params": mid or {}},
        "b": {"class": AFF, "inputs": ["a"], "params": {"scale": 1.5, "offset": -2.0, "lag": 2}},
        "out1": {"class": SINK, "inputs": ["b"], "params": {"path": str(tmp / "out1.jsonl"), **(sink_params or {})}},
        "out2": {"class": SINK, "inputs": ["b"], "params": {"path": str(tmp / "out2.jsonl")}},
    }
    return from_dict({"nodes": nodes, "runtime": runtime or {}})


def lines(path):
    return [json.loads(l) for l in path.read_text().splitlines()]


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("ref")
    r = run_graph(replay_graph(tmp), mode="direct", fast=True)
    assert r.exit_code == EXIT_OK
    return (tmp / "out1.jsonl").read_bytes()


@pytest.mark.parametrize("mode", MODES)
def test_fast_replay_identical_in_every_mode(mode, tmp_path, reference):
    r = run_graph(replay_graph(tmp_path), mode=mode, fast=True)
    assert r.exit_code == EXIT_OK, r.table()
    out1, out2 = (tmp_path / "out1.jsonl").read_bytes(), (tmp_path / "out2.jsonl").read_bytes()
    assert out1 == reference and out2 == reference           # bit for bit, both fan-out branches
    got = lines(tmp_path / "out1.jsonl")
    assert [d["frame"] for d in got] == list(range(120))      # every frame once, in order, flush ran
    assert got[0]["meta"] == {"i": 0, "path": ["a", "b"], "topic": "b"}
    s = r.nodes
    assert s["src"]["out"] == 120 and s["out1"]["in"] == s["out2"]["in"] == 120
    assert s["b"]["counters"] == {"frames": 120}
    assert all(s[n]["drops"] == s[n]["lost"] == s[n]["rejects"] == 0 for n in s)
    assert s["out1"]["hops"]["b"][2] == 120 and s["out1"]["hops"]["b"][0] >= 0


@pytest.mark.parametrize("mode", ["threads", "processes"])
def test_fast_flow_batches_frames_behind_a_slow_node_output_identical(mode, tmp_path, reference):
    """A slow sink: frames wait, so links carry several per message; nothing changes in the output."""
    r = run_graph(replay_graph(tmp_path, sink_params={"delay_s": 0.002}), mode=mode, fast=True)
    assert r.exit_code == EXIT_OK, r.table()
    assert (tmp_path / "out1.jsonl").read_bytes() == reference
    assert (tmp_path / "out2.jsonl").read_bytes() == reference
    s = r.nodes
    assert s["out1"]["in"] == s["out2"]["in"] == 120
    assert any(s[n]["msgs_in"] < s[n]["in"] for n in ("b", "out1", "out2")), r.nodes   # batches were used
    assert s["out1"]["hops"]["b"][2] == 120


def test_fast_flow_source_batches_only_when_it_is_quick(tmp_path, reference):
    """A replay that yields frames quickly sends them in batches; a source slower than
    0.2 ms a frame sends each frame at once (no frame waits for a batch)."""
    quick = run_graph(replay_graph(tmp_path), mode="processes", fast=True)
    assert (tmp_path / "out1.jsonl").read_bytes() == reference
    assert quick.nodes["a"]["msgs_in"] < quick.nodes["a"]["in"] == 120, quick.nodes["a"]
    slow = run_graph(replay_graph(tmp_path, src_params={"sleep_s": 0.001}), mode="threads", fast=True)
    assert (tmp_path / "out1.jsonl").read_bytes() == reference
    assert slow.nodes["a"]["msgs_in"] == 121, slow.nodes["a"]                # 120 frames + end of stream


class SlowAffine(__import__("tests._graph_nodes", fromlist=["Affine"]).Affine):
    """Affine taking 3 ms a frame."""

    def process(self, frame):
        import time
        time.sleep(0.003)
        return super().process(frame)


def test_fast_flow_slow_node_outputs_do_not_wait_for_its_whole_round(tmp_path):
    """A slow node takes a full batch from its inbox, but each output leaves within about
    BATCH_WINDOW_NS + one process() call, so its consumer works in parallel."""
    g = from_dict({"nodes": {
        "src": {"class": SRC, "params": {"n": 100}},
        "a": {"class": "tests.test_runtime:SlowAffine", "inputs": ["src"]},
        "out": {"class": SINK, "inputs": ["a"], "params": {"path": str(tmp_path / "out.jsonl")}}}})
    r = run_graph(g, mode="threads", fast=True)
    assert [d["frame"] for d in lines(tmp_path / "out.jsonl")] == list(range(100))
    assert r.nodes["a"]["msgs_in"] < 100                   # it did take several frames per message
    assert r.nodes["out"]["hops"]["a"][0] < 30, r.table()   # p50 ms; a whole round would be ~100


def test_processes_repeatable_over_tcp(tmp_path, reference):
    r = run_graph(replay_graph(tmp_path, runtime={"transport": "tcp"}), mode="processes", fast=True)
    assert r.exit_code == EXIT_OK and (tmp_path / "out1.jsonl").read_bytes() == reference


def test_curve_links(tmp_path, reference):
    r = run_graph(replay_graph(tmp_path, runtime={"transport": "tcp", "curve": True}), mode="processes", fast=True)
    assert r.exit_code == EXIT_OK and (tmp_path / "out1.jsonl").read_bytes() == reference


@pytest.mark.parametrize("mode", MODES)
def test_invalid_frames_rejected_counted_rest_processed(mode, tmp_path, caplog):
    bad = [10, 11, 50]
    r = run_graph(replay_graph(tmp_path, src_params={"bad_at": bad}), mode=mode, fast=True)
    assert r.exit_code == EXIT_REJECTED
    assert r.nodes["a"]["rejects"] == 3 and r.rejected == 3
    assert [d["frame"] for d in lines(tmp_path / "out1.jsonl")] == [i for i in range(120) if i not in bad]
    if mode != "processes":          # worker processes log to their own stderr
        assert caplog.text.count("keypoints2d holds NaN") == 3


def test_live_slow_sink_gets_newest_and_drops_are_counted(tmp_path):
    n = 150
    g = from_dict({"runtime": {"stats_every_s": 0}, "nodes": {
        "src": {"class": SRC, "params": {"n": n, "fps": 300}},
        "a": {"class": AFF, "inputs": ["src"]},
        "slow": {"class": SINK, "inputs": ["a"], "params": {"path": str(tmp_path / "slow.jsonl"), "delay_s": 0.03}},
        "fast": {"class": SINK, "inputs": ["a"], "params": {"path": str(tmp_path / "fast.jsonl")}}}})
    r = run_graph(g, mode="processes", fast=False)
    s = r.nodes
    got = [d["frame"] for d in lines(tmp_path / "slow.jsonl")]
    assert r.exit_code == EXIT_OK, r.table()
    assert got == sorted(got) and len(got) < n / 2             # the slow sink kept up by skipping
    assert s["slow"]["drops"] > 0 and s["slow"]["lost"] == 0
    # every frame is accounted for: processed, or dropped (latest wins at an inbox, or a full link)
    upstream = s["src"]["drops"] + s["a"]["drops"] - s["a"]["dropped_to"].get("fast", 0)
    assert len(got) + s["slow"]["drops"] + upstream == n
    assert got[-1] == n - 1                                    # latest wins: it ends on the newest
    assert len(lines(tmp_path / "fast.jsonl")) > 2 * len(got)  # the fast sibling is not held back


def test_live_first_frames_are_not_held_back_at_start(tmp_path):
    # a producer's connect that comes before its consumer's bind retries after
    # transport.RECONNECT_MS; libzmq's default (100 ms) held the first 50-150 frames of a
    # 1 kHz run back, and latest wins then dropped them
    g = from_dict({"runtime": {"stats_every_s": 0}, "nodes": {
        "src": {"class": SRC, "params": {"n": 300, "fps": 1000}},
        "a": {"class": AFF, "inputs": ["src"]},
        "out": {"class": SINK, "inputs": ["a"], "params": {"path": str(tmp_path / "out.jsonl")}}}})
    r = run_graph(g, mode="processes", fast=False)
    got = [d["frame"] for d in lines(tmp_path / "out.jsonl")]
    assert r.exit_code == EXIT_OK and got[0] < 30, (got[:5], r.table())


def test_setup_failure_names_the_node(tmp_path):
    g = replay_graph(tmp_path)
    g.nodes["out2"].params["path"] = str(tmp_path / "no" / "such" / "dir.jsonl")
    with pytest.raises(NodeFailed, match="node 'out2' failed to start: FileNotFoundError"):
        run_graph(g, mode="processes", fast=True)


@pytest.mark.parametrize("sleep_s", [0.0, 0.002])
def test_node_exception_restarts_thread_and_loss_is_counted(tmp_path, sleep_s):
    """sleep_s: a slow source, so the node's outputs before frame 30 reach the sink before it
    crashes, and the restarted node's re-computed copies of them arrive as duplicates first
    (the skipped frame must still be counted once, by the node that skipped it)."""
    g = from_dict({"nodes": {
        "src": {"class": SRC, "params": {"n": 200, "sleep_s": sleep_s}},
        "c": {"class": CRASH, "inputs": ["src"], "params": {"at": 30}},
        "out": {"class": SINK, "inputs": ["c"], "params": {"path": str(tmp_path / "o.jsonl")}}}})
    r = run_graph(g, mode="threads", fast=True)
    got = [d["frame"] for d in lines(tmp_path / "o.jsonl")]
    # the first restart retries frame 30 (it is re-sent); raising on it again, the node skips it
    assert r.exit_code == EXIT_LOST and r.nodes["c"]["restarts"] == 2
    assert 30 not in got and got == sorted(got)
    # counted once: by c, or (when c had sent nothing since its restart) by out at the gap
    assert len(got) + r.total("lost") == 200 and r.total("lost") == 1, r.table()
    assert sum("boom at 30" in e for e in r.events) == 2


def test_node_crashing_every_time_fails_the_run_after_max_restarts(tmp_path):
    g = from_dict({"runtime": {"max_restarts": 2}, "nodes": {
        "src": {"class": SRC, "params": {"n": 400, "sleep_s": 0.005}},
        "c": {"class": CRASH, "inputs": ["src"], "params": {"always": True}},
        "out": {"class": SINK, "inputs": ["c"], "params": {"path": str(tmp_path / "o.jsonl")}}}})
    with pytest.raises(NodeFailed, match=r"node 'c' crashed 3 times, giving up \(last: RuntimeError: boom at \d+\)"):
        run_graph(g, mode="threads", fast=True)


def test_live_kill_mid_stream_recovers(tmp_path):
    g = from_dict({"runtime": {"stats_every_s": 0}, "nodes": {
        "src": {"class": SRC, "params": {"n": 200, "fps": 200}},
        "a": {"class": AFF, "inputs": ["src"], "params": {"kill_at": 50, "once_file": str(tmp_path / "once")}},
        "out": {"class": SINK, "inputs": ["a"], "params": {"path": str(tmp_path / "o.jsonl")}}}})
    r = run_graph(g, mode="processes", fast=False)
    got = [d["frame"] for d in lines(tmp_path / "o.jsonl")]
    assert r.exit_code == EXIT_LOST and r.nodes["a"]["restarts"] == 1
    assert got == sorted(set(got)) and got[-1] == 199 and 50 not in got
    accounted = len(got) + r.nodes["out"]["lost"] + sum(r.nodes[n]["drops"] for n in ("src", "a", "out"))
    assert accounted >= 200 - 1           # the crashed incarnation's own skipped frames died with its stats


def test_worker_side_never_imports_the_supervisor():
    """runtime.py (worker) and supervisor.py do not import each other both ways: no cycle."""
    import ast

    from planted.stream.paths import REPO

    def imports(name):
        tree = ast.parse((REPO / "stream" / f"{name}.py").read_text())
        return {(n.module or "").lstrip(".").rpartition(".")[2] for n in ast.walk(tree)
                if isinstance(n, ast.ImportFrom)}
    assert "supervisor" not in imports("runtime") and "runner" not in imports("runtime")
    assert "runner" not in imports("supervisor") and "runner" not in imports("direct")


def test_deliver_records_last_in_only_after_process_returned():
    """The one delivery function (direct and process modes): a node that raised on a frame
    has not taken it, so its restart counts it as lost."""
    from planted.stream.host import deliver
    from planted.stream.messages import Frame
    from planted.stream.stats import NodeStats

    class Boom:
        def process(self, f):
            if f.frame == 1:
                raise RuntimeError("boom")
            return [f]

    stats = NodeStats("n")
    assert len(deliver(Boom(), stats, "src", Frame(frame=0, t_ns=0), 0)) == 1
    assert stats.last_in == {"src": 0}
    with pytest.raises(RuntimeError):
        deliver(Boom(), stats, "src", Frame(frame=1, t_ns=1), 1)
    assert stats.last_in == {"src": 0}


def test_slow_sink_keeps_its_heartbeat_through_a_batch(tmp_path):
    """Fast flow hands a node up to MAX_BATCH frames in one message; a slow process() (a
    lossless video sink on a loaded box) must still heartbeat between them, or the supervisor
    kills it as hung (the sports2d demo exited 4 that way)."""
    # a full batch takes 64 x 40 ms = 2.6 s, twice the timeout; the timeout itself leaves a
    # loaded box 1 s of slack over the 0.2 s heartbeat (0.6 s failed once under load 8)
    g = replay_graph(tmp_path, n=80, sink_params={"delay_s": 0.04}, runtime={"heartbeat_timeout_s": 1.2})
    r = run_graph(g, mode="processes", fast=True)
    assert r.exit_code == EXIT_OK and r.nodes["out1"]["restarts"] == 0, r.table()
    assert len(lines(tmp_path / "out1.jsonl")) == 80


def test_a_stall_names_each_waiting_node_with_its_counts(tmp_path, monkeypatch):
    """Fast flow: nothing moving for STALL_S fails the run with one line that says, per
    unfinished node, its state and counts (a stall on CI must be diagnosable from the log)."""
    import planted.stream.supervisor as sup
    monkeypatch.setattr(sup, "STALL_S", 0.5)
    g = from_dict({"nodes": {
        "src": {"class": SRC, "params": {"n": 2, "sleep_s": 1.5}},
        "out": {"class": SINK, "inputs": ["src"], "params": {"path": str(tmp_path / "o.jsonl")}}}})
    with pytest.raises(NodeFailed, match=r"no frame moved .* not finished: src \(running, epoch 0, "
                                         r"restarts 0, in 0 out 0 .*; out \(running, .*in 0 out 0"):
        run_graph(g, mode="threads", fast=True)


def test_a_start_read_by_the_heartbeat_tick_still_starts_the_node():
    """The node's heartbeat tick drains the control link; a START it read while the node
    waited for it must still start the node (it was dropped: the node heartbeat on, never
    started, and a CI run stalled with its inbox full)."""
    import threading
    import zmq
    from planted.stream import control as C
    from planted.stream.graphs import NodeSpec
    from planted.stream.runtime import NodeRunner, Plan
    ctx = zmq.Context()
    router = ctx.socket(zmq.ROUTER)
    router.bind("inproc://start-race-ctl")
    spec = NodeSpec("out", SINK, {"path": "unused"}, ["src"])
    runner = NodeRunner(Plan(spec=spec.to_dict(), inbox=None, consumers=[], ctl="inproc://start-race-ctl",
                             fast=True, hwm=10), ctx)
    runner.ctl = ctx.socket(zmq.DEALER)
    runner.ctl.identity = C.identity("out", 0)
    runner.ctl.connect("inproc://start-race-ctl")
    try:
        runner.send_ctl(C.HELLO, pid=0)
        ident, _ = router.recv_multipart()
        router.send_multipart([ident, C.pack(C.START)])
        assert runner.ctl.poll(2000, zmq.POLLIN)
        runner.tick(force=True)                      # the heartbeat reads the START first
        started = threading.Event()
        t = threading.Thread(target=lambda: (runner.wait_for(C.START), started.set()), daemon=True)
        t.start()
        assert started.wait(2.0), "the START read by the tick was lost"
    finally:
        if not started.is_set():                      # release the waiting thread
            router.send_multipart([ident, C.pack(C.STOP)])
            t.join(2.0)
        runner.ctl.close(0)
        router.close(0)
        ctx.term()
