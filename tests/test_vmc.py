"""VMC feed: real UDP on loopback to python-osc's server, to liblo's oscdump (an independent
OSC implementation) and to our own decoder; T-pose and a recorded mocap clip round-trip."""
from __future__ import annotations

import gzip
import os
import shutil
import socket
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from planted.kinematics import quat, skeleton as sk
from planted.nodes.vmc import (BONES, MAX_DATAGRAM_BYTES, OscError, VmcDecoder, VmcSink, frame_messages,
                       from_unity_quat, pack_bundles, parse_osc, to_unity_pos, to_unity_quat)
from tests.conftest import requires
from tests.testpose import pose_frame, tpose_frame, walk_frames
from planted.stream.errors import ConfigError
from planted.stream.layout import BODY_25, INDEX
from planted.stream.messages import Frame

REPO = Path(__file__).resolve().parents[1]
BANDAI = REPO / ".." / "shared" / "data" / "mocap" / "bandai"
# Unity's HumanBodyBones names (the body part of the enum).
HUMAN_BODY_BONES = {
    "Hips", "LeftUpperLeg", "RightUpperLeg", "LeftLowerLeg", "RightLowerLeg", "LeftFoot", "RightFoot",
    "Spine", "Chest", "UpperChest", "Neck", "Head", "LeftShoulder", "RightShoulder", "LeftUpperArm",
    "RightUpperArm", "LeftLowerArm", "RightLowerArm", "LeftHand", "RightHand", "LeftToes", "RightToes",
    "LeftEye", "RightEye", "Jaw"}
# Single-child BODY_25 joints: IK points them exactly, so the rotation alone gives the bone.
LIMBS = {"LeftUpperArm": ("LShoulder", "LElbow"), "LeftLowerArm": ("LElbow", "LWrist"),
         "RightUpperArm": ("RShoulder", "RElbow"), "RightLowerArm": ("RElbow", "RWrist"),
         "LeftUpperLeg": ("LHip", "LKnee"), "LeftLowerLeg": ("LKnee", "LAnkle"),
         "RightUpperLeg": ("RHip", "RKnee"), "RightLowerLeg": ("RKnee", "RAnkle")}


class UdpReceiver:
    """A plain UDP socket on 127.0.0.1 with a random port, drained by a thread while the
    sender runs (a burst would overflow the kernel buffer otherwise, as UDP does)."""

    def __init__(self):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)   # capped by rmem_max
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.2)
        self.port = self.sock.getsockname()[1]
        self.got: list[bytes] = []
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._drain, daemon=True)
        self._t.start()

    def _drain(self):
        while not self._stop.is_set():
            try:
                self.got.append(self.sock.recv(65535))
            except (socket.timeout, OSError):
                continue

    def frames(self, n: int, timeout_s: float = 3.0) -> tuple[list, list[int]]:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            dec, out = VmcDecoder(), []
            for d in list(self.got):
                out += dec.feed(d)
            if len(out) >= n:
                return out, [len(d) for d in self.got]
            time.sleep(0.01)
        raise TimeoutError(f"{len(out)} of {n} VMC frames arrived in {timeout_s} s")

    def close(self):
        self._stop.set()
        self._t.join(2)
        self.sock.close()


def _send(frames, port, **kw) -> VmcSink:
    sink = VmcSink("127.0.0.1", port, **kw)
    sink.setup()
    for f in frames:
        sink.write(f)
    sink.teardown()
    return sink


def recorded_clip(n: int = 60) -> list[Frame]:
    from planted.kinematics import bvh
    from planted.offline import mocap
    path = sorted((BANDAI).rglob("*_walk_normal_001.bvh.gz"))[0]
    m = bvh.read_bvh(path)
    pos = mocap.body25_world(m)[:n]
    return [Frame(frame=i, t_ns=int(i * m.frame_time_s * 1e9), source=f"bvh:{path.name}",
                  arrays={"joints": pos[i].astype(np.float32)}, meta={"joint_names": list(BODY_25)})
            for i in range(len(pos))]


def test_unity_conversion_is_the_x_mirror():
    rng = np.random.default_rng(0)
    q = quat.normalize(rng.normal(size=(50, 4)))
    m = np.diag([-1.0, 1.0, 1.0])
    qu = to_unity_quat(q)                                        # x, y, z, w
    ru = quat.to_matrix(np.c_[qu[:, 3], qu[:, :3]])
    assert np.allclose(ru, m @ quat.to_matrix(q) @ m)            # R_unity = M R M
    assert np.allclose(from_unity_quat(qu), q)
    v = rng.normal(size=(50, 3))
    assert np.allclose(quat.rotate(np.c_[qu[:, 3], qu[:, :3]], to_unity_pos(v)),
                       to_unity_pos(quat.rotate(q, v)))


