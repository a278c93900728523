"""`openpose:DIR`: a folder of OpenPose `--write_json` files, one frame per file.

Reads  every *.json in DIR (usually `*_keypoints.json`) in natural file-name order
       (`f2` before `f10`), format version 1.3: {"people": [{"pose_keypoints_2d": [x, y, c] * 25}]}.
Emits  one Frame per file: frame = position in that order, t_ns = frame / fps, layout BODY_25
       (a BODY_25B folder is mapped by name, stream/layout.py), keypoints2d (25, 3) float32
       of the performer, meta {"people": n, "file": name, "detector_layout": ..., "tracking",
       "track"}.

- Several people: every good person of every file is tracked (nodes/tracking.py: stable
  track ids, a constant-velocity gate of max_speed body sizes per second, a track kept
  through max_lost_s of misses). The whole take is read first; the performer is the track
  with the most prominence summed over the take (box diagonal x centrality x confidence;
  `person=N`: the N-th), then, when its track ends, the most prominent one going on after it.
  meta["tracking"] says per frame none | new | tracked | lost | reacquired and meta["track"]
  the performer's track id (-1 none); a frame where the performer is not seen carries no
  person (all confidences 0), never a bystander.
- `people: []` is a frame with no detection: all confidences 0, still emitted.
- An unreadable or corrupt file is rejected (one line naming the file, counted) and
  emitted as a frame with no detection, so the timeline stays intact. A bad person entry
  (wrong count, non-numbers, NaN, beyond ±1e6 px) is rejected alone and the file's other
  people are kept; an empty entry (no body keypoints: a face- or hand-only detection) is
  no person and no rejection.
- layout = BODY_25 | BODY_25B | auto (default): auto looks at the first readable frames;
  BODY_25 puts the eyes (15, 16) beside the nose, BODY_25B puts the ankles there, a body
  height away. When that is not clear it stays BODY_25.
- camera: None unless width and height are given; fx from fx (fy = fx, centre in the middle
  unless cx/cy are given) or else from hfov_deg (default 60).
"""
from __future__ import annotations

import json
import logging
import math
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import numpy as np

from planted.nodes.base import Source
from planted.nodes.tracking import (Crowd, Tracker, max_lost_s_option, max_speed_option, people_option,
                                    plan_performer, plan_states)
from planted.stream.people import MAX_PEOPLE, pack
from planted.stream.errors import BadMessage, ConfigError, SourceError
from planted.stream.layout import K25, to_body25
from planted.stream.messages import INT64, Camera, Frame, empty_keypoints, make_camera
from planted.stream.options import REQUIRED, RunOptions, option
from planted.stream.recording import paced

log = logging.getLogger("planted")
LAYOUTS = ("BODY_25", "BODY_25B")


def natural_key(name: str) -> list:
    """'f10.json' sorts after 'f2.json'; ties fall back to the plain name."""
    return [int(p) if p.isdigit() else p for p in re.split(r"(\d+)", name)] + [name]


MAX_FILE_BYTES = 64 * 1024 * 1024      # an OpenPose frame is a few KB; more is not one
MAX_PEOPLE = 1000
MAX_PX = 1e6                           # |x|, |y| of a keypoint (stream/messages.py LIMITS)


def _person(p, i: int) -> np.ndarray | None:
    """One entry of "people" -> (25, 3) float32, or None when it has no body keypoints
    (OpenPose writes [] for a person found only by the face or hand detector). Raises
    ValueError naming what is wrong."""
    kp = p.get("pose_keypoints_2d", p.get("pose_keypoints")) if isinstance(p, dict) else None
    if isinstance(kp, list) and not kp:
        return None
    if not isinstance(kp, list) or len(kp) != 3 * K25:
        n = len(kp) if isinstance(kp, list) else "no"
        raise ValueError(f"person {i}: pose_keypoints_2d has {n} values, want {3 * K25}")
    if not all(type(v) in (int, float) for v in kp):
        raise ValueError(f"person {i}: pose_keypoints_2d holds non-numbers")
    try:
        a = np.array(kp, np.float64).reshape(K25, 3)
    except OverflowError:               # an integer beyond float64
        raise ValueError(f"person {i}: pose_keypoints_2d holds a number too large") from None
    if not np.isfinite(a).all():
        raise ValueError(f"person {i}: pose_keypoints_2d holds NaN or inf")
    if np.abs(a[:, :2]).max() > MAX_PX:
        raise ValueError(f"person {i}: a keypoint beyond ±{MAX_PX:g} px")
    a[:, 2] = np.clip(a[:, 2], 0.0, 1.0)
    a[a[:, 2] == 0] = 0.0
    return a.astype(np.float32)


