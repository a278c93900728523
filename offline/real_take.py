"""The pose2sim balancing take (../shared/data/multiview/pose2sim_balancing) as a reference:
loading and associating the four views' OpenPose JSON, the triangulated reference and its
support surface and contacts, and BlazePose on the videos (cached). Used by models/eval_real.py;
docs/eval-real.md says what each step does and why."""
from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from planted.offline import triangulate as T
from planted.offline.mocap import CONTACT_HEIGHT_M, CONTACT_SPEED_MPS
from planted.stream import calibration
from planted.stream.layout import FOOT_POINT_INDEX, to_body25
from planted.stream.messages import Camera
from planted.stream.paths import REPO, SHARED_DATA

TAKE_DIR = SHARED_DATA / "multiview" / "pose2sim_balancing"
CACHE = REPO / "data-cache" / "eval-real"
FPS = 60.0
VIDEO_OFFSET = 1            # OpenPose JSON frame f shows video frame f + 1 (the data README)


@dataclass
class Take:
    views: list                     # stream.calibration.Calibration per camera
    kp25: np.ndarray                # (V, F, 25, 3) BODY_25 detections of the associated participant
    kp25b: np.ndarray               # (V, F, 25, 3) the same, BODY_25B (as triangulated)
    choice: np.ndarray              # (V, F) chosen person index, -1 none
    people_per_frame: np.ndarray    # (V, F) detected people


@dataclass
class Reference:
    X_m: np.ndarray                 # (F, 25, 3) BODY_25, lab frame (metres, Z up), NaN missing
    support_m: float                # support surface height (lab z)
    height_m: np.ndarray            # (F, 4) foot points above it
    contacts: np.ndarray            # (F, 4) bool
    defined: np.ndarray             # (F, 4) bool: the foot point is triangulated
    tri: T.Result


def load_take(root: Path = TAKE_DIR, frames: int | None = None) -> Take:
    from planted.nodes.openpose_source import read_people
    views = calibration.read_all(root / "Calib.qca.txt")
    people = []
    for v in range(len(views)):
        files = sorted((root / "pose" / f"cam{v + 1:02d}_json").glob("*.json"))[:frames]
        seq = []
        for p in files:
            try:
                found = read_people(p)[0]
            except ValueError:
                found = []
            seq.append([k for k in found if (k[:, 2] > 0).sum() >= 3])     # empty entries out
        people.append(seq)
    choice = T.associate(views, people)
    kp25b = T.pick(people, choice, 25)
    kp25 = np.stack([[to_body25(k, "BODY_25B") for k in kv] for kv in kp25b])
    counts = np.array([[len(p) for p in seq] for seq in people])
    return Take(views, kp25, kp25b, choice, counts)


def tracker_agreement(v: int, kp25: np.ndarray) -> float:
    """Share of frames where OpenPoseSource's main-person tracker (one view alone; layout given:
    its auto-detection reads cam03/cam04 as BODY_25) picks the person the views agree on."""
    from planted.nodes.openpose_source import OpenPoseSource
    src = OpenPoseSource(str(TAKE_DIR / "pose" / f"cam{v + 1:02d}_json"), fps=FPS, layout="BODY_25B", fast=True)
    same = [np.allclose(f["keypoints2d"], kp25[f.frame]) for f in src.frames() if f.frame < len(kp25)]
    return float(np.mean(same)) if same else float("nan")


def _body25_3d(X_b25b: np.ndarray) -> np.ndarray:
    ok = np.isfinite(X_b25b).all(-1)
    out = np.stack([to_body25(np.c_[np.nan_to_num(x), o], "BODY_25B") for x, o in zip(X_b25b, ok)])
    return np.where(out[..., 3:] > 0, out[..., :3], np.nan).astype(np.float64)


def smooth(x: np.ndarray, sigma_f: float = 2.0) -> np.ndarray:
    """Gaussian smoothing along axis 0, NaN-aware (for velocities of a noisy reference)."""
    r = int(3 * sigma_f)
    k = np.exp(-0.5 * (np.arange(-r, r + 1) / sigma_f) ** 2)
    ok = np.isfinite(x)
    num = np.apply_along_axis(lambda a: np.convolve(a, k, "same"), 0, np.where(ok, x, 0.0))
    den = np.apply_along_axis(lambda a: np.convolve(a, k, "same"), 0, ok.astype(float))
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(den > 0.3 * k.sum(), num / den, np.nan)


def reference_contacts(X_m: np.ndarray, fps: float = FPS):
    """(F, 25, 3) lab-frame joints -> (support level, heights (F, 4), contacts (F, 4), defined (F, 4))."""
    feet = X_m[:, FOOT_POINT_INDEX]
    sm = smooth(feet)
    speed = np.linalg.norm(np.gradient(sm, axis=0) * fps, axis=-1)           # (F, 4) m/s
    z = np.where(np.isfinite(speed) & (speed < CONTACT_SPEED_MPS), sm[..., 2], np.nan)
    with np.errstate(all="ignore"):
        lowest = np.nanmin(z, 1)                                  # (F,) the lowest still point
    support = float(np.nanmedian(lowest)) if np.isfinite(lowest).any() else float(np.nanmin(feet[..., 2]))
    h = z - support
    with np.errstate(invalid="ignore"):
        ground = np.clip(np.nanpercentile(h, 2, axis=0), 0.0, 0.06)
        contacts = (h - ground < CONTACT_HEIGHT_M) & (speed < CONTACT_SPEED_MPS)
    return support, feet[..., 2] - support, contacts & np.isfinite(h), np.isfinite(feet).all(-1)


