"""`jsonl:FILE` as source and sink: the JSON-lines exchange format (docs/formats.md).

Line 1, the header:
    {"format": "planted-frames", "version": 1, "layout": "BODY_25", "fps": 30.0,
     "camera": {"width", "height", "fx", "fy", "cx", "cy"} or null}
then one object per frame:
    "frame" int, "t" seconds, "t_ns" int (exact; wins over "t" when both are there),
    "keypoints2d" K rows [x px, y px, confidence], "keypoints3d" K rows [x, y, z] m or null,
    sinks add "contacts" {left_toe, left_heel, right_toe, right_heel: probability},
    "contact_state" {same keys: bool}, "joints" {name: [x, y, z]} (world, m, Y up),
    "rotations" {name: [w, x, y, z]}, "root" [x, y, z, w, x, y, z], "lag_frames", "floor",
    "source", "meta" {the rest of the frame's meta}.

Numbers are written as the shortest decimal that reads back to the same float32, so a
file written by the sink and read by the source gives the frames back bit for bit.
A line that cannot be read is rejected with FILE:LINE and the reason; the rest is read.
A sink restarted after a crash appends (cutting a torn last line first): see JsonlSink.
"""
from __future__ import annotations

import json
import logging
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import numpy as np

from planted.nodes.base import FileSink, Source
from planted.stream.errors import BadMessage, ConfigError, SourceError
from planted.stream.layout import FOOT_POINTS, LAYOUTS, to_body25
from planted.stream.messages import DTYPES, INT64, MAX_ARRAYS, Camera, Frame, make_camera, validate
from planted.stream.options import REQUIRED, RunOptions, option
from planted.stream.people import MAX_PEOPLE, by_frame, recorded, replay_people_option
from planted.stream.recording import paced

log = logging.getLogger("planted")
FORMAT, VERSION = "planted-frames", 1
CAMERA_KEYS = ("width", "height", "fx", "fy", "cx", "cy")
MIN_FPS, MAX_FPS = 1e-3, 1e6
MAX_T_S = 9.2e9                  # "t": seconds that still fit the int64 ns clock
MAX_LINE_BYTES = 16 * 1024 * 1024
# Frame-line keys the source understands; anything else goes to meta.
KNOWN = {"frame", "t", "t_ns", "keypoints2d", "keypoints3d", "contacts", "contact_state", "joints",
         "rotations", "root", "lag_frames", "floor", "source", "meta", "camera"}


def _strs(a: np.ndarray) -> np.ndarray:
    """Numbers -> same-shape array of JSON number strings (float32: shortest exact decimal)."""
    if a.dtype != np.float32:
        return np.array([json.dumps(v) for v in a.ravel().tolist()], object).reshape(a.shape)
    s = a.astype(str)
    bad = s.astype(np.float64).astype(np.float32).view(np.uint32) != a.view(np.uint32)
    if bad.any():                                      # never seen; be exact anyway
        s[bad] = [repr(float(v)) for v in a[bad]]
    return s


def _row_strs(a: np.ndarray) -> list[str]:
    """(N, C) array -> N strings "[v,v,...]" (one conversion for the whole array)."""
    return ["[" + ",".join(r) + "]" for r in _strs(np.asarray(a)).tolist()]


def _num(a: np.ndarray) -> str:
    """Array -> JSON nested lists."""
    a = np.asarray(a)
    if a.dtype == np.bool_:
        return json.dumps(a.tolist())
    if a.ndim == 1:
        return "[" + ",".join(_strs(a).tolist()) + "]"
    return "[" + ",".join(_row_strs(a.reshape(len(a), -1)) if a.ndim == 2 else (_num(r) for r in a)) + "]"


def _named(values: np.ndarray, names) -> str:
    v = np.asarray(values)
    rows = _row_strs(v) if v.ndim == 2 else _strs(v).tolist()
    return "{" + ",".join(f"{json.dumps(n)}:{r}" for n, r in zip(names, rows)) + "}"


