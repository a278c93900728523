"""Camera calibration files -> `Calibration` (intrinsics, distortion, optional extrinsics).

Formats (docs/formats.md, "Camera calibration files"), chosen by content, not only suffix:
  OpenCV YAML / XML  cv2.FileStorage: camera_matrix, image_width, image_height
                     [, distortion_coefficients] [, rotation (3x3 or rvec), translation_m]
  TOML, ours         [camera] width, height, fx, fy, cx, cy [, dist, rvec, translation_m,
                     camera_height_m, camera_pitch_deg, camera_roll_deg]
  TOML, Pose2Sim     [cam_NN] name, size, matrix, distortions, rotation (rvec), translation (m)
  Qualisys .qca      XML (also the .qca.txt Pose2Sim ships): intrinsics in 1/64 px, principal
                     point shifted by fov_video left/top, camera centre x y z in mm, r11..r33
  JSON               {"width", "height", "fx", "fy", "cx", "cy"} or {"width", "height", "K"}
A file with several cameras (Pose2Sim TOML, .qca) needs a name: `FILE:NAME` (NAME matches
case-, '_'- and leading-zero-blind, so cam1, cam01 and cam_01 are the same), or a 1-based index.

Extrinsics are world -> OpenCV camera (x right, y down, z forward): p_cam = R p_world + t,
metres. The world's up axis is +Z for Pose2Sim and Qualisys (lab frame; z = 0 the lab floor),
`world_up` for ours. Camera height / pitch above a floor come from them only with a floor
level (`camera_floor`): the lab floor is not always what the person stands on.
"""
from __future__ import annotations

import json
import re
import tomllib
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from .errors import CalibrationError
from .messages import Camera

UP_AXES = {"x": (1.0, 0, 0), "y": (0, 1.0, 0), "z": (0, 0, 1.0), "-y": (0, -1.0, 0), "-z": (0, 0, -1.0)}


@dataclass(frozen=True)
class Calibration:
    name: str
    camera: Camera                          # intrinsics, pixels of the calibrated image
    dist: np.ndarray                        # (5,) k1 k2 p1 p2 k3 (OpenCV order), zeros if none
    R: np.ndarray | None = None             # (3, 3) world -> camera
    t_m: np.ndarray | None = None           # (3,)
    up: np.ndarray = field(default_factory=lambda: np.array(UP_AXES["z"]))   # world up (unit)
    height_m: float | None = None           # the floor given directly (our TOML keys)
    pitch_deg: float | None = None
    roll_deg: float | None = None

    @property
    def has_extrinsics(self) -> bool:
        return self.R is not None and self.t_m is not None

    @property
    def centre_m(self) -> np.ndarray:
        """(3,) camera centre in the world."""
        return -self.R.T @ self.t_m

    def floor_pose(self, floor_level_m: float = 0.0) -> tuple[float, float]:
        """(camera height above the plane `up . p = floor_level_m`, pitch in degrees: the optical
        axis below the horizontal, positive looking down), as ReconNode's camera_height_m /
        camera_pitch_deg options mean them (nodes/_floor.py)."""
        n_cam = self.R @ self.up                   # world up in camera coordinates
        pitch = float(np.degrees(np.arcsin(np.clip(-n_cam[2], -1, 1))))
        return float(self.up @ self.centre_m - floor_level_m), pitch

    def roll_deg_from_extrinsics(self) -> float:
        """The camera's roll about its optical axis against the world up, in degrees, as
        ReconNode's camera_roll_deg means it (nodes/_floor.plane_from_pitch): the up seen in
        the image turned from straight up towards +x. Hand-held and tripod cameras are rarely
        level: the pose2sim take's cameras are rolled 13, -3, -3 and -26 degrees."""
        n_cam = self.R @ self.up
        return float(np.degrees(np.arctan2(n_cam[0], -n_cam[1])))

    def for_image(self, width: int, height: int) -> "Calibration":
        """The calibration for an image of width x height: scaled when only the resolution
        differs (same aspect), unchanged when it is a crop (one side equal: the pose2sim
        cam01/cam02 videos are 1080 px wide against 1088 calibrated)."""
        c = self.camera
        if (width, height) == (c.width, c.height):
            return self
        sx, sy = width / c.width, height / c.height
        if width == c.width or height == c.height:
            return replace(self, camera=Camera(int(width), int(height), c.fx, c.fy, c.cx, c.cy))
        return replace(self, camera=Camera(int(width), int(height), c.fx * sx, c.fy * sy, c.cx * sx, c.cy * sy))

    def undistort_px(self, uv_px: np.ndarray) -> np.ndarray:
        """(N, 2) distorted pixels -> (N, 2) ideal pinhole pixels (same K)."""
        uv = np.asarray(uv_px, np.float64).reshape(-1, 2)
        if not self.dist.any() or not len(uv):
            return uv.copy()
        import cv2
        K = self.camera.matrix()
        return cv2.undistortPoints(uv[:, None, :], K, self.dist, P=K).reshape(-1, 2)

    def project(self, p_world_m: np.ndarray) -> np.ndarray:
        """(..., 3) world points -> (..., 2) pixels, distortion applied."""
        p = np.asarray(p_world_m, np.float64)
        q = p.reshape(-1, 3) @ self.R.T + self.t_m
        x, y = q[:, 0] / q[:, 2], q[:, 1] / q[:, 2]
        k1, k2, p1, p2, k3 = self.dist
        r2 = x * x + y * y
        rad = 1 + k1 * r2 + k2 * r2 ** 2 + k3 * r2 ** 3
        xd = x * rad + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
        yd = y * rad + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
        c = self.camera
        return np.stack([c.fx * xd + c.cx, c.fy * yd + c.cy], -1).reshape(p.shape[:-1] + (2,))


