"""Clean exits after any signal sequence: two Ctrl-C 50 ms apart leave no ipc files and no
orphans; kill -9 of the parent takes its nodes down (PDEATHSIG) and the next run removes
the ipc folder it left; the BVH spool of a killed run becomes a BVH with one command; the
BVH sink holds nothing in memory but its spool."""
import os
import signal
import time
from pathlib import Path


from planted.cli.main import main
from planted.kinematics import bvh as pbvh
from planted.nodes.bvh_sink import SPOOL, BvhSink
from planted.stream.errors import EXIT_INTERRUPTED
from planted.stream.supervisor import reap_stale
from tests.test_faults import frames_in, planted, write_chain
from tests.test_sink_restart import _bvh_frames, fed


def _started(tmp_path, sink_delay_s: float = 0.0):
    out = tmp_path / "out.jsonl"
    g = write_chain(tmp_path, 'flow = "live"\nstats_every_s = 0', "n = -1, fps = 100", out)
    if sink_delay_s:           # a sink slow to finish its frame: the stop takes that long
        g.write_text(g.read_text().replace("params = { path", f"params = {{ delay_s = {sink_delay_s}, path"))
    p = planted("-v", "run", str(g))
    end = time.monotonic() + 30
    while not (out.exists() and len(out.read_text().splitlines()) >= 5):
        assert p.poll() is None and time.monotonic() < end, "graph did not start"
        time.sleep(0.05)
    return p, out


def _pids_and_tmp(err: str):
    pids = [int(ln.split("pid ")[1].split()[0]) for ln in err.splitlines() if ": pid " in ln]
    tmp = [ln.split(" tmp ")[1].strip() for ln in err.splitlines() if " tmp " in ln]
    return pids, tmp


def _gone(pid: int, timeout_s: float = 5.0) -> bool:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        try:
            stat = Path(f"/proc/{pid}/stat").read_text()
        except FileNotFoundError:
            return True
        if stat.split(") ")[1].startswith("Z"):    # a zombie: dead, not yet reaped by its parent
            return True
        time.sleep(0.05)
    return False


def test_two_sigints_50_ms_apart_leave_nothing_behind(tmp_path):
    # the second lands while the supervisor is still stopping its nodes
    p, out = _started(tmp_path, sink_delay_s=0.4)
    try:
        p.send_signal(signal.SIGINT)
        time.sleep(0.05)
        p.send_signal(signal.SIGINT)
        _, err = p.communicate(timeout=20)
    finally:
        if p.poll() is None:
            p.kill()
    assert p.returncode == EXIT_INTERRUPTED, err
    pids, tmp = _pids_and_tmp(err)
    assert len(pids) == 3 and len(tmp) == 1
    assert all(_gone(pid) for pid in pids)
    assert not Path(tmp[0]).exists(), "ipc files left behind"
    assert "Traceback" not in err and frames_in(out)


def test_sigkill_of_the_parent_kills_the_nodes_and_the_next_run_cleans_up(tmp_path):
    p, out = _started(tmp_path)
    time.sleep(0.5)                                  # the debug lines (pids, tmp) are out
    p.kill()
    _, err = p.communicate(timeout=20)
    pids, tmp = _pids_and_tmp(err)
    assert len(pids) == 3 and len(tmp) == 1
    assert all(_gone(pid) for pid in pids), "a node outlived its killed supervisor"
    assert Path(tmp[0]).exists()                     # nothing could clean up after kill -9 ...
    assert tmp[0] in reap_stale([str(Path(tmp[0]).parent)])     # ... the next run's start does
    assert not Path(tmp[0]).exists()


def test_reap_leaves_live_runs_and_other_names_alone(tmp_path):
    mine = tmp_path / f"planted-{os.getpid()}-abc"
    live = tmp_path / f"planted-{os.getppid()}-abc"
    other = tmp_path / "planted-notapid-abc"
    for d in (mine, live, other):
        d.mkdir()
    assert reap_stale([str(tmp_path)]) == []
    assert mine.exists() and live.exists() and other.exists()


def test_bvh_of_a_killed_run_is_recovered_from_its_spool(tmp_path, capsys):
    path = tmp_path / "walk.bvh"
    s = fed(BvhSink(str(path)), _bvh_frames(30))
    s._spool.write(b"\x01" * (SPOOL.itemsize // 3))        # killed mid-record; no teardown, no BVH
    assert not path.exists()
    assert main(["recover", str(s.spool_path)]) == 0
    assert "30 frames" in capsys.readouterr().out
    ref = BvhSink(str(tmp_path / "ref.bvh"))                # the same frames, written normally
    ref.setup()
    for f in _bvh_frames(30):
        ref.write(f)
    ref.flush(), ref.teardown()
    a, b = pbvh.read_bvh(path), pbvh.read_bvh(tmp_path / "ref.bvh")
    assert a.n_frames == b.n_frames == 30 and path.read_bytes() == (tmp_path / "ref.bvh").read_bytes()
    assert not s.spool_path.exists()


def test_bvh_sink_keeps_frames_on_disk_not_in_memory(tmp_path):
    s = fed(BvhSink(str(tmp_path / "w.bvh")), _bvh_frames(20))
    assert s.n_spooled == 20 and s.spool_path.stat().st_size == 20 * SPOOL.itemsize
    assert not any(isinstance(v, list) and v for v in vars(s).values())     # no per-frame lists
    s.flush(), s.teardown()