def frame_line(f: Frame) -> str:
    """One frame -> one JSON line (no newline); ValueError for what JSON cannot hold (NaN, inf:
    the line would not be JSON)."""
    parts = [f'"frame":{int(f.frame)}', f'"t":{repr(f.t_ns / 1e9)}', f'"t_ns":{int(f.t_ns)}']
    a = f.arrays
    for name, v in a.items():
        if v.dtype.kind == "f" and not np.isfinite(v).all():
            raise ValueError(f"{name} holds NaN or inf")
    if "keypoints2d" in a:
        parts.append(f'"keypoints2d":{_num(a["keypoints2d"])}')
    if "keypoints3d" in a:
        k3 = a["keypoints3d"]
        rows = [r if ok else "null" for r, ok in zip(_row_strs(k3), k3.any(1))]
        parts.append('"keypoints3d":[' + ",".join(rows) + "]")
    if "contacts" in a:
        parts.append(f'"contacts":{_named(a["contacts"], FOOT_POINTS)}')
    if "contact_state" in a:
        parts.append('"contact_state":' + json.dumps(dict(zip(FOOT_POINTS, a["contact_state"].tolist())), separators=(",", ":")))
    names = f.meta.get("joint_names")
    for key in ("joints", "rotations"):
        if key in a:
            jn = names if names and len(names) == len(a[key]) else [f"j{i}" for i in range(len(a[key]))]
            parts.append(f'"{key}":{_named(a[key], jn)}')
    if "root" in a:
        parts.append(f'"root":{_num(a["root"])}')
    for key in ("lag_frames", "floor"):
        if key in f.meta:
            parts.append(f'"{key}":{json.dumps(f.meta[key], default=_plain, allow_nan=False)}')
    if f.source:
        parts.append(f'"source":{json.dumps(f.source)}')
    rest = {k: v for k, v in f.meta.items() if k not in ("topic", "joint_names", "lag_frames", "floor")}
    extra = {n: v for n, v in a.items() if n not in KNOWN}
    if extra:
        rest["arrays"] = {n: {"dtype": v.dtype.name, "data": v.tolist()} for n, v in extra.items()}
    if rest:
        parts.append(f'"meta":{json.dumps(rest, separators=(",", ":"), default=_plain, allow_nan=False)}')
    return "{" + ",".join(parts) + "}"


def _plain(x):
    if isinstance(x, np.generic):
        return x.item()
    raise TypeError(f"cannot write {type(x).__name__} to JSON")


def _camera(d, where: str = "camera") -> Camera:
    """A JSON camera object -> checked Camera (extra keys ignored); ValueError naming the problem."""
    if not isinstance(d, dict) or not all(k in d for k in CAMERA_KEYS):
        raise ValueError(f"{where} needs {', '.join(CAMERA_KEYS)}")
    try:
        return make_camera(*(d[k] for k in CAMERA_KEYS), where=where)
    except BadMessage as e:
        raise ValueError(e.why) from None


def check_fps(fps) -> str | None:
    """Why `fps` is not a usable frame rate (None: it is)."""
    if type(fps) not in (int, float) or not (math.isfinite(fps) and MIN_FPS <= fps <= MAX_FPS):
        return f"fps {fps!r} is not a number in [{MIN_FPS:g}, {MAX_FPS:g}]"
    return None


def header_line(fps: float | None, camera: Camera | None, layout: str = "BODY_25") -> str:
    cam = None if camera is None else {k: getattr(camera, k) for k in CAMERA_KEYS}
    return json.dumps({"format": FORMAT, "version": VERSION, "layout": layout, "fps": fps, "camera": cam},
                      allow_nan=False)


def _numbers(rows: list, name: str) -> None:
    """Every value a JSON number (json gives int or float; strings and bools are not numbers)."""
    for r in rows:
        if type(r) is not list or not all(type(v) is float or type(v) is int for v in r):
            raise ValueError(f"{name} rows must be lists of numbers")


def _array(v, dtype, name: str) -> np.ndarray:
    try:
        with np.errstate(over="ignore"):   # 1e39 -> float32 inf, refused by validate
            return np.array(v, dtype)      # raises on ragged rows and non-numbers
    except OverflowError:                  # an integer beyond the dtype
        raise ValueError(f"{name} holds a number too large") from None


def _rows(v, k: int, width: int, name: str, allow_null: bool = False) -> np.ndarray:
    if not isinstance(v, list) or len(v) != k:
        raise ValueError(f"{name} needs {k} rows, got {len(v) if isinstance(v, list) else type(v).__name__}")
    if allow_null:
        v = [[0.0] * width if r is None else r for r in v]
    _numbers(v, name)
    a = _array(v, np.float32, name)
    if a.shape != (k, width):
        raise ValueError(f"{name} rows must have {width} numbers")
    return a