def reference(take: Take, exclude: int | None = None, opts: T.Options = T.Options()) -> Reference:
    use = None if exclude is None else np.arange(len(take.views)) != exclude
    tri = T.triangulate(take.views, take.kp25b, opts, use)
    X = _body25_3d(tri.X_m)
    support, h, c, d = reference_contacts(X)
    return Reference(X, support, h, c, d, tri)


# ---- BlazePose on the videos (cached) --------------------------------------------------------
def blazepose_video(v: int, frames: int | None = None, log=print) -> dict:
    """BlazePose (nodes/pose.py) on cam0{v+1}.mp4: keypoints2d (F, 25, 3), landmarks (F, 33, 3),
    world (F, 33, 3), image size. Cached in data-cache/eval-real/ (the pose model is the slow part;
    the camera-frame 3D is re-fitted per intrinsics by `video_kp3d`)."""
    import cv2
    path = TAKE_DIR / "videos" / f"cam{v + 1:02d}.mp4"
    cf = CACHE / f"{path.stem}-blazepose-full.npz"
    if cf.exists():
        z = np.load(cf)
        if frames is None or len(z["kp2d"]) >= frames:
            return {k: z[k][:frames] if z[k].ndim > 1 else z[k] for k in z.files}
    from planted.nodes.pose import BlazePose
    pose = BlazePose("full", threads=1)
    cap = cv2.VideoCapture(str(path))
    kp2, lm, wd = [], [], []
    try:
        while frames is None or len(kp2) < frames:
            ok, image = cap.read()
            if not ok:
                break
            h, w = image.shape[:2]
            res = pose(image, Camera.from_fov(w, h, 60.0))
            kp2.append(res.keypoints2d)
            lm.append(res.landmarks)
            wd.append(res.world_m)
    finally:
        cap.release()
    out = {"kp2d": np.array(kp2, np.float32), "landmarks": np.array(lm, np.float32),
           "world": np.array(wd, np.float32), "size": np.array([w, h])}
    if frames is None:
        CACHE.mkdir(parents=True, exist_ok=True)
        np.savez_compressed(cf, **out)
    if log:
        log(f"  BlazePose on {path.name}: {len(kp2)} frames (cached in {cf.relative_to(REPO)})")
    return out


def video_kp3d(bp: dict, camera: Camera) -> np.ndarray:
    """Camera-frame BODY_25 3D for these intrinsics: BlazePose's placement, as the video
    source does it (nodes/pose.py BlazePose._decode: turned onto the viewing ray, translated)."""
    from planted.nodes.pose import place_world
    out = np.zeros(bp["kp2d"].shape, np.float32)
    for f, (lm, world) in enumerate(zip(bp["landmarks"], bp["world"].astype(np.float64))):
        cam = place_world(world, lm[:, :2], lm[:, 2], camera)
        if cam is None:
            continue
        kp3 = np.zeros((len(lm), 4), np.float32)
        kp3[:, :3], kp3[:, 3] = cam, cam[:, 2] > 0.05
        k3 = to_body25(kp3, "BLAZEPOSE_33")
        out[f] = np.where(k3[:, 3:] > 0, k3[:, :3], 0.0)
    return out


def on_person(kp2d: np.ndarray, ref: Reference, view, offset: int, max_px: float = 60.0) -> np.ndarray:
    """(F_ref,) bool: the detection is the participant (median 2D distance to the reference
    projected under max_px). BlazePose tracks one person and can follow a bystander."""
    F = min(len(kp2d) - offset, len(ref.X_m))
    k = kp2d[offset:offset + F]
    e = np.linalg.norm(k[..., :2] - view.project(np.nan_to_num(ref.X_m[:F])), axis=-1)
    e = np.where((k[..., 2] > 0) & np.isfinite(ref.X_m[:F]).all(-1), e, np.nan)
    with np.errstate(all="ignore"):
        med = np.nanmedian(e, 1)
    out = np.zeros(len(ref.X_m), bool)
    out[:F] = med < max_px
    return out


def masked(ref: Reference, keep: np.ndarray) -> Reference:
    """The reference with the frames not in keep (F,) left out of every score."""
    return replace(ref, X_m=np.where(keep[:, None, None], ref.X_m, np.nan), contacts=ref.contacts & keep[:, None],
                   defined=ref.defined & keep[:, None])


def video_size(v: int) -> tuple[int, int]:
    import cv2
    cap = cv2.VideoCapture(str(TAKE_DIR / "videos" / f"cam{v + 1:02d}.mp4"))
    try:
        return int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
    finally:
        cap.release()
