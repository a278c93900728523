"""The frame message: one versioned schema for every hop, and its wire encoding.

On the wire a frame is a ZeroMQ multipart message: a msgpack header, then one raw
buffer per named array (C order, little endian). Never pickle. `decode` validates
everything at the edge and raises `BadMessage` with the reason; the runtime counts it,
logs one line and keeps running.

Arrays with fixed names (shapes; K = 25 for BODY_25):
    keypoints2d   (K, 3) float32  x px, y px, confidence in [0, 1]; missing = confidence 0
    keypoints3d   (K, 3) float32  metres, camera frame (x right, y down, z forward);
                                  a missing row is all zeros (z <= 0 is never a real point)
    contacts      (4,)   float32  probabilities, FOOT_POINTS order (l toe, l heel, r toe, r heel)
    contact_state (4,)   bool     hysteresis states, same order
    joints        (J, 3) float32  world frame: metres, Y up, floor at y = 0; names in meta["joint_names"]
    rotations     (J, 4) float32  local joint rotations, unit quaternions (w, x, y, z)
    root          (7,)   float32  root transform: position (3) m, rotation quaternion (4) w,x,y,z
Other arrays are allowed (numeric dtypes below), finite values only.

Everything else in a message is checked too (`check_header`): frame index an int in
[0, 2^63), t_ns an int64, source and hop names short strings, at most MAX_HOPS hops of
(name, int64), a camera of positive sizes and finite focal lengths / centre (check_camera),
and meta of JSON-able values only (str keys, finite floats, int64 ints, at most
MAX_META_DEPTH deep and MAX_META_ITEMS values), with the keys nodes read typed (META_TYPES).
Float arrays of the fixed names are bounded as well (LIMITS): a finite but absurd value
(a coordinate of 1e30) would overflow the maths downstream.
"""
from __future__ import annotations

import dataclasses
import math
import sys
import time
from dataclasses import dataclass, field

import msgpack
import numpy as np

from .errors import BadMessage
from .layout import K25, LAYOUTS

SCHEMA_VERSION = 1
MAX_MESSAGE_BYTES = 4 * 1024 * 1024     # the runtime also sets ZMQ_MAXMSGSIZE to this
MAX_ARRAYS = 256             # a people frame holds about 8 per person (stream/people.py)
MAX_HOPS = 256
MAX_NAME = 1024               # characters of a source id, a hop's node name
MAX_META_DEPTH = 8
MAX_META_ITEMS = 4096         # values in meta, all levels together
INT64 = 1 << 63
MAX_IMAGE_PX = 1 << 16        # camera width / height
MIN_FOCAL_PX, MAX_FOCAL_PX = 1.0, 1e7    # below a pixel: a field of view of 180 degrees
MAX_CENTRE_PX = 1e7
DTYPES = {"float32", "float64", "bool", "uint8", "int32", "int64", "uint16"}

# name -> (trailing shape, dtype); None in a shape means "any length".
FIXED = {
    "keypoints2d": ((None, 3), "float32"),
    "keypoints3d": ((None, 3), "float32"),
    "contacts": ((4,), "float32"),
    "contact_state": ((4,), "bool"),
    "joints": ((None, 3), "float32"),
    "rotations": ((None, 4), "float32"),
    "root": ((7,), "float32"),
}
# |value| bounds of the fixed float arrays (keypoints2d: the x, y columns; confidence is
# [0, 1]); pixels within a 1e6 px image plane, metres within 10 km, unit-ish quaternions.
LIMITS = {"keypoints2d": 1e6, "keypoints3d": 1e4, "joints": 1e4, "root": 1e4, "rotations": 1e4,
          "contacts": 1.0}
# meta keys that nodes read, and the type each must have
META_TYPES = {"lag_frames": int, "topic": str, "keypoints3d_depth": bool, "joint_names": list,
              "tracking": str, "track": int, "tracks": list, "persons": list}
# the performer's tracking state per frame (nodes/tracking.py STATES; the VMC tracking status)
TRACKING_STATES = ("none", "new", "tracked", "lost", "reacquired")


_NAMES: dict = {}          # dtype -> name: numpy's dtype.name builds a new string each call (~2 us)
_WIRE: dict = {}           # name -> little-endian dtype
_LITTLE = sys.byteorder == "little"