def test_tpose_sends_identity_rotations_and_hip_height():
    rx = UdpReceiver()
    try:
        _send([tpose_frame()], rx.port)
        (vf,), sizes = rx.frames(1)
    finally:
        rx.close()
    assert set(vf.bones) == set(BONES) and set(vf.bones) <= HUMAN_BODY_BONES
    assert vf.ok == 1 and vf.t_s == 0.0
    for name, (p, q) in vf.bones.items():
        assert np.allclose(q, [0, 0, 0, 1], atol=1e-6), name
    hip_y = tpose_frame()["joints"][INDEX["MidHip"], 1]
    assert vf.bones["Hips"][0] == pytest.approx([0.0, hip_y, 0.0], abs=1e-6)
    # The left upper arm starts at +X in planted = -X in Unity.
    assert vf.bones["LeftUpperArm"][0][0] < 0
    assert max(sizes) <= MAX_DATAGRAM_BYTES and len(sizes) >= 2   # split: 21 bones > 1472 B


def test_bent_torso_sends_spine_and_chest_rotations():
    """A torso bent sideways at the Spine and forwards at the Chest: VMC Spine and Chest carry
    those rotations (identity before the body model had torso joints), from the frame's
    rotations and from IK of its joints alike; the neck above them stays straight."""
    lrot = quat.identity((sk.J,))
    lrot[sk.SPINE] = quat.from_axis_angle(np.array([0.0, 0.0, 1.0]), 0.25)
    lrot[sk.CHEST] = quat.from_axis_angle(np.array([1.0, 0.0, 0.0]), 0.3)
    with_rot = pose_frame(lrot, np.zeros(3))
    joints_only = pose_frame(lrot, np.zeros(3))
    del joints_only.arrays["rotations"]
    rx = UdpReceiver()
    try:
        _send([with_rot, joints_only], rx.port)
        got, _ = rx.frames(2)
    finally:
        rx.close()
    for k, vf in enumerate(got):
        q = {name: np.asarray(vf.bones[name][1]) for name in ("Spine", "Chest")}
        assert all(abs(v[3]) < 0.995 for v in q.values())                  # not identity
        if k == 0:                                                          # the frame's own rotations
            for name, j in (("Spine", sk.SPINE), ("Chest", sk.CHEST)):
                assert abs(abs(q[name] @ to_unity_quat(lrot[j])) - 1) < 1e-6, name
        # Either way the two carry the whole bend (IK shares the twist between them).
        both = quat.mul(from_unity_quat(q["Spine"]), from_unity_quat(q["Chest"]))
        assert abs(abs(both @ quat.mul(lrot[sk.SPINE], lrot[sk.CHEST])) - 1) < 1e-6
        assert np.allclose(vf.bones["Neck"][1], [0, 0, 0, 1], atol=1e-5)


@requires(BANDAI)
def test_recorded_clip_round_trips_through_decoder():
    clip = recorded_clip(60)
    rx = UdpReceiver()
    try:
        sink = _send(clip, rx.port, max_datagram_bytes=8192)
        got, sizes = rx.frames(len(clip))
    finally:
        rx.close()
    assert sink.counters["frames"] == 60 and len(sizes) == 60     # one datagram per frame here
    for f, vf in zip(clip, got):
        assert vf.t_s == pytest.approx(f.t_ns * 1e-9, abs=1e-6)
        j = sk.complete_torso(f["joints"].astype(float))         # BODY_25 only: a straight torso
        world = vf.world()
        for name, (parent, at, _) in BONES.items():
            if not at.startswith("mid:"):
                assert np.abs(world[name][0] - j[sk.INDEX[at]]).max() < 1e-5, (f.frame, name)
        for name, (a, b) in LIMBS.items():                       # the rotation alone places the limb
            d = j[INDEX[b]] - j[INDEX[a]]
            rest = sk.REST_DIRS[INDEX[b]]
            r = quat.rotate(world[name][1], rest)
            assert np.degrees(np.arccos(np.clip(r @ d / np.linalg.norm(d), -1, 1))) < 0.05, (f.frame, name)
        for _, q in vf.bones.values():
            assert abs(np.linalg.norm(q) - 1) < 1e-5


