"""Compiled body of `skeleton.ik` (numba): the tree walk, the shortest-arc rotations, the
torso twist share and the quaternions of every joint in one loop per frame, instead of a
few dozen numpy calls per depth of the tree.

The branch fits (`skeleton._branch_worlds`, a batched SVD) stay in numpy and come in as
`gb`. Not the same bits as `skeleton.ik_numpy`: numpy multiplies the 3x3 matrices through
BLAS (fused multiply-adds), these loops do not; the rotations agree to ~1e-15 (tests/
test_skeleton.py), far below the float32 the frames carry. The IK only makes the emitted
rotations: nothing of it goes back into the window, so the reconstruction is unchanged.
"""
from __future__ import annotations

import math

import numba as nb
import numpy as np

_R2 = nb.types.Array(nb.float64, 2, "C", readonly=True)
_R3 = nb.types.Array(nb.float64, 3, "C", readonly=True)
_R4 = nb.types.Array(nb.float64, 4, "C", readonly=True)
_I1 = nb.types.Array(nb.int64, 1, "C", readonly=True)


@nb.njit(cache=True, nogil=True)
def _tmul(a, b, out):
    """out = a^T b (3x3)."""
    for i in range(3):
        for j in range(3):
            out[i, j] = a[0, i] * b[0, j] + a[1, i] * b[1, j] + a[2, i] * b[2, j]


@nb.njit(cache=True, nogil=True)
def _mul(a, b, out):
    """out = a b (3x3)."""
    for i in range(3):
        for j in range(3):
            out[i, j] = a[i, 0] * b[0, j] + a[i, 1] * b[1, j] + a[i, 2] * b[2, j]


@nb.njit(cache=True, nogil=True)
def _between(u, v, out):
    """skeleton._between_m: the shortest rotation taking unit u to unit v (Rodrigues);
    opposite vectors: a half turn about an axis normal to u. (Written out: loops over
    tuples cost seconds of compile time.)"""
    k0, k1, k2 = u[1] * v[2] - u[2] * v[1], u[2] * v[0] - u[0] * v[2], u[0] * v[1] - u[1] * v[0]
    c = u[0] * v[0] + u[1] * v[1] + u[2] * v[2]
    if c < -1 + 1e-9:
        a0, a1, a2 = 0.0, u[2], -u[1]                       # u x (1, 0, 0)
        if a1 * a1 + a2 * a2 < 1e-8:
            a0, a1, a2 = -u[2], 0.0, u[0]                   # u x (0, 1, 0)
        n = max(math.sqrt(a0 * a0 + a1 * a1 + a2 * a2), 1e-12)
        a0, a1, a2 = a0 / n, a1 / n, a2 / n
        out[0, 0], out[0, 1], out[0, 2] = 2 * a0 * a0 - 1.0, 2 * a0 * a1, 2 * a0 * a2
        out[1, 0], out[1, 1], out[1, 2] = 2 * a1 * a0, 2 * a1 * a1 - 1.0, 2 * a1 * a2
        out[2, 0], out[2, 1], out[2, 2] = 2 * a2 * a0, 2 * a2 * a1, 2 * a2 * a2 - 1.0
        return
    den = max(1 + c, 1e-9)
    out[0, 0], out[0, 1], out[0, 2] = c + k0 * k0 / den, -k2 + k0 * k1 / den, k1 + k0 * k2 / den
    out[1, 0], out[1, 1], out[1, 2] = k2 + k1 * k0 / den, c + k1 * k1 / den, -k0 + k1 * k2 / den
    out[2, 0], out[2, 1], out[2, 2] = -k1 + k2 * k0 / den, k0 + k2 * k1 / den, c + k2 * k2 / den


@nb.njit(cache=True, nogil=True)
def _quat(m, q):
    """quat.from_matrix (Shepperd's method: the largest of tr, m00, m11, m22, first on a
    tie), w >= 0."""
    m00, m11, m22 = m[0, 0], m[1, 1], m[2, 2]
    tr = m00 + m11 + m22
    best, top = 0, tr
    if m00 > top:
        best, top = 1, m00
    if m11 > top:
        best, top = 2, m11
    if m22 > top:
        best = 3
    if best == 0:
        q[0], q[1], q[2], q[3] = 1 + tr, m[2, 1] - m[1, 2], m[0, 2] - m[2, 0], m[1, 0] - m[0, 1]
    elif best == 1:
        q[0], q[1], q[2], q[3] = m[2, 1] - m[1, 2], 1 + m00 - m11 - m22, m[0, 1] + m[1, 0], m[0, 2] + m[2, 0]
    elif best == 2:
        q[0], q[1], q[2], q[3] = m[0, 2] - m[2, 0], m[0, 1] + m[1, 0], 1 - m00 + m11 - m22, m[1, 2] + m[2, 1]
    else:
        q[0], q[1], q[2], q[3] = m[1, 0] - m[0, 1], m[0, 2] + m[2, 0], m[1, 2] + m[2, 1], 1 - m00 - m11 + m22
    n = max(math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]), 1e-12)
    s = -1.0 / n if q[0] / n < 0 else 1.0 / n
    for i in range(4):
        q[i] = q[i] * s


@nb.jit(nb.void(_R3, _R4, _R2, _I1, _I1, _I1, _I1, _I1, nb.int64, nb.int64, nb.float64[:, :, ::1]),
        cache=True, nogil=True, nopython=True, error_model="numpy")
def ik_frames(pos, gb, rest_dirs, order, parents, child, slot, kind, spine, chest, lrot):
    """lrot (F, J, 4) local rotations of pos (F, J, 3). gb (F, B, 3, 3) branch world
    rotations; per joint: kind 0 leaf (identity), 1 one child (`child`), 2 branch (`slot`
    into gb); order: parents first."""
    F, J = pos.shape[0], pos.shape[1]
    lm = np.empty((J, 3, 3))
    g = np.empty((J, 3, 3))
    eye = np.eye(3)
    d = np.empty(3)
    v = np.empty(3)
    h = np.empty((3, 3))
    tmp = np.empty((3, 3))
    for f in range(F):
        for j in order:
            gp = g[parents[j]] if parents[j] >= 0 else eye
            if kind[j] == 2:
                _tmul(gp, gb[f, slot[j]], lm[j])
                g[j] = gb[f, slot[j]]
            elif kind[j] == 1:
                c = child[j]
                for i in range(3):
                    d[i] = pos[f, c, i] - pos[f, j, i]
                for i in range(3):                          # gp^T d: in the parent's frame
                    v[i] = gp[0, i] * d[0] + gp[1, i] * d[1] + gp[2, i] * d[2]
                n = max(math.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2]), 1e-12)
                for i in range(3):
                    v[i] = v[i] / n
                _between(rest_dirs[c], v, lm[j])
                _mul(gp, lm[j], g[j])
            else:
                lm[j] = eye
        # skeleton._share_torso_twist: half of Chest's twist about the spine (rest Y) to Spine
        c3 = lm[chest]
        half = math.atan2(c3[0, 2] - c3[2, 0], 1.0 + (c3[0, 0] + c3[1, 1] + c3[2, 2]))
        s, co = math.sin(half), math.cos(half)
        for i in range(3):
            for j in range(3):
                h[i, j] = co if i == j else 0.0
        h[1, 1] += (1 - co)                                 # the axis (0, 1, 0): a a^T is only [1, 1]
        h[0, 2] += s
        h[2, 0] -= s
        _mul(lm[spine], h, tmp)
        lm[spine] = tmp
        _tmul(h, c3, tmp)
        lm[chest] = tmp
        for j in range(J):
            _quat(lm[j], lrot[f, j])
