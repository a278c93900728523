"""World frame and floor for the reconstruction node (a static camera is assumed).

The floor is a plane in the camera frame (x right, y down, z forward): height of a point
h(p) = n . p + d, n unit and pointing up, d = camera height above the floor (m). World frame
(metres, Y up, floor at y = 0): Y = n, Z = the camera's viewing direction projected onto the
floor, X = Y x Z (right-handed; +X is the camera's left), origin = the point of the floor
below the camera (then slid along the floor as the tilt is refined, see `step`). So
p_world = R_wc (p_cam - o).

Sources (reported in messages as meta["floor"]["source"]):
  options   camera_height_m and camera_pitch_deg (and camera_roll_deg, else 0) given: held as given
  depth     a robust plane fit to observed 3D foot points in contact (OAK-D depth: keypoints3d
            in the camera frame, the same code path as any 3D keypoints)
  contacts  the same fit to the reconstructed foot points in contact (2D / BlazePose input)
  default   before any fit: the floor under the lowest foot point, normal along the body's
            mean spine direction (`bootstrap`); no floor terms are used then
The fit is iteratively reweighted (Huber) least squares on the newest `buffer` contact points,
first from `min_points` (8: two or three stances) and, while young (`young_s` after the first
fit), refitted on every frame that brings contact points, then every `refit_frames` frames: a
dash's stances are 2-3 frames in 10, and with 20 points and a refit every 10 contact frames its
first fit came 20-50 frames in, the body-up prior 8-21 degrees off until then (the fit along
its path: 1-6). Young, every fit replaces the estimate; after that the next
`tilt_refits - 1` are blended in at `rate`; then the tilt is held (turning the world frame
would move every planted foot) and only the height keeps being refined, until `hold_s`
seconds after the first fit, when everything is held. With too little spread (one foot
position) only the height is fitted and the normal stays at its prior (level, or the pitch option);
along a straight path the normal is the prior turned to contain the path.
The world frame of the output follows the estimate at a bounded rate (`step`), turning about
a planted foot: it never jumps and never slides that foot.
If the camera moves after the floor is held, the world frame is wrong by that motion: feet
hover or sink and contacts stop pinning them to y = 0; reset() (a seek, a gap) refits.
"""
from __future__ import annotations

import numpy as np


def plane_from_pitch(height_m: float, pitch_deg: float, roll_deg: float = 0.0) -> tuple[np.ndarray, float]:
    """Camera `height_m` above the floor, looking down by `pitch_deg`, turned about its optical
    axis by `roll_deg` (the angle `FloorEstimate.info` reports: the floor's up seen in the image
    turns from straight up towards +x). A roll left out puts the floor wrong by tan(roll) x
    the sideways distance: the real take's cam04 is rolled 26 degrees (docs/eval-real.md)."""
    th, ro = np.radians(pitch_deg), np.radians(roll_deg)
    return np.array([np.sin(ro) * np.cos(th), -np.cos(ro) * np.cos(th), -np.sin(th)]), float(height_m)


# tan(forward lean) per m/s of horizontal speed, fitted on the training mocap (offline/mocap
# train split: run 12 deg at 2.7 m/s, dash 14-19 deg, walk 4 deg at 1.2 m/s): a runner's
# spine is not the vertical, and the floor's normal prior must not lean with it.
LEAN_PER_MPS = 0.06


def upright(up_cam: np.ndarray, velocity_mps: np.ndarray | None) -> np.ndarray:
    """(3,) the body's up with the lean of its motion removed: up - LEAN_PER_MPS x the
    velocity across it (velocity_mps: (3,) root velocity, camera frame; None: none)."""
    u = up_cam / np.linalg.norm(up_cam)
    if velocity_mps is None or not np.isfinite(velocity_mps).all():
        return u
    v = velocity_mps - (velocity_mps @ u) * u
    g = u - LEAN_PER_MPS * v
    return g / np.linalg.norm(g)