def _dtname(dt: np.dtype) -> str:
    try:
        return _NAMES[dt]
    except KeyError:
        return _NAMES.setdefault(dt, dt.name)


def _wire_dtype(name: str) -> np.dtype:
    try:
        return _WIRE[name]
    except KeyError:
        return _WIRE.setdefault(name, np.dtype(name).newbyteorder("<"))


@dataclass(frozen=True, slots=True)
class Camera:
    """Pinhole intrinsics in pixels of the image the keypoints are in."""
    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float

    def matrix(self) -> np.ndarray:
        """(3, 3) float64 K."""
        return np.array([[self.fx, 0, self.cx], [0, self.fy, self.cy], [0, 0, 1]], np.float64)

    @classmethod
    def from_fov(cls, width: int, height: int, hfov_deg: float) -> "Camera":
        fx = 0.5 * width / np.tan(np.radians(hfov_deg) / 2)
        return cls(width, height, float(fx), float(fx), width / 2, height / 2)


def check_camera(width, height, fx, fy, cx, cy) -> str | None:
    """Why these intrinsics cannot be used (None: they can). Sizes are whole numbers in
    [1, MAX_IMAGE_PX], focal lengths finite in [MIN_FOCAL_PX, MAX_FOCAL_PX], the centre finite."""
    for name, v in (("width", width), ("height", height)):
        if type(v) is bool or not isinstance(v, (int, float, np.integer, np.floating)):
            return f"camera {name} is {type(v).__name__}, not a number"
        if not (math.isfinite(v) and v == int(v) and 1 <= v <= MAX_IMAGE_PX):
            return f"camera {name} {v!r} is not a whole number of pixels in [1, {MAX_IMAGE_PX}]"
    for name, v, lo, hi in (("fx", fx, MIN_FOCAL_PX, MAX_FOCAL_PX), ("fy", fy, MIN_FOCAL_PX, MAX_FOCAL_PX),
                            ("cx", cx, -MAX_CENTRE_PX, MAX_CENTRE_PX), ("cy", cy, -MAX_CENTRE_PX, MAX_CENTRE_PX)):
        if type(v) is bool or not isinstance(v, (int, float, np.integer, np.floating)):
            return f"camera {name} is {type(v).__name__}, not a number"
        if not (math.isfinite(v) and lo <= v <= hi):
            return f"camera {name} {v!r} is not a finite number in [{lo:g}, {hi:g}]"
    return None


def make_camera(width, height, fx, fy, cx, cy, where: str = "camera") -> "Camera":
    """Checked Camera (sizes as int, the rest as float); raises BadMessage naming the problem."""
    why = check_camera(width, height, fx, fy, cx, cy)
    if why is not None:
        raise BadMessage(where, why)
    return Camera(int(width), int(height), float(fx), float(fy), float(cx), float(cy))


def _bad_leaf(x) -> str | None:
    """Why a scalar cannot travel in meta, or None; "" for a container (look inside)."""
    t = type(x)
    if t is str or t is bool or x is None:
        return None
    if t is float:
        return None if x - x == 0.0 else f"{x!r} (not finite)"     # inf - inf and NaN are NaN
    if t is int:
        return None if -INT64 <= x < INT64 else f"integer {x} outside int64"
    if t is list or t is tuple or t is dict:
        return ""
    if isinstance(x, np.generic) and x.dtype.kind in "biuf":
        return _bad_leaf(x.item())
    return f"holds {t.__name__}"


def _bad_value(v, depth: int, budget: list) -> str | None:
    """Why a meta container cannot travel (JSON-able values only, bounded), or None. Leaves
    are checked inline (most of meta is short strings and numbers: no call per value)."""
    if depth >= MAX_META_DEPTH:
        return f"nested deeper than {MAX_META_DEPTH}"
    budget[0] -= len(v)
    if budget[0] < 0:
        return f"more than {MAX_META_ITEMS} values"
    is_dict = type(v) is dict
    if is_dict:
        for k in v:
            if type(k) is not str:
                return f"key {k!r} is not a string"
    for k, x in (v.items() if is_dict else enumerate(v)):
        tx = type(x)
        if tx is str or tx is bool or tx is int and -INT64 <= x < INT64 or tx is float and x - x == 0.0:
            continue
        why = _bad_leaf(x)
        if why == "":
            why = _bad_value(x, depth + 1, budget)
        if why is not None:
            return f"{k}: {why}" if is_dict else why
    return None