def _dist5(d) -> np.ndarray:
    d = np.asarray(d if d is not None else [], np.float64).ravel()
    if len(d) > 5 and np.any(d[5:] != 0):
        raise ValueError("only the 5-term OpenCV distortion (k1 k2 p1 p2 k3) is supported")
    return np.r_[d[:5], np.zeros(5 - min(len(d), 5))]


def _rotation(r) -> np.ndarray:
    r = np.asarray(r, np.float64)
    if r.size == 9:
        return r.reshape(3, 3)
    if r.size == 3:
        import cv2
        return cv2.Rodrigues(r.reshape(3, 1))[0]
    raise ValueError(f"rotation must be a 3x3 matrix or a Rodrigues vector, got {r.size} values")


def _make(name, width, height, K, dist=None, R=None, t=None, up="z", height_m=None, pitch_deg=None,
          roll_deg=None) -> Calibration:
    K = np.asarray(K, np.float64)
    if K.shape != (3, 3) or K[0, 0] <= 0 or K[1, 1] <= 0 or not np.isfinite(K).all():
        raise ValueError("need a 3x3 camera matrix with positive fx, fy")
    if int(width) <= 0 or int(height) <= 0:
        raise ValueError("need the image size (width, height > 0)")
    if up not in UP_AXES:
        raise ValueError(f"world_up must be one of {', '.join(UP_AXES)}, not {up!r}")
    cam = Camera(int(width), int(height), float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]))
    Rm = None if R is None else _rotation(R)
    tm = None if t is None else np.asarray(t, np.float64).reshape(3)
    if (Rm is None) != (tm is None):
        raise ValueError("give both the rotation and the translation, or neither")
    if Rm is not None and not np.allclose(Rm @ Rm.T, np.eye(3), atol=1e-3):
        raise ValueError("the rotation is not orthonormal")
    return Calibration(str(name), cam, _dist5(dist), Rm, tm, np.array(UP_AXES[up], np.float64),
                       None if height_m is None else float(height_m), None if pitch_deg is None else float(pitch_deg),
                       None if roll_deg is None else float(roll_deg))


def _read_qca(text: str) -> list[Calibration]:
    root = ET.fromstring(text)
    out = []
    for cam in root.iter("camera"):
        fov, tr, it = cam.find("fov_video"), cam.find("transform"), cam.find("intrinsic")
        if fov is None or tr is None or it is None:
            raise ValueError(f"camera {cam.get('serial')!r}: needs fov_video, transform and intrinsic")
        g = lambda e, k: float(e.get(k))      # noqa: E731
        left, top = g(fov, "left"), g(fov, "top")
        w, h = int(g(fov, "right") - left + 1), int(g(fov, "bottom") - top + 1)
        fx, fy = g(it, "focalLengthU") / 64, g(it, "focalLengthV") / 64
        cx, cy = g(it, "centerPointU") / 64 - left, g(it, "centerPointV") / 64 - top
        dist = [g(it, "radialDistortion1"), g(it, "radialDistortion2"), g(it, "tangentalDistortion1"),
                g(it, "tangentalDistortion2"), g(it, "radialDistortion3")]
        M = np.array([[g(tr, f"r{i}{j}") for j in (1, 2, 3)] for i in (1, 2, 3)])
        R = np.diag([1.0, -1.0, -1.0]) @ M            # Qualisys camera axes -> OpenCV's
        c_m = np.array([g(tr, "x"), g(tr, "y"), g(tr, "z")]) / 1000.0
        out.append(_make(cam.get("serial") or f"cam{len(out) + 1}", w, h,
                         [[fx, 0, cx], [0, fy, cy], [0, 0, 1]], dist, R, -R @ c_m, "z"))
    if not out:
        raise ValueError("no <camera> in the file")
    return out


