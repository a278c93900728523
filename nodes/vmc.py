"""`vmc:HOST:PORT` sink: the motion as a VMC protocol feed (OSC over UDP) for VTuber and
retargeting clients (VSeeFace, Warudo, VirtualMotionCapture, EVMC4U in Unity), plus a
VMC decoder used by the tests and tools. docs/vmc.md gives the bone mapping and frames.

Reads: joints (J, 3) world metres (Y up, right-handed, facing +Z, left = +X) with
meta["joint_names"] (kinematics/skeleton.NAMES: BODY_25 and the torso's Spine, Chest; a frame
with BODY_25 only gets them on its straight MidHip-Neck line), and rotations (J, 4) local
(w, x, y, z) in the kinematics/skeleton convention (when absent, from skeleton.ik(joints)).
Emits per frame, in bundles that each fit one UDP datagram (max_datagram_bytes):
    /VMC/Ext/Root/Pos "root" p.xyz q.xyzw       the floor point under the pelvis, no rotation
    /VMC/Ext/Bone/Pos NAME p.xyz q.xyzw         local position/rotation per Unity HumanBodyBones
    /VMC/Ext/OK loaded calibrated=3 mode=0 tracking (V2.7: loaded 0 when the frame has no
    pose; tracking 0 while meta["tracking"] is lost or none) and /VMC/Ext/T source time in
    seconds, last
Unity is left-handed (X right, Y up, Z forward): positions go (x, y, z) -> (-x, y, z) and
rotations (w, x, y, z) -> Unity (x, -y, -z, w), a mirror through the YZ plane.
"""
from __future__ import annotations

import collections
import logging
import socket
import struct
import time
from dataclasses import dataclass, field

import numpy as np

from planted.kinematics import quat, skeleton as sk
from planted.stream.errors import ConfigError
from planted.stream.options import RunOptions, option

from .base import Sink
from .bvh_sink import skeleton_arrays

INDEX = sk.INDEX

log = logging.getLogger("planted")
DEFAULT_HOST, DEFAULT_PORT = "127.0.0.1", 39539
MAX_DATAGRAM_BYTES = 1472          # Ethernet MTU 1500 - IPv4 20 - UDP 8: no IP fragmentation
_BUNDLE_HEAD = 16                  # "#bundle\0" + 8-byte timetag
_BUNDLE_TAG = b"#bundle\0" + struct.pack(">Q", 1)   # timetag 1: immediately (OSC 1.0)

# Unity bone -> (Unity parent, skeleton joint it sits on, skeleton joint whose world rotation
# it takes). Rotations are relative to the T-pose in both models, so they transfer directly.
# Spine and Chest are the skeleton's torso joints (the lumbar bend, the thorax: shoulders and
# neck ride on it); LeftShoulder/RightShoulder (clavicles) have no joint of their own and take
# the Chest's rotation (identity locally), as do Toes and Hands theirs.
BONES = {
    "Hips": (None, "MidHip", "MidHip"),
    "Spine": ("Hips", "Spine", "Spine"),
    "Chest": ("Spine", "Chest", "Chest"),
    "Neck": ("Chest", "Neck", "Neck"),
    "Head": ("Neck", "Nose", "Nose"),
    "LeftShoulder": ("Chest", "Neck", "Chest"),
    "LeftUpperArm": ("LeftShoulder", "LShoulder", "LShoulder"),
    "LeftLowerArm": ("LeftUpperArm", "LElbow", "LElbow"),
    "LeftHand": ("LeftLowerArm", "LWrist", "LWrist"),
    "RightShoulder": ("Chest", "Neck", "Chest"),
    "RightUpperArm": ("RightShoulder", "RShoulder", "RShoulder"),
    "RightLowerArm": ("RightUpperArm", "RElbow", "RElbow"),
    "RightHand": ("RightLowerArm", "RWrist", "RWrist"),
    "LeftUpperLeg": ("Hips", "LHip", "LHip"),
    "LeftLowerLeg": ("LeftUpperLeg", "LKnee", "LKnee"),
    "LeftFoot": ("LeftLowerLeg", "LAnkle", "LHeel"),
    "LeftToes": ("LeftFoot", "LBigToe", "LHeel"),
    "RightUpperLeg": ("Hips", "RHip", "RHip"),
    "RightLowerLeg": ("RightUpperLeg", "RKnee", "RKnee"),
    "RightFoot": ("RightLowerLeg", "RAnkle", "RHeel"),
    "RightToes": ("RightFoot", "RBigToe", "RHeel"),
}
_MIRROR = np.array([-1.0, 1.0, 1.0])