def test_python_osc_server_receives_every_frame():
    from pythonosc.dispatcher import Dispatcher
    from pythonosc.osc_server import ThreadingOSCUDPServer
    got = []
    disp = Dispatcher()
    disp.set_default_handler(lambda addr, *args: got.append((addr, args)))
    server = ThreadingOSCUDPServer(("127.0.0.1", 0), disp)
    t = threading.Thread(target=server.serve_forever, kwargs={"poll_interval": 0.05}, daemon=True)
    t.start()
    try:
        frames = walk_frames(10)
        _send(frames, server.server_address[1])
        deadline = time.monotonic() + 3
        while sum(a == "/VMC/Ext/T" for a, _ in got) < 10 and time.monotonic() < deadline:
            time.sleep(0.01)
    finally:
        server.shutdown()
        server.server_close()
    addrs = [a for a, _ in got]
    assert addrs.count("/VMC/Ext/T") == 10 and addrs.count("/VMC/Ext/OK") == 10
    assert addrs.count("/VMC/Ext/Root/Pos") == 10
    bones = [args for a, args in got if a == "/VMC/Ext/Bone/Pos"]
    assert len(bones) == 10 * len(BONES)
    assert {b[0] for b in bones} == set(BONES)
    q = np.array([b[4:8] for b in bones])
    assert np.allclose(np.linalg.norm(q, axis=1), 1, atol=1e-5)
    assert all(len(b) == 8 and isinstance(b[0], str) for b in bones)
    oks = [args for a, args in got if a == "/VMC/Ext/OK"]
    assert all(o == (1, 3, 0, 1) for o in oks)          # V2.7: loaded, calibrated, normal, tracking OK


OSCDUMP_SENDER = textwrap.dedent("""
    import subprocess, sys, time
    subprocess.run(["ip", "link", "set", "lo", "up"], check=False)
    port = int(sys.argv[1])
    dump = subprocess.Popen(["oscdump", "-L", str(port)], stdout=subprocess.PIPE, text=True)
    time.sleep(0.4)
    from tests.testpose import pose_frame, tpose_frame, walk_frames
    from planted.nodes.vmc import VmcSink
    sink = VmcSink("127.0.0.1", port)
    sink.setup()
    for f in [tpose_frame()] + walk_frames(5):
        sink.write(f)
    sink.teardown()
    time.sleep(0.4)
    dump.terminate()
    sys.stdout.write(dump.communicate(timeout=5)[0])
""")


@pytest.mark.skipif(shutil.which("oscdump") is None, reason="oscdump absent (apt-get install liblo-tools; .ci/run does)")
def test_oscdump_peer_parses_our_bundles(tmp_path):
    # oscdump listens on all interfaces; run it and the sender in a private network
    # namespace (loopback only) when we may (root), so nothing is exposed.
    script = tmp_path / "send.py"
    script.write_text(OSCDUMP_SENDER)
    probe = subprocess.run(["unshare", "-n", "true"], capture_output=True) if shutil.which("unshare") else None
    prefix = ["unshare", "-n"] if probe is not None and probe.returncode == 0 else []
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    env = dict(os.environ, PYTHONPATH=str(REPO))
    out = subprocess.run(prefix + [sys.executable, str(script), str(port)], capture_output=True,
                         text=True, timeout=30, env=env, cwd=REPO).stdout
    lines = [ln.split(None, 1)[1] for ln in out.splitlines() if " /VMC/" in ln]
    bones = [ln for ln in lines if ln.startswith("/VMC/Ext/Bone/Pos ")]
    assert sum(ln.startswith("/VMC/Ext/T f ") for ln in lines) == 6
    assert sum(ln == "/VMC/Ext/OK iiii 1 3 0 1" for ln in lines) == 6
    assert sum(ln.startswith("/VMC/Ext/Root/Pos sfffffff \"root\"") for ln in lines) == 6
    assert len(bones) == 6 * len(BONES)
    names = set()
    for ln in bones:
        parts = ln.split()
        assert parts[1] == "sfffffff"
        names.add(parts[2].strip('"'))
        q = np.array(parts[6:10], float)
        assert abs(np.linalg.norm(q) - 1) < 1e-4
    assert names == set(BONES)
    tpose = bones[:len(BONES)]                        # first frame: all identity rotations
    assert all(np.allclose(np.array(ln.split()[6:10], float), [0, 0, 0, 1], atol=1e-5) for ln in tpose)


def test_frame_without_pose_sends_ok_0_and_time():
    msgs = frame_messages(Frame(frame=3, t_ns=1_500_000_000))
    (d,) = pack_bundles(msgs)
    assert parse_osc(d) == [("/VMC/Ext/OK", [0, 3, 0, 0]), ("/VMC/Ext/T", [1.5])]


def test_lost_performer_sends_tracking_status_bad():
    """A frame whose performer is lost (the pose is the window's carried one) still carries
    bones, but VMC V2.7's tracking status says 0; tracked frames say 1; the decoder reads it."""
    frames = walk_frames(3)
    frames[1].meta["tracking"], frames[2].meta["tracking"] = "lost", "reacquired"
    dec = VmcDecoder()
    got = [vf for f in frames for d in pack_bundles(frame_messages(f), 65507) for vf in dec.feed(d)]
    assert [(g.ok, g.tracking) for g in got] == [(1, 1), (1, 0), (1, 1)]
    assert all(len(g.bones) == len(BONES) for g in got)