def fit_plane(pts: np.ndarray, prior_n: np.ndarray, min_spread_m: float = 0.15,
              huber_m: float = 0.02, iters: int = 5) -> tuple[np.ndarray, float]:
    """Robust plane through pts (N, 3), normal oriented like prior_n. Returns (n, d)."""
    w = np.ones(len(pts))
    n = prior_n / np.linalg.norm(prior_n)
    for _ in range(iters):
        c = (w[:, None] * pts).sum(0) / w.sum()
        q = pts - c
        cov = (w[:, None, None] * q[:, :, None] * q[:, None, :]).sum(0) / w.sum()
        ev, evec = np.linalg.eigh(cov)
        if np.sqrt(ev[1]) >= min_spread_m:         # two in-plane directions are spread out
            n = evec[:, 0] * np.sign(evec[:, 0] @ prior_n or 1.0)
        elif np.sqrt(ev[2]) >= min_spread_m:       # a straight path: the floor contains it
            e = evec[:, 2]
            m = prior_n - (prior_n @ e) * e        # the prior, tilted to contain the path
            n = m / max(np.linalg.norm(m), 1e-12)  # (removes a runner's forward lean)
        d = -float(n @ c)
        r = pts @ n + d
        w = np.where(np.abs(r) > huber_m, huber_m / np.maximum(np.abs(r), 1e-12), 1.0)
    return n, d


class FootLift:
    """A vertical offset of the output that puts the feet in contact on the fitted floor.

    A body reconstructed at the wrong depth along the camera's rays has its planted feet
    above or below the floor by about camera height x depth error (a runner 9 % too near a
    camera 1.7 m high: 15 cm above it); a floor term pulls only the foot and bends the leg
    (PA-MPJPE cost, docs/recon.md). Instead the whole emitted body moves along the floor's
    normal: the pose, its image-free metrics and the foot speeds along the floor do not change.
    `update(heights_m)` per emitted frame takes the world heights (P,) of its foot points
    in contact before the offset (none: the offset holds) and moves it towards their median, at
    `rate` per frame and at most `max_step_m` (the fitted floor passes through the foot points
    in contact, and the floor terms hold them at 0 too; the mocap's are 0-1 cm above its floor).
    Measured (docs/recon.md): rate 0.5 and 3 cm against 0.7 and 5 cm, 1.0 and 10 cm: the
    faster ones hardly lower the foot height further and bob the body more. While the floor
    is young (`update(..., young=True)`: before the first fit and 2 s after it, the world frame
    still turning towards the fits) the offset moves at `young_rate`, at most `young_max_step_m`:
    a dash's stances, 2-3 frames each, come 0.1-0.2 m apart in height on a floor not settled yet
    (dash foot height 33 / 19 -> 27 / 16 mm novel / test, root vertical acceleration error
    +0.3 mm/frame^2 pooled; 1.0 and 10 cm: 19 / 17 mm, +0.9 to +1.3).
    """

    def __init__(self, rate: float = 0.5, max_step_m: float = 0.03, max_lift_m: float = 1.0,
                 young_rate: float = 0.7, young_max_step_m: float = 0.05):
        self.rate, self.max_step_m, self.max_lift_m = rate, max_step_m, max_lift_m
        self.young_rate, self.young_max_step_m = young_rate, young_max_step_m
        self.reset()

    def reset(self) -> None:
        self.value_m = 0.0

    def update(self, heights_m: np.ndarray, young: bool = False) -> float:
        h = np.asarray(heights_m, np.float64)
        h = h[np.isfinite(h)]
        if len(h):
            rate, max_step = (self.young_rate, self.young_max_step_m) if young else (self.rate, self.max_step_m)
            target = float(np.clip(np.median(h), -self.max_lift_m, self.max_lift_m))
            step = np.clip(rate * (target - self.value_m), -max_step, max_step)
            self.value_m += float(step)
        return self.value_m