def to_unity_pos(p: np.ndarray) -> np.ndarray:
    """(..., 3) right-handed Y-up metres -> Unity left-handed (negate x). Its own inverse."""
    return np.asarray(p, np.float64) * _MIRROR


def to_unity_quat(q_wxyz: np.ndarray) -> np.ndarray:
    """(..., 4) w,x,y,z (right-handed) -> Unity (..., 4) x,y,z,w (left-handed, mirrored x)."""
    q = np.asarray(q_wxyz, np.float64)
    return np.stack([q[..., 1], -q[..., 2], -q[..., 3], q[..., 0]], -1)


def from_unity_quat(q_xyzw: np.ndarray) -> np.ndarray:
    """Inverse of to_unity_quat: Unity x,y,z,w -> right-handed w,x,y,z."""
    q = np.asarray(q_xyzw, np.float64)
    return np.stack([q[..., 3], q[..., 0], -q[..., 1], -q[..., 2]], -1)


# BONES as index arrays for vectorised conversion: where each bone sits (a pair of skeleton
# joints averaged, written "mid:A:B"; the same joint twice for most), whose rotation it takes,
# its parent row.
_NAMES = list(BONES)
_AT = np.array([[INDEX[x] for x in (at.split(":")[1:] if at.startswith("mid:") else (at, at))]
                for _, at, _ in BONES.values()])
_ROT = np.array([INDEX[r] for _, _, r in BONES.values()])
_PARENT = np.array([-1 if p is None else _NAMES.index(p) for p, _, _ in BONES.values()])


# The skeleton's tree by depth below the root (parents first): world rotations a level at a time.
_DEPTH = np.zeros(sk.J, int)
for _j in sk.ORDER[1:]:
    _DEPTH[_j] = _DEPTH[sk.PARENTS[_j]] + 1
_LEVELS = [sk.ORDER[_DEPTH[sk.ORDER] == d] for d in range(1, _DEPTH.max() + 1)]


def skeleton_pose(frame) -> tuple[np.ndarray, np.ndarray] | None:
    """(joints (J, 3), world rotations (J, 4) w,x,y,z) of a frame in skeleton order, or None."""
    got = skeleton_arrays(frame)
    if got is None:
        return None
    joints, rot = got
    if rot is None:
        rot, _ = sk.ik(joints)
    rot = quat.normalize(rot)
    g = np.empty((sk.J, 4))
    g[sk.ROOT] = rot[sk.ROOT]
    for js in _LEVELS:
        g[js] = quat.mul(g[sk.PARENTS[js]], rot[js])
    return joints, g


def vmc_bones(joints: np.ndarray, grot: np.ndarray) -> tuple[np.ndarray, dict]:
    """-> (root position (3,) right-handed, {bone: (local pos (3,), local rot (4,) w,x,y,z)}),
    both in the planted frame (convert with to_unity_* on the wire)."""
    root = joints[INDEX["MidHip"]] * [1.0, 0.0, 1.0]
    p = 0.5 * (joints[_AT[:, 0]] + joints[_AT[:, 1]])          # (B, 3) world
    g = grot[_ROT]                                             # (B, 4) world
    pp = np.where(_PARENT[:, None] < 0, root, p[_PARENT])
    gp = np.where(_PARENT[:, None] < 0, quat.identity(), g[_PARENT])
    gi = quat.conj(gp)
    lp = quat.rotate(gi, p - pp)
    lq = quat.normalize(quat.mul(gi, g))
    return root, {n: (lp[k], lq[k]) for k, n in enumerate(_NAMES)}


class OscMsg:
    """One encoded OSC message: address, dgram (bytes), size. The same bytes as python-osc's
    OscMessageBuilder(...).build(), which parses every datagram it builds back into an
    OscMessage (and the bundle builder once more): 6 ms of a frame's 24 messages, the VMC
    sink's whole cost (tests/test_vmc.py checks the bytes against python-osc)."""
    __slots__ = ("address", "dgram", "size")

    def __init__(self, address: str, dgram: bytes):
        self.address, self.dgram, self.size = address, dgram, len(dgram)


