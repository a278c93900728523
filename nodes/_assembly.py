"""Compiled assembly of the window problem's normal equations (numba), for nodes/_solver.py.

The numpy assembly (`_solver.normal_equations_numpy`) builds every J^T J and J^T r entry of
every Term as arrays, concatenates them and sums them with `np.bincount`: about sixty numpy
calls per solve on arrays of a few hundred numbers, where the calls cost more than the
arithmetic. These kernels do the same sums with one call per slot pair (J^T J) and one per
slot (J^T r), writing straight into the band.

Same bits as the numpy assembly: `bincount` adds its weights to each bin in the order they
come; the kernels visit terms, slot pairs, rows and block entries in that same order and
form each entry's value the same way (a 3x3 block entry as the sum over the residual axis
in increasing order, from zero; a scalar slot s as s * I3), so every bin gets the same
additions in the same order (tests/test_assembly.py checks equality over recorded windows).

Kernels are compiled with explicit signatures, cached on disk (`cache=True`: the first
import on a machine compiles, about NUMBA_COMPILE_S below, later imports load the cache) and
release the GIL. Arrays come in as float64 / int64, C-contiguous (the callers convert).

Layout: the band is LAPACK's lower form flattened, entry (row r, column c), r >= c, at
(r - c) * n + c; `n` unknowns, `band` the last diagonal kept.
"""
from __future__ import annotations

import numba as nb
import numpy as np

_F1 = nb.float64[::1]                                   # written: the band, the gradient
_R1, _R2, _R3 = (nb.types.Array(nb.float64, d, "C", readonly=True) for d in (1, 2, 3))   # read only
_I1 = nb.types.Array(nb.int64, 1, "C", readonly=True)
_OPTS = dict(cache=True, nogil=True, nopython=True, error_model="numpy")


@nb.jit(nb.int64(_F1, nb.int64, nb.int64, _I1, _I1, _R1, _R1), **_OPTS)
def hess_diag(ab, n, band, ba, bb, sa, sb):
    """Both slots scalar (s_a I3, s_b I3): three entries s_a s_b per row. Returns the count
    of entries outside the band (skipped)."""
    bad = 0
    for q in range(ba.shape[0]):
        v = sa[q] * sb[q]
        for i in range(3):
            r, c = ba[q] + i, bb[q] + i
            d = r - c if r >= c else c - r
            if d > band:
                bad += 1
            else:
                ab[d * n + (c if r >= c else r)] += v
    return bad


@nb.jit(nb.int64(_F1, nb.int64, nb.int64, _I1, _R3), **_OPTS)
def hess_lower(ab, n, band, ba, ja):
    """A slot with itself, full Jacobian (N, m, 3): the block's lower triangle, entries
    (0,0) (1,0) (1,1) (2,0) (2,1) (2,2)."""
    m = ja.shape[1]
    for q in range(ba.shape[0]):
        b = ba[q]
        for i in range(3):
            for j in range(i + 1):
                v = 0.0
                for k in range(m):
                    v += ja[q, k, i] * ja[q, k, j]
                ab[(i - j) * n + b + j] += v
    return 0


@nb.jit(nb.int64(_F1, nb.int64, nb.int64, _I1, _I1, _R3, _R3, nb.boolean, nb.boolean), **_OPTS)
def hess_all(ab, n, band, ba, bb, ja, jb, a_scalar, b_scalar):
    """Two different slots, at least one full: the whole 3x3 block, row-major. A scalar
    slot comes as (N, 1, 1) and stands for s I3 (its entries s * 1 and s * 0, as the numpy
    assembly writes them)."""
    m = ja.shape[1] if not a_scalar else jb.shape[1]
    bad = 0
    for q in range(ba.shape[0]):
        for i in range(3):
            for j in range(3):
                v = 0.0
                for k in range(m):
                    x = ja[q, 0, 0] * (1.0 if k == i else 0.0) if a_scalar else ja[q, k, i]
                    y = jb[q, 0, 0] * (1.0 if k == j else 0.0) if b_scalar else jb[q, k, j]
                    v += x * y
                r, c = ba[q] + i, bb[q] + j
                d = r - c if r >= c else c - r
                if d > band:
                    bad += 1
                else:
                    ab[d * n + (c if r >= c else r)] += v
    return bad


@nb.jit(nb.void(_F1, _I1, _R1, _R2), **_OPTS)
def grad_scalar(g, ba, s, r):
    """J^T r of a scalar slot: s * r, rows (N, 3)."""
    for q in range(ba.shape[0]):
        for i in range(3):
            g[ba[q] + i] += s[q] * r[q, i]


@nb.jit(nb.void(_F1, _I1, _R3, _R2), **_OPTS)
def grad_full(g, ba, ja, r):
    """J^T r of a full slot (N, m, 3) against rows (N, m)."""
    m = ja.shape[1]
    for q in range(ba.shape[0]):
        for i in range(3):
            v = 0.0
            for k in range(m):
                v += ja[q, k, i] * r[q, k]
            g[ba[q] + i] += v