def check_meta(meta) -> str | None:
    """Why `meta` cannot travel (None: it can); see the module docstring."""
    if type(meta) is not dict:
        return f"meta is {type(meta).__name__}, not a map"
    if meta:
        why = _bad_value(meta, 0, [MAX_META_ITEMS])
        if why is not None:
            return f"meta {why}"
        for key, typ in META_TYPES.items():
            if key in meta:
                v = meta[key]
                if type(v) is not typ and not (typ is list and type(v) is tuple):
                    return f"meta {key} is {type(v).__name__}, want {typ.__name__}"
        lag = meta.get("lag_frames", 0)
        if not 0 <= lag <= 1_000_000:
            return f"meta lag_frames {lag} outside [0, 1000000]"
        if meta.get("tracking", "none") not in TRACKING_STATES:
            return f"meta tracking {meta['tracking']!r} is not one of {', '.join(TRACKING_STATES)}"
        if not -1 <= meta.get("track", -1) < 2**31:
            return f"meta track {meta['track']} outside [-1, 2^31)"
        names = meta.get("joint_names", ())
        if not all(type(n) is str for n in names):
            return "meta joint_names holds a non-string"
        if "tracks" in meta:                 # a people frame (stream/people.py)
            return _check_people(meta["tracks"], meta.get("persons", ()))
    return None


def _check_people(tracks, persons) -> str | None:
    """Why a people frame's meta is bad: track ids, and one meta map per person, each as
    check_meta wants it (the per-track nodes read them)."""
    if not all(type(t) is int and -1 <= t < 2**31 for t in tracks):
        return "meta tracks holds something that is not a track id in [-1, 2^31)"
    if len(persons) != len(tracks) or not all(type(p) is dict and "tracks" not in p for p in persons):
        return "meta persons is not one map per entry of meta tracks"
    for i, p in enumerate(persons):
        why = check_meta(p)
        if why is not None:
            return f"meta persons[{i}]: {why[5:]}"
    return None


def check_fields(frame, t_ns, source, hops) -> str | None:
    """Why a frame's scalar fields and hops are bad (None: good)."""
    if type(frame) is not int:
        return f"frame index is {type(frame).__name__}, not an integer"
    if not 0 <= frame < INT64:
        return f"frame index {frame} outside [0, 2^63)"
    if type(t_ns) is not int:
        return f"t_ns is {type(t_ns).__name__}, not an integer"
    if not -INT64 <= t_ns < INT64:
        return f"t_ns {t_ns} outside int64"
    if type(source) is not str or len(source) > MAX_NAME:
        return f"source is not a string of at most {MAX_NAME} characters"
    if type(hops) is not list and type(hops) is not tuple:
        return f"hops is {type(hops).__name__}, not a list"
    if len(hops) > MAX_HOPS:
        return f"{len(hops)} hops, at most {MAX_HOPS}"
    for h in hops:
        if (type(h) is not list and type(h) is not tuple) or len(h) != 2:
            return "a hop is not a (node, time) pair"
        n, t = h
        if type(n) is not str or len(n) > MAX_NAME or type(t) is not int or not -INT64 <= t < INT64:
            return "a hop is not a (node name, int64 time) pair"
    return None


@dataclass(slots=True)
class Frame:
    """One frame of one stream, as it travels through the pipeline.

    frame  -- index from the source, 0-based; a jump means loss
    t_ns   -- source (capture) timestamp, ns since the stream started: the only clock nodes use
    source -- source id, e.g. "openpose:/path" or "webcam:0"
    layout -- keypoint layout of keypoints2d/3d (always "BODY_25" after ingest)
    camera -- intrinsics when known
    hops   -- [(node name, time.monotonic_ns() when it emitted)] for latency accounting
    arrays -- named numpy arrays, see the module docstring
    meta   -- small msgpack-able extras (warm-up flags, floor source, lag, ...)
    """
    frame: int
    t_ns: int
    source: str = ""
    layout: str = "BODY_25"
    camera: Camera | None = None
    hops: list = field(default_factory=list)
    arrays: dict = field(default_factory=dict)
    meta: dict = field(default_factory=dict)
    version: int = SCHEMA_VERSION

    def __getitem__(self, name: str) -> np.ndarray:
        return self.arrays[name]

    def get(self, name: str, default=None):
        return self.arrays.get(name, default)

    def stamp(self, node: str) -> "Frame":
        """Record that `node` emitted this frame now (monotonic clock, shared by processes)."""
        self.hops.append((node, time.monotonic_ns()))
        return self

    def copy(self, **changes) -> "Frame":
        """Shallow copy with fresh hops/arrays/meta containers (arrays themselves shared)."""
        new = dataclasses.replace(self, hops=list(self.hops), arrays=dict(self.arrays),
                                  meta=dict(self.meta))
        for k, v in changes.items():
            setattr(new, k, v)
        return new