def read_people(path: Path, on_bad=None) -> tuple[list[np.ndarray], list[int]]:
    """One OpenPose JSON file -> ([(25, 3) float32 per person], [person_id per person]).
    Raises ValueError naming what is wrong with the file; a bad person entry is passed to
    on_bad(why) and left out (default: raise), so the good people in a file are kept."""
    try:
        if path.stat().st_size > MAX_FILE_BYTES:
            raise ValueError(f"{path.stat().st_size} bytes, over the {MAX_FILE_BYTES}-byte limit")
        doc = json.loads(path.read_bytes())
    except OSError as e:
        raise ValueError(f"cannot read: {e.strerror or e}") from None
    except UnicodeDecodeError:
        raise ValueError("not JSON (not UTF-8 text)") from None
    except json.JSONDecodeError as e:
        raise ValueError(f"not JSON ({e})") from None
    except RecursionError:
        raise ValueError("not an OpenPose file: nested too deep") from None
    except ValueError as e:             # an integer of more than 4300 digits, and the size above
        raise ValueError(f"not JSON ({e})" if "digits" in str(e) else str(e)) from None
    if not isinstance(doc, dict) or not isinstance(doc.get("people"), list):
        raise ValueError('not an OpenPose file: no "people" list')
    if len(doc["people"]) > MAX_PEOPLE:
        raise ValueError(f"{len(doc['people'])} people, at most {MAX_PEOPLE}")
    people, ids = [], []
    for i, p in enumerate(doc["people"]):
        try:
            a = _person(p, i)
        except ValueError as e:
            if on_bad is None:
                raise
            on_bad(str(e))
            continue
        if a is None:
            continue
        people.append(a)
        pid = p.get("person_id", -1)
        pid = pid[0] if isinstance(pid, list) and pid else pid
        ids.append(pid if type(pid) is int and -INT64 <= pid < INT64 else -1)
    return people, ids


def _size(kp: np.ndarray) -> tuple[float, np.ndarray] | None:
    """(bounding-box diagonal px, centre (2,)) of the detected keypoints, or None."""
    m = kp[:, 2] > 0
    if not m.any():
        return None
    lo, hi = kp[m, :2].min(0), kp[m, :2].max(0)
    return float(np.hypot(*(hi - lo))), (lo + hi) / 2


def guess_layout(people: list[np.ndarray]) -> str | None:
    """BODY_25 or BODY_25B from where keypoints 15/16 sit; None if unclear.

    First by their distance to the nose (BODY_25: the eyes, beside it; BODY_25B: the ankles,
    far from it); when the nose is rarely seen (a person filmed from behind), by their height
    against keypoints 11/14 (BODY_25: eyes far above the ankles; BODY_25B: ankles below the
    left hip and the right knee), in body sizes, image y down."""
    near_nose, above = [], []
    for kp in people:
        s = _size(kp)
        if s is None or s[0] <= 0:
            continue
        for j in (15, 16):
            if kp[j, 2] < 0.2:
                continue
            if kp[0, 2] >= 0.2:
                near_nose.append(np.hypot(*(kp[j, :2] - kp[0, :2])) / s[0])
            low = [kp[k, 1] for k in (11, 14) if kp[k, 2] >= 0.2]
            if low:
                above.append((np.mean(low) - kp[j, 1]) / s[0])
    if len(near_nose) >= 3:
        r = float(np.median(near_nose))
        return "BODY_25" if r < 0.15 else "BODY_25B" if r > 0.4 else None
    if len(above) >= 3:
        r = float(np.median(above))
        return "BODY_25" if r > 0.4 else "BODY_25B" if r < 0.0 else None
    return None


@dataclass(frozen=True)
class OpenPoseOptions:
    dir: str = option(REQUIRED, "the folder of OpenPose JSON files (openpose:DIR), read in natural order")
    fps: float = option(30.0, "frame rate for the timestamps (the files have none; default: the "
                              "run's --fps, else 30)", "frames/s")
    layout: str = option("auto", "keypoint layout of the files; auto guesses from up to 60 files spread over the take",
                         choices=("auto", *LAYOUTS))
    width: int | None = option(None, "image width, for a camera (with height); none: no intrinsics", "px")
    height: int | None = option(None, "image height", "px")
    fx: float | None = option(None, "focal length x (default: from hfov_deg)", "px")
    fy: float | None = option(None, "focal length y (default: fx)", "px")
    cx: float | None = option(None, "principal point x (default: the image centre)", "px")
    cy: float | None = option(None, "principal point y (default: the image centre)", "px")
    hfov_deg: float = option(60.0, "horizontal field of view when fx is not given", "deg")
    person: int = option(0, "which person is the performer: 0 the most prominent over the take "
                            "(largest, most central, most confident), 1 the next, ...")
    max_speed: float = max_speed_option()
    max_lost_s: float = max_lost_s_option()
    people: int = people_option()


