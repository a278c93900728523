"""BlazePose GHUM on onnxruntime: one image in, BODY_25 2D keypoints and camera-frame 3D out.

Reads a BGR image (any size) and the camera intrinsics; returns `PoseResult` with
keypoints2d (25, 3) [x_px, y_px, conf] and keypoints3d (25, 3) metres in the camera frame
(x right, y down, z forward; missing rows zero), plus per-stage timings. This is the paper's
pose-estimation step (Zou et al. 2020, Sec. 3: OpenPose 2D + HMR 3D), done here by BlazePose.

Stages, after MediaPipe's pose_landmark graph (Bazarevsky et al. 2020, "BlazePose"):
  region    person detector (first frame, or after tracking is lost) or the previous frame's
            auxiliary landmarks 33/34 -> rotated square ROI -> 256x256 crop (cv2.warpAffine)
  inference the landmark model (models/pose_landmark_{full,lite}.onnx)
  post      heatmap refinement, crop -> image pixels, sigmoid visibility/presence into
            confidence, world landmarks -> camera frame (translation fit, docs/pose.md), BODY_25
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from planted.nodes import tracking
from planted.nodes.contacts import open_session
from planted.stream.errors import SourceError
from planted.stream.layout import to_body25
from planted.stream.messages import Camera
from planted.stream.paths import MODELS_DIR

MODELS = MODELS_DIR
LANDMARK_MODELS = {"full": "pose_landmark_full.onnx", "lite": "pose_landmark_lite.onnx",
                   "heavy": "pose_landmark_heavy.onnx"}
DETECTOR_MODEL = "pose_detection.onnx"
DET_SIZE = 224          # detector input, letterboxed square
LM_SIZE = 256           # landmark model input crop
HM_SIZE = 64            # landmark heatmap side
N_LM = 33               # BlazePose landmarks; rows 33, 34 are the auxiliary ROI points


def sigmoid(x: np.ndarray) -> np.ndarray:
    return 1.0 / (1.0 + np.exp(-np.clip(x, -80.0, 80.0)))


def ssd_anchors() -> np.ndarray:
    """(2254, 2) anchor centres, normalised. MediaPipe SsdAnchors with strides 8, 16, 32, 32, 32,
    two anchors per layer, fixed size 1: the three stride-32 layers share a 7x7 grid (6 each)."""
    out = []
    for fm, per_cell in ((28, 2), (14, 2), (7, 6)):
        c = (np.arange(fm) + 0.5) / fm
        xy = np.stack(np.meshgrid(c, c), -1).reshape(-1, 2)    # row-major: y outer, x inner
        out.append(np.repeat(xy, per_cell, axis=0))
    return np.concatenate(out).astype(np.float32)


@dataclass(frozen=True, slots=True)
class Roi:
    """Rotated square region in image pixels: centre, side, rotation (rad, clockwise on screen)."""
    cx: float
    cy: float
    size: float
    rotation: float

    @classmethod
    def from_points(cls, centre: np.ndarray, scale_pt: np.ndarray, enlarge: float) -> "Roi":
        """Centre at `centre` (px); side 2*|scale_pt - centre|*enlarge; rotated so the
        centre->scale_pt vector points up (MediaPipe AlignmentPointsRects, target 90 deg)."""
        d = scale_pt - centre
        rot = math.pi / 2 - math.atan2(-d[1], d[0])
        rot = (rot + math.pi) % (2 * math.pi) - math.pi
        return cls(float(centre[0]), float(centre[1]), float(2 * np.hypot(*d) * enlarge), rot)

    def crop_to_image(self, n: int) -> np.ndarray:
        """(2, 3) affine: n x n crop pixels -> image pixels."""
        c, s = math.cos(self.rotation), math.sin(self.rotation)
        r = np.array([[c, -s], [s, c]]) * (self.size / n)
        t = np.array([self.cx, self.cy]) - r @ np.array([n / 2, n / 2])
        return np.hstack([r, t[:, None]])


@dataclass(slots=True)
class PoseResult:
    keypoints2d: np.ndarray           # (25, 3) float32 x_px, y_px, conf; missing = 0
    keypoints3d: np.ndarray           # (25, 3) float32 metres, camera frame; missing row = 0
    landmarks: np.ndarray             # (33, 3) float32 BlazePose order, x_px, y_px, conf
    world_m: np.ndarray               # (33, 3) float32 camera-aligned, origin mid-hip, metres
    presence: float                   # pose flag in [0, 1]
    roi: Roi | None
    detected: bool                    # the detector ran on this frame
    timings_ms: dict = field(default_factory=dict)
    tracking: str = "none"            # the performer's state (nodes/tracking.py STATES)
    track: int = -1                   # the performer's track id, -1 none

    @property
    def found(self) -> bool:
        return self.roi is not None


def _session(path: Path, threads: int):
    if not path.is_file():
        raise SourceError(f"pose model {path} is missing (see models/POSE_MODEL.md to rebuild it)")
    return open_session(path, threads)     # threads 1: steadier p99 on a 2-core box (docs/pose.md)


class BlazePose:
    """Stateful single-performer estimator: tracks the region and the performer.

    The performer (docs/pose.md "Who is the performer"): the first person found, the most
    prominent detection (largest ROI x centrality; `person` = N: the N-th); kept by a
    nodes/tracking.py Track: a landmark result whose root jumps beyond the gate (max_speed body
    sizes per second at fps) is someone else, and the detector looks for the performer near
    their predicted root; not found: no person, state "lost"; back within max_lost_s: the
    same track id ("reacquired"); after that the next person found is a new performer.

    model          full (default) | lite | heavy (if converted): accuracy vs speed; auto: full,
                   lite while `light` is set (the video source sets it while it runs late)
    min_detection  detector score to accept a person (MediaPipe: 0.5)
    min_presence   pose flag below which tracking is lost and the detector runs again (0.5)
    refine         heatmap refinement of x, y (MediaPipe: kernel 7, min confidence 0.5)
    """

    def __init__(self, model: str = "full", *, threads: int = 1, min_detection: float = 0.5,
                 min_presence: float = 0.5, refine: bool = True, nms_iou: float = 0.3,
                 person: int = 0, max_speed: float = 6.0, max_lost_s: float = 1.0, fps: float = 30.0,
                 models_dir: Path = MODELS):
        if model not in LANDMARK_MODELS and model != "auto":
            raise SourceError(f"unknown pose model {model!r}; choose from {', '.join(LANDMARK_MODELS)}, auto")
        # auto: full, and lite while `light` is set (a paced source that runs late sets it)
        self.landmark = _session(Path(models_dir) / LANDMARK_MODELS["full" if model == "auto" else model], threads)
        self.landmark_lite = _session(Path(models_dir) / LANDMARK_MODELS["lite"], threads) if model == "auto" else None
        self.light = False
        self.detector = _session(Path(models_dir) / DETECTOR_MODEL, threads)
        self._lm_outputs = [o.name for o in self.landmark.get_outputs()]
        self.anchors = ssd_anchors()
        self.min_detection, self.min_presence = min_detection, min_presence
        self.refine, self.nms_iou = refine, nms_iou
        self._track: Roi | None = None
        self.stats = {"detector_runs": 0, "lost": 0, "rejected_jumps": 0}
        self.person, self.max_speed, self.max_lost_s, self.fps = int(person), max_speed, max_lost_s, fps
        self.performer: tracking.Track | None = None
        self.gate = True                             # False: no performer gate (the baseline of eval tracking)
        self.next_id = 0
        self.chosen = 0                              # performers chosen so far

    def reset(self) -> None:
        """Forget the region and the performer (a new take); track ids keep counting."""
        self._track = None
        self.performer = None
        self.chosen = 0

    # --- region -----------------------------------------------------------------------------
    def detect(self, image: np.ndarray) -> Roi | None:
        """Best person (weighted NMS over the top cluster) -> ROI in image pixels, or None."""
        rois = self.detect_all(image, 1)
        return rois[0][0] if rois else None

    def detect_all(self, image: np.ndarray, max_people: int = 8) -> list[tuple[Roi, float]]:
        """Every person the detector finds, best score first: [(ROI in image px, score)].
        Weighted NMS cluster by cluster: the best remaining box and all candidates with IoU >
        nms_iou with it are averaged with their scores as weights, then removed."""
        h, w = image.shape[:2]
        s = DET_SIZE / max(h, w)
        nw, nh = max(1, round(w * s)), max(1, round(h * s))
        ox, oy = (DET_SIZE - nw) // 2, (DET_SIZE - nh) // 2
        small = cv2.resize(image, (nw, nh), interpolation=cv2.INTER_AREA)
        box = np.zeros((DET_SIZE, DET_SIZE, 3), np.uint8)          # letterbox, zero border
        box[oy:oy + nh, ox:ox + nw] = small
        x = (box[None, :, :, ::-1].astype(np.float32) * (2 / 255.0) - 1.0)   # RGB in [-1, 1]
        raw, logits = self.detector.run(None, {"input_1": x})
        self.stats["detector_runs"] += 1
        score = sigmoid(logits[0, :, 0])
        cand = np.flatnonzero(score >= self.min_detection)
        if not len(cand):
            return []
        raw = raw[0] / DET_SIZE
        cxy = raw[:, 0:2] + self.anchors
        half = 0.5 * raw[:, 2:4]
        boxes = np.hstack([cxy - half, cxy + half])                 # (N, 4) x0 y0 x1 y1
        kps = raw[:, 4:12].reshape(-1, 4, 2) + self.anchors[:, None, :]
        cand = cand[np.argsort(-score[cand])]
        out = []
        while len(cand) and len(out) < max_people:
            b, top = boxes[cand], boxes[cand[0]]
            inter = np.prod(np.clip(np.minimum(b[:, 2:], top[2:]) - np.maximum(b[:, :2], top[:2]), 0, None), 1)
            area = np.prod(b[:, 2:] - b[:, :2], 1)
            iou = inter / np.maximum(area + np.prod(top[2:] - top[:2]) - inter, 1e-9)
            near = iou > self.nms_iou
            near[0] = True
            cluster = cand[near]
            wts = score[cluster] / score[cluster].sum()             # MediaPipe WEIGHTED NMS
            kp = np.tensordot(wts, kps[cluster], axes=1)            # (4, 2) normalised
            kp_px = (kp * DET_SIZE - [ox, oy]) / s                  # letterbox removal
            out.append((Roi.from_points(kp_px[0], kp_px[1], 1.25), float(score[cand[0]])))
            cand = cand[~near]
        return out

    def crop(self, image: np.ndarray, roi: Roi) -> tuple[np.ndarray, np.ndarray]:
        """(1, 256, 256, 3) RGB float in [0, 1], and the (2, 3) crop->image affine."""
        a = roi.crop_to_image(LM_SIZE)
        patch = cv2.warpAffine(image, a, (LM_SIZE, LM_SIZE),
                               flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                               borderMode=cv2.BORDER_REPLICATE)
        return patch[None, :, :, ::-1].astype(np.float32) * (1 / 255.0), a

    # --- main entry -------------------------------------------------------------------------
    def landmarks(self, image: np.ndarray, roi: Roi, camera: Camera, detected: bool,
                   tm: dict) -> tuple[PoseResult, Roi] | None:
        """The landmark model on one ROI -> (result, next frame's ROI), or None (no pose flag)."""
        x, a = self.crop(image, roi)
        ti = time.perf_counter()
        sess = self.landmark_lite if self.light and self.landmark_lite is not None else self.landmark
        out = dict(zip(self._lm_outputs, sess.run(self._lm_outputs, {"input_1": x})))
        tm["inference"] = tm.get("inference", 0.0) + (time.perf_counter() - ti) * 1e3
        if float(out["Identity_1"].ravel()[0]) < self.min_presence:
            return None
        tp = time.perf_counter()
        got = self._decode(out, a, roi, image.shape, camera, detected)
        tm["post"] = tm.get("post", 0.0) + (time.perf_counter() - tp) * 1e3
        return got

    def _accepts(self, kp2d: np.ndarray) -> bool:
        """Is this the performer? Anyone when there is none yet; else within the track's gate."""
        if self.performer is None or not self.gate:
            return tracking.box(kp2d) is not None
        return self.performer.gate(tracking.Seen.of(kp2d), self.max_speed / self.fps)

    def _ranked(self, rois: list[tuple[Roi, float]], shape: tuple) -> list[Roi]:
        """Detections to try: near the performer's predicted root, nearest first (at most 2);
        with no performer, the most prominent (largest, most central) first, `person` = N
        taking the N-th at the very first choice."""
        h, w = shape[:2]
        if not self.gate:                            # as before tracking: the best score
            return [r for r, _ in rois[:1]]
        if self.performer is None:
            half = np.array([w, h]) / 2
            prom = [r.size * (1 - 0.75 * min(1.0, float(np.hypot(*(([r.cx, r.cy] - half) / half))) / math.sqrt(2)))
                    for r, _ in rois]
            order = [rois[i][0] for i in np.argsort(prom)[::-1]]
            if self.chosen == 0 and self.person:
                order = order[min(self.person, len(order) - 1):][:1]
            return order[:2]
        t = self.performer
        # the detector ROI side is about 1.4 body sizes; twice the gate radius is generous
        limit = 2 * t.step_limit(self.max_speed / self.fps) * t.size
        d = [float(np.hypot(r.cx - t.predicted()[0], r.cy - t.predicted()[1])) for r, _ in rois]
        return [rois[i][0] for i in np.argsort(d) if d[i] <= limit][:2]

    def __call__(self, image: np.ndarray, camera: Camera) -> PoseResult:
        """image: (H, W, 3) uint8 BGR. Returns the performer tracked or detected in it, or no
        person (found False, tracking "lost" or "none") when they are not in this image."""
        tm: dict[str, float] = {}
        t0 = time.perf_counter()
        detected = False
        got = None
        if self._track is not None:                  # tracked ROI first
            got = self.landmarks(image, self._track, camera, False, tm)
            if got is None or not self._accepts(got[0].keypoints2d):
                if got is not None:
                    self.stats["rejected_jumps"] += 1    # the ROI slid onto someone else
                got = None
                self.stats["lost"] += 1
        if got is None:                              # then the detector, on this same frame
            td = time.perf_counter()
            rois = self.detect_all(image)
            tm["detect"] = (time.perf_counter() - td) * 1e3
            detected = True
            for roi in self._ranked(rois, image.shape):
                got = self.landmarks(image, roi, camera, True, tm)
                if got is not None and self._accepts(got[0].keypoints2d):
                    break
                got = None
        tm["region"] = (time.perf_counter() - t0) * 1e3 - tm.get("inference", 0.0) - tm.get("post", 0.0)
        if got is None:
            self._track = None
            t = self.performer
            state = "none"
            if t is not None:
                t.missed += 1
                state = "lost"
                if t.missed > round(self.max_lost_s * self.fps) and self.gate:
                    self.performer = None            # gone too long: the next person is new
            tm.setdefault("post", 0.0)
            z = np.zeros((25, 3), np.float32)
            return PoseResult(z, z.copy(), np.zeros((N_LM, 3), np.float32),
                              np.zeros((N_LM, 3), np.float32), 0.0, None, detected, tm, state,
                              t.id if t is not None else -1)
        res, self._track = got
        kp = res.keypoints2d
        if self.performer is None:
            self.performer = tracking.Track(self.next_id, kp, tracking.root_px(kp), tracking.size_px(kp),
                                            box=tracking.box(kp))
            self.next_id += 1
            self.chosen += 1
            res.tracking = "new"
        else:
            res.tracking = "reacquired" if self.performer.missed else "tracked"
            self.performer.update(kp)
        res.track = self.performer.id
        res.timings_ms = tm
        return res

    # --- post -------------------------------------------------------------------------------
    def _decode(self, out: dict, a: np.ndarray, roi: Roi, shape: tuple, camera: Camera,
                detected: bool) -> tuple[PoseResult, Roi]:
        lm = out["Identity"].reshape(39, 5)
        xy = lm[:, :2] / LM_SIZE                                    # (39, 2) crop-normalised
        if self.refine and "Identity_3" in out:
            xy = refine_from_heatmap(xy, out["Identity_3"][0])
        xy_px = (xy * LM_SIZE) @ a[:, :2].T + a[:, 2]               # (39, 2) image pixels
        conf = landmark_confidence(lm[:N_LM, 3], lm[:N_LM, 4])
        h, w = shape[:2]
        inside = (xy_px[:N_LM, 0] >= 0) & (xy_px[:N_LM, 0] < w) & (xy_px[:N_LM, 1] >= 0) & (xy_px[:N_LM, 1] < h)
        conf = np.where(inside, conf, 0.0)                          # BODY_25 has no off-image points
        kp33 = np.column_stack([xy_px[:N_LM], conf]).astype(np.float32)
        c, s = math.cos(roi.rotation), math.sin(roi.rotation)
        world = out["Identity_4"].reshape(39, 3)[:N_LM].astype(np.float64)
        world[:, :2] = world[:, :2] @ np.array([[c, -s], [s, c]]).T  # undo the crop rotation
        cam = place_world(world, kp33[:, :2], conf, camera)
        kp3 = np.zeros((N_LM, 4), np.float32)
        if cam is not None:
            kp3[:, :3], kp3[:, 3] = cam, (cam[:, 2] > 0.05)         # a point behind the lens is noise
        presence = float(out["Identity_1"].ravel()[0])
        k3 = to_body25(kp3, "BLAZEPOSE_33")
        k3 = np.where(k3[:, 3:] > 0, k3[:, :3], 0.0).astype(np.float32)
        res = PoseResult(to_body25(kp33, "BLAZEPOSE_33"), k3, kp33, world.astype(np.float32),
                         presence, roi, detected)
        return res, Roi.from_points(xy_px[33], xy_px[34], 1.25)   # next frame: the auxiliary points


def landmark_confidence(vis_logit: np.ndarray, pres_logit: np.ndarray) -> np.ndarray:
    """(33,) confidence = sigmoid(visibility) * sigmoid(presence): visible AND in frame."""
    return (sigmoid(vis_logit) * sigmoid(pres_logit)).astype(np.float32)


def refine_from_heatmap(xy: np.ndarray, hm: np.ndarray, kernel: int = 7,
                        min_conf: float = 0.5) -> np.ndarray:
    """xy: (L, 2) crop-normalised; hm: (64, 64, L) logits. Weighted mean of the sigmoid heatmap in a
    kernel x kernel window at each landmark, where the window's max >= min_conf (MediaPipe's rule,
    including its cell-index (not cell-centre) coordinates and the window clipped at the border)."""
    n = hm.shape[-1]
    cell = np.floor(xy * HM_SIZE).astype(int)                       # (L, 2) col, row
    off = np.arange(kernel) - kernel // 2
    cols, rows = cell[:, 0:1] + off, cell[:, 1:2] + off             # (L, k)
    valid = ((cols >= 0) & (cols < HM_SIZE))[:, None, :] & ((rows >= 0) & (rows < HM_SIZE))[:, :, None]
    ci, ri = np.clip(cols, 0, HM_SIZE - 1), np.clip(rows, 0, HM_SIZE - 1)
    vals = hm[ri[:, :, None], ci[:, None, :], np.arange(n)[:, None, None]]   # (L, k, k)
    wgt = sigmoid(vals) * valid
    tot = wgt.sum((1, 2))
    ok = (wgt.max((1, 2)) >= min_conf) & (tot > 0) & (cell >= 0).all(1) & (cell < HM_SIZE).all(1)
    mx = (wgt * cols[:, None, :]).sum((1, 2)) / np.maximum(tot, 1e-9)
    my = (wgt * rows[:, :, None]).sum((1, 2)) / np.maximum(tot, 1e-9)
    out = xy.copy()
    out[ok] = np.column_stack([mx, my])[ok] / HM_SIZE
    return out


def ray_rotation(direction: np.ndarray) -> np.ndarray:
    """(3, 3) the rotation taking the optical axis (0, 0, 1) onto `direction` (3,), about their
    common perpendicular (no roll)."""
    d = np.asarray(direction, np.float64) / max(np.linalg.norm(direction), 1e-12)
    v = np.array([-d[1], d[0], 0.0])                # (0, 0, 1) x d
    s, c = np.linalg.norm(v), d[2]
    if s < 1e-9:
        return np.eye(3)
    vx = np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])
    return np.eye(3) + vx + vx @ vx * ((1.0 - c) / s ** 2)


