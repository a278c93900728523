"""The window problem of the reconstruction node: sparse Gauss-Newton with analytic Jacobians.

Variables: x (W, J, 3) joint positions in the CAMERA frame (metres; x right, y down,
z forward), J = kinematics/skeleton.J (the 25 BODY_25 joints and the torso's Spine and
Chest), frame-major: variable index = (t * J + joint) * 3 + axis. Solving in the
camera frame keeps the floor estimate out of the variables: the floor enters as a plane
n . p + d = height above the floor (n unit, pointing up), so a floor update never moves
the window.

Every cost term is a sum of squared residuals r / sigma (sigmas in metres, or metres at the
body's depth for image terms), written as a `Term`: residual rows (N, m) and up to three
"slots", each a joint variable block (base index (N,), Jacobian (N, m, 3)). The same terms
give the residual vector and the sparse Jacobian (tests, the scipy baseline) and the normal
equations J^T J, J^T r in LAPACK lower banded form: acceleration couples frame t with t +- 2,
so the bandwidth is 2 * 3J (162 for J = 27) whatever W is, and one banded Cholesky solves
a step (about 1.5 ms at W = 16 on one core). No randomness, fixed iteration counts, one code
path: the same input gives the same bits.

Stage 1 (SFV-like, Zou et al. 2020 Sec. 4 / Arnab et al. 2019): 2D reprojection weighted by
confidence, 3D keypoint consistency (absolute camera-frame or root-relative), bone lengths,
branch rigidity (keeps the pose representable by models/skeleton), acceleration smoothness,
a weak velocity prior (bridges frames with no person), closeness of emitted frames, and a
bending prior on the torso's unobserved joints (`_torso_term`).
Stage 2: the same plus zero velocity of foot points in contact in two consecutive frames
(world or image space), the root's motion tied to a planted foot through the 3D keypoints,
a floor term holding them at height 0 and a no-penetration term.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import os

import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp
from threadpoolctl import threadpool_limits

from planted.kinematics import skeleton as sk
from planted.nodes import _assembly as _asm
from planted.stream.layout import FOOT_POINT_INDEX, INDEX


# One BLAS thread for the whole process. Our banded Cholesky is small (a few hundred
# unknowns): threads only cost here; on a busy 2-core machine OpenBLAS threads spinning
# against each other made one step 100x slower (seen: 280 ms instead of 2), and a threaded
# reduction is not guaranteed bit-identical. OMP_NUM_THREADS is read when numpy loads, too
# early for a node, so the limit is set in the loaded libraries (threadpoolctl; it persists).
threadpool_limits(limits=1, user_api="blas")
# LAPACK's banded Cholesky itself (what scipy.linalg.cholesky_banded / cho_solve_banded
# call, without their argument handling: ~0.1 ms per frame).
_PBTRF, _PBTRS = sla.get_lapack_funcs(("pbtrf", "pbtrs"), dtype=np.float64)
# The compiled assembly of the normal equations (nodes/_assembly.py); False: the numpy one.
COMPILED = os.environ.get("PLANTED_COMPILED", "1") != "0"
# The terms built in the kernel too (_assembly.standard_terms); False (PLANTED_COMPILED_TERMS=0):
# built in numpy, assembled compiled (for A/B runs of the same code).
COMPILED_TERMS = os.environ.get("PLANTED_COMPILED_TERMS", "1") != "0"

J = sk.J
NV = 3 * J                      # variables per frame
BAND = 2 * NV                   # acceleration couples (t, joint, axis) and (t + 2, joint, axis)
FOOT = FOOT_POINT_INDEX         # (4,) LBigToe, LHeel, RBigToe, RHeel
PEN_JOINTS = np.array(sorted(set(FOOT) | {INDEX["LSmallToe"], INDEX["RSmallToe"]}))
TIE_GATE_M = 0.08              # the root-foot tie only where the 3D foot agrees with the window's
_BONE_CHILD = sk.BONES
_BONE_PARENT = sk.PARENTS[sk.BONES]
_PAIRS = np.ascontiguousarray(sk.branch_pairs(sk.DEFAULT_LENGTHS_M)[0], np.int64)
_I3 = np.eye(3)


@dataclass(frozen=True)
class Weights:
    """Term strengths as standard deviations (a cost term is sum (r / sigma)^2).

    sigma_2d_m    -- 2D reprojection, metres at the body's depth (px * depth / f); detector noise
    sigma_3d_m    -- 3D keypoints; BlazePose world landmarks / depth are good to a few cm
    sigma_root_m  -- root-relative 3D: the absolute root position (a coarse translation fit;
                     its depth disagrees with the depth the 2D and bone lengths give, and
                     held at 10 cm it pulled the body off its observations: 30 cm is better)
    sigma_bone_m  -- bone lengths and branch rigidity; small, so FK of the IK reproduces the joints
    sigma_acc_m   -- joint acceleration per frame^2: lower is smoother but lags and rounds corners
                     (5 cm cost hands and feet more than it removed: 10 cm)
    sigma_vel_m   -- weak velocity prior; only matters where a joint has no observation
    sigma_hold_m  -- a joint with no 2D and no 3D observation keeps its pose relative to the
                     root from one frame to the next (0: off). Without it an unseen limb
                     flew on at its last velocity: a runner leaving the image, novel
                     PA-MPJPE two-stage 47.4 -> 42.4 mm on 8 clips (test 41.8 -> 42.2).
                     Only where the frame has 3D keypoints (see terms(): from 2D alone it drifted)
    sigma_emit_m  -- already emitted frames stay near where they were emitted (no visible
                     jump); loose, or a live (lag 0) window turns into a heavy integrator
    sigma_emit_foot_m -- an emitted foot point that was locked stays exactly where it was shown
    sigma_zv_m    -- zero velocity of a foot point in contact, scaled by w_zv
    w_zv          -- zero-velocity weight (paper: 0.5)
    sigma_tie_m   -- over a locked step, the root's displacement against the change of the observed
                     root-to-foot vector (the body's depth tied to the planted foot; 0: off; Huber).
                     Only where the 3D foot is within TIE_GATE_M of the window's. After the
                     merge with torso / feet: novel / test two-stage PA-MPJPE 43.6 / 43.3 ->
                     43.3 / 42.8 mm, skate 4.07 / 2.60 -> 3.73 / 2.49 (docs/recon.md)
    sigma_pen_m   -- no foot point below the floor
    sigma_bend    -- the torso's bending prior, radians per joint: the change of direction at
                     Spine and at Chest along MidHip-Spine-Chest-Neck (an elastic rod's
                     bending energy: the bend is spread over both and a straight trunk costs
                     nothing). It places the unobserved joints; the observations of the
                     neck, shoulders and head still bend the torso
    sigma_pelvis_m -- change per frame of the hip axis (LHip - RHip): the pelvis turns smoothly
                     (0: off)
    sigma_trunk_2d_m -- in frames without 3D keypoints, the four hips-to-shoulders distances held
                     at the rest pose's: from 2D alone the torso's bend and twist are not
                     observable (sigma_bend 0.01-0.001 in those frames did not help: the twist
                     stayed free). Real take, JSON, cam01 + cam04, live PA-MPJPE none / K:
                     off 186.9 / 243.1, 0.01: 166.1 / 180.2, 0.001: 135.3 / 133.9 mm (0: off)
    sigma_pose1_m -- stage 2 keeps each frame's root-relative leg pose (x_j - x_root) near the stage-1
                     result of the same solve (Problem.pose1_m), Huber (0: off): a lock is then met
                     by moving the whole body (its depth is nearly free for the 2D term) rather
                     than by bending the legs of the locked foot. Only in frames with 3D keypoints
    huber         -- robust 2D/3D observation residuals beyond this many sigmas (IRLS)
    damping       -- Marquardt damping (times diag(J^T J)) of stage 1
    damping2      -- stage 2 damping: the LM analogue of the paper's one-tenth learning rate
    """
    sigma_2d_m: float = 0.04
    sigma_3d_m: float = 0.05
    sigma_root_m: float = 0.3
    sigma_bone_m: float = 0.001
    sigma_acc_m: float = 0.1
    sigma_vel_m: float = 0.3
    sigma_hold_m: float = 0.05
    sigma_emit_m: float = 0.02
    sigma_emit_foot_m: float = 0.001
    sigma_zv_m: float = 0.001
    w_zv: float = 0.5
    sigma_tie_m: float = 0.01
    sigma_floor_m: float = 0.03
    sigma_pen_m: float = 0.003
    sigma_bend: float = 0.2
    sigma_trunk_2d_m: float = 0.001
    sigma_pelvis_m: float = 0.0
    sigma_pose1_m: float = 0.015
    huber: float = 2.5
    damping: float = 1e-4
    damping2: float = 1e-3


@dataclass
class Problem:
    """Observations and constraints of one window (t = 0 oldest ... W-1 newest).

    uv_px (W,J,2), conf2d (W,J) in [0,1] (0 = not used); cam = (fx, fy, cx, cy) or None;
    zref_m (W,) the body's depth, scales image residuals to metres;
    obs3d_m (W,J,3) camera frame, mask3d (W,J) bool, rel3d: root-relative (BlazePose world);
    J = kinematics/skeleton.J: the torso joints (skeleton.TORSO) are never observed (conf2d 0,
    mask3d False); lengths_m (J,); emit_m (W,J,3) with emitted (W,) bool and emit_foot (W,4)
    lock weights;
    zv (W,4) contact weight of the velocity from t-1 to t (row 0 unused), zv_image;
    floor (W,4) contact weight of the floor term; plane = (n (3,), d); penetration: bool.
    """
    W: int
    uv_px: np.ndarray
    conf2d: np.ndarray
    cam: tuple | None
    zref_m: np.ndarray
    obs3d_m: np.ndarray
    mask3d: np.ndarray
    rel3d: bool
    lengths_m: np.ndarray
    emit_m: np.ndarray
    emitted: np.ndarray
    zv: np.ndarray
    floor: np.ndarray
    plane: tuple = (np.array([0.0, -1.0, 0.0]), 1.5)
    emit_foot: np.ndarray | None = None         # (W, 4) lock weights of emitted foot points
    pose1_m: np.ndarray | None = None           # (W, J, 3) stage 1's result (sigma_pose1_m)
    penetration: bool = False
    zv_image: bool = False
    weights: Weights = field(default_factory=Weights)

    def rows(self, start: int) -> "Problem":
        """The sub-problem of frames start..W-1 (same terms, fewer frames)."""
        per_frame = ("uv_px", "conf2d", "zref_m", "obs3d_m", "mask3d", "emit_m", "emitted", "zv", "floor")
        kw = {k: getattr(self, k)[start:] for k in per_frame}
        for k in ("emit_foot", "pose1_m"):
            if getattr(self, k) is not None:
                kw[k] = getattr(self, k)[start:]
        if len(kw["zv"]):
            kw["zv"] = kw["zv"].copy()
            kw["zv"][0] = 0.0                    # its previous frame is not in the sub-problem
        return dataclasses.replace(self, W=self.W - start, **kw)

    @classmethod
    def empty(cls, W: int, **kw) -> "Problem":
        z = dict(uv_px=np.zeros((W, J, 2)), conf2d=np.zeros((W, J)), cam=None,
                 zref_m=np.full(W, 3.0), obs3d_m=np.zeros((W, J, 3)),
                 mask3d=np.zeros((W, J), bool), rel3d=False, lengths_m=sk.DEFAULT_LENGTHS_M,
                 emit_m=np.zeros((W, J, 3)), emitted=np.zeros(W, bool), zv=np.zeros((W, 4)),
                 floor=np.zeros((W, 4)))
        z.update(kw)
        return cls(W=W, **z)


@dataclass
class Term:
    """r (N, m); slots [(base (N,), jac)] where jac is (N, m, 3), or (N,) meaning jac * I3
    (m = 3). `const`: the Hessian of this term does not depend on x or the data (cached)."""
    r: np.ndarray
    slots: list
    const: tuple | None = None
    key: tuple | None = None                    # structure (slot indices) depends only on this


def _base(t, k):
    return (np.asarray(t) * J + np.asarray(k)) * 3


def _eye(s, n):
    """Scalar slot: s * I3 for each of n rows (s scalar or (n,)); a scalar's is cached."""
    if np.ndim(s) == 0:
        key = (float(s), n)
        e = _EYES.get(key)
        if e is None:
            if len(_EYES) > 4096:
                _EYES.clear()
            e = _EYES[key] = np.broadcast_to(np.asarray(s, np.float64), (n,))
        return e
    s = np.asarray(s, np.float64)
    return s if s.shape == (n,) else np.broadcast_to(s, (n,))


_EYES: dict = {}
_LENGTH_CONSTS: dict = {}
# The trunk held from 2D alone: hips to shoulders, straight and crossed.
_TRUNK_A = np.array([INDEX[n] for n in ("LHip", "RHip", "LHip", "RHip")])
_TRUNK_B = np.array([INDEX[n] for n in ("LShoulder", "RShoulder", "RShoulder", "LShoulder")])


def _length_consts(lengths_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(sk.branch_pairs' rest distances, the rest pose's _TRUNK_A-_TRUNK_B distances), cached
    by the lengths (held after shape_s)."""
    key = np.asarray(lengths_m, np.float64).tobytes()
    c = _LENGTH_CONSTS.get(key)
    if c is None:
        if len(_LENGTH_CONSTS) > 64:
            _LENGTH_CONSTS.clear()
        rest = sk.rest_pose(lengths_m)
        c = _LENGTH_CONSTS[key] = (sk.branch_pairs(lengths_m)[1],
                                   np.linalg.norm(rest[_TRUNK_A] - rest[_TRUNK_B], axis=-1))
    return c
_WINDOWS: dict = {}


def _window(W: int) -> dict:
    """Index arrays of a W-frame window that every call of `terms` needs (cached per W)."""
    c = _WINDOWS.get(W)
    if c is None:
        tt, kk = np.meshgrid(np.arange(W), np.arange(J), indexing="ij")
        pairs = sk.branch_pairs(sk.DEFAULT_LENGTHS_M)[0]
        c = _WINDOWS[W] = dict(
            bone=(np.repeat(np.arange(W), len(_BONE_CHILD)), np.tile(_BONE_CHILD, W), np.tile(_BONE_PARENT, W)),
            pair=(np.repeat(np.arange(W), len(pairs)), np.tile(pairs[:, 0], W), np.tile(pairs[:, 1], W)),
            acc=[_base(tt[1:-1].ravel() + d, kk[1:-1].ravel()) for d in (-1, 0, 1)],
            vel=[_base(tt[1:].ravel() + d, kk[1:].ravel()) for d in (0, -1)])
    return c


def _huber(r: np.ndarray, k: float) -> np.ndarray:
    """IRLS scale sqrt(w) per residual row (norm over the row), Huber with threshold k."""
    n = np.sqrt(np.add.reduce(r * r, axis=1))          # np.linalg.norm's own sum, without its overhead
    return np.sqrt(np.where(n > k, k / np.maximum(n, 1e-12), 1.0))


def _dist_term(x, t, a, b, target, sigma, key=None):
    d = x.reshape(-1, 3)[t * J + a] - x.reshape(-1, 3)[t * J + b]       # x[t, a] - x[t, b]
    n = np.sqrt(np.add.reduce(d * d, axis=-1))
    u = d / np.maximum(n, 1e-9)[:, None]
    r = ((n - target) / sigma)[:, None]
    ja = (u / sigma)[:, None, :]
    return Term(r, [(_base(t, a), ja), (_base(t, b), -ja)], key=key)


def _proj(x, t, k):
    """Normalised image coordinates of x[t, k] and their Jacobian (N, 2, 3)."""
    p = x[t, k]
    z = np.maximum(p[:, 2], 0.05)
    inv = 1.0 / z
    xy = p[:, :2] * inv[:, None]
    jac = np.zeros((len(t), 2, 3))
    jac[:, 0, 0] = inv
    jac[:, 1, 1] = inv
    jac[:, :, 2] = -xy * inv[:, None]
    return xy, jac


def terms(x: np.ndarray, pb: Problem, stage: int) -> list[Term]:
    """All cost terms at x (W, J, 3) for stage 1 or 2."""
    w, W, out = pb.weights, pb.W, []
    win = _window(W)
    if pb.cam is not None:
        t, k = np.nonzero((pb.conf2d > 0) & (x[:, :, 2] > 0.05))
        if len(t):
            fx, fy, cx, cy = pb.cam
            xy, jac = _proj(x, t, k)
            obs = (pb.uv_px[t, k] - (cx, cy)) / (fx, fy)
            s = np.sqrt(pb.conf2d[t, k]) * pb.zref_m[t] / w.sigma_2d_m
            r = (xy - obs) * s[:, None]
            h = _huber(r, w.huber)
            out.append(Term(r * h[:, None], [(_base(t, k), jac * (s * h)[:, None, None])]))
    if pb.mask3d.any():
        root = sk.ROOT
        if pb.rel3d:
            m = pb.mask3d & pb.mask3d[:, root:root + 1]
            m[:, root] = False
            t, k = np.nonzero(m)
            rel = (x[t, k] - x[t, root]) - (pb.obs3d_m[t, k] - pb.obs3d_m[t, root])
            r = rel / w.sigma_3d_m
            h = _huber(r, w.huber)
            s = h / w.sigma_3d_m
            out.append(Term(r * h[:, None],
                            [(_base(t, k), _eye(s, len(t))), (_base(t, root), _eye(-s, len(t)))]))
            t = np.flatnonzero(pb.mask3d[:, root])
            if len(t):
                s = 1.0 / w.sigma_root_m
                out.append(Term((x[t, root] - pb.obs3d_m[t, root]) * s,
                                [(_base(t, np.full(len(t), root)), _eye(s, len(t)))]))
        else:
            t, k = np.nonzero(pb.mask3d)
            r = (x[t, k] - pb.obs3d_m[t, k]) / w.sigma_3d_m
            h = _huber(r, w.huber)
            out.append(Term(r * h[:, None], [(_base(t, k), _eye(h / w.sigma_3d_m, len(t)))]))
    tb, ch, pa = win["bone"]
    out.append(_dist_term(x, tb, ch, pa, np.tile(pb.lengths_m[_BONE_CHILD], W), w.sigma_bone_m, ("bone", W)))
    pd = _length_consts(pb.lengths_m)[0]
    tp, p0, p1 = win["pair"]
    out.append(_dist_term(x, tp, p0, p1, np.tile(pd, W), w.sigma_bone_m, ("pair", W)))
    if W >= 3:
        bm, b0, bp = win["acc"]
        n, s = len(b0), 1.0 / w.sigma_acc_m
        r = (x[2:] - 2 * x[1:-1] + x[:-2]).reshape(n, 3) * s      # rows (t, k), t = 1 .. W-2
        out.append(Term(r, [(bm, _eye(s, n)), (b0, _eye(-2 * s, n)), (bp, _eye(s, n))],
                        const=("acc", W, s)))
    if W >= 2 and w.sigma_pelvis_m > 0:
        # The hips are 13 cm apart: a few mm of noise on each turns the pelvis (VMC Hips) by
        # degrees a frame. A velocity term (t-1, t) on the hip axis, not an acceleration one:
        # (t-1, LHip) against (t+1, RHip) would couple wider than the band.
        lh, rh = INDEX["LHip"], INDEX["RHip"]
        a = x[:, lh] - x[:, rh]                                      # (W, 3) hip axis
        n, s = W - 1, 1.0 / w.sigma_pelvis_m
        t = np.arange(1, W)
        slots = [(_base(t - dt, k), _eye(c * sign * s, n))
                 for dt, c in ((0, 1.0), (1, -1.0)) for k, sign in ((lh, 1.0), (rh, -1.0))]
        out.append(Term((a[1:] - a[:-1]) * s, slots))
    if W >= 2:
        b0, bm = win["vel"]
        n, s = len(b0), 1.0 / w.sigma_vel_m
        out.append(Term((x[1:] - x[:-1]).reshape(n, 3) * s, [(b0, _eye(s, n)), (bm, _eye(-s, n))],
                        const=("vel", W, s)))
    if W >= 2 and w.sigma_hold_m > 0:
        # An unobserved joint keeps its pose relative to the root (the body carries it)
        # instead of flying on at its last velocity (a runner leaving the image).
        hold = (pb.conf2d[1:] <= 0) & ~pb.mask3d[1:]
        # Only in frames with 3D elsewhere on the body: from 2D alone (OpenPose JSON) the root's
        # depth is too loose to carry a limb, and held to it the body drifted through the floor
        # (real 4-camera take, cam03/cam04: PA-MPJPE 150 -> 300 mm, camera height found < 0).
        hold &= pb.mask3d[1:].any(axis=1, keepdims=True)
        hold[:, sk.ROOT] = False
        hold[:, sk.TORSO] = False               # never observed: the bending prior places them
        hold[:, FOOT] &= pb.zv[1:] <= 0         # a locked foot point stays where it is
        t, k = np.nonzero(hold)
        if len(t):
            t = t + 1
            root = np.full(len(t), sk.ROOT)
            n, s = len(t), 1.0 / w.sigma_hold_m
            r = ((x[t, k] - x[t, root]) - (x[t - 1, k] - x[t - 1, root])) * s
            out.append(Term(r, [(_base(t, k), _eye(s, n)), (_base(t, root), _eye(-s, n)),
                                (_base(t - 1, k), _eye(-s, n)), (_base(t - 1, root), _eye(s, n))]))
    if pb.emitted.any():
        sj = np.where(pb.emitted[:, None], 1.0 / w.sigma_emit_m, 0.0) * np.ones(J)
        if pb.emit_foot is not None:
            sj[:, FOOT] = np.maximum(sj[:, FOOT], np.sqrt(pb.emit_foot) / w.sigma_emit_foot_m)
        t, k = np.nonzero(sj > 0)
        s = sj[t, k]
        out.append(Term((x[t, k] - pb.emit_m[t, k]) * s[:, None], [(_base(t, k), _eye(s, len(t)))]))
    out.append(_torso_term(x, pb))
    if w.sigma_trunk_2d_m > 0:
        t2 = np.flatnonzero(~pb.mask3d.any(axis=1))
        if len(t2):
            d = _length_consts(pb.lengths_m)[1]
            out.append(_dist_term(x, np.repeat(t2, 4), np.tile(_TRUNK_A, len(t2)), np.tile(_TRUNK_B, len(t2)),
                                  np.tile(d, len(t2)), w.sigma_trunk_2d_m))
    if stage >= 2:
        out += _contact_terms(x, pb)
        if w.sigma_pose1_m > 0 and pb.pose1_m is not None and pb.mask3d.any():
            out.append(_pose1_term(x, pb))
    return out


# The legs only: the upper body follows its own observations (all joints held: 2 per type, 150
# frames, PA-MPJPE novel / test 41.24 / 40.43 mm against 40.89 / 39.56 with the legs only).
_POSE1_JOINTS = np.array([INDEX[f"{s}{n}"] for s in "LR" for n in ("Hip", "Knee", "Ankle", "Heel", "BigToe", "SmallToe")])


def _pose1_term(x: np.ndarray, pb: Problem) -> Term:
    """Stage 2's pull towards stage 1's root-relative leg pose: rows (W * 12, 3),
    ((x_k - x_root) - (x1_k - x1_root)) / sigma, Huber. Why: at lag 0 the body's depth wanders
    from frame to frame while a locked foot stays where the lock began; without this the
    locked leg absorbed the difference (novel heels 55 mm against stage 1's 48)."""
    W, s = pb.W, 1.0 / pb.weights.sigma_pose1_m
    # Only in frames with 3D keypoints: from 2D alone stage 1's legs are no pose to keep (real
    # take, OpenPose JSON, live PA-MPJPE none / K 154.8 / 149.5 mm without the term, 178.0 /
    # 192.4 with it in every frame; with 3D in every frame, video, nothing changes).
    frames = np.flatnonzero(pb.mask3d.any(axis=1))
    k = np.tile(_POSE1_JOINTS, len(frames))
    t = np.repeat(frames, len(_POSE1_JOINTS))
    root = np.full(len(t), sk.ROOT)
    rel = (x[t, k] - x[t, root]) - (pb.pose1_m[t, k] - pb.pose1_m[t, root])
    r = rel * s
    h = _huber(r, pb.weights.huber)                # IRLS scale of each row
    return Term(r * h[:, None], [(_base(t, k), _eye(h * s, len(t))), (_base(t, root), _eye(-h * s, len(t)))],
                key=("pose1", W) if len(frames) == W else ("pose1", W, frames.tobytes()))


_ROD = np.array([sk.ROOT, sk.SPINE, sk.CHEST, sk.INDEX["Neck"]])     # MidHip-Spine-Chest-Neck


def _torso_term(x: np.ndarray, pb: Problem) -> Term:
    """Bending prior of the torso: at Spine and at Chest, the difference of the unit
    directions of the segments before and after, (p1 - p0) / l1 - (p2 - p1) / l2 (~ the
    bend angle in radians; exact unit vectors where the bone terms hold the lengths). Linear
    in x. Rows (2W, 3): Spine's of every frame, then Chest's."""
    W, s = pb.W, 1.0 / pb.weights.sigma_bend
    inv = 1.0 / np.maximum(pb.lengths_m[_ROD[1:]], 1e-3)                 # (3,) 1 / segment length
    r = []
    slots = []
    for k in (0, 1):                                                     # the joint at _ROD[k + 1]
        p0, p1, p2 = x[:, _ROD[k]], x[:, _ROD[k + 1]], x[:, _ROD[k + 2]]
        r.append(((p1 - p0) * inv[k] - (p2 - p1) * inv[k + 1]) * s)
        slots.append(((-inv[k]) * s, (inv[k] + inv[k + 1]) * s, (-inv[k + 1]) * s))
    t = np.tile(np.arange(W), 2)
    joint = [np.repeat(_ROD[i:i + 2], W) for i in range(3)]              # (2W,) per slot
    coef = [np.repeat([slots[0][i], slots[1][i]], W) for i in range(3)]
    return Term(np.concatenate(r), [(_base(t, joint[i]), coef[i]) for i in range(3)], key=("bend", W))


def _contact_terms(x: np.ndarray, pb: Problem) -> list[Term]:
    w, out = pb.weights, []
    n_, d_ = np.asarray(pb.plane[0], np.float64), float(pb.plane[1])
    t, f = np.nonzero(pb.zv[1:] > 0)
    t = t + 1
    if len(t):
        k = FOOT[f]
        s = np.sqrt(w.w_zv * pb.zv[t, f]) / w.sigma_zv_m
        if pb.zv_image:
            a, ja = _proj(x, t, k)
            b, jb = _proj(x, t - 1, k)
            s = s * pb.zref_m[t]
            out.append(Term((a - b) * s[:, None], [(_base(t, k), ja * s[:, None, None]),
                                                   (_base(t - 1, k), -jb * s[:, None, None])]))
        else:
            out.append(Term((x[t, k] - x[t - 1, k]) * s[:, None],
                            [(_base(t, k), _eye(s, len(t))), (_base(t - 1, k), _eye(-s, len(t)))]))
    if w.sigma_tie_m > 0 and pb.mask3d.any():
        # The body's motion tied to a planted foot: over a locked step (t-1, t) the root moves as
        # the observed root-to-foot vector changes (the foot stands still), not as the 2D scale
        # of the body says (that wanders in depth at lag 0 and the locked leg absorbed it).
        root = sk.ROOT
        t, f = np.nonzero(pb.zv[1:] > 0)
        t = t + 1
        k = FOOT[f]
        ok = pb.mask3d[t, k] & pb.mask3d[t - 1, k] & pb.mask3d[t, root] & pb.mask3d[t - 1, root]
        # Only where the 3D foot is the window's foot: a mislabelled or lost 3D foot (the real
        # take's cam02, mirrored frames) would carry the body with another foot's swing.
        seen = (pb.obs3d_m[t - 1, k] - pb.obs3d_m[t - 1, root]) - (x[t - 1, k] - x[t - 1, root])
        ok &= np.linalg.norm(seen, axis=-1) < TIE_GATE_M
        t, f, k = t[ok], f[ok], k[ok]
        if len(t):
            rt = np.full(len(t), root)
            d = (pb.obs3d_m[t, rt] - pb.obs3d_m[t, k]) - (pb.obs3d_m[t - 1, rt] - pb.obs3d_m[t - 1, k])
            s = np.sqrt(pb.zv[t, f]) / w.sigma_tie_m
            r = ((x[t, rt] - x[t - 1, rt]) - d) * s[:, None]
            h = _huber(r, w.huber)              # a detector's bad 3D frame must not carry the body
            s = s * h
            out.append(Term(r * h[:, None], [(_base(t, rt), _eye(s, len(t))), (_base(t - 1, rt), _eye(-s, len(t)))]))
    t, f = np.nonzero(pb.floor > 0)
    if len(t):
        k = FOOT[f]
        s = np.sqrt(pb.floor[t, f]) / w.sigma_floor_m
        h = x[t, k] @ n_ + d_
        out.append(Term((h * s)[:, None], [(_base(t, k), (s[:, None] * n_)[:, None, :])]))
    if pb.penetration:
        h = x[:, PEN_JOINTS] @ n_ + d_
        t, i = np.nonzero(h < 0)                # active set at x: only points below the floor
        if len(t):
            s = 1.0 / w.sigma_pen_m
            jac = np.broadcast_to(n_ * s, (len(t), 1, 3))
            out.append(Term((h[t, i] * s)[:, None], [(_base(t, PEN_JOINTS[i]), jac)]))
    return out


def residuals(x: np.ndarray, pb: Problem, stage: int) -> np.ndarray:
    return np.concatenate([tm.r.ravel() for tm in terms(x, pb, stage)])


def jacobian(x: np.ndarray, pb: Problem, stage: int) -> sp.csr_matrix:
    """Sparse (M, W * 3J) Jacobian of `residuals`."""
    rows, cols, vals, off = [], [], [], 0
    for tm in terms(x, pb, stage):
        n, m = tm.r.shape
        ridx = off + np.arange(n * m).reshape(n, m)
        for base, jac in tm.slots:
            jac = _full(jac)
            rows.append(np.broadcast_to(ridx[:, :, None], (n, m, 3)).ravel())
            cols.append(np.broadcast_to(base[:, None, None] + np.arange(3), (n, m, 3)).ravel())
            vals.append(jac.ravel())
        off += n * m
    return sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                         shape=(off, pb.W * NV))


def _full(jac):
    return jac[:, None, None] * _I3 if jac.ndim == 1 else jac


_LOWER = np.array([(i, j) for i in range(3) for j in range(3) if i >= j])
_LOWER_FLAT = _LOWER[:, 0] * 3 + _LOWER[:, 1]          # the same entries of a flattened 3x3 block
_CONST_CACHE: dict = {}


def _hessian_index(tm: Term, n: int) -> list:
    """Per unordered slot pair: flat banded indices (|row - col| * n + min(row, col)) and
    how to pick the values from its block. A block between different variables lands in
    the lower triangle whichever way round it is."""
    ar = np.arange(3)
    out = []
    for ia, (ba, ja) in enumerate(tm.slots):
        for ib in range(ia, len(tm.slots)):
            bb, jb = tm.slots[ib]
            same = ia == ib
            if ja.ndim == 1 and jb.ndim == 1:                  # s_a s_b I: three entries
                r, c, pick = ba[:, None] + ar, bb[:, None] + ar, "diag"
            elif same:
                r, c, pick = ba[:, None] + _LOWER[:, 0], ba[:, None] + _LOWER[:, 1], "lower"
            else:
                r = np.broadcast_to(ba[:, None, None] + ar[:, None], (len(ba), 3, 3))
                c = np.broadcast_to(bb[:, None, None] + ar[None, :], (len(ba), 3, 3))
                pick = "all"
            idx = (np.abs(r - c) * n + np.minimum(r, c)).ravel()
            out.append((ia, ib, idx, pick))
    return out


def _structure(tm: Term, n: int):
    """What the indices of a term's J^T J and J^T r entries depend on: its declared key, or
    its slots' variable blocks (bytes) and kinds. Equal structure, equal indices."""
    if tm.const is not None:
        return tm.const + (n,)
    if tm.key is not None:
        return tm.key + (n,)
    return (n,) + tuple((jac.ndim, base.tobytes()) for base, jac in tm.slots)


_PLANS: dict = {}                                 # structures of a term list -> its assembly plan
_MAX_PLANS = 256


def _plan(ts: list, n: int, size: int):
    """Concatenated banded indices of J^T J (non-constant terms) and of J^T r (all terms),
    and the slot pairs whose values go with them, in the order the values are built."""
    ar = np.arange(3)
    hi, gi, pairs = [], [], []
    for tm in ts:
        gi += [(ba[:, None] + ar).ravel() for ba, _ in tm.slots]
        if tm.const is None:
            index = _hessian_index(tm, n)
            hi += [ix for _, _, ix, _ in index]
            pairs.append([(ia, ib, pick) for ia, ib, _, pick in index])
        else:
            pairs.append(None)
    hi = np.concatenate(hi)
    assert hi.max() < size, "term couples frames further apart than the band"
    return hi, np.concatenate(gi), pairs


def _const_hessian(tm: Term, n: int, size: int) -> np.ndarray:
    key = tm.const + (n,)
    if key not in _CONST_CACHE:
        _CONST_CACHE[key] = np.bincount(*_hessian_entries(tm, n), minlength=size)
    return key


def _pair_values(tm: Term, pairs) -> list:
    """J^T J values of a term's slot pairs, in the order of its indices."""
    val = []
    for pair in pairs:
        ia, ib, pick = pair[0], pair[1], pair[-1]
        ja, jb = tm.slots[ia][1], tm.slots[ib][1]
        if pick == "diag":
            v = np.repeat(ja * jb, 3)
        else:
            blk = np.einsum("nmi,nmj->nij", _full(ja), _full(jb))
            v = blk.reshape(-1, 9)[:, _LOWER_FLAT] if pick == "lower" else blk
        val.append(np.ravel(v))
    return val


def _hessian_entries(tm: Term, n: int):
    """Flat banded indices and values of J^T J for one term (built anew: no cache)."""
    index = _hessian_index(tm, n)
    return np.concatenate([ix for _, _, ix, _ in index]), np.concatenate(_pair_values(tm, index))


def normal_equations(x: np.ndarray, pb: Problem, stage: int):
    """J^T J in lower banded form (BAND + 1, n), J^T r (n,), and the cost 0.5 |r|^2.

    Compiled (nodes/_assembly.py), the same values as `normal_equations_numpy` (the same sums
    in the same order); the band comes column-major, a transposed view, which LAPACK reads
    without a copy. While `terms` and its helpers are the declarations the compiled terms
    were written from (`_assembly.TERMS_FINGERPRINT`), the terms are built and assembled in
    one kernel call (`_assembly.standard_terms`); else `terms` builds them and each is
    assembled by one kernel call (`normal_equations_terms`). COMPILED False
    (PLANTED_COMPILED=0 in the environment): the numpy assembly."""
    if not COMPILED:
        return normal_equations_numpy(x, pb, stage)
    if COMPILED_TERMS and standard_terms_current():
        out = _normal_equations_standard(x, pb, stage)
        if out is not None:
            return out
    return normal_equations_terms(x, pb, stage)


# What the compiled standard terms were written from: these functions' code (docstrings and
# comments aside). A change to any of them means _assembly.standard_terms no longer builds
# what they declare: Terms are built in numpy again until it follows (tests/test_assembly.py
# fails meanwhile, saying so).
TERM_DECLARATIONS = ("terms", "_contact_terms", "_pose1_term", "_torso_term", "_dist_term", "_proj",
                     "_huber", "_eye", "_base", "_window", "_length_consts")
_CHECKED: list = [None, False]                  # [the declarations checked, they match]


def terms_fingerprint() -> str:
    """A hash of the code of TERM_DECLARATIONS (the AST, without docstrings)."""
    import ast
    import hashlib
    import inspect
    import textwrap
    parts = []
    for name in TERM_DECLARATIONS:
        tree = ast.parse(textwrap.dedent(inspect.getsource(globals()[name])))
        for node in ast.walk(tree):
            body = getattr(node, "body", None)
            if (isinstance(node, (ast.FunctionDef, ast.ClassDef)) and body and isinstance(body[0], ast.Expr)
                    and isinstance(body[0].value, ast.Constant) and isinstance(body[0].value.value, str)):
                node.body = body[1:] or [ast.Pass()]
        parts.append(ast.dump(tree))
    return hashlib.sha256("\n".join(parts).encode()).hexdigest()[:16]


def standard_terms_current() -> bool:
    """Whether `_assembly.standard_terms` builds what the term declarations declare now."""
    fns = tuple(globals()[n] for n in TERM_DECLARATIONS)
    if _CHECKED[0] != fns:
        try:
            ok = terms_fingerprint() == _asm.TERMS_FINGERPRINT
        except (OSError, TypeError, SyntaxError):     # no source (a replaced function)
            ok = False
        _CHECKED[:] = [fns, ok]
    return _CHECKED[1]


_WEIGHT_VECTORS: dict = {}


def _weights_vector(w: Weights) -> np.ndarray:
    """The weights `_assembly.standard_terms` reads, in its order (cached per Weights)."""
    v = _WEIGHT_VECTORS.get(w)
    if v is None:
        if len(_WEIGHT_VECTORS) > 64:
            _WEIGHT_VECTORS.clear()
        v = _WEIGHT_VECTORS[w] = np.array([
            w.sigma_2d_m, w.sigma_3d_m, w.sigma_root_m, w.sigma_bone_m, w.sigma_acc_m, w.sigma_vel_m,
            w.sigma_hold_m, w.sigma_emit_m, w.sigma_emit_foot_m, w.sigma_zv_m, w.w_zv, w.sigma_tie_m,
            w.sigma_floor_m, w.sigma_pen_m, w.sigma_bend, w.sigma_trunk_2d_m, w.sigma_pelvis_m,
            w.sigma_pose1_m, w.huber, TIE_GATE_M], np.float64)
    return v


_HIPS = np.array([INDEX["LHip"], INDEX["RHip"]])


def _normal_equations_standard(x: np.ndarray, pb: Problem, stage: int):
    """`normal_equations_terms` with the terms built in the kernel; None when a constant
    term's J^T J is not cached yet (the caller builds it the other way once)."""
    W, w = pb.W, pb.weights
    n = W * NV
    band = min(BAND, n - 1)
    ld = band + 1
    const = ([("acc", W, 1.0 / w.sigma_acc_m, n)] if W >= 3 else []) + ([("vel", W, 1.0 / w.sigma_vel_m, n)]
                                                                        if W >= 2 else [])
    if any(k not in _CONST_CACHE for k in const):
        return None
    c64 = np.ascontiguousarray
    x = c64(x, np.float64)
    n_, d_ = np.asarray(pb.plane[0], np.float64), float(pb.plane[1])
    floor = c64(pb.floor, np.float64)
    if stage >= 2 and floor.any():
        t, f = np.nonzero(floor > 0)
        floor_h = c64(x[t, FOOT[f]] @ n_ + d_, np.float64)
    else:
        floor_h = np.zeros(0)
    pen_h = c64(x[:, PEN_JOINTS] @ n_ + d_, np.float64) if stage >= 2 and pb.penetration else np.zeros((0, 0))
    pair_d, trunk_d = _length_consts(pb.lengths_m)
    ab, g = np.zeros(ld * n), np.zeros(n)
    cost, bad = _asm.standard_terms(
        x, stage, pb.cam is not None, np.asarray(pb.cam if pb.cam is not None else (0.0,) * 4, np.float64),
        c64(pb.uv_px, np.float64), c64(pb.conf2d, np.float64), c64(pb.zref_m, np.float64),
        c64(pb.obs3d_m, np.float64), c64(pb.mask3d, bool), bool(pb.rel3d),
        c64(pb.lengths_m, np.float64), pair_d, _PAIRS, _BONE_CHILD, _BONE_PARENT, trunk_d, _TRUNK_A, _TRUNK_B,
        c64(pb.emit_m, np.float64), c64(pb.emitted, bool), pb.emit_foot is not None,
        c64(pb.emit_foot if pb.emit_foot is not None else np.zeros((W, 4)), np.float64),
        c64(pb.zv, np.float64), floor, floor_h, n_, pen_h, PEN_JOINTS, bool(pb.zv_image),
        c64(pb.pose1_m if pb.pose1_m is not None else np.zeros((0, J, 3)), np.float64), pb.pose1_m is not None,
        FOOT, _ROD, sk.TORSO, _HIPS, _POSE1_JOINTS, sk.ROOT, _weights_vector(w), ab, g, ld, band)
    assert bad == 0, "term couples frames further apart than the band"
    idx, val = _const_entries(const, n, ld)
    ab[idx] += val
    return ab.reshape(n, ld).T, g, cost


def normal_equations_terms(x: np.ndarray, pb: Problem, stage: int):
    """`normal_equations` of the Terms `terms` builds (numpy), each assembled by one kernel call."""
    n = pb.W * NV
    band = min(BAND, n - 1)
    ld = band + 1
    ab, g, cost, const, bad = np.zeros(ld * n), np.zeros(n), 0.0, [], 0
    for tm in terms(x, pb, stage):
        cost += 0.5 * float(np.sum(tm.r * tm.r))
        if tm.const is not None:
            const.append(_const_hessian(tm, n, ld * n))
        r = np.ascontiguousarray(tm.r, np.float64)
        b = [np.ascontiguousarray(b, np.int64) for b, _ in tm.slots]
        j = [np.ascontiguousarray(j, np.float64) for _, j in tm.slots]
        j = [a if a.ndim == 3 else a.reshape(-1, 1, 1) for a in j]    # a scalar slot as (N, 1, 1)
        if len(b) <= 4:                          # one kernel call for the whole term
            k = len(b)
            bad += _asm.term(ab, g, ld, band, r, k, *(b + [_NO_BASE] * (4 - k)), *(j + [_NO_JAC] * (4 - k)),
                             tm.const is None)
            continue
        for ba, ja in zip(b, j):
            _asm.grad(g, ba, ja, r)
        if tm.const is None:
            for ia in range(len(b)):
                for ib in range(ia, len(b)):
                    bad += _asm.pair(ab, ld, band, b[ia], b[ib], j[ia], j[ib], ia == ib)
    assert bad == 0, "term couples frames further apart than the band"
    idx, val = _const_entries(const, n, ld)
    ab[idx] += val
    return ab.reshape(n, ld).T, g, cost


_NO_BASE, _NO_JAC = np.zeros(0, np.int64), np.zeros((0, 1, 1))      # unused slots of _asm.term
_CONST_ENTRIES: dict = {}


def _const_entries(const: list, n: int, ld: int) -> tuple[np.ndarray, np.ndarray]:
    """The constant terms' summed J^T J as (indices into the column-major band, values),
    nonzero entries only (a few diagonals; adding a zero changes no value, at most the sign
    of a zero)."""
    key = (tuple(const), n, ld)
    e = _CONST_ENTRIES.get(key)
    if e is None:
        if len(_CONST_ENTRIES) > 256:
            _CONST_ENTRIES.clear()
        cs = np.broadcast_to(_const_sum(const), (ld * n,))
        nz = np.flatnonzero(cs)
        d, c = np.divmod(nz, n)
        e = _CONST_ENTRIES[key] = (c * ld + d, cs[nz].copy())
    return e


def _const_sum(const: list) -> np.ndarray | float:
    """The constant terms' J^T J, summed once per combination (cached)."""
    ckey = tuple(const)
    if ckey not in _CONST_CACHE:
        _CONST_CACHE[ckey] = sum(_CONST_CACHE[k] for k in const) if const else 0.0
    return _CONST_CACHE[ckey]


def normal_equations_numpy(x: np.ndarray, pb: Problem, stage: int):
    """`normal_equations` assembled with numpy (the reference of the compiled assembly).

    The indices of every entry depend only on the terms' structure (which joints of which
    frames they hold), which repeats from frame to frame: they are computed once per
    structure (`_plan`) and only the values are built per call, in the same order, so the
    sums (bincount) are the same bits as building the indices anew."""
    n = pb.W * NV
    band = min(BAND, n - 1)
    size = (band + 1) * n
    ts = terms(x, pb, stage)
    skey = tuple(_structure(tm, n) for tm in ts)
    plan = _PLANS.get(skey)
    if plan is None:
        if len(_PLANS) >= _MAX_PLANS:            # structures that changed often: start afresh
            _PLANS.clear()
        plan = _PLANS[skey] = _plan(ts, n, size)
    hi, gi, pairs = plan
    hv, gv, cost, const = [], [], 0.0, []
    for tm, tp in zip(ts, pairs):
        cost += 0.5 * float(np.sum(tm.r * tm.r))
        for ba, ja in tm.slots:
            gv.append((ja[:, None] * tm.r if ja.ndim == 1 else np.einsum("nmi,nm->ni", ja, tm.r)).ravel())
        if tp is None:
            const.append(_const_hessian(tm, n, size))
        else:
            hv += _pair_values(tm, tp)
    ab = np.bincount(hi, np.concatenate(hv), minlength=size)
    ab += _const_sum(const)
    g = np.bincount(gi, np.concatenate(gv), minlength=n)
    return ab.reshape(band + 1, n), g, cost


def solve(x0: np.ndarray, pb: Problem, stage: int, iterations: int,
          max_step_m: float = 0.5, project=None, free_from: int = 0) -> tuple[np.ndarray, dict]:
    """Fixed-budget Levenberg-Marquardt from x0 (W, J, 3). Returns x and stats.

    Each iteration is one banded Cholesky solve. `project(x) -> x` (optional) maps a step
    back onto the skeleton (FK of the IK, models/skeleton): the Gauss-Newton step moves
    joints along the tangent of the stiff bone-length terms, the projection restores the
    lengths, so a step never lengthens a bone (a retraction, as on a manifold). A step that
    raised the cost (seen at the next linearisation) is taken back and retried with ten
    times the damping; the last step is kept unchecked (a receding horizon revisits it at
    the next frame, and the newest frame must move onto its observation).
    free_from: frames before it are held fixed (they still enter the terms)."""
    x = np.array(x0, np.float64)
    lam0 = pb.weights.damping if stage == 1 else pb.weights.damping2
    lam, costs, rejected, prev = lam0, [], 0, None   # prev: (x, ab, g, cost, diag) last accepted
    f0 = free_from * NV
    for it in range(iterations):
        ab, g, c = normal_equations(x, pb, stage)
        diag = ab[0, f0:].copy()                 # undamped; damping is written into ab
        if prev is not None and c > prev[3]:
            rejected += 1
            x, ab, g, c, diag = prev
            lam *= 10.0
        else:
            costs.append(c)
            lam = max(lam * 0.3, lam0)
        prev = (x, ab, g, c, diag)
        abd = ab[:, f0:]                         # a view; dpbtrf factors a copy
        for _ in range(3):
            abd[0] = diag * (1.0 + lam) + 1e-9
            chol, info = _PBTRF(abd, lower=1)
            if info == 0:
                break
            if info < 0:
                raise ValueError(f"dpbtrf: illegal value in argument {-info}")
            lam *= 100.0                        # not positive definite: damp harder, retry
        else:
            break
        sol, info = _PBTRS(chol, g[f0:], lower=1)
        step = np.zeros(x.size)
        step[f0:] = -sol
        step = step.reshape(x.shape)
        # A crude trust region: no joint moves more than max_step_m in one iteration.
        norm = np.linalg.norm(step, axis=-1).max()
        if norm > max_step_m:
            step *= max_step_m / norm
        x = x + step
        if project is not None:
            x = project(x)
            if free_from:
                x[:free_from] = prev[0][:free_from]
    return x, {"costs": costs, "rejected": rejected}


def cost(x: np.ndarray, pb: Problem, stage: int) -> float:
    r = residuals(x, pb, stage)
    return 0.5 * float(r @ r)