_CONF_ONE = 0x3F800000     # bits of float32 1.0: +0.0 <= c <= 1.0 exactly when bits(c) <= this
_ISFINITE = np.isfinite


def _finite(a: np.ndarray) -> bool:
    """np.isfinite(a).all(), in half the time: ndarray.all() goes through Python code,
    a search of the mask's bytes for a False does not."""
    return b"\x00" not in _ISFINITE(a).tobytes()


def _conf_ok(conf: np.ndarray) -> bool:
    """All of conf (finite, float32) in [0, 1]. One reduction over the bits: non-negative
    float32 order like their bits, and every negative number (sign bit) is above 1.0's
    bits; -0.0 and anything out of range get the exact check."""
    if conf.dtype == np.float32 and (not conf.size or int(_UMAX(conf.view(np.uint32))) <= _CONF_ONE):
        return True
    return not (conf.size and (conf.min() < 0 or conf.max() > 1))


_UMAX = np.maximum.reduce


def validate(f: Frame, where: str = "frame") -> Frame:
    """Check a frame's schema; raise BadMessage naming the first problem."""
    w = f"{where} #{f.frame}"
    why = check_fields(int(f.frame) if isinstance(f.frame, np.integer) else f.frame,
                       int(f.t_ns) if isinstance(f.t_ns, np.integer) else f.t_ns, f.source, f.hops)
    if why is None and f.camera is not None:
        c = f.camera
        why = check_camera(c.width, c.height, c.fx, c.fy, c.cx, c.cy)
    if why is None:
        why = check_meta(f.meta)
    if why is not None:
        raise BadMessage(w, why)
    if f.version != SCHEMA_VERSION:
        raise BadMessage(w, f"unknown schema version {f.version!r} (this build reads {SCHEMA_VERSION})")
    if type(f.layout) is not str or f.layout not in LAYOUTS:
        raise BadMessage(w, f"unknown layout {f.layout!r}")
    k = len(LAYOUTS[f.layout])
    if len(f.arrays) > MAX_ARRAYS:
        raise BadMessage(w, f"{len(f.arrays)} arrays, at most {MAX_ARRAYS}")
    for name, a in f.arrays.items():
        if not isinstance(a, np.ndarray):
            raise BadMessage(w, f"{name} is {type(a).__name__}, not an array")
        dtname = _dtname(a.dtype)
        if dtname not in DTYPES:
            raise BadMessage(w, f"{name} has dtype {dtname}")
        fixed = _fixed(name)
        if fixed is not None:
            shape, dtype = FIXED[fixed]
            if fixed.startswith("keypoints"):
                shape = (k, 3)
            ok = a.ndim == len(shape) and all(s is None or s == n for s, n in zip(shape, a.shape))
            if not ok or dtname != dtype:
                want = "x".join("J" if s is None else str(s) for s in shape)
                raise BadMessage(w, f"{name} is {a.dtype.name}{list(a.shape)}, want {dtype}[{want}]")
        if a.dtype.kind == "f":
            _check_floats(name, a, w)
    for name in _kp2_names(f.arrays):
        if not _conf_ok(f.arrays[name][:, 2]):           # NaN was refused above
            raise BadMessage(w, f"{name} confidence outside [0, 1]")
    return f


_MAX, _MIN = np.maximum.reduce, np.minimum.reduce


def _fixed(name: str) -> str | None:
    """The fixed name whose rules an array follows: its own, or NAME for a people frame's
    NAME.I (stream/people.py); None for a free array."""
    if name in FIXED:
        return name
    base, dot, slot = name.rpartition(".")
    return base if dot and base in FIXED and slot.isdigit() else None


def _kp2_names(arrays: dict) -> list:
    """keypoints2d, and a people frame's keypoints2d.I."""
    return [n for n in arrays if n == "keypoints2d" or n.startswith("keypoints2d.") and _fixed(n)]


