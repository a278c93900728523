"""A sink restarted by the supervisor never destroys what it wrote before the crash.

Real processes: the sink process kills itself (SIGKILL) mid-replay, half-way through
writing a frame, and the supervisor restarts it. JSONL appends after cutting the torn
line; MCAP goes on in OUT.1.mcap; BVH takes its spool back; video goes on in OUT.1.mp4.
Every frame not counted as lost is in the output, once, in order.
"""
from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from planted.nodes.bvh_sink import SPOOL, BvhSink
from planted.nodes.jsonl_io import JsonlSink, JsonlSource, frame_line
from planted.nodes.mcap_io import McapSink, McapSource
from planted.cli.main import main
from planted.stream.errors import EXIT_LOST, EXIT_OK
from planted.stream.graphs import from_dict
from planted.stream.options import option
from planted.stream.recording import (LINK, ReadReport, continuation_path, frame_to_json, read_recording,
                              recording_parts)
from planted.stream.runner import run_graph
from tests._graph_nodes import CountSource, kill_once
from tests.test_faults import AFF, SRC

N, KILL_AT = 300, 200
HERE = "tests.test_sink_restart"


@dataclasses.dataclass(frozen=True, kw_only=True)
class FailOptions:
    kill_at: int = option(-1, "the frame at which to fail, once")
    once_file: str = option("", "remembers that it failed")


def with_fail_options(sink_class):
    """The sink's typed options plus kill_at and once_file (the graph loader checks them)."""
    return dataclasses.make_dataclass(f"{sink_class.__name__}FailOptions", [],
                                      bases=(sink_class.Options, FailOptions), frozen=True)


class FailOnce:
    """Mixin for a file sink: at frame `kill_at`, the first time only (`once_file` remembers),
    `fail(frame)` runs before the frame is written; subclasses make it die or raise."""

    def __init__(self, path: str, kill_at: int = -1, once_file: str = "", **kw):
        super().__init__(path, **kw)
        self.kill_at, self.once_file = kill_at, once_file

    def write(self, frame):
        if frame.frame == self.kill_at and not Path(self.once_file).exists():
            self.fail(frame)
        super().write(frame)