def _read_toml(text: str) -> list[Calibration]:
    doc = tomllib.loads(text)
    if "camera" in doc and isinstance(doc["camera"], dict):          # ours
        c = doc["camera"]
        for k in ("width", "height"):
            if k not in c:
                raise ValueError(f"[camera] needs {k}")
        K = c["K"] if "K" in c else [[c["fx"], 0, c["cx"]], [0, c["fy"], c["cy"]], [0, 0, 1]]
        return [_make(c.get("name", "camera"), c["width"], c["height"], K, c.get("dist"), c.get("rotation"),
                      c.get("translation_m"), c.get("world_up", "z"), c.get("camera_height_m"),
                      c.get("camera_pitch_deg"), c.get("camera_roll_deg"))]
    out = []
    for key, c in doc.items():                                       # Pose2Sim's Calib.toml
        if not isinstance(c, dict) or "matrix" not in c:
            continue
        if c.get("fisheye", False):
            raise ValueError(f"[{key}]: fisheye calibrations are not supported")
        w, h = c["size"]
        out.append(_make(c.get("name", key), w, h, c["matrix"], c.get("distortions"), c.get("rotation"),
                         c.get("translation"), "z"))
    if not out:
        raise ValueError("no [camera] table (ours) and no Pose2Sim camera table (with matrix)")
    return out


def _read_opencv(path: Path) -> list[Calibration]:
    import cv2
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    try:
        if not fs.isOpened():
            raise ValueError("cv2.FileStorage cannot open it (not OpenCV YAML/XML)")
        node = lambda *names: next((fs.getNode(n) for n in names if not fs.getNode(n).empty()), None)  # noqa: E731
        K = node("camera_matrix", "cameraMatrix", "K")
        if K is None:
            raise ValueError("no camera_matrix")
        w, h = node("image_width"), node("image_height")
        if w is None or h is None:
            raise ValueError("no image_width / image_height")
        d, r, t = node("distortion_coefficients", "dist_coeffs", "D"), node("rotation", "rvec", "R"), \
            node("translation_m", "tvec", "T")
        up = node("world_up")
        return [_make(path.stem, w.real(), h.real(), K.mat(), None if d is None else d.mat(),
                      None if r is None else r.mat(), None if t is None else t.mat(),
                      "z" if up is None else up.string())]
    finally:
        fs.release()


def _read_json(text: str, stem: str) -> list[Calibration]:
    d = json.loads(text)
    K = d["K"] if "K" in d else [[d["fx"], 0, d["cx"]], [0, d["fy"], d["cy"]], [0, 0, 1]]
    return [_make(d.get("name", stem), d["width"], d["height"], K, d.get("dist"))]


def read_all(path: str | Path) -> list[Calibration]:
    """Every camera in a calibration file (see the module docstring for the formats)."""
    p = Path(path)
    if not p.is_file():
        raise CalibrationError(p, "no such file")
    try:
        text = p.read_text(errors="replace")
        head = text.lstrip()[:4096]
        if head.startswith("<") and "<calibration" in head and "<cameras" in text:
            return _read_qca(text)
        if p.suffix.lower() == ".toml":
            return _read_toml(text)
        if p.suffix.lower() == ".json" or head.startswith("{"):
            return _read_json(text, p.stem)
        return _read_opencv(p)
    except CalibrationError:
        raise
    except (ValueError, KeyError, TypeError, ET.ParseError, tomllib.TOMLDecodeError, json.JSONDecodeError) as e:
        why = f"missing key {e}" if isinstance(e, KeyError) else str(e)
        raise CalibrationError(p, why) from None
    except Exception as e:     # cv2.error and the like, with the file named
        raise CalibrationError(p, f"{type(e).__name__}: {e}") from None


def _norm(name: str) -> str:
    return re.sub(r"(?<![0-9])0+(?=[0-9])", "", re.sub(r"[^a-z0-9]", "", name.lower()))


def load(spec: str | Path) -> Calibration:
    """`FILE` or `FILE:NAME` (NAME, or a 1-based index, picks one camera of several)."""
    spec = str(spec)
    path, name = spec, None
    if not Path(spec).is_file() and ":" in spec:
        path, _, name = spec.rpartition(":")
    cams = read_all(path)
    if name is None:
        if len(cams) > 1:
            raise CalibrationError(path, f"{len(cams)} cameras ({', '.join(c.name for c in cams)}): "
                                         f"pick one as {path}:NAME")
        return cams[0]
    if name.isdigit() and 1 <= int(name) <= len(cams) and not any(_norm(c.name) == _norm(name) for c in cams):
        return cams[int(name) - 1]
    for c in cams:
        if _norm(c.name) == _norm(name):
            return c
    raise CalibrationError(path, f"no camera {name!r}; it has {', '.join(c.name for c in cams)}")