def _check_floats(name: str, a: np.ndarray, where: str) -> None:
    """Finite, and within LIMITS for the fixed names (their dtype and shape checked before).
    For those a max and a min do both: NaN propagates through them and fails the bound
    (keypoints2d's confidence column, in [0, 1], is within its bound too)."""
    lim = LIMITS.get(name)
    if lim is None and "." in name:                      # a people frame's NAME.I
        lim = LIMITS.get(_fixed(name) or "")
    if lim is None:
        if not _finite(a):
            raise BadMessage(where, f"{name} holds NaN or inf")
        return
    if a.size and not (_MAX(a, axis=None) <= lim and _MIN(a, axis=None) >= -lim):
        raise BadMessage(where, f"{name} holds NaN or inf" if not _finite(a) else
                         f"{name} holds a value beyond ±{lim:g}")


def _header(f: Frame, specs: list) -> dict:
    return {
        "v": f.version, "frame": f.frame, "t_ns": f.t_ns, "source": f.source, "layout": f.layout,
        "camera": None if (c := f.camera) is None else (c.width, c.height, c.fx, c.fy, c.cx, c.cy),
        "hops": f.hops, "meta": f.meta, "arrays": specs,
    }


def _plain(x):
    """msgpack fallback: numpy scalars (an np.int64 t_ns, a float32 in meta) as Python numbers."""
    if isinstance(x, np.generic):
        return x.item()
    raise TypeError(f"cannot serialise {type(x).__name__}")


def _little(dt: np.dtype) -> bool:
    return dt.byteorder in "<|" or (_LITTLE and dt.byteorder == "=")


def encode(f: Frame, copy: bool = False) -> list[bytes | memoryview]:
    """Frame -> multipart parts [header, buffer per array]. Buffers are not copied
    (unless an array is not C-contiguous little endian: the wire is always little endian);
    copy=True gives bytes, a snapshot that later in-place changes to the arrays do not touch.
    A frame over MAX_MESSAGE_BYTES raises BadMessage (in every mode: the sender counts it)."""
    specs, bufs = [], []
    for n, a in f.arrays.items():
        dt = a.dtype
        specs.append([n, _dtname(dt), list(a.shape)])
        if copy:
            bufs.append((a if _little(dt) else a.astype(dt.newbyteorder("<"))).tobytes())   # C order
            continue
        if not (a.flags.c_contiguous and _little(dt)):
            a = np.ascontiguousarray(a, dtype=dt.newbyteorder("<"))
        bufs.append(memoryview(a).cast("B") if a.size else b"")
    head = _packb(_header(f, specs), use_bin_type=True, default=_plain)
    total = len(head) + sum(map(len, bufs))
    if total > MAX_MESSAGE_BYTES:      # the receiving socket would drop it without a word
        raise BadMessage(f"frame #{f.frame}", f"{total} bytes, over the {MAX_MESSAGE_BYTES}-byte "
                                              "message limit; not sent")
    return [head, *bufs]


_packb = msgpack.packb


class _Plan:
    """What a successful decode proved about one (layout, array specs) pair: names, dtypes
    and shapes all valid. The next message with equal specs only needs the checks that
    depend on its bytes (lengths, finite values, confidence range)."""
    __slots__ = ("layout", "specs", "arrays", "floats", "kp2")

    def __init__(self, layout: str, specs: list, f: Frame):
        self.layout, self.specs = layout, [[n, d, list(sh)] for n, d, sh in specs]
        self.arrays = [(n, _wire_dtype(d), math.prod(sh) * _wire_dtype(d).itemsize, d) for n, d, sh in specs]
        self.floats = [n for n, a in f.arrays.items() if a.dtype.kind == "f"]    # validate's order
        self.kp2 = _kp2_names(f.arrays)


_GOOD_CAM: list = [None]   # the last camera that passed check_camera (msgpack gives a list)
_PLANS: list = []          # a few recent plans (a node sees one or two kinds of frame)


def _find_plan(layout, specs) -> _Plan | None:
    for p in _PLANS:
        if p.layout == layout and p.specs == specs:
            return p
    return None