def parse_frame(d: dict, layout: str, fps: float | None, camera: Camera | None, source: str) -> Frame:
    """A decoded frame line -> validated BODY_25 Frame; raises ValueError/BadMessage."""
    if not isinstance(d, dict):
        raise ValueError("not a JSON object")
    if type(d.get("frame")) is not int:
        raise ValueError('"frame" must be an integer')
    if not 0 <= d["frame"] < INT64:
        raise ValueError(f'"frame" {d["frame"]} outside [0, 2^63)')
    if type(d.get("t_ns")) is int:
        t_ns = d["t_ns"]
    elif type(d.get("t")) in (int, float) and math.isfinite(d["t"]) and abs(d["t"]) < MAX_T_S:
        t_ns = round(d["t"] * 1e9)
    elif d.get("t") is not None:
        raise ValueError(f'"t" {d["t"]!r} is not a number of seconds within ±{MAX_T_S:g}')
    elif fps:
        t_ns = round(d["frame"] * 1e9 / fps)
        if not -INT64 <= t_ns < INT64:
            raise ValueError(f'frame {d["frame"]} at {fps} fps is beyond the int64 clock')
    else:
        raise ValueError('no "t" and no fps in the header')
    k = len(LAYOUTS[layout])
    meta = d.get("meta") or {}
    if type(meta) is not dict:
        raise ValueError('"meta" must be an object')
    arrays, meta = {}, dict(meta)
    extra = meta.pop("arrays", None) or {}
    if type(extra) is not dict:
        raise ValueError('"meta" "arrays" must be an object {name: {"dtype", "data"}}')
    kp2 = _rows(d.get("keypoints2d"), k, 3, "keypoints2d")
    arrays["keypoints2d"] = kp2 if layout == "BODY_25" else to_body25(kp2, layout)
    if d.get("keypoints3d") is not None:
        kp3 = _rows(d["keypoints3d"], k, 3, "keypoints3d", allow_null=True)
        if layout != "BODY_25":
            present = np.concatenate([kp3, kp3.any(1, keepdims=True).astype(np.float32)], 1)
            kp3 = to_body25(present, layout)[:, :3]
        arrays["keypoints3d"] = kp3
    for key, dtype in (("contacts", np.float32), ("contact_state", np.bool_)):
        if key in d:
            v = d[key]
            if not isinstance(v, dict) or set(v) != set(FOOT_POINTS):
                raise ValueError(f"{key} needs the keys {', '.join(FOOT_POINTS)}")
            if dtype is np.bool_ and not all(isinstance(v[n], bool) for n in FOOT_POINTS):
                raise ValueError(f"{key} values must be true/false")
            if dtype is not np.bool_:
                _numbers([[v[n] for n in FOOT_POINTS]], key)
            arrays[key] = np.array([v[n] for n in FOOT_POINTS], dtype)
    names = None
    for key, width in (("joints", 3), ("rotations", 4)):
        if key in d:
            v = d[key]
            if not isinstance(v, dict):
                raise ValueError(f"{key} must be an object {{name: [...]}}")
            arrays[key] = _rows(list(v.values()), len(v), width, key)
            names = names or list(v)
    if names is not None:
        meta["joint_names"] = names
    if "root" in d:
        _numbers([d["root"]], "root")
        arrays["root"] = _array(d["root"], np.float32, "root")
    for key in ("lag_frames", "floor"):
        if key in d:
            meta[key] = d[key]
    if len(extra) > MAX_ARRAYS:
        raise ValueError(f'"meta" "arrays": {len(extra)} arrays, at most {MAX_ARRAYS}')
    for name, spec in extra.items():
        if type(spec) is not dict or spec.get("dtype") not in DTYPES or "data" not in spec:
            raise ValueError(f'"meta" "arrays" {name}: want {{"dtype": one of {", ".join(sorted(DTYPES))}, "data"}}')
        arrays[name] = _array(spec["data"], spec["dtype"], name)
        if arrays[name].dtype == object:
            raise ValueError(f'"meta" "arrays" {name}: data is not a (rectangular) array of numbers')
    for key in [k for k in d if k not in KNOWN]:       # file order: deterministic
        meta[key] = d[key]
    cam = d.get("camera")
    if cam is not None:
        camera = _camera(cam)
    f = Frame(frame=d["frame"], t_ns=int(t_ns), source=str(d.get("source") or source), camera=camera,
              arrays=arrays, meta=meta)
    return validate(f, source)


@dataclass(frozen=True)
class JsonlSourceOptions:
    path: str = option(REQUIRED, "the .jsonl file (jsonl:FILE)")
    fps: float | None = option(None, 'frame rate when lines have no "t" and the header no fps '
                                     '(default: the run\'s --fps)', "frames/s")
    people: int = replay_people_option()


@dataclass(frozen=True)
class JsonlSinkOptions:
    path: str = option(REQUIRED, "the .jsonl file to write, its folder made (jsonl:FILE)")
    fps: float | None = option(None, "the header's fps when the frames' timestamps do not tell "
                                     "(one frame); else the first two frames decide", "frames/s")


