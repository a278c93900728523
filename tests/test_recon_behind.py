"""ReconNode's `behind` policy: a late frame (live) gets one solve instead of two, counted."""
from __future__ import annotations

import time

import numpy as np
import pytest

from planted.nodes.recon import ReconNode
from planted.stream.layout import FOOT_POINT_INDEX
from tests.test_recon import _frames, _run, walk  # noqa: F401  (walk: the module's fixture)


def _skate_mm(out) -> float:
    """Mean horizontal step of the foot points the emitted frames hold locked, mm/frame."""
    j = np.array([g["joints"] for g in out], np.float64)
    lock = np.array([g.meta["recon"]["locks"] for g in out])
    planted = (lock[1:] >= 1.0) & (lock[:-1] >= 1.0)
    step = np.linalg.norm(np.diff(j[:, FOOT_POINT_INDEX], axis=0)[..., [0, 2]], axis=-1)
    return 1e3 * float(step[planted].mean())


def test_every_frame_late_gets_one_solve_and_is_counted(walk):
    base = _run(ReconNode(), _frames(*walk))
    node = ReconNode(behind="stage1", behind_ms=0)        # 0: every frame counts as late
    late = _run(node, _frames(*walk))
    assert node.counters["behind"] == len(base) == len(late)
    assert [g.frame for g in late] == [g.frame for g in base]
    assert {g.meta["recon"]["stage"] for g in late[:-1]} == {1}   # (the flushed tail is labelled as emitted)
    assert {g.meta["recon"]["stage"] for g in base} == {1, 2}
    assert _skate_mm(late) > 2 * _skate_mm(base)           # the cost: no foot locks on a late frame


def test_only_live_frames_older_than_behind_ms_are_late(walk):
    frames = list(_frames(*walk))[:10]
    node = ReconNode(behind="stage1", behind_ms=35.0)
    for i, f in enumerate(frames):
        age_ns = 100_000_000 if i % 2 else 1_000_000     # every other frame captured 100 ms ago
        f.hops = [("source.capture", time.monotonic_ns() - age_ns)]
        node.process(f)
    assert node.counters["behind"] == 5
    replay = ReconNode(behind="stage1", behind_ms=0)
    replay.fast = True                                   # a lossless replay (--fast): never late
    out = _run(replay, _frames(*walk))
    assert replay.counters["behind"] == 0
    ref = _run(ReconNode(), _frames(*walk))
    assert all(np.array_equal(a["joints"], b["joints"]) for a, b in zip(out, ref))


def test_behind_is_checked():
    with pytest.raises(ValueError, match="behind must be"):
        ReconNode(behind="sometimes")


def test_the_runtime_tells_a_stage_the_run_is_a_replay():
    from planted.stream.graphs import standard_graph
    from planted.stream.options import RunOptions
    g = standard_graph("jsonl:x.jsonl", ["jsonl:y.jsonl"], {"recon": {"behind": "stage1"}})
    assert g.nodes["recon"].build(RunOptions(fast=True)).fast
    assert not g.nodes["recon"].build(RunOptions(fast=False)).fast