def _keep_plan(h: dict, f: Frame) -> None:
    specs = h["arrays"]
    # only plain str names and int dims: equality then means the same frame layout
    # (shapes are reshaped from the message's own list, so a 25.0 still fails as before)
    if type(h["layout"]) is str and all(type(n) is str and type(d) is str and type(sh) is list
                                        and all(type(x) is int for x in sh) for n, d, sh in specs):
        if len(_PLANS) >= 8:
            _PLANS.pop(0)
        _PLANS.append(_Plan(h["layout"], specs, f))


def decode(parts: list, where: str = "message", max_bytes: int = MAX_MESSAGE_BYTES) -> Frame:
    """Multipart parts -> validated Frame; raises BadMessage with the reason."""
    total = sum(map(len, parts))
    if total > max_bytes:
        raise BadMessage(where, f"{total} bytes, over the {max_bytes}-byte limit")
    if not parts:
        raise BadMessage(where, "empty message")
    try:
        h = _unpackb(parts[0], raw=False, strict_map_key=True)
    except Exception as e:  # msgpack raises several unrelated types on garbage
        raise BadMessage(where, f"header is not msgpack ({type(e).__name__}: {e})") from None
    plan = None
    try:
        if not isinstance(h, dict):
            raise TypeError("header is not a map")
        if h.get("v") != SCHEMA_VERSION:
            raise BadMessage(where, f"unknown schema version {h.get('v')!r} (this build reads {SCHEMA_VERSION})")
        specs = h["arrays"]
        if len(specs) != len(parts) - 1:
            raise BadMessage(where, f"header lists {len(specs)} arrays but {len(parts) - 1} buffers follow")
        arrays = {}
        plan = _find_plan(h.get("layout"), specs)
        if plan is not None:           # the same checks, minus those the plan proved
            for (name, dt, nbytes, dtype), (_, _, shape), buf in zip(plan.arrays, specs, parts[1:]):
                if nbytes != len(buf):
                    raise BadMessage(where, f"{name}: {len(buf)} bytes do not fill {dtype}{list(shape)}")
                a = np.frombuffer(buf, dt)
                arrays[name] = (a if dt.isnative else a.astype(dtype, copy=False)).reshape(shape)
        else:
            for (name, dtype, shape), buf in zip(specs, parts[1:]):
                if dtype not in DTYPES:
                    raise BadMessage(where, f"{name} has dtype {dtype!r}")
                dt = _wire_dtype(dtype)
                n = math.prod(int(s) for s in shape)
                if any(int(s) < 0 for s in shape) or n * dt.itemsize != len(buf):
                    raise BadMessage(where, f"{name}: {len(buf)} bytes do not fill {dtype}{list(shape)}")
                a = np.frombuffer(buf, dt)
                arrays[str(name)] = (a if dt.isnative else a.astype(dtype, copy=False)).reshape(shape)
        cam, hops, meta = h["camera"], h["hops"], h["meta"]
        why = check_fields(h["frame"], h["t_ns"], h["source"], hops) or check_meta(meta)
        if why is None and cam is not None and cam != _GOOD_CAM[0]:   # a stream keeps its camera
            if type(cam) is not list or len(cam) != 6:
                why = "camera is not [width, height, fx, fy, cx, cy]"
            else:
                why = check_camera(*cam)
                if why is None:
                    _GOOD_CAM[0] = cam
        if why is not None:
            raise BadMessage(where, why)
        if type(h["layout"]) is not str:
            raise BadMessage(where, "layout is not a string")
        f = Frame(
            frame=h["frame"], t_ns=h["t_ns"], source=h["source"],
            layout=h["layout"], camera=None if cam is None else Camera(*cam),
            hops=[tuple(x) for x in hops], arrays=arrays, meta=meta, version=h["v"],
        )
    except BadMessage:
        raise
    except Exception as e:
        raise BadMessage(where, f"malformed header ({type(e).__name__}: {e})") from None
    if plan is None:
        validate(f, where)
        _keep_plan(h, f)
        return f
    for name in plan.floats:
        _check_floats(name, arrays[name], f"{where} #{f.frame}")
    for name in plan.kp2:
        if not _conf_ok(arrays[name][:, 2]):
            raise BadMessage(f"{where} #{f.frame}", f"{name} confidence outside [0, 1]")
    return f


_unpackb = msgpack.unpackb


def empty_keypoints(k: int = K25) -> np.ndarray:
    """(k, 3) float32 of zeros: every keypoint missing."""
    return np.zeros((k, 3), np.float32)