def _osc_str(s: str) -> bytes:
    b = s.encode("utf-8")
    return b + b"\0" * (4 - len(b) % 4)            # NUL-terminated, padded to 4 bytes


_OSC_FMT = {"s": None, "i": ">i", "f": ">f"}


def _msg(address: str, *args) -> OscMsg:
    tags = "".join("s" if isinstance(a, str) else ("i" if isinstance(a, int) else "f") for a in args)
    out = [_osc_str(address), _osc_str("," + tags)]
    for tag, a in zip(tags, args):
        out.append(_osc_str(a) if tag == "s" else struct.pack(_OSC_FMT[tag], a))
    return OscMsg(address, b"".join(out))


def frame_messages(frame) -> list:
    """The OSC messages (OscMsg) for one frame, OK and T last."""
    msgs = []
    pose = skeleton_pose(frame)
    if pose is not None:
        root, bones = vmc_bones(*pose)
        msgs.append(_msg("/VMC/Ext/Root/Pos", "root", *to_unity_pos(root).tolist(), 0.0, 0.0, 0.0, 1.0))
        lp = to_unity_pos(np.array([p for p, _ in bones.values()])).tolist()     # all bones at once
        lq = to_unity_quat(np.array([q for _, q in bones.values()])).tolist()
        for name, p, q in zip(bones, lp, lq):
            msgs.append(_msg("/VMC/Ext/Bone/Pos", name, *p, *q))
    # V2.7: loaded, calibration state (3 calibrated), calibration mode (0 normal), tracking
    # status (1 OK, 0 bad): bad while the performer is lost, so the pose sent is not live.
    tracked = pose is not None and frame.meta.get("tracking", "tracked") not in ("lost", "none")
    msgs.append(_msg("/VMC/Ext/OK", 1 if pose is not None else 0, 3, 0, 1 if tracked else 0))
    msgs.append(_msg("/VMC/Ext/T", float(frame.t_ns * 1e-9)))
    return msgs


def pack_bundles(msgs: list, max_bytes: int = MAX_DATAGRAM_BYTES) -> list[bytes]:
    """Greedy split of messages (in order) into OSC bundles of at most max_bytes each."""
    out, cur, size = [], [], _BUNDLE_HEAD
    for m in msgs:
        need = 4 + m.size
        if _BUNDLE_HEAD + need > max_bytes:
            raise ValueError(f"OSC message {m.address} ({m.size} B) exceeds {max_bytes} B")
        if cur and size + need > max_bytes:
            out.append(cur)
            cur, size = [], _BUNDLE_HEAD
        cur.append(m)
        size += need
    if cur:
        out.append(cur)
    return [_BUNDLE_TAG + b"".join(struct.pack(">i", m.size) + m.dgram for m in group) for group in out]


@dataclass(frozen=True)
class VmcOptions:
    host: str = option(DEFAULT_HOST, "the receiver's address (vmc:HOST:PORT)")
    port: int = option(DEFAULT_PORT, "the receiver's UDP port (39539: the VMC default)")
    max_datagram_bytes: int = option(MAX_DATAGRAM_BYTES, "bundle size limit: 1472 avoids IP fragmentation "
                                     "on Ethernet; on loopback up to 65507 sends one datagram per frame", "bytes")
    latency_breakdown: bool = option(False, "a diagnostic: p50/p99 of each step from capture to the datagram "
                                            "(between consecutive hop stamps) in the counters at the end")