def test_bundles_split_in_order_under_the_limit():
    msgs = frame_messages(walk_frames(2)[1])
    for limit in (300, 600, 1472, 65507):
        dgrams = pack_bundles(msgs, limit)
        assert all(len(d) <= limit for d in dgrams)
        flat = [a for d in dgrams for a, _ in parse_osc(d)]
        assert flat == [m.address for m in msgs] and flat[-1] == "/VMC/Ext/T"
    with pytest.raises(ValueError, match="exceeds"):
        pack_bundles(msgs, 60)


def test_decoder_rejects_garbage_and_ignores_unknown():
    with pytest.raises(OscError):
        parse_osc(b"#bundle\0" + b"\0" * 8 + b"\x00\x00\x10\x00abc")
    with pytest.raises(OscError):
        parse_osc(b"nope\0\0\0\0")
    from pythonosc.osc_message_builder import OscMessageBuilder
    dec = VmcDecoder()
    assert dec.feed(OscMessageBuilder("/VMC/Ext/Blend/Val").build().dgram) == []
    assert dec.ignored["/VMC/Ext/Blend/Val"] == 1


def test_spec_parsing_and_latency():
    s = VmcSink.from_spec("")
    assert s.addr == ("127.0.0.1", 39539)
    assert VmcSink.from_spec("10.0.0.2:40000").addr == ("10.0.0.2", 40000)
    with pytest.raises(ConfigError, match="vmc:HOST:PORT"):
        VmcSink.from_spec("host:port")
    rx = UdpReceiver()
    try:
        frames = walk_frames(20)
        for f in frames:
            f.stamp("source")
        sink = _send(frames, rx.port)
    finally:
        rx.close()
    lat = sink.latency_ms()
    assert lat["n"] == 20 and 0 < lat["p50"] <= lat["p99"]
    assert sink.counters["e2e_latency_p99_us"] >= sink.counters["e2e_latency_p50_us"] > 0


def test_latency_breakdown_splits_capture_to_datagram_by_hop():
    rx = UdpReceiver()
    try:
        frames = walk_frames(10)
        for f in frames:
            t = time.monotonic_ns()
            f.hops = [("source.capture", t - 14_000_000), ("source", t - 4_000_000), ("recon", t)]
        sink = _send(frames, rx.port, latency_breakdown=True)
        plain = _send(frames[:2], rx.port)
    finally:
        rx.close()
    c = sink.counters
    assert c["lat_source.capture>source_p50_us"] == 10_000 and c["lat_source>recon_p99_us"] == 4_000
    assert 0 < c["lat_recon>vmc_p50_us"] <= c["lat_recon>vmc_p99_us"] < 1_000_000
    # the steps add up to the end-to-end figure (to the us of each step's rounding)
    assert abs(c["lat_source.capture>source_p50_us"] + c["lat_source>recon_p50_us"]
               + c["lat_recon>vmc_p50_us"] - c["e2e_latency_p50_us"]) <= 3 + c["lat_recon>vmc_p99_us"]
    assert not any(k.startswith("lat_") for k in plain.counters)


def test_send_errors_are_counted_not_raised():
    sink = VmcSink("127.0.0.1", 9)
    sink.setup()
    sink.sock.close()                                 # a dead socket: every send fails
    sink.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sink.sock.close()
    sink.write(tpose_frame())
    assert sink.counters["send_errors"] == 1


def test_messages_and_bundles_are_python_osc_bytes():
    """Our encoder gives exactly python-osc's bytes (messages and bundles), without its
    parse-back of every datagram."""
    from pythonosc.osc_bundle_builder import IMMEDIATELY, OscBundleBuilder
    from pythonosc.osc_message_builder import OscMessageBuilder
    frames = walk_frames(3)
    frames[2].meta["tracking"] = "lost"
    for f in frames + [Frame(frame=9, t_ns=7)]:
        msgs = frame_messages(f)
        ref = []
        for m in msgs:
            b = OscMessageBuilder(m.address)
            for a in parse_osc(m.dgram)[0][1]:
                b.add_arg(a, "s" if isinstance(a, str) else ("i" if isinstance(a, int) else "f"))
            ref.append(b.build())
        assert [m.dgram for m in msgs] == [r.dgram for r in ref]
        for limit in (300, 65507):
            want = []
            for group in _groups(ref, limit):
                bb = OscBundleBuilder(IMMEDIATELY)
                for r in group:
                    bb.add_content(r)
                want.append(bb.build().dgram)
            assert pack_bundles(msgs, limit) == want


def _groups(msgs, limit):
    out, cur, size = [], [], 16
    for m in msgs:
        if cur and size + 4 + m.size > limit:
            out.append(cur)
            cur, size = [], 16
        cur.append(m)
        size += 4 + m.size
    return out + [cur]
