"""bvh:FILE sink: written BVH reads back through kinematics/bvh and the third-party `bvh`
parser (PyPI, MIT) within 1 mm of the frames' joints."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from planted.kinematics import bvh as pbvh, quat, skeleton as sk
from planted.nodes.bvh_sink import DFS, BvhSink
from tests.testpose import walk_frames
from planted.stream.errors import ConfigError
from planted.stream.layout import BODY_25
from planted.stream.messages import Frame
from tests.conftest import requires

REPO = Path(__file__).resolve().parents[1]
BANDAI = REPO / ".." / "shared" / "data" / "mocap" / "bandai"


def _run(frames, path, **kw) -> BvhSink:
    sink = BvhSink(str(path), **kw)
    sink.setup()
    for f in frames:
        sink.process(f)
    sink.flush()
    sink.teardown()
    return sink


def _joints(frames):
    return np.stack([f["joints"] for f in frames]).astype(float)


def _project_fk(path: Path):
    """Read with the project's loader; FK positions back in skeleton order (sk.NAMES)."""
    m = pbvh.read_bvh(path)
    assert sorted(m.skeleton.names) == sorted(sk.NAMES)
    order = [m.skeleton.names.index(n) for n in sk.NAMES]
    return m, m.fk()[1][:, order]


def test_walk_with_rotations_reads_back_within_1mm(tmp_path):
    frames = walk_frames(45, fps=30, speed_mps=0.8)
    sink = _run(frames, tmp_path / "walk.bvh")
    m, pos = _project_fk(tmp_path / "walk.bvh")
    assert m.n_frames == 45 and m.frame_time_s == pytest.approx(1 / 30, rel=1e-6)
    err = np.linalg.norm(pos - _joints(frames), axis=-1)
    assert err.max() < 1e-3, f"max FK error {err.max() * 1e3:.3f} mm"
    assert sink.counters["frames_written"] == 45 and sink.counters["fk_error_max_um"] < 1000
    # The hierarchy carries the estimated bone lengths.
    lengths = np.linalg.norm(m.skeleton.offsets_m, axis=1)
    want = sk.DEFAULT_LENGTHS_M[[sk.NAMES.index(n) for n in m.skeleton.names]]
    assert lengths[1:] == pytest.approx(want[1:], abs=1e-6)
    # The torso: MidHip -> Spine -> Chest -> Neck, the shoulders on the Chest.
    parent = {n: m.skeleton.names[p] if p >= 0 else None for n, p in zip(m.skeleton.names, m.skeleton.parents)}
    assert [parent[n] for n in ("Spine", "Chest", "Neck", "LShoulder", "RShoulder", "LHip")] == \
        ["MidHip", "Spine", "Chest", "Chest", "Chest", "MidHip"]


@requires(BANDAI)
def test_recorded_joints_without_rotations_via_ik(tmp_path):
    from planted.offline import mocap
    path = sorted(BANDAI.rglob("*_walk_normal_001.bvh.gz"))[0]
    src = pbvh.read_bvh(path)
    # A real clip, made exactly representable: IK then FK with the clip's median lengths.
    raw = sk.complete_torso(mocap.body25_world(src)[:60])
    lengths = np.median(sk.bone_lengths(raw), axis=0)
    lrot, root = sk.ik(raw, lengths)
    pos = sk.fk(lrot, root[:, :3], lengths)
    frames = [Frame(frame=i, t_ns=int(i * src.frame_time_s * 1e9), arrays={"joints": pos[i].astype(np.float32)},
                    meta={"joint_names": list(sk.NAMES)}) for i in range(len(pos))]
    _run(frames, tmp_path / "clip.bvh.gz")
    m, got = _project_fk(tmp_path / "clip.bvh.gz")
    assert np.linalg.norm(got - _joints(frames), axis=-1).max() < 1e-3


def test_body25_only_frames_get_a_straight_torso(tmp_path):
    """Frames with the 25 BODY_25 joints only (recorded before the torso joints): the BVH
    has Spine and Chest on the MidHip-Neck line and reproduces the BODY_25 joints."""
    frames = walk_frames(10)
    for f in frames:
        f.arrays["joints"] = f.arrays["joints"][:25]
        f.meta["joint_names"] = list(BODY_25)
        del f.arrays["rotations"]
    sink = _run(frames, tmp_path / "old.bvh")
    assert sink.counters["frames_written"] == 10 and not sink.counters.get("rejected")
    _, pos = _project_fk(tmp_path / "old.bvh")
    want = _joints(frames)
    assert np.linalg.norm(pos[:, :25] - want, axis=-1).max() < 1e-3
    assert np.abs(pos[:, sk.TORSO] - sk.complete_torso(want)[:, sk.TORSO]).max() < 1e-3


