"""The body model: a kinematic tree over the 25 BODY_25 joints and two torso joints the
detectors do not see, Spine and Chest (no SMPL: its licence forbids redistribution here).

Joints: the BODY_25 names of `planted.stream.layout.BODY_25`, in that index order (0..24),
then Spine (25) and Chest (26): `NAMES`, `J` = 27; `BODY25` indexes the observed ones.
The root is MidHip. The four foot points (LBigToe, LHeel, RBigToe, RHeel) are ordinary joints.

Tree (child <- parent):
    MidHip <- root         Spine <- MidHip         Chest <- Spine         Neck <- Chest
    Nose <- Neck           REye, LEye <- Nose      REar <- REye           LEar <- LEye
    RShoulder, LShoulder <- Chest;  RElbow <- RShoulder <- ...;  RWrist <- RElbow (same left)
    RHip, LHip <- MidHip;  RKnee <- RHip;  RAnkle <- RKnee   (same on the left)
    RHeel <- RAnkle;  RBigToe <- RHeel;  RSmallToe <- RBigToe   (same on the left)
The foot is a chain ankle -> heel -> big toe -> small toe, so every foot point is reproduced
exactly by FK (no rigid-foot assumption). Three joints have several children (branches):
MidHip {Spine, RHip, LHip} (the pelvis: hips rigid to it), Chest {Neck, RShoulder, LShoulder}
(the thorax: shoulders and the neck's base rigid to it), Nose {REye, LEye} (the head). The
torso bends and twists at Spine and Chest; the head turns at Neck and Nose.

Rest pose: a T-pose, Y up, facing +Z, the character's left = +X (the mocap convention).
The offset of joint j from its parent, in the parent's frame, is `rest_offsets(lengths_m)[j]`:
REST_DIRS[j] * lengths_m[j] (spine and neck up, arms along -X (right) / +X (left), legs down,
heels down-back, toes +Z), except the shoulders, which sit level with the Neck beside it:
(-+w, h, 0) from the Chest, h = the Chest-Neck length, w = sqrt(L^2 - h^2) (`rest_dirs`).

Torso proportions (`TORSO_FRACTIONS`): heights over stature H from Drillis & Contini (1966),
as drawn in Winter, Biomechanics and Motor Control of Human Movement (4th ed., Fig. 4.1):
hip joint 0.530 H, chest 0.720 H, shoulder 0.818 H; Spine (the waist, a landmark that figure
lacks) midway between hip and chest, 0.625 H. MidHip -> Spine -> Chest -> Neck is then
0.095 / 0.095 / 0.098 H: fractions 0.33 / 0.33 / 0.34 of the MidHip-Neck distance, which the
3D keypoints measure (`lengths_from_observed`).

Rotations: `lrot[j]` is the local rotation of joint j (unit quaternion w, x, y, z, models/quat
conventions), the BVH meaning: it rotates the offsets of j's children. World rotation
G[j] = G[parent[j]] * lrot[j]; position p[c] = p[j] + G[j] * offset[c] for each child c;
G[root] = root rotation, p[root] = root position. Leaves have identity rotations.
`root` (7,) = position (3, metres) + world rotation (4) of MidHip, as in the frame schema.

Inverse (`ik`): a single-child joint takes the shortest rotation (from its parent's frame)
that points its rest offset at the child (twist about the bone = none), except Spine, which
takes half of Chest's twist about the spine (the torso twists along its length; FK is the
same). A branch takes the rotation that best fits all its
children at once (weighted Kabsch: no child is favoured, so the fit is mirror-symmetric;
left and right get the same error). So FK(ik(p)) == p (to float precision) whenever bone
lengths match and each branch's children sit where the rest pose puts them relative to each
other; `branch_pairs` gives the sibling distances the optimiser holds so that its output
stays representable.
"""
from __future__ import annotations

import os

import numpy as np

from planted.stream.layout import BODY_25, K25
from . import quat

try:                                          # compiled kernels (numba): a declared dependency
    from . import _ik, _retract
except ImportError:                           # pragma: no cover - only without numba installed
    _ik = _retract = None
if os.environ.get("PLANTED_COMPILED", "1") == "0":   # the numpy paths (A/B benches, as nodes/_solver.py)
    _ik = _retract = None