class JsonlSource(Source):
    """path -- the .jsonl file; fps -- used when lines have no "t" and the header no fps;
    people -- for a file written with --people N: lines of one frame index are that frame's
    people; 1 keeps the first (lowest slot), N > 1 makes a people frame (stream/people.py) of
    up to N; fast -- no pacing (lossless replay)."""
    Options = JsonlSourceOptions
    emits = None                     # whatever the file holds

    def __init__(self, path: str, fps: float | None = None, people: int = 1, fast: bool = False):
        super().__init__()
        if fps is not None and (why := check_fps(fps)) is not None:
            raise ConfigError(f"jsonl: {why}")
        if type(people) is not int or not 1 <= people <= MAX_PEOPLE:
            raise ConfigError(f"jsonl: people must be an integer in [1, {MAX_PEOPLE}], not {people!r}")
        self.path, self.fps, self.fast, self.people = Path(path), fps, bool(fast), people

    @classmethod
    def from_spec(cls, arg: str, run: RunOptions = RunOptions(), **params) -> "JsonlSource":
        if not arg:
            raise ConfigError("jsonl: needs a file, e.g. jsonl:take.jsonl")
        return cls(arg, **{"fps": run.fps, **params})

    def _header(self, line: str) -> tuple[dict | None, str]:
        try:
            h = json.loads(line)
        except (ValueError, RecursionError):
            return None, "not JSON"
        if not isinstance(h, dict) or h.get("format") != FORMAT:
            return None, f'first line is not a header {{"format": "{FORMAT}", ...}}'
        if h.get("version") != VERSION:
            raise SourceError(f"{self.path}:1: format version {h.get('version')!r}, this build reads {VERSION}")
        if h.get("layout", "BODY_25") not in LAYOUTS:
            raise SourceError(f"{self.path}:1: unknown layout {h.get('layout')!r}; known: {', '.join(LAYOUTS)}")
        return h, ""

    def frames(self) -> Iterator[Frame]:
        try:
            fh = open(self.path, "rb")
        except OSError as e:
            raise SourceError(f"jsonl: cannot open {self.path}: {e.strerror}") from None
        return paced(by_frame(self._read(fh), self.people, self.counters), self.fast,
                     start_ns=self.start_at_ns)

    def _read(self, fh) -> Iterator[Frame]:
        source = f"jsonl:{self.path}"
        layout, fps, camera = "BODY_25", self.fps, None
        with fh:
            for n, raw in enumerate(_lines(fh), 1):
                where = f"{self.path}:{n}"
                if raw is None:
                    self.reject(where, f"line over {MAX_LINE_BYTES} bytes; skipped")
                    continue
                try:
                    line = raw.decode("utf-8").strip()
                except UnicodeDecodeError:
                    self.reject(where, "not UTF-8 text")
                    continue
                if not line:
                    continue
                if n == 1:
                    h, why = self._header(line)
                    if h is not None:
                        layout = h.get("layout", "BODY_25")
                        if h.get("fps") is not None:
                            why = check_fps(h["fps"])
                            if why is None:
                                fps = h["fps"]
                            else:
                                self.reject(where, f"header {why}; ignored")
                        cam = h.get("camera")
                        try:
                            camera = None if cam is None else _camera(cam, "header camera")
                        except ValueError as e:
                            self.reject(where, f"{e}; ignored")
                        continue
                    self.reject(where, f"{why}; reading on without one")
                try:
                    yield parse_frame(json.loads(line), layout, fps, camera, source)
                except BadMessage as e:
                    self.reject(where, e.why)
                except RecursionError:
                    self.reject(where, "not JSON (nested too deep)")
                except (ValueError, TypeError, KeyError) as e:
                    self.reject(where, str(e) if not isinstance(e, json.JSONDecodeError) else f"not JSON ({e})")


def _lines(fh) -> Iterator[bytes | None]:
    """The file's lines, each at most MAX_LINE_BYTES (None stands for a longer one, skipped
    without holding it in memory)."""
    while True:
        raw = fh.readline(MAX_LINE_BYTES + 1)
        if not raw:
            return
        if len(raw) > MAX_LINE_BYTES and not raw.endswith(b"\n"):
            while True:                           # the rest of that line
                more = fh.readline(MAX_LINE_BYTES)
                if not more or more.endswith(b"\n"):
                    break
            yield None
            continue
        yield raw