class OpenPoseSource(Source):
    """dir -- folder of OpenPose JSON; fps -- frame rate for t_ns (default 30); layout --
    BODY_25 | BODY_25B | auto; width, height (+ fx, fy, cx, cy or hfov_deg) -- the camera;
    person, max_speed, max_lost_s -- who the performer is and how tracks are kept
    (nodes/tracking.py); people -- N > 1: every frame is a people frame (stream/people.py) of
    up to N tracks (nodes/tracking.py Crowd, ranked by the take's summed prominence);
    fast -- no pacing (lossless replay)."""
    Options = OpenPoseOptions
    emits = ("keypoints2d",)

    def __init__(self, dir: str, fps: float = 30.0, layout: str = "auto", width: int | None = None,
                 height: int | None = None, fx: float | None = None, fy: float | None = None,
                 cx: float | None = None, cy: float | None = None, hfov_deg: float = 60.0,
                 person: int = 0, max_speed: float = 6.0, max_lost_s: float = 1.0,
                 people: int = 1, fast: bool = False):
        super().__init__()
        if type(fps) not in (int, float) or not (math.isfinite(fps) and 1e-3 <= fps <= 1e6):
            raise ConfigError(f"openpose: fps must be a number in [0.001, 1e6], not {fps!r}")
        if layout not in LAYOUTS + ("auto",):
            raise ConfigError(f"openpose: layout must be one of {', '.join(LAYOUTS)}, auto; not {layout!r}")
        if (width is None) != (height is None):
            raise ConfigError("openpose: give both width and height for the camera, or neither")
        self.dir, self.fps, self.layout, self.fast = Path(dir), float(fps), layout, bool(fast)
        self.camera = None
        if type(person) is not int or person < 0:
            raise ConfigError(f"openpose: person must be an integer >= 0, not {person!r}")
        for name, v in (("hfov_deg", hfov_deg), ("max_speed", max_speed), ("max_lost_s", max_lost_s)):
            if type(v) not in (int, float) or not (math.isfinite(v) and v > 0):
                raise ConfigError(f"openpose: {name} must be a positive number, not {v!r}")
        if not hfov_deg < 180:
            raise ConfigError(f"openpose: hfov_deg must be below 180, not {hfov_deg!r}")
        if width is not None:
            if type(width) is not int or type(height) is not int or width < 1 or height < 1:
                raise ConfigError(f"openpose: width and height must be positive integers, not {width!r}, {height!r}")
            cam = Camera.from_fov(width, height, hfov_deg)
            fx = cam.fx if fx is None else fx
            try:
                self.camera = make_camera(width, height, fx, fx if fy is None else fy,
                                          cam.cx if cx is None else cx, cam.cy if cy is None else cy, "openpose")
            except BadMessage as e:
                raise ConfigError(str(e)) from None
        self.person, self.max_speed, self.max_lost_s = person, float(max_speed), float(max_lost_s)
        if type(people) is not int or not 1 <= people <= MAX_PEOPLE:
            raise ConfigError(f"openpose: people must be an integer in [1, {MAX_PEOPLE}], not {people!r}")
        self.people = people

    @classmethod
    def from_spec(cls, arg: str, run: RunOptions = RunOptions(), **params) -> "OpenPoseSource":
        if not arg:
            raise ConfigError("openpose: needs a folder, e.g. openpose:out/json")
        return cls(arg, **{**({"fps": run.fps} if run.fps else {}), **params})

    def files(self) -> list[Path]:
        if not self.dir.is_dir():
            raise SourceError(f"openpose: no folder {self.dir}")
        files = sorted((p for p in self.dir.iterdir() if p.suffix.lower() == ".json" and p.is_file()),
                       key=lambda p: natural_key(p.name))
        if not files:
            raise SourceError(f"openpose: no .json files in {self.dir}")
        return files

    def _detect_layout(self, files: list[Path]) -> str:
        if self.layout != "auto":
            return self.layout
        seen = []
        for p in files[:: max(1, len(files) // 60)][:60]:    # spread over the take: the start may lack a face
            try:
                seen += read_people(p, lambda why: None)[0]
            except ValueError:
                continue
        guess = guess_layout(seen)
        if guess is None:
            log.info("openpose: %s: layout not clear from the keypoints, reading it as BODY_25 "
                     "(set layout=BODY_25B if it is)", self.dir)
            return "BODY_25"
        return guess

    def _read_all(self, files: list[Path]) -> list[tuple[list[np.ndarray] | None, list[str]]]:
        """Per file: (its good people, or None when rejected whole; why each was rejected)."""
        out = []
        for path in files:
            bad: list[str] = []
            try:
                people, _ = read_people(path, bad.append)
            except ValueError as e:
                out.append((None, [str(e)]))
            else:
                out.append((people, bad))
        return out

    def frames(self) -> Iterator[Frame]:
        files = self.files()
        layout = self._detect_layout(files)
        source = f"openpose:{self.dir}"
        # Read the whole take first: tracks over all of it, then the performer by the take's
        # summed prominence (nodes/tracking.py plan_performer), so a bystander alone in the
        # first frames is not locked on to.
        read = self._read_all(files)
        wh = (self.camera.width, self.camera.height) if self.camera is not None else None
        tracker = Tracker(self.fps, self.max_speed, self.max_lost_s, wh)
        ids = [tracker.update(people or []) for people, _ in read]
        totals = {t.id: t.prominence for t in [*tracker.tracks.values(), *tracker.ended]}
        if self.people > 1:
            self.tracks = len(totals)
            yield from paced(self._people_frames(files, read, ids, totals, tracker, layout, source),
                             self.fast, start_ns=self.start_at_ns)
            return
        want = plan_performer(ids, totals, self.person)
        states = plan_states(ids, want)
        self.tracks = len(totals)

        def gen():
            for i, (path, (people, bad), w, state) in enumerate(zip(files, read, want, states)):
                meta, people = self._file_meta(path, people, bad, layout)
                meta.update(tracking=state, track=w)
                kp = _body25(people, ids[i].index(w) if w in ids[i] else None, layout)
                self.counters[f"tracking_{state}"] += 1
                yield Frame(frame=i, t_ns=round(i * 1e9 / self.fps), source=source, camera=self.camera,
                            arrays={"keypoints2d": kp}, meta=meta)
        yield from paced(gen(), self.fast, start_ns=self.start_at_ns)

    def _file_meta(self, path, people, bad, layout) -> tuple[dict, list]:
        """One file's frame meta, its rejections reported and counted; (meta, people or [])."""
        meta = {"file": path.name, "people": 0, "detector_layout": layout}
        if people is None:
            self.reject(str(path), bad[0])
            meta["rejected"] = True
            return meta, []
        for why in bad:
            self.reject(str(path), why)
        meta["people"] = len(people)
        return meta, people

    def _people_frames(self, files, read, ids, totals, tracker, layout, source) -> Iterator[Frame]:
        """--people N: one people frame per file, up to N tracks, each alive from its first to
        its last sighting (the whole take is known: no track is held past its last frame)."""
        last = {}
        for f, row in enumerate(ids):
            for t in row:
                if t is not None:
                    last[t] = f
        crowd = Crowd(tracker, self.people, rank=totals)
        for i, (path, (people, bad)) in enumerate(zip(files, read)):
            meta, people = self._file_meta(path, people, bad, layout)
            alive = {t for t, end in last.items() if end >= i and t not in crowd.given_up}
            alive = {t for t in alive if t in ids[i] or t in crowd.slots}
            persons = []
            for slot, track, k, state in crowd.assign(ids[i], people, alive):
                kp = _body25(people, k, layout)
                self.counters[f"tracking_{state}"] += 1
                persons.append(Frame(i, 0, arrays={"keypoints2d": kp},
                                     meta={**meta, "tracking": state, "track": track, "slot": slot}))
            base = Frame(frame=i, t_ns=round(i * 1e9 / self.fps), source=source, camera=self.camera, meta=meta)
            yield pack(base, persons)


def _body25(people: list, k: int | None, layout: str) -> np.ndarray:
    """(25, 3) person k of a file in BODY_25 order, or no keypoints when k is None."""
    if k is None:
        return empty_keypoints()
    return to_body25(people[k], layout) if layout != "BODY_25" else people[k]