NAMES = tuple(BODY_25) + ("Spine", "Chest")
J = len(NAMES)
INDEX = {n: i for i, n in enumerate(NAMES)}
BODY25 = np.arange(K25)                       # the observed joints (BODY_25 order) in NAMES
SPINE, CHEST = INDEX["Spine"], INDEX["Chest"]
TORSO = np.array([SPINE, CHEST])              # joints no detector sees: the fit places them
ROOT = INDEX["MidHip"]
# MidHip -> Spine -> Chest -> Neck as fractions of the MidHip-Neck distance (module docstring).
TORSO_FRACTIONS = np.array([0.33, 0.33, 0.34])

_PARENT_OF = {
    "MidHip": None, "Spine": "MidHip", "Chest": "Spine", "Neck": "Chest", "Nose": "Neck",
    "REye": "Nose", "LEye": "Nose", "REar": "REye", "LEar": "LEye",
    "RShoulder": "Chest", "RElbow": "RShoulder", "RWrist": "RElbow",
    "LShoulder": "Chest", "LElbow": "LShoulder", "LWrist": "LElbow",
    "RHip": "MidHip", "RKnee": "RHip", "RAnkle": "RKnee",
    "LHip": "MidHip", "LKnee": "LHip", "LAnkle": "LKnee",
    "RHeel": "RAnkle", "RBigToe": "RHeel", "RSmallToe": "RBigToe",
    "LHeel": "LAnkle", "LBigToe": "LHeel", "LSmallToe": "LBigToe",
}
PARENTS = np.array([-1 if _PARENT_OF[n] is None else INDEX[_PARENT_OF[n]] for n in NAMES])
# What the 3D keypoints can measure (BODY_25 pairs): the trunk MidHip-Neck, the shoulder
# width Neck-Shoulder; every other bone as in PARENTS; the torso joints nothing (-1).
OBS_PARENTS = PARENTS.copy()
OBS_PARENTS[[INDEX["Neck"], INDEX["RShoulder"], INDEX["LShoulder"]]] = [ROOT, INDEX["Neck"], INDEX["Neck"]]
OBS_PARENTS[TORSO] = -1

_DIR = {
    "MidHip": (0, 0, 0), "Spine": (0, 1, 0), "Chest": (0, 1, 0), "Neck": (0, 1, 0), "Nose": (0, 2, 1),
    "REye": (-1, 1, -0.6), "LEye": (1, 1, -0.6), "REar": (-1, 0, -1.5), "LEar": (1, 0, -1.5),
    "RShoulder": (-1, 0, 0), "RElbow": (-1, 0, 0), "RWrist": (-1, 0, 0),
    "LShoulder": (1, 0, 0), "LElbow": (1, 0, 0), "LWrist": (1, 0, 0),
    "RHip": (-1, 0, 0), "RKnee": (0, -1, 0), "RAnkle": (0, -1, 0),
    "LHip": (1, 0, 0), "LKnee": (0, -1, 0), "LAnkle": (0, -1, 0),
    "RHeel": (0, -1, -0.5), "RBigToe": (0, 0, 1), "RSmallToe": (-1, 0, -0.6),
    "LHeel": (0, -1, -0.5), "LBigToe": (0, 0, 1), "LSmallToe": (1, 0, -0.6),
}
REST_DIRS = np.array([_DIR[n] for n in NAMES], np.float64)
_n = np.linalg.norm(REST_DIRS, axis=1, keepdims=True)
REST_DIRS = np.where(_n > 0, REST_DIRS / np.where(_n > 0, _n, 1), 0.0)
SHOULDERS = np.array([INDEX["RShoulder"], INDEX["LShoulder"]])
_SHOULDER_SIDE = np.array([-1.0, 1.0])

# Typical adult (about 1.7 m), metres: the start value before a person's lengths are known.
# Trunk MidHip-Neck 0.49 m (0.288 H) split by TORSO_FRACTIONS; the shoulders 0.18 m beside
# the Neck: sqrt(0.18^2 + 0.167^2) from the Chest.
_TRUNK_M, _HALF_SHOULDERS_M = 0.49, 0.18
_LEN = {
    "MidHip": 0.0, "Nose": 0.22, "REye": 0.04, "LEye": 0.04, "REar": 0.08,
    "LEar": 0.08, "RElbow": 0.28, "LElbow": 0.28,
    "RWrist": 0.26, "LWrist": 0.26, "RHip": 0.10, "LHip": 0.10, "RKnee": 0.42, "LKnee": 0.42,
    "RAnkle": 0.41, "LAnkle": 0.41, "RHeel": 0.08, "LHeel": 0.08, "RBigToe": 0.22,
    "LBigToe": 0.22, "RSmallToe": 0.05, "LSmallToe": 0.05,
}
_LEN.update(zip(("Spine", "Chest", "Neck"), _TRUNK_M * TORSO_FRACTIONS))
_LEN["RShoulder"] = _LEN["LShoulder"] = float(np.hypot(_HALF_SHOULDERS_M, _LEN["Neck"]))
DEFAULT_LENGTHS_M = np.array([_LEN[n] for n in NAMES], np.float64)