def place_world(world_m: np.ndarray, uv_px: np.ndarray, w: np.ndarray, camera: Camera) -> np.ndarray | None:
    """(N, 3) camera-frame landmarks: the world landmarks turned onto the viewing ray, then
    translated (`fit_translation`). BlazePose gives the 3D as seen from straight ahead of its
    crop: a person off the image centre is seen along a ray turned from the optical axis, and
    the pose placed without that turn disagrees with its own 2D by the ray's angle (on the real
    4-camera take this made the fit worse than its input; turned: eval real video, K, live
    PA-MPJPE 82.6 -> 81.8 mm, docs/eval-real.md). None where no translation fits."""
    t = fit_translation(world_m, uv_px, w, camera)
    if t is None:
        return None
    turned = world_m @ ray_rotation(t).T
    t = fit_translation(turned, uv_px, w, camera)
    return None if t is None else turned + t


def fit_translation(world_m: np.ndarray, uv_px: np.ndarray, w: np.ndarray, camera: Camera,
                    min_conf: float = 0.5) -> np.ndarray | None:
    """Camera-frame translation t (3,) m so that world_m + t projects onto uv_px through K.

    world_m: (N, 3) metric, camera-aligned axes; uv_px: (N, 2); w: (N,) confidences.
    Scale stays 1: the world landmarks are metric, and under perspective a scale and the depth
    cannot be told apart from 2D alone. Linear weighted least squares on the projection equations
    multiplied out by depth (docs/pose.md); None if fewer than 4 confident points or t_z <= 0.
    """
    use = w >= min_conf
    if use.sum() < 4:
        return None
    X, Y, Z = world_m[use].T
    du, dv = uv_px[use, 0] - camera.cx, uv_px[use, 1] - camera.cy
    zeros, ones = np.zeros_like(du), np.ones_like(du)
    A = np.concatenate([np.column_stack([camera.fx * ones, zeros, -du]),
                        np.column_stack([zeros, camera.fy * ones, -dv])])
    b = np.concatenate([du * Z - camera.fx * X, dv * Z - camera.fy * Y])
    sw = np.sqrt(np.concatenate([w[use], w[use]]))
    t, *_ = np.linalg.lstsq(A * sw[:, None], b * sw, rcond=None)
    return t if t[2] > 0.1 else None
