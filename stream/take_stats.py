"""The figures of one finished take, read back from the JSON-lines file it wrote.

Shared by `planted demo` (its printed summary) and `planted batch` (one summary row per
take), so both report the same numbers from what a user gets on disk:
  frames, fps, person found (>= 8 keypoints with confidence > 0),
  contact share per foot point, contact state changes per second over the 4 foot points,
  foot skate during detected contact: mean foot-point speed in mm/frame, before
  (observed 3D keypoints) and after (reconstructed joints) reconstruction.
"""
from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from .layout import FOOT_POINT_INDEX, FOOT_POINT_JOINTS, FOOT_POINTS


def read_jsonl(path: Path) -> tuple[dict, list[dict]]:
    """Header and frame rows of a planted-frames JSON-lines file."""
    lines = Path(path).read_text().splitlines()
    return json.loads(lines[0]), [json.loads(x) for x in lines[1:] if x.strip()]


def foot_speed_mm(points_m: np.ndarray, contact: np.ndarray) -> float:
    """points_m: (F, 4, 3) foot points; contact: (F, 4) bool. Mean speed (mm/frame) of the
    points over frame pairs in contact at both ends and observed at both ends (finite)."""
    step = np.linalg.norm(np.diff(points_m, axis=0), axis=-1) * 1000.0      # (F-1, 4)
    both = contact[1:] & contact[:-1] & np.isfinite(step)
    return float(step[both].mean()) if both.any() else float("nan")


@dataclass
class TakeFigures:
    frames: int
    fps: float
    person_share: float | None = None             # frames with a person found, 0..1
    contact_share: dict | None = None             # foot point -> share of frames in contact
    contacts_per_s: float | None = None           # contact state changes/s, 4 foot points together
    skate_before_mm: float | None = None          # mm/frame during contact, observed 3D
    skate_after_mm: float | None = None           # mm/frame during contact, reconstructed

    def to_dict(self) -> dict:
        return asdict(self)


def _none_if_nan(x: float) -> float | None:
    return None if x is None or not np.isfinite(x) else float(x)


def tracks_in(jsonl: Path) -> list[int]:
    """The track ids of a file written with --people N (one line per person per frame), in
    order of appearance; [] for a one-person file."""
    _, rows = read_jsonl(jsonl)
    seen = dict.fromkeys(r["meta"]["track"] for r in rows
                         if "slot" in r.get("meta", {}) and "track" in r["meta"])
    return list(seen)


def take_figures(jsonl: Path, track: int | None = None) -> TakeFigures:
    """track -- of a --people file, that person's lines alone (the frames they were captured in)."""
    header, rows = read_jsonl(jsonl)
    if track is not None:
        rows = [r for r in rows if r.get("meta", {}).get("track") == track]
    n = len(rows)
    fig = TakeFigures(frames=n, fps=float(header.get("fps") or 30.0))
    if not n:
        return fig
    person = np.array([sum(k[2] > 0 for k in r["keypoints2d"]) >= 8 for r in rows])
    fig.person_share = float(person.mean())
    state = np.array([[bool(r.get("contact_state", {}).get(p, False)) for p in FOOT_POINTS] for r in rows])
    if any("contact_state" in r for r in rows):
        changes = np.abs(np.diff(state.astype(int), axis=0)).sum(axis=0)
        fig.contact_share = {p: float(s) for p, s in zip(FOOT_POINTS, state.mean(axis=0))}
        fig.contacts_per_s = float(changes.sum() / max(n / fig.fps, 1e-9))
    before = np.full((n, 4, 3), np.nan)
    for i, r in enumerate(rows):
        kp3 = r.get("keypoints3d")
        if kp3:
            for j, k in enumerate(FOOT_POINT_INDEX):
                if kp3[k] is not None:
                    before[i, j] = kp3[k]
    if np.isfinite(before).any() and state.any():
        fig.skate_before_mm = _none_if_nan(foot_speed_mm(before, state))
    if any("joints" in r for r in rows):            # frames before the first person found have none
        after = np.array([[r.get("joints", {}).get(nm, [np.nan] * 3) for nm in FOOT_POINT_JOINTS]
                          for r in rows], float)
        fig.skate_after_mm = _none_if_nan(foot_speed_mm(after, state))
    return fig