CHILDREN = [tuple(int(c) for c in np.flatnonzero(PARENTS == j)) for j in range(J)]
# Parents before children: FK/IK order.
ORDER = []
_todo = [ROOT]
while _todo:
    j = _todo.pop(0)
    ORDER.append(j)
    _todo.extend(CHILDREN[j])
ORDER = np.array(ORDER)
BONES = np.array([j for j in ORDER if PARENTS[j] >= 0])          # child index of each bone
BRANCHES = tuple(j for j in range(J) if len(CHILDREN[j]) > 1)
_SUBTREE = np.zeros(J)                        # joints in each joint's subtree, itself included
for _j in ORDER[::-1]:
    _SUBTREE[_j] += 1
    if PARENTS[_j] >= 0:
        _SUBTREE[PARENTS[_j]] += _SUBTREE[_j]

# The branch fits in one batch: each branch's children padded to the most any branch has.
# A pad is the branch joint itself with weight 0 (a zero offset): it adds exact zeros.
_BR = np.array(BRANCHES, int)
_NKIDS = max(len(CHILDREN[b]) for b in BRANCHES)
_BR_KIDS = np.array([list(CHILDREN[b]) + [b] * (_NKIDS - len(CHILDREN[b])) for b in BRANCHES])     # (B, C)
_BR_WEIGHT = np.array([[_SUBTREE[c] for c in CHILDREN[b]] + [0.0] * (_NKIDS - len(CHILDREN[b]))
                       for b in BRANCHES])
_BR_REAL = np.array([c < len(CHILDREN[b]) for b in BRANCHES for c in range(_NKIDS)])   # (B * C,)
_BR_CHILD = _BR_KIDS.ravel()[_BR_REAL]                                            # joints placed by a fit


__all__ = ["J", "NAMES", "INDEX", "BODY25", "SPINE", "CHEST", "TORSO", "TORSO_FRACTIONS", "PARENTS",
           "OBS_PARENTS", "ROOT", "REST_DIRS", "DEFAULT_LENGTHS_M", "CHILDREN", "ORDER", "BONES", "BRANCHES",
           "rest_dirs", "rest_offsets", "rest_pose", "bone_lengths", "observed_lengths",
           "lengths_from_observed", "complete_torso", "fk", "ik", "retract", "branch_pairs"]


def rest_dirs(lengths_m: np.ndarray) -> np.ndarray:
    """lengths_m: (..., J) -> (..., J, 3) unit rest directions: REST_DIRS, except the shoulders
    (from the Chest), which sit level with the Neck: height h = the Chest-Neck length, at most
    60 degrees up (a shoulder shorter than the neck segment, only in random tests)."""
    L = np.asarray(lengths_m, np.float64)
    if L.ndim == 1:                  # one person's lengths, held after shape_s: cached (read-only)
        key = L.tobytes()
        out = _REST_DIRS_CACHE.get(key)
        if out is None:
            if len(_REST_DIRS_CACHE) >= 64:
                _REST_DIRS_CACHE.clear()
            out = _REST_DIRS_CACHE[key] = _rest_dirs(L)
            out.setflags(write=False)
        return out
    return _rest_dirs(L)


_REST_DIRS_CACHE: dict = {}


def _rest_dirs(L: np.ndarray) -> np.ndarray:
    ls = L[..., SHOULDERS]                                               # (..., 2)
    h = np.minimum(L[..., INDEX["Neck"], None], ls * np.sin(np.pi / 3))
    w = np.sqrt(np.maximum(ls * ls - h * h, 0.0))
    d = np.stack([_SHOULDER_SIDE * w, h, np.zeros_like(h)], axis=-1) / np.maximum(ls, 1e-12)[..., None]
    out = np.broadcast_to(REST_DIRS, L.shape[:-1] + (J, 3)).copy()
    out[..., SHOULDERS, :] = d
    return out


def rest_offsets(lengths_m: np.ndarray) -> np.ndarray:
    """lengths_m: (..., J) bone length to the parent (root entry ignored) -> (..., J, 3)."""
    L = np.asarray(lengths_m, np.float64)
    return rest_dirs(L) * L[..., None]