class TornJsonlSink(FailOnce, JsonlSink):
    """JsonlSink that dies (once) half-way through writing frame `kill_at`."""
    Options = with_fail_options(JsonlSink)

    def fail(self, frame):
        line = frame_line(frame)
        self._fh.write(line[: len(line) // 2])     # a torn line, as a crash mid-write leaves it
        self._fh.flush()
        kill_once(self.once_file)


class TornMcapSink(FailOnce, McapSink):
    """McapSink that dies (once) half-way through writing frame `kill_at`'s chunk."""
    Options = with_fail_options(McapSink)

    def fail(self, frame):
        self.setup()
        f = self._rec._file
        f.write(b"\x06" + (4096).to_bytes(8, "little") + frame_to_json(frame)[:100])   # chunk opcode, cut
        f.flush()
        kill_once(self.once_file)


class RaisingJsonlSink(FailOnce, JsonlSink):
    """JsonlSink whose write() raises (once) at frame `kill_at`: a sink bug, teardown runs."""
    Options = with_fail_options(JsonlSink)

    def fail(self, frame):
        Path(self.once_file).write_text("raised")
        raise RuntimeError(f"boom at {frame.frame}")


def graph(tmp: Path, sink_class: str, out: Path, **sink_params):
    return from_dict({"runtime": {}, "nodes": {
        "src": {"class": SRC, "params": {"n": N, "sleep_s": 0.001}},
        "a": {"class": AFF, "inputs": ["src"]},
        "out": {"class": sink_class, "inputs": ["a"], "params": {"path": str(out), **sink_params}}}})


def check_no_silent_loss(got: list[int], r, why: str = "killed by SIGKILL") -> None:
    """Nothing lost at all: the producer re-sends what the sink had not finished (the torn
    frame too), and the restarted sink skips what its file already holds."""
    assert r.nodes["out"]["restarts"] == 1 and why in r.events[0], r.table()
    assert r.exit_code == EXIT_OK and r.total("lost") == 0, r.table()
    assert got == list(range(N))                                    # every frame once, in order


def test_killed_jsonl_sink_appends_after_cutting_the_torn_line(tmp_path, capfd):
    ref = tmp_path / "ref.jsonl"
    assert run_graph(graph(tmp_path, "planted.nodes.jsonl_io:JsonlSink", ref), mode="direct").exit_code == EXIT_OK
    out = tmp_path / "out.jsonl"
    r = run_graph(graph(tmp_path, f"{HERE}:TornJsonlSink", out, kill_at=KILL_AT,
                        once_file=str(tmp_path / "once")), mode="processes", fast=True)
    assert (tmp_path / "once").exists()
    err = capfd.readouterr().err
    assert "jsonl: restart 1: appending to" in err and "(cut a half-written last line of" in err
    src = JsonlSource(str(out), fast=True)
    got = [f.frame for f in src.frames()]
    assert src.counters["rejected"] == 0                            # no torn line, no second header
    check_no_silent_loss(got, r)
    lines, want = out.read_text().splitlines(), ref.read_text().splitlines()
    assert lines[0] == want[0] and sum('"format"' in ln for ln in lines) == 1
    assert lines == want                                            # the same bytes as a clean run


@pytest.mark.parametrize("mode", ["threads", "processes"])
def test_sink_that_raises_is_restarted_and_the_frame_counted(tmp_path, mode):
    out = tmp_path / "out.jsonl"
    r = run_graph(graph(tmp_path, f"{HERE}:RaisingJsonlSink", out, kill_at=KILL_AT,
                        once_file=str(tmp_path / "once")), mode=mode, fast=True)
    src = JsonlSource(str(out), fast=True)
    got = [f.frame for f in src.frames()]
    assert src.counters["rejected"] == 0
    check_no_silent_loss(got, r, f"boom at {KILL_AT}")


def test_killed_mcap_sink_goes_on_in_a_numbered_file(tmp_path, capfd):
    out = tmp_path / "rec.mcap"
    r = run_graph(graph(tmp_path, f"{HERE}:TornMcapSink", out, kill_at=KILL_AT,
                        once_file=str(tmp_path / "once")), mode="processes", fast=True)
    part1 = tmp_path / "rec.1.mcap"
    assert "cannot be appended to" in capfd.readouterr().err and part1.is_file()
    assert recording_parts(out) == ([out, part1], [])
    rep = ReadReport(str(out))                                      # the crashed part alone: a chunk a frame,
    assert [f.frame for _, f in read_recording(out, rep)] == list(range(KILL_AT))   # all it took is there
    assert "cut short" in rep.stopped
    src = McapSource(str(out), fast=True)
    got = [f.frame for f in src.frames()]
    assert src.counters["rejected"] == 0 and src.reports[0].stopped and not src.reports[1].stopped
    check_no_silent_loss(got, r)
    assert [f.frame for f in McapSource(str(part1), fast=True).frames()] == [i for i in got if i >= KILL_AT]
    assert main(["info", str(out)]) == EXIT_OK
    text = capfd.readouterr().out
    assert "the recorder was restarted" in text and f"part 1: {part1}" in text


def fed(sink, frames):
    """The sink set up and given these frames (no teardown: as a killed run leaves it)."""
    sink.setup()
    for f in frames:
        sink.write(f)
    return sink


def frames(n: int, start: int = 0):
    return [f for f in CountSource(n=start + n).frames()][start:]


def test_jsonl_restart_keeps_what_is_there(tmp_path, caplog):
    path = tmp_path / "a.jsonl"
    s = fed(JsonlSink(str(path)), frames(5))
    s._fh.write('{"frame": 5, "t": 0.1')                             # killed mid-line: no teardown
    s._fh.flush()
    s2 = JsonlSink(str(path))
    s2.restart_count = 1
    s2.setup()
    for f in frames(5, 6):
        s2.write(f)
    s2.teardown()
    assert "cut a half-written last line of 21 bytes" in caplog.text
    src = JsonlSource(str(path), fast=True)
    assert [f.frame for f in src.frames()] == [0, 1, 2, 3, 4, 6, 7, 8, 9, 10]
    assert src.counters["rejected"] == 0
    # killed before even the header was out: the restarted sink writes one
    empty = tmp_path / "b.jsonl"
    empty.write_bytes(b'{"format": "planted-fr')
    s3 = JsonlSink(str(empty))
    s3.restart_count = 2
    s3.setup()
    for f in frames(3):
        s3.write(f)
    s3.teardown()
    src = JsonlSource(str(empty), fast=True)
    assert [f.frame for f in src.frames()] == [0, 1, 2] and src.counters["rejected"] == 0
    # a fresh run (no restart) still starts the file anew
    s4 = JsonlSink(str(path))
    s4.setup()
    s4.teardown()
    assert len(path.read_text().splitlines()) == 1


def _record(path: Path, fr, restart: int = 0) -> None:
    s = McapSink(str(path))
    s.restart_count = restart
    s.setup()
    for f in fr:
        s.write(f)
    s.teardown()


def test_mcap_continuations_chain_in_order_and_skip_strangers(tmp_path, caplog):
    path = tmp_path / "take.mcap"
    _record(tmp_path / "take.1.mcap", frames(4, 100))                # another take's file, same name
    _record(path, frames(10))
    _record(path, frames(10, 10), restart=1)
    _record(path, frames(10, 20), restart=2)
    parts, notes = recording_parts(path)
    assert parts == [path, tmp_path / "take.2.mcap", tmp_path / "take.3.mcap"]
    assert len(notes) == 1 and "take.1.mcap is not a continuation of take.mcap" in notes[0]
    assert (tmp_path / "take.1.mcap").is_file()                       # never overwritten
    assert "recording on in" in caplog.text
    assert [f.frame for f in McapSource(str(path), fast=True).frames()] == list(range(30))
    assert [f.frame for f in McapSource(str(tmp_path / "take.1.mcap"), fast=True).frames()] == \
        list(range(100, 104))
    # a part whose predecessor changed since (re-recorded) is not chained
    _record(path, frames(3))
    assert recording_parts(path)[0] == [path]


def test_continuation_names():
    assert continuation_path("out/take.mcap", 2) == Path("out/take.2.mcap")
    assert continuation_path("a.b.bvh.gz", 1) == Path("a.b.1.bvh.gz")
    assert continuation_path("clip.mp4", 3) == Path("clip.3.mp4")
    assert LINK == "planted.continues"


def _bvh_frames(n: int, start: int = 0):
    from tests.testpose import walk_frames
    return walk_frames(start + n, fps=30, speed_mps=0.8)[start:]


def test_bvh_restart_after_a_kill_takes_its_spool_back(tmp_path, caplog):
    from planted.kinematics import bvh as pbvh
    whole = tmp_path / "whole.bvh"
    ref = fed(BvhSink(str(whole)), _bvh_frames(40))
    ref.flush(), ref.teardown()
    path = tmp_path / "walk.bvh"
    s = fed(BvhSink(str(path)), _bvh_frames(25))
    s._spool.write(b"\x01" * (SPOOL.itemsize // 2))                  # killed mid-record, no teardown
    assert not path.exists()
    s2 = BvhSink(str(path))
    s2.restart_count = 1
    s2.setup()
    assert "took back 25 frames" in caplog.text
    for f in _bvh_frames(15, 25):
        s2.write(f)
    s2.flush(), s2.teardown()
    assert not s2.spool_path.exists()
    a, b = pbvh.read_bvh(path), pbvh.read_bvh(whole)
    assert a.n_frames == 40
    assert np.abs(a.fk()[1] - b.fk()[1]).max() < 1e-6                # the same take as a clean run


def test_bvh_restart_after_a_saved_crash_goes_to_a_numbered_file(tmp_path, caplog):
    from planted.kinematics import bvh as pbvh
    path = tmp_path / "walk.bvh"
    s = fed(BvhSink(str(path)), _bvh_frames(20))
    s.teardown()                                  # an exception: teardown saved what arrived
    s2 = BvhSink(str(path))
    s2.restart_count = 1
    s2.setup()
    for f in _bvh_frames(10, 20):
        s2.write(f)
    s2.flush(), s2.teardown()
    assert "the rest goes to" in caplog.text
    assert pbvh.read_bvh(path).n_frames == 20 and pbvh.read_bvh(tmp_path / "walk.1.bvh").n_frames == 10


def test_video_restart_goes_to_a_numbered_file(tmp_path, caplog):
    cv2 = pytest.importorskip("cv2")
    from planted.render.sinks import VideoSink
    from tests.testpose import walk_frames
    out = tmp_path / "v.mp4"
    counts = []
    for restart, fr in ((0, walk_frames(8)), (1, walk_frames(5))):
        sink = VideoSink(str(out), fps=30, width=160, height=90, lossless=True)
        sink.restart_count = restart
        sink.setup()
        for f in fr:
            sink.write(f)
        sink.flush(), sink.teardown()
    assert "the rest goes to" in caplog.text
    for p in (out, tmp_path / "v.1.mp4"):
        cap = cv2.VideoCapture(str(p))
        n = 0
        while cap.read()[0]:
            n += 1
        counts.append(n)
    assert counts == [8, 5]