class VmcSink(Sink):
    """host, port -- receiver (default 127.0.0.1:39539, the VMC default port);
    max_datagram_bytes -- bundle size limit (1472 avoids IP fragmentation on Ethernet;
    on loopback up to 65507 sends one datagram per frame)."""
    Options = VmcOptions
    reads = (("joints",),)

    def __init__(self, host: str = DEFAULT_HOST, port: int = DEFAULT_PORT,
                 max_datagram_bytes: int = MAX_DATAGRAM_BYTES, latency_breakdown: bool = False, **params):
        super().__init__(**params)
        self.breakdown: dict | None = {} if latency_breakdown else None   # "a>b" -> deque of ns
        self.addr = (host, int(port))
        self.max_bytes = int(max_datagram_bytes)
        if not 64 <= self.max_bytes <= 65507:
            raise ConfigError(f"vmc: max_datagram_bytes {self.max_bytes} out of range 64..65507 (UDP over IPv4)")
        self.sock: socket.socket | None = None
        self.latency_ns: collections.deque = collections.deque(maxlen=100_000)
        self._warned = False

    @classmethod
    def from_spec(cls, arg: str, run: RunOptions = RunOptions(), **params) -> "VmcSink":
        host, port = DEFAULT_HOST, DEFAULT_PORT
        if arg:
            h, _, p = arg.rpartition(":")
            try:
                port = int(p)
            except ValueError:
                raise ConfigError(f"vmc:{arg}: want vmc:HOST:PORT (default {DEFAULT_HOST}:{DEFAULT_PORT})") from None
            host = h or host
        if not 0 < port < 65536:
            raise ConfigError(f"vmc:{arg}: port {port} out of range")
        return cls(host, port, **params)

    @staticmethod
    def per_track_spec(arg: str, track: int, slot: int) -> str:
        """--people N: the person in slot S (0..N-1) goes to PORT + S, consecutive ports from
        the one given (stream/people.py); a slot keeps its port while its track lives."""
        h, _, p = arg.rpartition(":") if arg else ("", "", "")
        port = int(p) if p.strip().isdigit() else DEFAULT_PORT
        return f"{h or DEFAULT_HOST}:{port + slot}"

    def setup(self) -> None:
        try:
            self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            socket.getaddrinfo(self.addr[0], self.addr[1], socket.AF_INET, socket.SOCK_DGRAM)
        except OSError as e:
            raise ConfigError(f"vmc:{self.addr[0]}:{self.addr[1]}: {e}") from None

    def write(self, frame) -> None:
        if self.sock is None:
            self.setup()
        dgrams = pack_bundles(frame_messages(frame), self.max_bytes)
        try:
            for d in dgrams:
                self.sock.sendto(d, self.addr)
        except OSError as e:          # no receiver yet, network down: count, keep going
            self.counters["send_errors"] += 1
            if not self._warned:
                self._warned = True
                log.warning("vmc: sending to %s:%d failed (%s); counting further failures", *self.addr, e)
            return
        sent = time.monotonic_ns()
        self.counters["frames"] += 1
        self.counters["datagrams"] += len(dgrams)
        if "joints" not in frame.arrays:
            self.counters["no_pose"] += 1
        if frame.meta.get("tracking") in ("lost", "none"):
            self.counters["tracking_bad"] += 1
        if frame.hops:
            self.latency_ns.append(sent - int(frame.hops[0][1]))
            if self.breakdown is not None:
                self._split(frame.hops, sent)

    def _split(self, hops: list, sent_ns: int) -> None:
        """Each step between consecutive stamps: a node's emit to the next one's emit is the
        hop (queue, transport, decode) plus that node's process(); the last step ends here."""
        steps = [(str(n), int(t)) for n, t in hops] + [("vmc", sent_ns)]
        for (a, ta), (b, tb) in zip(steps, steps[1:]):
            q = self.breakdown.get(f"{a}>{b}")
            if q is None:
                q = self.breakdown[f"{a}>{b}"] = collections.deque(maxlen=100_000)
            q.append(tb - ta)

    def latency_ms(self) -> dict:
        """p50/p99/max of source emit (first hop, monotonic) -> last datagram sent, in ms."""
        if not self.latency_ns:
            return {}
        a = np.array(self.latency_ns, np.float64) * 1e-6
        return {"n": len(a), "p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99)),
                "max": float(a.max())}

    def teardown(self) -> None:
        lat = self.latency_ms()
        if lat:
            self.counters["e2e_latency_p50_us"] = int(lat["p50"] * 1000)
            self.counters["e2e_latency_p99_us"] = int(lat["p99"] * 1000)
        for step, q in (self.breakdown or {}).items():
            a = np.array(q, np.float64)
            self.counters[f"lat_{step}_p50_us"] = int(np.percentile(a, 50) / 1e3)
            self.counters[f"lat_{step}_p99_us"] = int(np.percentile(a, 99) / 1e3)
        if self.sock is not None:
            self.sock.close()
            self.sock = None


# -- decoding (an OSC parser of our own, independent of python-osc) ---------------------

class OscError(ValueError):
    """A datagram that is not valid OSC."""


def _string(data: bytes, i: int) -> tuple[str, int]:
    end = data.index(b"\0", i)
    return data[i:end].decode("utf-8"), (end + 4) & ~3