def rest_pose(lengths_m: np.ndarray = DEFAULT_LENGTHS_M) -> np.ndarray:
    """(J, 3) T-pose positions with the root at the origin."""
    return fk(quat.identity((J,)), np.zeros(3), lengths_m)


def bone_lengths(pos_m: np.ndarray) -> np.ndarray:
    """pos_m: (..., J, 3) -> (..., J) distance of each joint to its parent (root: 0)."""
    pos_m = np.asarray(pos_m, np.float64)
    par = np.where(PARENTS < 0, np.arange(J), PARENTS)
    return np.linalg.norm(pos_m - pos_m[..., par, :], axis=-1)


def observed_lengths(lengths_m: np.ndarray) -> np.ndarray:
    """Bone lengths (..., J) -> (..., J) what 3D keypoints of the rest pose measure between
    each joint and its OBS_PARENTS entry (Neck: the MidHip-Neck trunk; the shoulders: the
    Neck-Shoulder width; the torso joints and the root 0)."""
    L = np.asarray(lengths_m, np.float64)
    d = L.copy()
    neck = INDEX["Neck"]
    d[..., neck] = L[..., SPINE] + L[..., CHEST] + L[..., neck]
    off = rest_offsets(L)
    d[..., SHOULDERS] = np.linalg.norm(off[..., SHOULDERS, :] - off[..., neck:neck + 1, :], axis=-1)
    d[..., TORSO] = 0.0
    return d


def lengths_from_observed(d_m: np.ndarray) -> np.ndarray:
    """Inverse of observed_lengths: measured (..., J) (the trunk in the Neck entry, the
    shoulder width in the shoulders'; torso entries ignored) -> bone lengths (..., J). The
    trunk is split by TORSO_FRACTIONS; a shoulder sits beside the Neck, level with it."""
    d = np.asarray(d_m, np.float64)
    L = d.copy()
    neck = INDEX["Neck"]
    L[..., [SPINE, CHEST, neck]] = d[..., neck, None] * TORSO_FRACTIONS
    L[..., SHOULDERS] = np.hypot(d[..., SHOULDERS], L[..., neck, None])
    return L


def complete_torso(pos_m: np.ndarray) -> np.ndarray:
    """(..., 25, 3) BODY_25 positions (or (..., J, 3), torso rows ignored) -> (..., J, 3)
    with Spine and Chest on the straight MidHip-Neck line at TORSO_FRACTIONS: a pose without
    torso joints (an older recording, a first guess) as the rigid-trunk model had it."""
    p = np.asarray(pos_m, np.float64)
    out = np.zeros(p.shape[:-2] + (J, 3))
    out[..., :K25, :] = p[..., :K25, :]
    a, b = p[..., ROOT, :], p[..., INDEX["Neck"], :]
    f = np.cumsum(TORSO_FRACTIONS)[:2]
    out[..., TORSO, :] = a[..., None, :] + f[:, None] * (b - a)[..., None, :]
    return out


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """np.cross for (..., 3), without its per-call overhead (this runs 25 times per solve)."""
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    return np.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], axis=-1)


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.maximum(np.sqrt(np.sum(v * v, axis=-1, keepdims=True)), 1e-12)


_EPS = np.zeros((3, 3, 3))
for _a, _b, _c in ((0, 1, 2), (1, 2, 0), (2, 0, 1)):
    _EPS[_a, _b, _c], _EPS[_a, _c, _b] = 1.0, -1.0
_SKEW = -_EPS.transpose(2, 0, 1).reshape(3, 9)          # k @ _SKEW = [k]x, flattened


def _skew(k: np.ndarray) -> np.ndarray:
    return (k @ _SKEW).reshape(k.shape[:-1] + (3, 3))


_I3 = np.eye(3)