def _growing(frames):
    """Frames whose bone lengths grow 5 % over the clip (like the reconstruction's refinement)."""
    out = []
    for i, f in enumerate(frames):
        lrot = f["rotations"].astype(float)
        lengths = sk.DEFAULT_LENGTHS_M * (1 + 0.05 * i / len(frames))
        pos = sk.fk(lrot, f["joints"][sk.ROOT].astype(float), lengths)
        g = f.copy()
        g.arrays["joints"] = pos.astype(np.float32)
        out.append(g)
    return out


@pytest.mark.parametrize("growing", [False, True])
def test_third_party_parser_agrees(tmp_path, growing):
    bvh_mod = pytest.importorskip("bvh", reason="pip install bvh (in the [test] extras)")
    frames = walk_frames(20, fps=25, speed_mps=0.5)
    if growing:
        frames = _growing(frames)
    out = tmp_path / "walk.bvh"
    _run(frames, out)
    doc = bvh_mod.Bvh(out.read_text())
    assert doc.get_joints_names() == [sk.NAMES[i] for i in DFS]
    assert doc.nframes == 20 and doc.frame_time == pytest.approx(0.04)
    root = "MidHip"
    assert doc.joint_channels(root) == ["Xposition", "Yposition", "Zposition",
                                        "Zrotation", "Xrotation", "Yrotation"]
    assert doc.joint_channels("LKnee") == (["Xposition", "Yposition", "Zposition"] if growing else []) + [
        "Zrotation", "Xrotation", "Yrotation"]
    # FK from the third-party parser's numbers (cm, degrees) reproduces the joints.
    names = doc.get_joints_names()
    parent = {n: doc.joint_parent(n).name if doc.joint_parent(n) else None for n in names}
    pos = np.zeros((20, len(names), 3))
    for f in range(20):
        g = {}
        for k, n in enumerate(names):
            off = np.array(doc.joint_offset(n), float) / 100
            if parent[n] is not None and "Xposition" in doc.joint_channels(n):
                off = np.array(doc.frame_joint_channels(f, n, ["Xposition", "Yposition", "Zposition"])) / 100
            ang = np.radians(doc.frame_joint_channels(f, n, ["Zrotation", "Xrotation", "Yrotation"]))
            q = quat.from_euler(np.array(ang), "ZXY")
            if parent[n] is None:
                p = off + np.array(doc.frame_joint_channels(f, n, ["Xposition", "Yposition", "Zposition"])) / 100
                g[n] = (p, q)
            else:
                pp, pq = g[parent[n]]
                g[n] = (pp + quat.rotate(pq, off), quat.mul(pq, q))
            pos[f, k] = g[n][0]
    want = _joints(frames)[:, [sk.NAMES.index(n) for n in names]]
    assert np.linalg.norm(pos - want, axis=-1).max() < 1e-3


def test_varying_bone_lengths_still_within_1mm(tmp_path):
    frames = _growing(walk_frames(30))
    sink = _run(frames, tmp_path / "grow.bvh")
    assert sink.counters["bone_position_channels"] == 1
    _, pos = _project_fk(tmp_path / "grow.bvh")
    assert np.linalg.norm(pos - _joints(frames), axis=-1).max() < 1e-3
    plain = _run(frames, tmp_path / "plain.bvh", bone_positions="never")
    assert plain.counters["fk_error_max_um"] > 1000      # one fixed hierarchy cannot follow


def test_bad_frames_are_rejected_and_counted(tmp_path):
    frames = walk_frames(5)
    bad = frames[1].copy(frame=99, t_ns=frames[1].t_ns + 1)
    bad.arrays["joints"] = bad.arrays["joints"][:20]                     # not all of BODY_25
    bad.meta["joint_names"] = bad.meta["joint_names"][:20]
    frames.insert(2, bad)
    sink = _run(frames, tmp_path / "x.bvh")
    assert sink.counters["rejected"] == 1 and sink.counters["frames_written"] == 5


def test_frames_before_a_person_is_seen_are_not_bad_input(tmp_path):
    """A video's first frames often have nobody in them: the reconstruction emits them without
    joints; they are counted as no_pose, never rejected (an ordinary video must not exit 3)."""
    frames = [Frame(frame=i, t_ns=i * 33_333_333) for i in range(3)] + walk_frames(5)[3:]
    sink = _run(frames, tmp_path / "x.bvh")
    assert sink.counters["rejected"] == 0 and sink.counters["no_pose"] == 3
    assert sink.counters["frames_written"] == 2


def test_spec_errors(tmp_path):
    with pytest.raises(ConfigError, match="bvh:OUT.bvh"):
        BvhSink.from_spec("")
    with pytest.raises(ConfigError, match=".bvh"):
        BvhSink.from_spec("out.txt")
    with pytest.raises(ConfigError, match="does not exist"):
        BvhSink.from_spec(str(tmp_path / "nope" / "a.bvh")).setup()
