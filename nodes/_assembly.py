"""Compiled assembly of the window problem's normal equations (numba), for nodes/_solver.py.

The numpy assembly (`_solver.normal_equations_numpy`) builds every J^T J and J^T r entry of
every Term as arrays, concatenates them and sums them with `np.bincount`: about sixty numpy
calls per solve on arrays of a few hundred numbers, where the calls cost more than the
arithmetic. Here one call per Term (`term`; per slot pair and per slot for a term of more
than four slots) writes straight into the band.

Same bits as the numpy assembly: `bincount` adds its weights to each bin in the order they
come; the kernels visit terms, slot pairs, rows and block entries in that same order and
form each entry's value the same way (a 3x3 block entry as the sum over the residual axis
in increasing order, from zero; a scalar slot s as s * I3), so every bin gets the same
additions in the same order (tests/test_assembly.py checks equality over recorded windows).

Slots: base (N,) int64, Jacobian (N, m, 3) float64, or (N, 1, 1) for a scalar slot (s I3).
Band: LAPACK's lower form, stored column-major so that LAPACK reads it without a transposing
copy: entry (row r, column c), r >= c, at c * ld + (r - c), ld = band + 1 (the diagonals
kept); an entry further than `band` from the diagonal is counted, not written.

Compiled with explicit signatures, cached on disk (`cache=True`: the first import on a
machine compiles, later ones load; docs/speed.md gives both times), GIL released.
"""
from __future__ import annotations

import numba as nb

_F1 = nb.float64[::1]                                   # written: the band, the gradient
_R2, _R3 = (nb.types.Array(nb.float64, d, "C", readonly=True) for d in (2, 3))   # read only
_I1 = nb.types.Array(nb.int64, 1, "C", readonly=True)
_OPTS = dict(cache=True, nogil=True, nopython=True, error_model="numpy")


@nb.jit(nb.void(_F1, _I1, _R3, _R2), **_OPTS)
def grad(g, ba, ja, r):
    """g += J^T r of one slot against rows r (N, m)."""
    if ja.shape[2] == 1:
        for q in range(ba.shape[0]):
            for i in range(3):
                g[ba[q] + i] += ja[q, 0, 0] * r[q, i]
        return
    m = ja.shape[1]
    for q in range(ba.shape[0]):
        for i in range(3):
            v = 0.0
            for k in range(m):
                v += ja[q, k, i] * r[q, k]
            g[ba[q] + i] += v


@nb.njit(nogil=True, cache=True, inline="always")
def _add(ab, ld, band, r, c, v):
    """ab[r, c] += v in the lower band (r, c swapped above the diagonal); 1 when outside the band."""
    if r < c:
        r, c = c, r
    if r - c > band:
        return 1
    ab[c * ld + r - c] += v
    return 0


@nb.jit(nb.int64(_F1, nb.int64, nb.int64, _I1, _I1, _R3, _R3, nb.boolean), **_OPTS)
def pair(ab, ld, band, ba, bb, ja, jb, same):
    """ab += the J^T J block of slots a, b (same: a slot with itself). Entries as the numpy
    assembly orders them: both scalar, the diagonal (3 per row); a full slot with itself,
    the lower triangle (0,0) (1,0) (1,1) (2,0) (2,1) (2,2); else the whole block row-major.
    Returns the count of entries outside the band."""
    a_scalar, b_scalar = ja.shape[2] == 1, jb.shape[2] == 1
    bad = 0
    if a_scalar and b_scalar:
        for q in range(ba.shape[0]):
            v = ja[q, 0, 0] * jb[q, 0, 0]
            for i in range(3):
                bad += _add(ab, ld, band, ba[q] + i, bb[q] + i, v)
    elif same:
        m = ja.shape[1]
        for q in range(ba.shape[0]):
            b = ba[q]
            for i in range(3):
                for j in range(i + 1):
                    v = 0.0
                    for k in range(m):
                        v += ja[q, k, i] * ja[q, k, j]
                    ab[(b + j) * ld + i - j] += v
    else:
        m = jb.shape[1] if a_scalar else ja.shape[1]
        for q in range(ba.shape[0]):
            for i in range(3):
                for j in range(3):
                    v = 0.0
                    for k in range(m):
                        x = ja[q, 0, 0] * (1.0 if k == i else 0.0) if a_scalar else ja[q, k, i]
                        y = jb[q, 0, 0] * (1.0 if k == j else 0.0) if b_scalar else jb[q, k, j]
                        v += x * y
                    bad += _add(ab, ld, band, ba[q] + i, bb[q] + j, v)
    return bad


@nb.njit(nogil=True, cache=True, inline="always")
def _pick(s, a0, a1, a2, a3):
    return a0 if s == 0 else a1 if s == 1 else a2 if s == 2 else a3


@nb.jit(nb.int64(_F1, _F1, nb.int64, nb.int64, _R2, nb.int64, _I1, _I1, _I1, _I1, _R3, _R3, _R3, _R3, nb.boolean),
        **_OPTS)
def term(ab, g, ld, band, r, nslots, b0, b1, b2, b3, j0, j1, j2, j3, hessian):
    """One Term of up to four slots (bs, js; the unused ones empty): its J^T r slot by
    slot, then (`hessian`) its J^T J pair by pair (a, b >= a). Returns `pair`'s count."""
    for s in range(nslots):
        grad(g, _pick(s, b0, b1, b2, b3), _pick(s, j0, j1, j2, j3), r)
    bad = 0
    if hessian:
        for ia in range(nslots):
            for ib in range(ia, nslots):
                bad += pair(ab, ld, band, _pick(ia, b0, b1, b2, b3), _pick(ib, b0, b1, b2, b3),
                            _pick(ia, j0, j1, j2, j3), _pick(ib, j0, j1, j2, j3), ia == ib)
    return bad