def _between_m(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Shortest rotation matrix (..., 3, 3) taking unit u to unit v (Rodrigues); u = -v: a
    half turn about an axis normal to u."""
    k = _cross(u, v)                             # u, v broadcast against each other
    c = np.sum(u * v, axis=-1)
    opp = c < -1 + 1e-9
    any_opp = bool(opp.any())
    if any_opp:
        u = np.broadcast_to(u, k.shape)
        alt = _cross(u, np.array([1.0, 0.0, 0.0]))
        alt = np.where(np.sum(alt * alt, -1, keepdims=True) < 1e-8, _cross(u, np.array([0.0, 1.0, 0.0])), alt)
        alt = _unit(alt)
        half = 2 * alt[..., :, None] * alt[..., None, :] - np.eye(3)
    # R = c I + [k]x + k k^T / (1 + c)
    r = c[..., None, None] * _I3 + _skew(k) + (k[..., :, None] * k[..., None, :]) / np.maximum(1 + c, 1e-9)[..., None, None]
    return np.where(opp[..., None, None], half, r) if any_opp else r


def _axis_angle_m(axis: np.ndarray, s: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Rotation matrices about unit axis (..., 3) with sin s and cos c of the angle (...)."""
    # R = c I + s [a]x + (1 - c) a a^T
    return (c[..., None, None] * np.eye(3) + s[..., None, None] * _skew(axis)
            + (1 - c)[..., None, None] * (axis[..., :, None] * axis[..., None, :]))


def fk(lrot: np.ndarray, root_pos_m: np.ndarray, lengths_m: np.ndarray,
       return_global: bool = False):
    """Forward kinematics.

    lrot       -- (..., J, 4) local rotations (root entry = root world rotation)
    root_pos_m -- (..., 3) MidHip position
    lengths_m  -- (..., J) or (J,) bone lengths
    Returns positions (..., J, 3) float64; with return_global also world rotations (..., J, 4).
    """
    lrot = np.asarray(lrot, np.float64)
    assert lrot.shape[-2:] == (J, 4), lrot.shape
    return _fk_m(quat.to_matrix(lrot), root_pos_m, lengths_m, return_global)


def _fk_m(lm: np.ndarray, root_pos_m, lengths_m, return_global=False):
    off = rest_offsets(lengths_m)
    lead = np.broadcast_shapes(lm.shape[:-3], np.shape(root_pos_m)[:-1], off.shape[:-2])
    g = np.empty(lead + (J, 3, 3))
    p = np.empty(lead + (J, 3))
    for j in ORDER:
        par = PARENTS[j]
        if par < 0:
            g[..., j, :, :] = lm[..., j, :, :]
            p[..., j, :] = root_pos_m
        else:
            p[..., j, :] = p[..., par, :] + np.einsum("...ik,...k->...i", g[..., par, :, :], off[..., j, :])
            g[..., j, :, :] = g[..., par, :, :] @ lm[..., j, :, :]
    return (p, quat.from_matrix(g)) if return_global else p


def _branch_worlds(pos_m: np.ndarray, dirs: np.ndarray) -> np.ndarray:
    """World rotations (..., B, 3, 3) of the branch joints BRANCHES, in one batched SVD: the
    rotation that best carries the rest offsets of all a branch's children onto where pos_m
    has them (weighted Kabsch). No child is favoured: an exact 'primary' child put the whole
    fitting error on the others, and with MidHip -> LHip and Neck -> LShoulder primary that
    was the right side (1.4x the left's error). A child's weight is the joints it carries
    (itself and its subtree): a hip moves a whole leg. All branches at once because each fit
    reads only pos_m (per-branch calls were a third of the solver's retraction time).
    dirs (..., J, 3): rest_dirs of the lengths."""
    b = pos_m[..., _BR_KIDS, :] - pos_m[..., _BR, None, :]           # (..., B, C, 3)
    n = np.sqrt(np.sum(b * b, -1, keepdims=True))
    a = dirs[..., _BR_KIDS, :] * n                                        # rest offsets, same lengths
    H = np.einsum("...ci,...ck->...ik", a * _BR_WEIGHT[:, :, None], b)
    u, _, vt = np.linalg.svd(H)
    R = np.swapaxes(vt, -1, -2) @ np.swapaxes(u, -1, -2)
    d = np.sign(np.linalg.det(R))
    if np.any(d < 0):                            # a reflection: flip the weakest axis
        vt = vt.copy()
        vt[..., 2, :] *= d[..., None]
        R = np.swapaxes(vt, -1, -2) @ np.swapaxes(u, -1, -2)
    return R


def ik(pos_m: np.ndarray, lengths_m: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """`ik_numpy` (below: the contract), compiled (kinematics/_ik.py; agrees to ~1e-15, not
    to the bit) for positions (J, 3) or (F, J, 3)."""
    pos_m = np.asarray(pos_m, np.float64)
    if _ik is None or pos_m.ndim not in (2, 3) or pos_m.shape[-2:] != (J, 3):
        return ik_numpy(pos_m, lengths_m)
    xf = np.ascontiguousarray(pos_m.reshape(-1, J, 3))
    L = bone_lengths(xf) if lengths_m is None else np.broadcast_to(np.asarray(lengths_m, np.float64), (len(xf), J))
    gb = np.ascontiguousarray(_branch_worlds(xf, rest_dirs(L[0]) if lengths_m is not None and
                                             np.ndim(lengths_m) == 1 else rest_dirs(L)))
    lrot = np.empty(xf.shape[:-1] + (4,))
    _ik.ik_frames(xf, gb, REST_DIRS, ORDER, PARENTS, _IK_CHILD, _IK_SLOT, _IK_KIND, SPINE, CHEST, lrot)
    lrot = lrot.reshape(pos_m.shape[:-1] + (4,))
    return lrot, np.concatenate([pos_m[..., ROOT, :], lrot[..., ROOT, :]], axis=-1)


def ik_numpy(pos_m: np.ndarray, lengths_m: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Local rotations from joint positions (see module docstring for the rules).

    pos_m -- (..., J, 3) joint positions. Returns lrot (..., J, 4) and root (..., 7).
    lengths_m -- the lengths `fk` will use (default bone_lengths(pos_m)): they set the
    shoulders' rest directions (rest_dirs), so fk(*ik(p, L), L) == retract(p, L).
    Joints of one tree depth are done together (a few dozen numpy calls in all).
    """
    pos_m = np.asarray(pos_m, np.float64)
    assert pos_m.shape[-2:] == (J, 3), pos_m.shape
    lead = pos_m.shape[:-2]
    lm = np.broadcast_to(np.eye(3), lead + (J, 3, 3)).copy()
    g = np.broadcast_to(np.eye(3), lead + (J, 3, 3)).copy()
    dirs = rest_dirs(bone_lengths(pos_m) if lengths_m is None else lengths_m)
    gb = _branch_worlds(pos_m, dirs)                                   # (..., B, 3, 3)
    for js, kids, brs in _IK_LEVELS:
        for b in brs:
            gj = gb[..., _BRANCH_SLOT[b], :, :]
            gp = g[..., PARENTS[b], :, :] if PARENTS[b] >= 0 else np.eye(3)
            lm[..., b, :, :] = np.swapaxes(gp, -1, -2) @ gj
            g[..., b, :, :] = gj
        if len(js):
            gp = g[..., PARENTS[js], :, :]                            # (..., n, 3, 3)
            d = pos_m[..., kids, :] - pos_m[..., js, :]
            d = (np.swapaxes(gp, -1, -2) @ d[..., None])[..., 0]      # in the parent's frame
            lm[..., js, :, :] = _between_m(REST_DIRS[kids], _unit(d))
            g[..., js, :, :] = gp @ lm[..., js, :, :]
    _share_torso_twist(lm)
    lrot = quat.from_matrix(lm)
    root = np.concatenate([pos_m[..., ROOT, :], lrot[..., ROOT, :]], axis=-1)
    return lrot, root


def _share_torso_twist(lm: np.ndarray) -> None:
    """In place on local rotation matrices (..., J, 3, 3): half of Chest's twist about the
    spine's axis moves to Spine (a spine twists along its length; the shortest-arc rule gave
    Spine none). Spine turns about its own bone (the Chest offset's axis, rest Y), so Chest's
    position and every world rotation from Chest up are unchanged: FK is the same."""
    c = lm[..., CHEST, :, :]
    # twist angle about Y (swing-twist): 2 atan2(q_y, q_w), q_y / q_w = (R02 - R20) / (1 + tr)
    half = np.arctan2(c[..., 0, 2] - c[..., 2, 0], 1.0 + np.trace(c, axis1=-2, axis2=-1))
    h = _axis_angle_m(np.broadcast_to(REST_DIRS[CHEST], half.shape + (3,)), np.sin(half), np.cos(half))
    lm[..., SPINE, :, :] = lm[..., SPINE, :, :] @ h
    lm[..., CHEST, :, :] = np.swapaxes(h, -1, -2) @ c


# Levels of the tree for `retract`: joints whose parent is not a branch, grouped by depth.
_DEPTH = np.zeros(J, int)
for _j in ORDER[1:]:
    _DEPTH[_j] = _DEPTH[PARENTS[_j]] + 1
_CHAIN = np.array([j for j in ORDER[1:] if PARENTS[j] not in BRANCHES], int)   # placed along their bone
_LEVELS = [np.array([j for j in ORDER if _DEPTH[j] == lv], int) for lv in range(1, _DEPTH.max() + 1)]
_BRANCH_SLOT = {b: i for i, b in enumerate(BRANCHES)}
# ik: per depth, the single-child joints (and their child) and the branches at that depth.
_IK_LEVELS = []
for _lv in range(_DEPTH.max() + 1):
    _js = [j for j in ORDER if _DEPTH[j] == _lv and len(CHILDREN[j]) == 1]
    _IK_LEVELS.append((np.array(_js, int), np.array([CHILDREN[j][0] for j in _js], int),
                       [b for b in BRANCHES if _DEPTH[b] == _lv]))


_LEGS = [tuple(INDEX[f"{s}{n}"] for n in ("Hip", "Knee", "Ankle", "Heel", "BigToe", "SmallToe"))
         for s in ("L", "R")]
_LEG_INDEX = np.array(_LEGS)                  # (2, 6) left, right: hip, knee, ankle, heel, big toe, small toe
# For the compiled IK: per joint 0 leaf, 1 one child (_IK_CHILD), 2 branch (_IK_SLOT into the branch fits).
_IK_KIND = np.array([0 if not CHILDREN[j] else 1 if len(CHILDREN[j]) == 1 else 2 for j in range(J)], np.int64)
_IK_CHILD = np.array([CHILDREN[j][0] if len(CHILDREN[j]) == 1 else -1 for j in range(J)], np.int64)
_IK_SLOT = np.array([_BRANCH_SLOT.get(j, -1) for j in range(J)], np.int64)
assert np.array_equal(REST_DIRS[CHEST], [0.0, 1.0, 0.0])      # the twist axis kinematics/_ik.py assumes
# For the compiled retraction: each real branch child's (branch, column), the joints below the root by depth.
_BR_SLOT = np.ascontiguousarray(np.argwhere(_BR_REAL.reshape(_BR_KIDS.shape)), np.int64)
_BELOW_ROOT = np.concatenate(_LEVELS).astype(np.int64)


def retract(pos_m: np.ndarray, lengths_m: np.ndarray, feet_first: bool | np.ndarray = False,
            toe_anchor: np.ndarray | None = None) -> np.ndarray:
    """`retract_numpy` (below: the contract), compiled (kinematics/_retract.py, the same bits)
    for one person's lengths (J,) and positions (J, 3) or (F, J, 3)."""
    x = np.asarray(pos_m, np.float64)
    L = np.asarray(lengths_m, np.float64)
    if L.shape != (J,) or x.ndim not in (2, 3) or x.shape[-2:] != (J, 3) or _retract is None:
        return retract_numpy(x, L, feet_first, toe_anchor)
    xf = np.ascontiguousarray(x.reshape(-1, J, 3))
    F = len(xf)
    dirs = rest_dirs(L)
    R = _branch_worlds(xf, dirs)                                       # (F, B, 3, 3)
    fit = np.einsum("fbik,bck->fbci", R, dirs[_BR_KIDS, :] * L[_BR_KIDS, None])
    ff = np.ascontiguousarray(np.broadcast_to(np.asarray(feet_first, bool), x.shape[:-2] + (2,)).reshape(F, 2))
    toe = (np.zeros((F, 2), bool) if toe_anchor is None else
           np.ascontiguousarray(np.broadcast_to(np.asarray(toe_anchor, bool), x.shape[:-2] + (2,)).reshape(F, 2)))
    q = np.empty_like(xf)
    _retract.retract_frames(xf, L, np.ascontiguousarray(fit), ff, toe, _CHAIN, PARENTS, _BR_CHILD, _BR_SLOT,
                            _BELOW_ROOT, _LEG_INDEX.ravel(), ROOT, q)
    return q.reshape(x.shape)


def retract_numpy(pos_m: np.ndarray, lengths_m: np.ndarray, feet_first: bool | np.ndarray = False,
                  toe_anchor: np.ndarray | None = None) -> np.ndarray:
    """fk(*ik(pos_m)) with these lengths, computed on positions only (fast): every bone keeps
    its direction and gets its length; each branch's children are placed rigidly by the
    branch fit. (..., J, 3) -> (..., J, 3).

    feet_first: the heels stay where pos_m has them (the toes keep their direction from the
    heel) and each leg reaches them by two-bone IK, bending the knee towards where pos_m has
    it; a heel out of reach is pulled in along the hip-heel line. The result is still
    exactly a pose of the tree (fk(ik(.)) reproduces it), but a foot the optimiser held
    still is not moved by lengths corrected up at the hip. feet_first may be (..., 2) bool
    (left, right): only those legs (a free leg keeps its knee direction instead: two-bone IK
    of a nearly straight leg turns millimetres of hip-to-heel distance into centimetres of
    knee). toe_anchor (..., 2) bool (left, right): keep the big toe instead of the heel (a
    foot planted on its toes)."""
    x = np.asarray(pos_m, np.float64)
    L = np.asarray(lengths_m, np.float64)
    dirs = rest_dirs(L)
    R = _branch_worlds(x, dirs)                                        # (..., B, 3, 3)
    off = np.empty_like(x)                                             # each joint from its parent
    off[..., _CHAIN, :] = _unit(x[..., _CHAIN, :] - x[..., PARENTS[_CHAIN], :]) * L[..., _CHAIN, None]
    rest = dirs[..., _BR_KIDS, :] * L[..., _BR_KIDS, None]                # (..., B, C, 3)
    fit = np.einsum("...bik,...bck->...bci", R, rest)
    off[..., _BR_CHILD, :] = fit.reshape(fit.shape[:-3] + (-1, 3))[..., _BR_REAL, :]
    q = np.empty_like(x)
    q[..., ROOT, :] = x[..., ROOT, :]
    for js in _LEVELS:
        q[..., js, :] = q[..., PARENTS[js], :] + off[..., js, :]
    ff = np.broadcast_to(np.asarray(feet_first, bool), x.shape[:-2] + (2,))
    sides = np.flatnonzero(ff.reshape(-1, 2).any(axis=0))      # the legs any frame reaches by IK
    if len(sides):                                             # both legs in one pass (side axis)
        legs = _LEG_INDEX[sides]                               # (S, 6)
        toe = None if toe_anchor is None else np.asarray(toe_anchor)[..., sides]
        free = q[..., legs[:, 1:], :].copy()
        _leg_ik(x, q, L, *legs.T, toe)
        f = ff[..., sides]
        if not f.all():
            q[..., legs[:, 1:], :] = np.where(f[..., None, None], q[..., legs[:, 1:], :], free)
    return q


def _leg_ik(x, q, L, hip, knee, ankle, heel, big, small, toe=None) -> None:
    """(Joint indices: ints, or (S,) arrays for S legs at once, toe then (..., S).)
    In place on q: place the foot at x's heel (or big toe where `toe`), the ankle
    towards x's ankle, then the knee by two-bone IK from q's hip."""
    P = q[..., hip, :]
    H = x[..., heel, :]
    if toe is not None and np.any(toe):
        from_toe = x[..., big, :] + _unit(x[..., heel, :] - x[..., big, :]) * L[..., big, None]
        H = np.where(np.asarray(toe)[..., None], from_toe, H)
    A = H + _unit(x[..., ankle, :] - H) * L[..., heel, None]           # ankle -> heel bone
    l1, l2 = L[..., knee], L[..., ankle]
    v = A - P
    d = np.sqrt(np.sum(v * v, -1))
    dc = np.clip(d, np.abs(l1 - l2) + 1e-4, l1 + l2 - 1e-4)
    u = v / np.maximum(d, 1e-9)[..., None]
    shift = (P + u * dc[..., None]) - A                                  # out of reach: pull in
    A = A + shift
    H = H + shift
    a = (l1 * l1 - l2 * l2 + dc * dc) / (2 * dc)
    h = np.sqrt(np.maximum(l1 * l1 - a * a, 0.0))
    k0 = x[..., knee, :] - P
    bend = _unit(k0 - np.sum(k0 * u, -1, keepdims=True) * u)
    q[..., knee, :] = P + u * a[..., None] + bend * h[..., None]
    q[..., ankle, :] = A
    q[..., heel, :] = H
    q[..., big, :] = H + _unit(x[..., big, :] - H + shift) * L[..., big, None]
    q[..., small, :] = q[..., big, :] + _unit(x[..., small, :] - x[..., big, :]) * L[..., small, None]


def branch_pairs(lengths_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Sibling pairs under each branch and their rest distances.

    Returns pairs (P, 2) int joint indices and dist_m (..., P). Holding these distances
    (plus the bone lengths) keeps a pose exactly representable by the tree."""
    pairs = []
    for b in BRANCHES:
        kids = CHILDREN[b]
        pairs += [(kids[i], kids[k]) for i in range(len(kids)) for k in range(i + 1, len(kids))]
    pairs = np.array(pairs)
    off = rest_offsets(lengths_m)
    return pairs, np.linalg.norm(off[..., pairs[:, 0], :] - off[..., pairs[:, 1], :], axis=-1)