def cut_to_last_line(path: Path) -> tuple[int, int]:
    """Truncate `path` after its last newline (a crash may leave half a line); returns
    (bytes kept, bytes cut). Reads backwards in blocks: a long file costs no more."""
    with open(path, "r+b") as fh:
        size = end = fh.seek(0, 2)
        keep = 0
        while end > 0:
            start = max(0, end - 65536)
            fh.seek(start)
            i = fh.read(end - start).rfind(b"\n")
            if i >= 0:
                keep = start + i + 1
                break
            end = start
        if keep < size:
            fh.truncate(keep)
    return keep, size - keep


class JsonlSink(FileSink):
    """path -- the .jsonl file to write (its folder is made); fps -- for the header when the
    frames' timestamps do not tell (the first two frames' t_ns decide otherwise).

    Restarted by the supervisor (restart_count > 0), it appends to what the crashed
    incarnation wrote, after cutting a half-written last line: no second header, nothing lost."""
    takes_people = True             # writes a people frame itself (stream/people.py)
    kind = "jsonl"
    Options = JsonlSinkOptions
    emits = ()

    def __init__(self, path: str, fps: float | None = None):
        super().__init__()
        if fps is not None and (why := check_fps(fps)) is not None:
            raise ConfigError(f"jsonl: {why}")
        self.path, self.fps = Path(path), fps
        self._fh = None
        self._first: tuple[Frame, str] | None = None     # (frame, its line)
        self._appending = False                          # a restart: the header is there already
        self.count = 0

    @classmethod
    def from_spec(cls, arg: str, run: RunOptions = RunOptions(), **params) -> "JsonlSink":
        if not arg:
            raise ConfigError("jsonl: needs a file, e.g. jsonl:out.jsonl")
        return cls(arg, **params)

    def setup(self) -> None:
        self._open()

    def _open(self) -> None:
        if self._fh is None:
            path = self.target()
            # line buffered: every finished line is on disk (a crash loses none; tail -f works)
            self._fh = open(path, "a" if self._appending else "w", encoding="utf-8", newline="\n", buffering=1)

    def resume(self) -> Path:
        """A restart appends to the same file, after cutting a half-written last line."""
        kept, cut = cut_to_last_line(self.path)
        self._appending = kept > 0             # nothing kept: not even the header yet
        log.warning("jsonl: restart %d: appending to %s after its %d bytes%s", self.restart_count,
                    self.path, kept, f" (cut a half-written last line of {cut} bytes)" if cut else "")
        return self.path

    @property
    def held_back(self) -> int:
        """Frames taken but not in the file yet: the first one, until the header (which waits
        for the second timestamp) is out."""
        return 1 if self._first is not None else 0

    def last_written(self) -> int | None:
        """The frame index of the file's last line (-1: no frame line yet)."""
        path = Path(self.path)
        if not path.is_file():
            return None
        with open(path, "rb") as fh:
            end = fh.seek(0, 2)
            block = b""
            while end > 0 and block.count(b"\n") < 2:     # the last whole line
                start = max(0, end - 65536)
                fh.seek(start)
                block = fh.read(end - start) + block
                end = start
        lines = block.rstrip(b"\n").rsplit(b"\n", 1)
        try:
            d = json.loads(lines[-1])
        except (ValueError, RecursionError):
            return None
        return d["frame"] if isinstance(d, dict) and type(d.get("frame")) is int else -1

    def write(self, frame: Frame) -> None:
        self._open()
        try:
            # several people (stream/people.py): one line per person, each with its meta.track
            line = "\n".join(frame_line(p) for p in recorded(frame))
        except (TypeError, ValueError) as e:        # meta that JSON cannot hold
            self.reject(f"{self.path} #{frame.frame}", f"not written: {e}")
            return
        if self.count == 0 and self._first is None and not self._appending:
            self._first = (frame, line)           # the header waits for the second timestamp
            return
        if self._first is not None:
            self._start(frame)
        self._fh.write(line + "\n")
        self.count += 1

    def _start(self, second: Frame | None) -> None:
        (first, line), self._first = self._first, None
        fps = self.fps
        if second is not None and second.t_ns > first.t_ns and second.frame > first.frame:
            fps = round(1e9 * (second.frame - first.frame) / (second.t_ns - first.t_ns), 3)
        self._fh.write(header_line(fps, first.camera) + "\n")
        self._fh.write(line + "\n")
        self.count += 1

    def flush(self) -> list[Frame]:
        if self._fh is not None and self._first is not None:
            self._start(None)
        if self._fh is not None:
            self._fh.flush()
        return []

    def teardown(self) -> None:
        if self._fh is not None:
            if self._first is not None:
                self._start(None)
            elif self.count == 0 and not self._appending:
                self._fh.write(header_line(self.fps, None) + "\n")
            self._fh.close()
            self._fh = None
