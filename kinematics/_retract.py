"""Compiled body of `skeleton.retract` (numba): the bones, the branch placement and the
two-bone leg IK in one loop per frame, instead of ~50 numpy calls on (W, 27, 3) arrays.

The branch fits (the batched SVD, `skeleton._branch_worlds`, and the offsets it places: one
einsum, whose summation order a loop does not reproduce) stay in numpy and come in as
`fit`; everything after them is here, written operation for operation as the numpy version
(`skeleton.retract_numpy`: the same products, sums over the last axis in increasing order,
the same clip and guards), so the result is the same bits (tests/test_skeleton.py checks).
Compiled once per machine and cached on disk, like nodes/_assembly.py.
"""
from __future__ import annotations

import math

import numba as nb
import numpy as np

_F3 = nb.types.Array(nb.float64, 3, "C", readonly=True)
_F4 = nb.types.Array(nb.float64, 4, "C", readonly=True)
_B2 = nb.types.Array(nb.boolean, 2, "C", readonly=True)
_I1 = nb.types.Array(nb.int64, 1, "C", readonly=True)
_I2 = nb.types.Array(nb.int64, 2, "C", readonly=True)
_F1 = nb.types.Array(nb.float64, 1, "C", readonly=True)


@nb.njit(cache=True, nogil=True, inline="always")
def _unit_to(out, v0, v1, v2, scale):
    """out[:] = v / max(|v|, 1e-12) * scale (skeleton._unit, then the length)."""
    n = max(math.sqrt(v0 * v0 + v1 * v1 + v2 * v2), 1e-12)
    out[0] = v0 / n * scale
    out[1] = v1 / n * scale
    out[2] = v2 / n * scale


@nb.njit(cache=True, nogil=True)
def _leg(x, q, L, leg, toe, t):
    """skeleton._leg_ik for one leg of one frame (x, q: (J, 3))."""
    hip, knee, ankle, heel, big, small = leg[0], leg[1], leg[2], leg[3], leg[4], leg[5]
    P0, P1, P2 = q[hip, 0], q[hip, 1], q[hip, 2]
    if toe:
        _unit_to(t, x[heel, 0] - x[big, 0], x[heel, 1] - x[big, 1], x[heel, 2] - x[big, 2], L[big])
        H0, H1, H2 = x[big, 0] + t[0], x[big, 1] + t[1], x[big, 2] + t[2]
    else:
        H0, H1, H2 = x[heel, 0], x[heel, 1], x[heel, 2]
    _unit_to(t, x[ankle, 0] - H0, x[ankle, 1] - H1, x[ankle, 2] - H2, L[heel])
    A0, A1, A2 = H0 + t[0], H1 + t[1], H2 + t[2]
    l1, l2 = L[knee], L[ankle]
    v0, v1, v2 = A0 - P0, A1 - P1, A2 - P2
    d = math.sqrt(v0 * v0 + v1 * v1 + v2 * v2)
    dc = min(max(d, abs(l1 - l2) + 1e-4), l1 + l2 - 1e-4)      # np.clip
    dd = max(d, 1e-9)
    u0, u1, u2 = v0 / dd, v1 / dd, v2 / dd
    s0, s1, s2 = (P0 + u0 * dc) - A0, (P1 + u1 * dc) - A1, (P2 + u2 * dc) - A2
    A0, A1, A2 = A0 + s0, A1 + s1, A2 + s2
    H0, H1, H2 = H0 + s0, H1 + s1, H2 + s2
    a = (l1 * l1 - l2 * l2 + dc * dc) / (2 * dc)
    h = math.sqrt(max(l1 * l1 - a * a, 0.0))
    k0, k1, k2 = x[knee, 0] - P0, x[knee, 1] - P1, x[knee, 2] - P2
    ku = k0 * u0 + k1 * u1 + k2 * u2
    _unit_to(t, k0 - ku * u0, k1 - ku * u1, k2 - ku * u2, 1.0)
    q[knee, 0] = P0 + u0 * a + t[0] * h
    q[knee, 1] = P1 + u1 * a + t[1] * h
    q[knee, 2] = P2 + u2 * a + t[2] * h
    q[ankle, 0], q[ankle, 1], q[ankle, 2] = A0, A1, A2
    q[heel, 0], q[heel, 1], q[heel, 2] = H0, H1, H2
    _unit_to(t, x[big, 0] - H0 + s0, x[big, 1] - H1 + s1, x[big, 2] - H2 + s2, L[big])
    q[big, 0], q[big, 1], q[big, 2] = H0 + t[0], H1 + t[1], H2 + t[2]
    _unit_to(t, x[small, 0] - x[big, 0], x[small, 1] - x[big, 1], x[small, 2] - x[big, 2], L[small])
    q[small, 0], q[small, 1], q[small, 2] = q[big, 0] + t[0], q[big, 1] + t[1], q[big, 2] + t[2]


@nb.jit(nb.void(_F3, _F1, _F4, _B2, _B2, _I1, _I1, _I1, _I2, _I1, _I1, nb.int64, nb.float64[:, :, ::1]),
        cache=True, nogil=True, nopython=True, error_model="numpy")
def retract_frames(x, L, fit, ff, toe, chain, parents, br_child, br_slot, order, legs_flat, root, q):
    """q (F, J, 3) = retract of x (F, J, 3). fit (F, B, C, 3): each branch child's offset as
    the branch fit places it; ff, toe (F, 2) bool per leg (left, right); chain: joints
    placed along their bone; br_child / br_slot: each real child and its (branch, column); order:
    the joints below the root, parents first; legs_flat (2 * 6,) hip .. small toe per leg."""
    F, J = x.shape[0], x.shape[1]
    off = np.empty((J, 3))
    tmp = np.empty(3)
    for f in range(F):
        for j in chain:
            p = parents[j]
            _unit_to(off[j], x[f, j, 0] - x[f, p, 0], x[f, j, 1] - x[f, p, 1], x[f, j, 2] - x[f, p, 2], L[j])
        for n in range(br_child.shape[0]):
            j, b, c = br_child[n], br_slot[n, 0], br_slot[n, 1]
            for i in range(3):
                off[j, i] = fit[f, b, c, i]
        for i in range(3):
            q[f, root, i] = x[f, root, i]
        for j in order:
            for i in range(3):
                q[f, j, i] = q[f, parents[j], i] + off[j, i]
        for s in range(2):
            if ff[f, s]:
                _leg(x[f], q[f], L, legs_flat[6 * s:6 * s + 6], toe[f, s], tmp)
