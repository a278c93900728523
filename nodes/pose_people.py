"""Several people per image with BlazePose (`--people N` on video:, webcam:, oakd).

Reads one BGR image; returns up to N people, each (slot, track id, PoseResult or None, state)
(nodes/tracking.py Crowd: a slot per chosen track, states new | tracked | lost | reacquired).

Per frame (docs/people.md):
  regions    every chosen person found in the last frame has a region (the landmark model's
             auxiliary points, as in single-person tracking): one landmark run per region
  detector   on the full frame: on the same frame when a person slipped out of their region,
             every frame while nobody is found (as the single-person path does), and every
             `detect_every` frames (default 5: 6 times a second at 30 fps) while a slot is
             free or a chosen person is missing; a detection
             over someone already found (its centre inside their box) is skipped, the others
             get a landmark run each, best score first, at most (free slots + 1)
  duplicates two results whose boxes overlap by IoU > 0.5, or whose roots are within a quarter
             body size, are one person (two regions on the same body): the first is kept
             (regions in slot order, then detections)
  identity   the Tracker gates and assigns every result (no jump faster than a person), the
             Crowd keeps the chosen tracks in their slots and fills free ones by prominence
So with N people in view and all found, the cost is N landmark runs a frame and no detector.
"""
from __future__ import annotations

import time

import numpy as np

from planted.nodes import tracking
from planted.nodes.pose import BlazePose, PoseResult, Roi
from planted.stream.messages import Camera

DUPLICATE_IOU = 0.5
DUPLICATE_ROOT = 0.25        # body sizes


def _roi_inside(roi: Roi, box: np.ndarray | None) -> bool:
    return box is not None and box[0] <= roi.cx <= box[2] and box[1] <= roi.cy <= box[3]


class MultiPose:
    """pose -- the BlazePose whose models, detector and decoding are used (its own
    single-performer state is not); n -- people at most; detect_every -- frames between
    detector runs while someone is missing; fps, max_speed, max_lost_s -- the tracker's gate."""

    def __init__(self, pose: BlazePose, n: int, *, detect_every: int = 5, fps: float = 30.0,
                 max_speed: float = 6.0, max_lost_s: float = 1.0):
        self.pose, self.n, self.detect_every = pose, int(n), max(1, int(detect_every))
        self.fps, self.max_speed, self.max_lost_s = fps, max_speed, max_lost_s
        self.stats = {"detector_runs": 0, "landmark_runs": 0, "duplicates": 0}
        self.reset()

    def reset(self) -> None:
        """Forget regions and tracks (a new take); track ids keep counting, so downstream a new
        person never continues someone else's state."""
        old = getattr(self, "tracker", None)
        self._next_id = old.next_id if old is not None else getattr(self, "_next_id", 0)
        self.tracker: tracking.Tracker | None = None
        self.crowd: tracking.Crowd | None = None
        self.regions: dict[int, Roi] = {}            # chosen track id -> this frame's region
        self.since_detect = self.detect_every        # detect on the first frame

    def __call__(self, image: np.ndarray, camera: Camera) -> tuple[list, dict, bool]:
        """image: (H, W, 3) uint8 BGR -> ([(slot, track, PoseResult | None, state)] in slot
        order, timings_ms {region, inference, post[, detect]}, whether the detector ran)."""
        h, w = image.shape[:2]
        if self.tracker is None:
            self.tracker = tracking.Tracker(self.fps, self.max_speed, self.max_lost_s, (w, h))
            self.tracker.next_id = self._next_id
            self.crowd = tracking.Crowd(self.tracker, self.n)
        tm: dict[str, float] = {}
        t0 = time.perf_counter()
        found: list[tuple[PoseResult, Roi, int]] = []      # (result, next region, track it came from)
        for track, roi in self.regions.items():
            got = self.pose.landmarks(image, roi, camera, False, tm)
            self.stats["landmark_runs"] += 1
            if got is not None and tracking.box(got[0].keypoints2d) is not None:
                found.append((*got, track))
        self.since_detect += 1
        detected = False
        # at once when someone just slipped out of their region or nobody is found (as the
        # single-person path does), else at the cadence while a slot is free
        just_lost = len(found) < len(self.regions)
        if len(found) < self.n and (just_lost or not found or self.since_detect >= self.detect_every):
            detected, self.since_detect = True, 0
            td = time.perf_counter()
            rois = self.pose.detect_all(image)
            tm["detect"] = (time.perf_counter() - td) * 1e3
            self.stats["detector_runs"] += 1
            budget = self.n - len(found) + 1
            for roi, _score in rois:
                if budget <= 0:
                    break
                if any(_roi_inside(roi, tracking.box(r.keypoints2d)) for r, _, _ in found):
                    continue                             # someone already found
                got = self.pose.landmarks(image, roi, camera, True, tm)
                self.stats["landmark_runs"] += 1
                budget -= 1
                if got is not None and tracking.box(got[0].keypoints2d) is not None:
                    found.append((*got, -1))
        found = self._unique(found)
        tm["region"] = (time.perf_counter() - t0) * 1e3 - tm.get("inference", 0.0) - tm.get("post", 0.0)
        tm.setdefault("post", 0.0)
        people = [r.keypoints2d for r, _, _ in found]
        out, self.regions = [], {}
        assigned = self.crowd.step(people)
        self.tracker.ended.clear()                   # live: ended tracks are not looked at again
        for slot, track, k, state in assigned:
            res = None
            if k is not None:
                res, nxt, _ = found[k]
                res.tracking, res.track = state, track
                self.regions[track] = nxt
            out.append((slot, track, res, state))
        return out, tm, detected

    def _unique(self, found: list) -> list:
        """Drop results that are an earlier one again (regions in slot order come before
        detections): boxes overlapping by IoU > 0.5, or roots within a quarter of the earlier
        one's body size."""
        keep: list = []
        for item in found:
            kp = item[0].keypoints2d
            b, r = tracking.box(kp), tracking.root_px(kp)
            if any(tracking.iou(b, tracking.box(k[0].keypoints2d)) > DUPLICATE_IOU or
                   np.hypot(*(r - tracking.root_px(k[0].keypoints2d))) < DUPLICATE_ROOT * tracking.size_px(k[0].keypoints2d)
                   for k in keep):
                self.stats["duplicates"] += 1
                continue
            keep.append(item)
        return keep