class FloorEstimate:
    def __init__(self, camera_height_m: float | None = None, camera_pitch_deg: float | None = None,
                 default_height_m: float = 1.2, buffer: int = 400, refit_frames: int = 10,
                 rate: float = 0.2, hold_s: float = 20.0, min_points: int = 8, tilt_refits: int = 3,
                 max_turn_rad: float = 1e-3, max_lift_m: float = 0.0015, young_s: float = 2.0,
                 young_turn_rad: float = 0.03, young_lift_m: float = 0.03, young_refit_frames: int = 1,
                 min_spread_m: float = 0.15, camera_roll_deg: float | None = None):
        self.min_spread_m = min_spread_m
        self.given = camera_height_m is not None
        pitch = 0.0 if camera_pitch_deg is None else float(camera_pitch_deg)
        roll = 0.0 if camera_roll_deg is None else float(camera_roll_deg)
        self.prior_n, _ = plane_from_pitch(1.0, pitch, roll)
        self.default = plane_from_pitch(default_height_m if camera_height_m is None else camera_height_m, pitch, roll)
        self.buffer, self.refit_frames, self.rate = buffer, refit_frames, rate
        self.hold_ns, self.min_points, self.tilt_refits = int(hold_s * 1e9), min_points, tilt_refits
        self.max_turn_rad, self.max_lift_m = max_turn_rad, max_lift_m
        self.young_refit_frames = young_refit_frames
        self.young_ns, self.young_turn_rad, self.young_lift_m = int(young_s * 1e9), young_turn_rad, young_lift_m
        self.reset()

    def reset(self) -> None:
        self.n, self.d = self.default[0].copy(), self.default[1]
        self.low_cam = None                               # the bootstrap's lowest foot point
        self.prior_count = 0
        self.nw, self.dw = self.n.copy(), self.d          # the world frame actually applied
        self.ab = np.zeros(2)                             # its origin's offset along world X, Z
        self.source = "options" if self.given else "default"
        self.pts: list[np.ndarray] = []
        self.since = 0
        self.refits = 0
        self.first_fit_ns = None

    @property
    def known(self) -> bool:
        """True once the floor is good enough to hold feet on it."""
        return self.source != "default"

    @property
    def plane(self) -> tuple[np.ndarray, float]:
        return self.n, self.d

    def bootstrap(self, feet_cam_m: np.ndarray, up_cam: np.ndarray) -> None:
        """Before any fit: the floor under the lowest foot point, normal = the body's up
        (mean spine direction; people stand upright on average). Floor terms stay off."""
        if self.given or self.known:
            return
        n = up_cam / np.linalg.norm(up_cam)
        self.prior_n = n
        self.low_cam = np.asarray(feet_cam_m)[int(np.argmin(np.asarray(feet_cam_m) @ n))].copy()
        self.n, self.d = n, -float(self.low_cam @ n)
        self.nw, self.dw = self.n.copy(), self.d
        self.ab = np.zeros(2)
        self.source = "default"

    def young(self, t_ns: int | None) -> bool:
        """True until young_s after the first fit: the estimate is still far from where the
        fits will settle, and the world frame converges fast (a few frames, not seconds)."""
        if self.given:
            return False
        return t_ns is not None and (self.first_fit_ns is None or t_ns - self.first_fit_ns < self.young_ns)

    def step(self, pivot_cam: np.ndarray | None = None, t_ns: int | None = None) -> None:
        """Once per frame: move the applied world frame towards the estimate, turning at most
        max_turn_rad and lifting at most max_lift_m (young_turn_rad, young_lift_m while
        `young`), about `pivot_cam` (a planted foot, camera
        frame): the origin slides along the floor so that the pivot keeps its world x, z.
        So a refined floor never jumps the output, and never slides the planted foot; other
        points move by their distance from it times the turn (0.3 m x 1e-3 rad = 0.3 mm)."""
        keep = None if pivot_cam is None else self.to_world(pivot_cam)
        young = self.young(t_ns)
        turn, lift = (self.young_turn_rad, self.young_lift_m) if young else (self.max_turn_rad, self.max_lift_m)
        c = float(np.clip(self.nw @ self.n, -1.0, 1.0))
        ang = np.arccos(c)
        if young:                               # a far-off first guess: close 20 % per frame
            turn, lift = max(turn, 0.2 * ang), max(lift, 0.2 * abs(self.d - self.dw))
        if ang > 1e-12:
            t = min(1.0, turn / ang)
            axis = np.cross(self.nw, self.n)
            axis /= max(np.linalg.norm(axis), 1e-12)
            a = t * ang                              # Rodrigues about axis by a
            self.nw = self.nw * np.cos(a) + np.cross(axis, self.nw) * np.sin(a) + axis * (axis @ self.nw) * (1 - np.cos(a))
            self.nw /= np.linalg.norm(self.nw)
        if keep is not None:                    # turn about the pivot: its height stays too
            self.dw = float(keep[1] - self.nw @ pivot_cam)
        self.dw += float(np.clip(self.d - self.dw, -lift, lift))
        if keep is not None:
            R = self.rotation()
            self.ab = np.array([R[0] @ pivot_cam, R[2] @ pivot_cam]) - keep[[0, 2]]

    def keep_in_place(self, before_cam: np.ndarray, after_cam: np.ndarray) -> None:
        """The world origin slides along the floor so that a point moved in the camera frame
        from before_cam (3,) to after_cam keeps its world x, z (ReconNode's body sized by a
        given floor: the planted foot stays where it was shown)."""
        R = self.rotation()
        self.ab = self.ab + np.array([R[0] @ (after_cam - before_cam), R[2] @ (after_cam - before_cam)])

    def update_prior(self, up_cam: np.ndarray, rate: float = 0.02) -> None:
        """Track the body's mean up direction (the normal prior while the floor is unknown)."""
        if self.given:
            return
        self.prior_count += 1
        rate = max(rate, 1.0 / self.prior_count)   # a plain mean at first: one frame is noisy
        m = (1 - rate) * self.prior_n + rate * up_cam / np.linalg.norm(up_cam)
        self.prior_n = m / np.linalg.norm(m)
        if self.source == "default" and getattr(self, "low_cam", None) is not None:
            # Before the first fit the guess follows the mean up (one frame's spine is noisy:
            # a dash's first frame gave 20 degrees of roll, 2.6 m of camera height error).
            self.n, self.d = self.prior_n.copy(), -float(self.low_cam @ self.prior_n)

    def held(self, t_ns: int) -> bool:
        return self.given or (self.first_fit_ns is not None and t_ns - self.first_fit_ns > self.hold_ns)

    def add(self, pts_cam_m: np.ndarray, t_ns: int, source: str) -> None:
        """Foot points (P, 3) in the camera frame, in contact in this frame."""
        if self.held(t_ns) or not len(pts_cam_m):
            return
        self.pts.extend(np.asarray(pts_cam_m, np.float64))
        del self.pts[:-self.buffer]
        self.since += 1
        every = self.young_refit_frames if self.young(t_ns) else self.refit_frames
        if len(self.pts) < self.min_points or self.since < every:
            return
        self.since = 0
        pts = np.array(self.pts)
        if self.refits >= self.tilt_refits and not self.young(t_ns):
            # The tilt is held: turning the world frame about the camera would move every
            # planted foot (5 m away, 0.1 deg is 9 mm). Only the height is refined.
            self.d = (1 - self.rate) * self.d + self.rate * float(np.median(-(pts @ self.n)))
        else:
            n, d = fit_plane(pts, self.prior_n, self.min_spread_m)
            # Young: every refit replaces the estimate (the world frame follows it fast);
            # then blended in at `rate` (the world frame follows slowly, step).
            rate = 1.0 if self.refits == 0 or self.young(t_ns) else self.rate
            m = (1 - rate) * self.n + rate * n
            self.n = m / np.linalg.norm(m)
            self.d = (1 - rate) * self.d + rate * d
        if not self.known:
            self.first_fit_ns = t_ns
        self.refits += 1
        self.source = source

    def rotation(self) -> np.ndarray:
        """R_wc (3, 3): rows are the world X, Y, Z axes in camera coordinates (cached per nw:
        it is asked for several times a frame)."""
        key = self.nw.tobytes()
        if getattr(self, "_rkey", None) != key:
            y = self.nw
            z = np.array([0.0, 0.0, 1.0]) - y[2] * y
            z /= np.linalg.norm(z)
            self._R, self._rkey = np.stack([np.cross(y, z), y, z]), key
        return self._R

    def origin(self) -> np.ndarray:
        """World origin in camera coordinates: on the floor, under the camera at first."""
        R = self.rotation()
        return -self.dw * self.nw + self.ab[0] * R[0] + self.ab[1] * R[2]

    def to_world(self, p_cam: np.ndarray) -> np.ndarray:
        return (np.asarray(p_cam) - self.origin()) @ self.rotation().T

    def to_camera(self, p_world: np.ndarray) -> np.ndarray:
        return np.asarray(p_world) @ self.rotation() + self.origin()

    def info(self) -> dict:
        """The estimate, and how far the applied world frame still is from it."""
        pitch = float(np.degrees(np.arcsin(np.clip(-self.n[2], -1, 1))))
        roll = float(np.degrees(np.arctan2(self.n[0], -self.n[1])))
        lag = float(np.degrees(np.arccos(np.clip(self.nw @ self.n, -1, 1))))
        return {"source": self.source, "height_m": round(float(self.d), 4),
                "pitch_deg": round(pitch, 2), "roll_deg": round(roll, 2),
                "world_lag_deg": round(lag, 3), "world_lag_m": round(abs(float(self.d - self.dw)), 4)}