def parse_osc(data: bytes) -> list[tuple[str, list]]:
    """One datagram -> [(address, args)] in order, bundles flattened. Types: i f d h s b T F N."""
    try:
        if data.startswith(b"#bundle\0"):
            out, i = [], 16
            while i < len(data):
                (n,) = struct.unpack_from(">i", data, i)
                if n < 0 or i + 4 + n > len(data):
                    raise OscError(f"bundle element of {n} bytes overruns the datagram")
                out += parse_osc(data[i + 4:i + 4 + n])
                i += 4 + n
            return out
        addr, i = _string(data, 0)
        if not addr.startswith("/"):
            raise OscError(f"address {addr!r} does not start with '/'")
        if i >= len(data):
            return [(addr, [])]
        tags, i = _string(data, i)
        if not tags.startswith(","):
            raise OscError(f"type tags {tags!r} do not start with ','")
        args = []
        for t in tags[1:]:
            if t == "i":
                args.append(struct.unpack_from(">i", data, i)[0]); i += 4
            elif t == "f":
                args.append(struct.unpack_from(">f", data, i)[0]); i += 4
            elif t == "d":
                args.append(struct.unpack_from(">d", data, i)[0]); i += 8
            elif t == "h":
                args.append(struct.unpack_from(">q", data, i)[0]); i += 8
            elif t == "s":
                s, i = _string(data, i); args.append(s)
            elif t == "b":
                (n,) = struct.unpack_from(">i", data, i)
                args.append(data[i + 4:i + 4 + n]); i = (i + 4 + n + 3) & ~3
            elif t in "TFN":
                args.append({"T": True, "F": False, "N": None}[t])
            else:
                raise OscError(f"unsupported OSC type tag {t!r}")
        return [(addr, args)]
    except (struct.error, ValueError, UnicodeDecodeError) as e:
        if isinstance(e, OscError):
            raise
        raise OscError(f"truncated or malformed OSC ({e})") from None


@dataclass
class VmcFrame:
    """One decoded VMC frame (Unity frame as received): t_s, ok, root (pos (3,), quat xyzw),
    bones {HumanBodyBones name: (local pos (3,), local quat xyzw)}."""
    t_s: float = 0.0
    ok: int | None = None
    tracking: int | None = None        # V2.7 tracking status (None: an older sender)
    root: tuple | None = None
    bones: dict = field(default_factory=dict)

    def world(self) -> dict:
        """{bone: (position (3,), world rotation (4,) w,x,y,z)} in the planted frame (Y up,
        right-handed), by FK over the Unity hierarchy of BONES."""
        rp = to_unity_pos(self.root[0]) if self.root else np.zeros(3)
        rq = from_unity_quat(self.root[1]) if self.root else quat.identity()
        out = {}
        for name, (parent, _, _) in BONES.items():
            if name not in self.bones:
                continue
            lp, lq = self.bones[name]
            pp, gp = (rp, rq) if parent is None else out[parent]
            out[name] = (pp + quat.rotate(gp, to_unity_pos(lp)), quat.mul(gp, from_unity_quat(lq)))
        return out


class VmcDecoder:
    """Feed datagrams; a frame is complete at its /VMC/Ext/T (the sender's last message).
    Unknown addresses are ignored (like EVMC4U); malformed datagrams raise OscError."""

    def __init__(self):
        self.current = VmcFrame()
        self.ignored = collections.Counter()

    def feed(self, datagram: bytes) -> list[VmcFrame]:
        done = []
        for addr, args in parse_osc(datagram):
            if addr == "/VMC/Ext/Bone/Pos" and len(args) >= 8:
                self.current.bones[args[0]] = (np.array(args[1:4], float), np.array(args[4:8], float))
            elif addr == "/VMC/Ext/Root/Pos" and len(args) >= 8:
                self.current.root = (np.array(args[1:4], float), np.array(args[4:8], float))
            elif addr == "/VMC/Ext/OK" and args:
                self.current.ok = int(args[0])
                self.current.tracking = int(args[3]) if len(args) >= 4 else None
            elif addr == "/VMC/Ext/T" and args:
                self.current.t_s = float(args[0])
                done.append(self.current)
                self.current = VmcFrame()
            else:
                self.ignored[addr] += 1
        return done
