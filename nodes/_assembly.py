"""Compiled assembly of the window problem's normal equations (numba), for nodes/_solver.py.

The numpy assembly (`_solver.normal_equations_numpy`) builds every J^T J and J^T r entry of
every Term as arrays, concatenates them and sums them with `np.bincount`: about sixty numpy
calls per solve on arrays of a few hundred numbers, where the calls cost more than the
arithmetic. Here one call per Term (`term`; per slot pair and per slot for a term of more
than four slots) writes straight into the band; and `standard_terms` (the second half of
this module) builds the Terms of `_solver.terms` themselves and assembles them, all in one
call per solve.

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
machine compiles, later ones load; docs/speed.md gives both times), GIL released. One
module on purpose: numba's cache sees a change only in the file of the function it
compiled, and `standard_terms` calls `term`.
"""
from __future__ import annotations

import math

import numba as nb
import numpy as np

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


# -- the standard terms, built and assembled in one call --------------------------------------
# `_solver.terms` declares the window problem's terms in numpy (~15 terms, ~100 small numpy
# calls a solve: about 0.5 ms, more than the assembly and the Cholesky). `standard_terms`
# builds the same terms in the same order, each row, slot and value as `_solver.terms` forms
# it (the same operations in the same order: elementwise as numpy does them, sums over a row
# left to right as np.add.reduce, a term's cost by numpy's pairwise sum), and assembles each
# with `term` as `_solver.normal_equations_terms` does, so the band, gradient and cost are the
# same bits (tests/test_assembly.py). `_solver` uses it only while its term declarations are
# the ones this was written from (`_solver.TERMS_FINGERPRINT`); a changed or added term
# falls back to building Terms in numpy until this follows.

# _solver.terms_fingerprint() of the declarations this follows
TERMS_FINGERPRINT = "0ced16234893e46d"
_F1R = nb.types.Array(nb.float64, 1, "C", readonly=True)
_B1, _B2 = (nb.types.Array(nb.boolean, d, "C", readonly=True) for d in (1, 2))
_I2 = nb.types.Array(nb.int64, 2, "C", readonly=True)


@nb.njit(nogil=True, cache=True)
def _pairwise_block(a, lo, n):
    """numpy's pairwise sum of a[lo:lo + n] for n <= 128: one pass, eight accumulators."""
    if n < 8:
        res = 0.0
        for i in range(lo, lo + n):
            res += a[i]
        return res
    r0, r1, r2, r3 = a[lo], a[lo + 1], a[lo + 2], a[lo + 3]
    r4, r5, r6, r7 = a[lo + 4], a[lo + 5], a[lo + 6], a[lo + 7]
    i = 8
    while i < n - n % 8:
        r0 += a[lo + i]
        r1 += a[lo + i + 1]
        r2 += a[lo + i + 2]
        r3 += a[lo + i + 3]
        r4 += a[lo + i + 4]
        r5 += a[lo + i + 5]
        r6 += a[lo + i + 6]
        r7 += a[lo + i + 7]
        i += 8
    res = ((r0 + r1) + (r2 + r3)) + ((r4 + r5) + (r6 + r7))
    while i < n:
        res += a[lo + i]
        i += 1
    return res


@nb.njit(nogil=True, cache=True)
def _pairwise(a):
    """numpy's pairwise sum of a (what np.sum does on a contiguous array): blocks of at most
    128, halved (at a multiple of 8) above that. Written with its own stack: numba's cache
    mishandles a recursive function (a segfault when loaded from the cache)."""
    n = a.shape[0]
    if n <= 128:
        return _pairwise_block(a, 0, n)
    los, ns, state = np.empty(128, np.int64), np.empty(128, np.int64), np.empty(128, np.int64)
    vals = np.empty(128)
    sp, vp = 1, 0
    los[0], ns[0], state[0] = 0, n, 0
    while sp:
        lo, m = los[sp - 1], ns[sp - 1]
        if m <= 128:
            sp -= 1
            vals[vp] = _pairwise_block(a, lo, m)
            vp += 1
            continue
        n2 = m // 2
        n2 -= n2 % 8
        if state[sp - 1] == 0:
            state[sp - 1] = 1
            los[sp], ns[sp], state[sp] = lo, n2, 0
            sp += 1
        elif state[sp - 1] == 1:
            state[sp - 1] = 2
            los[sp], ns[sp], state[sp] = lo + n2, m - n2, 0
            sp += 1
        else:
            sp -= 1
            vals[vp - 2] = vals[vp - 2] + vals[vp - 1]
            vp -= 1
    return vals[0]


@nb.njit(nogil=True, cache=True)
def _half_sumsq(r):
    """0.5 * np.sum(r * r) of rows r (N, m)."""
    sq = np.empty(r.shape[0] * r.shape[1])
    for q in range(r.shape[0]):
        for i in range(r.shape[1]):
            sq[q * r.shape[1] + i] = r[q, i] * r[q, i]
    return 0.5 * _pairwise(sq)


@nb.njit(nogil=True, cache=True, inline="always")
def _nmax(a, b):
    """np.maximum(a, b) for a constant b (a NaN stays NaN)."""
    return a if (a >= b or a != a) else b


@nb.njit(nogil=True, cache=True)
def _huber_scale(r, k):
    """_solver._huber: IRLS scale sqrt(w) per row of r (N, m), norm summed left to right."""
    h = np.empty(r.shape[0])
    for q in range(r.shape[0]):
        s = r[q, 0] * r[q, 0]
        for i in range(1, r.shape[1]):
            s += r[q, i] * r[q, i]
        n = math.sqrt(s)
        h[q] = math.sqrt(k / _nmax(n, 1e-12)) if n > k else 1.0
    return h


@nb.njit(nogil=True, cache=True)
def _scale_rows(r, h):
    """r * h[:, None] in place (a Huber-scaled residual)."""
    for q in range(r.shape[0]):
        for i in range(r.shape[1]):
            r[q, i] *= h[q]


@nb.njit(nogil=True, cache=True)
def _add_term(ab, g, ld, band, r, b0, b1, b2, b3, j0, j1, j2, j3, acc):
    """Assemble one built term of up to four slots (the unused ones empty; as `term`) and add
    its cost; acc = [cost, entries outside the band]. The slot count and every flag are
    runtime values here: a literal argument would compile a helper once per value."""
    nslots = (b0.shape[0] > 0) + (b1.shape[0] > 0) + (b2.shape[0] > 0) + (b3.shape[0] > 0)
    acc[0] += _half_sumsq(r)
    acc[1] += term(ab, g, ld, band, r, nslots, b0, b1, b2, b3, j0, j1, j2, j3, True)


@nb.njit(nogil=True, cache=True)
def _scalar_jac(s):
    """A scalar slot (N,) as the (N, 1, 1) Jacobian `term` takes."""
    out = np.empty((s.shape[0], 1, 1))
    for q in range(s.shape[0]):
        out[q, 0, 0] = s[q]
    return out


@nb.njit(nogil=True, cache=True)
def _dist(ab, g, ld, band, x, t, a, b, target, sigma, acc, J):
    """_solver._dist_term: rows (N, 1) (|x[t, a] - x[t, b]| - target) / sigma."""
    N = t.shape[0]
    r = np.empty((N, 1))
    ja, jb = np.empty((N, 1, 3)), np.empty((N, 1, 3))
    for q in range(N):
        d0 = x[t[q], a[q], 0] - x[t[q], b[q], 0]
        d1 = x[t[q], a[q], 1] - x[t[q], b[q], 1]
        d2 = x[t[q], a[q], 2] - x[t[q], b[q], 2]
        n = math.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
        m = _nmax(n, 1e-9)
        r[q, 0] = (n - target[q]) / sigma
        ja[q, 0, 0], ja[q, 0, 1], ja[q, 0, 2] = d0 / m / sigma, d1 / m / sigma, d2 / m / sigma
        jb[q, 0, 0], jb[q, 0, 1], jb[q, 0, 2] = -ja[q, 0, 0], -ja[q, 0, 1], -ja[q, 0, 2]
    e = np.zeros(0, np.int64)
    ej = np.zeros((0, 1, 1))
    _add_term(ab, g, ld, band, r, (t * J + a) * 3, (t * J + b) * 3, e, e, ja, jb, ej, ej, acc)


@nb.njit(nogil=True, cache=True)
def _proj_rows(x, t, k, xy, jac):
    """_solver._proj: normalised image coordinates xy (N, 2) of x[t, k] and their Jacobian (N, 2, 3)."""
    for q in range(t.shape[0]):
        z = _nmax(x[t[q], k[q], 2], 0.05)
        inv = 1.0 / z
        xy[q, 0] = x[t[q], k[q], 0] * inv
        xy[q, 1] = x[t[q], k[q], 1] * inv
        jac[q, 0, 0], jac[q, 0, 1], jac[q, 0, 2] = inv, 0.0, -xy[q, 0] * inv
        jac[q, 1, 0], jac[q, 1, 1], jac[q, 1, 2] = 0.0, inv, -xy[q, 1] * inv


@nb.njit(nogil=True, cache=True)
def _scalar_slots(bases, coefs):
    """Scalar slots: bases (S, N), coefs (S, N) -> the four (base, Jacobian) pairs `term` takes."""
    e = np.zeros(0, np.int64)
    ej = np.zeros((0, 1, 1))
    n = bases.shape[0]
    b0, j0 = bases[0].copy(), _scalar_jac(coefs[0])
    b1, j1 = (bases[1].copy(), _scalar_jac(coefs[1])) if n > 1 else (e, ej)
    b2, j2 = (bases[2].copy(), _scalar_jac(coefs[2])) if n > 2 else (e, ej)
    b3, j3 = (bases[3].copy(), _scalar_jac(coefs[3])) if n > 3 else (e, ej)
    return b0, b1, b2, b3, j0, j1, j2, j3


@nb.njit(nogil=True, cache=True)
def _scalar_term(ab, g, ld, band, r, bases, coefs, acc):
    """A term of scalar slots: bases (S, N), coefs (S, N), rows r (N, 3)."""
    b0, b1, b2, b3, j0, j1, j2, j3 = _scalar_slots(bases, coefs)
    _add_term(ab, g, ld, band, r, b0, b1, b2, b3, j0, j1, j2, j3, acc)


@nb.njit(nogil=True, cache=True)
def _scalar_grad(ab, g, ld, band, r, bases, coefs, acc):
    """`_scalar_term` of a constant term: its gradient and cost only (its J^T J is cached)."""
    b0, b1, b2, b3, j0, j1, j2, j3 = _scalar_slots(bases, coefs)
    acc[0] += _half_sumsq(r)
    term(ab, g, ld, band, r, bases.shape[0], b0, b1, b2, b3, j0, j1, j2, j3, False)


@nb.njit(nogil=True, cache=True)
def _contact_terms(ab, g, ld, band, x, zref, obs3d, mask3d, any3d, zv, floor, floor_h, plane_n, pen_h,
                   pen_joints, zv_image, foot, root, w, acc, t_, k_):
    """_solver._contact_terms: zero velocity of locked foot points, the root tied to a planted
    foot, the floor and no penetration."""
    W, J = x.shape[0], x.shape[1]
    szv, wzv, stie, sfloor, spen, huber, tie_gate = w[9], w[10], w[11], w[12], w[13], w[18], w[19]
    e = np.zeros(0, np.int64)
    ej = np.zeros((0, 1, 1))
    n = 0
    for t in range(1, W):
        for f in range(4):
            if zv[t, f] > 0:
                t_[n], k_[n] = t, f
                n += 1
    tt, ff = t_[:n].copy(), k_[:n].copy()
    kk = np.empty(n, np.int64)
    for q in range(n):
        kk[q] = foot[ff[q]]
    if n:
        s = np.empty(n)
        for q in range(n):
            s[q] = math.sqrt(wzv * zv[tt[q], ff[q]]) / szv
        if zv_image:
            a, ja = np.empty((n, 2)), np.empty((n, 2, 3))
            b, jb = np.empty((n, 2)), np.empty((n, 2, 3))
            _proj_rows(x, tt, kk, a, ja)
            _proj_rows(x, tt - 1, kk, b, jb)
            r = np.empty((n, 2))
            for q in range(n):
                s[q] = s[q] * zref[tt[q]]
                for i in range(2):
                    r[q, i] = (a[q, i] - b[q, i]) * s[q]
                    for c in range(3):
                        ja[q, i, c] = ja[q, i, c] * s[q]
                        jb[q, i, c] = -jb[q, i, c] * s[q]
            _add_term(ab, g, ld, band, r, (tt * J + kk) * 3, ((tt - 1) * J + kk) * 3, e, e, ja, jb, ej, ej, acc)
        else:
            r = np.empty((n, 3))
            bs, sc = np.empty((2, n), np.int64), np.empty((2, n))
            for q in range(n):
                t, k = tt[q], kk[q]
                for i in range(3):
                    r[q, i] = (x[t, k, i] - x[t - 1, k, i]) * s[q]
                bs[0, q], bs[1, q] = (t * J + k) * 3, ((t - 1) * J + k) * 3
                sc[0, q], sc[1, q] = s[q], -s[q]
            _scalar_term(ab, g, ld, band, r, bs, sc, acc)
    if stie > 0 and any3d:
        m = 0
        for q in range(n):
            t, k = tt[q], kk[q]
            if not (mask3d[t, k] and mask3d[t - 1, k] and mask3d[t, root] and mask3d[t - 1, root]):
                continue
            ss = 0.0
            for i in range(3):
                v = (obs3d[t - 1, k, i] - obs3d[t - 1, root, i]) - (x[t - 1, k, i] - x[t - 1, root, i])
                ss = v * v if i == 0 else ss + v * v
            if math.sqrt(ss) < tie_gate:
                t_[m], k_[m] = q, 0
                m += 1
        if m:
            r = np.empty((m, 3))
            s = np.empty(m)
            bs, sc = np.empty((2, m), np.int64), np.empty((2, m))
            for p in range(m):
                q = t_[p]
                t, k, f = tt[q], kk[q], ff[q]
                s[p] = math.sqrt(zv[t, f]) / stie
                for i in range(3):
                    d = (obs3d[t, root, i] - obs3d[t, k, i]) - (obs3d[t - 1, root, i] - obs3d[t - 1, k, i])
                    r[p, i] = ((x[t, root, i] - x[t - 1, root, i]) - d) * s[p]
                bs[0, p], bs[1, p] = (t * J + root) * 3, ((t - 1) * J + root) * 3
            h = _huber_scale(r, huber)
            _scale_rows(r, h)
            for p in range(m):
                sc[0, p] = s[p] * h[p]
                sc[1, p] = -sc[0, p]
            _scalar_term(ab, g, ld, band, r, bs, sc, acc)
    n = 0
    for t in range(W):
        for f in range(4):
            if floor[t, f] > 0:
                t_[n], k_[n] = t, f
                n += 1
    if n:
        r, jac = np.empty((n, 1)), np.empty((n, 1, 3))
        bs = np.empty(n, np.int64)
        for q in range(n):
            t, f = t_[q], k_[q]
            s1 = math.sqrt(floor[t, f]) / sfloor
            r[q, 0] = floor_h[q] * s1
            for i in range(3):
                jac[q, 0, i] = s1 * plane_n[i]
            bs[q] = (t * J + foot[f]) * 3
        _add_term(ab, g, ld, band, r, bs, e, e, e, jac, ej, ej, ej, acc)
    if pen_h.shape[0]:
        n = 0
        for t in range(W):
            for i in range(pen_joints.shape[0]):
                if pen_h[t, i] < 0:
                    t_[n], k_[n] = t, i
                    n += 1
        if n:
            s1 = 1.0 / spen
            r, jac = np.empty((n, 1)), np.empty((n, 1, 3))
            bs = np.empty(n, np.int64)
            for q in range(n):
                t, i = t_[q], k_[q]
                r[q, 0] = pen_h[t, i] * s1
                for c in range(3):
                    jac[q, 0, c] = plane_n[c] * s1
                bs[q] = (t * J + pen_joints[i]) * 3
            _add_term(ab, g, ld, band, r, bs, e, e, e, jac, ej, ej, ej, acc)


_SIG = nb.types.Tuple((nb.float64, nb.int64))(
    _R3, nb.int64, nb.boolean, _F1R, _R3, _R2, _F1R, _R3, _B2, nb.boolean,            # x .. rel3d
    _F1R, _F1R, _I2, _I1, _I1, _F1R, _I1, _I1,                                       # lengths .. trunk
    _R3, _B1, nb.boolean, _R2, _R2, _R2, _F1R, _F1R, _R2, _I1, nb.boolean, _R3, nb.boolean,   # emit .. pose1
    _I1, _I1, _I1, _I1, _I1, nb.int64, _F1R, _F1, _F1, nb.int64, nb.int64)


@nb.jit(_SIG, **_OPTS)
def standard_terms(x, stage, has_cam, cam, uv, conf2d, zref, obs3d, mask3d, rel3d,
                   lengths, pair_d, pairs, bone_child, bone_parent, trunk_d, trunk_a, trunk_b,
                   emit_m, emitted, has_emit_foot, emit_foot, zv, floor, floor_h, plane_n, pen_h, pen_joints,
                   zv_image, pose1, has_pose1,
                   foot, rod, torso, hips, pose1_joints, root, w, ab, g, ld, band):
    """`_solver.terms(x, pb, stage)` assembled into ab, g (as `_solver.normal_equations_terms`,
    the constant terms' J^T J left out: the caller adds it). Returns (cost, entries outside the band).

    The problem's arrays as `_solver.Problem` holds them; pair_d, trunk_d: `_solver._length_consts`;
    floor_h (F,): the floor term's heights n . x + d at its rows (np.nonzero(floor > 0) order),
    pen_h (W, P): those of pen_joints (empty without penetration); w: `_solver._weights_vector`."""
    W, J = x.shape[0], x.shape[1]
    s2d, s3d, sroot, sbone, sacc, svel, shold, semit, semitf, szv, wzv, stie, sfloor, spen, sbend, strunk, \
        spelvis, spose1, huber, tie_gate = (w[0], w[1], w[2], w[3], w[4], w[5], w[6], w[7], w[8], w[9], w[10],
                                            w[11], w[12], w[13], w[14], w[15], w[16], w[17], w[18], w[19])
    acc = np.zeros(2)
    e = np.zeros(0, np.int64)
    ej = np.zeros((0, 1, 1))
    t_ = np.empty(W * J, np.int64)
    k_ = np.empty(W * J, np.int64)
    any3d = mask3d.any()            # not a literal False |= ...: that compiles _contact_terms twice
    # 2D reprojection, weighted by confidence, Huber
    if has_cam:
        n = 0
        for t in range(W):
            for k in range(J):
                if conf2d[t, k] > 0 and x[t, k, 2] > 0.05:
                    t_[n], k_[n] = t, k
                    n += 1
        if n:
            tt, kk = t_[:n].copy(), k_[:n].copy()
            xy, jac = np.empty((n, 2)), np.empty((n, 2, 3))
            _proj_rows(x, tt, kk, xy, jac)
            fx, fy, cx, cy = cam[0], cam[1], cam[2], cam[3]
            r, s = np.empty((n, 2)), np.empty(n)
            for q in range(n):
                t, k = tt[q], kk[q]
                s[q] = math.sqrt(conf2d[t, k]) * zref[t] / s2d
                r[q, 0] = (xy[q, 0] - (uv[t, k, 0] - cx) / fx) * s[q]
                r[q, 1] = (xy[q, 1] - (uv[t, k, 1] - cy) / fy) * s[q]
            h = _huber_scale(r, huber)
            _scale_rows(r, h)
            for q in range(n):
                sh = s[q] * h[q]
                for a in range(2):
                    for i in range(3):
                        jac[q, a, i] *= sh
            _add_term(ab, g, ld, band, r, (tt * J + kk) * 3, e, e, e, jac, ej, ej, ej, acc)
    # 3D keypoints: root-relative (+ the coarse root) or absolute
    if any3d:
        if rel3d:
            n = 0
            for t in range(W):
                for k in range(J):
                    if mask3d[t, k] and mask3d[t, root] and k != root:
                        t_[n], k_[n] = t, k
                        n += 1
            r, sc = np.empty((n, 3)), np.empty((2, n))
            bs = np.empty((2, n), np.int64)
            for q in range(n):
                t, k = t_[q], k_[q]
                for i in range(3):
                    r[q, i] = ((x[t, k, i] - x[t, root, i]) - (obs3d[t, k, i] - obs3d[t, root, i])) / s3d
                bs[0, q], bs[1, q] = (t * J + k) * 3, (t * J + root) * 3
            h = _huber_scale(r, huber)
            _scale_rows(r, h)
            for q in range(n):
                sc[0, q] = h[q] / s3d
                sc[1, q] = -sc[0, q]
            _scalar_term(ab, g, ld, band, r, bs, sc, acc)
            n = 0
            for t in range(W):
                if mask3d[t, root]:
                    t_[n] = t
                    n += 1
            if n:
                s = 1.0 / sroot
                r = np.empty((n, 3))
                bs, sc = np.empty((1, n), np.int64), np.full((1, n), s)
                for q in range(n):
                    t = t_[q]
                    for i in range(3):
                        r[q, i] = (x[t, root, i] - obs3d[t, root, i]) * s
                    bs[0, q] = (t * J + root) * 3
                _scalar_term(ab, g, ld, band, r, bs, sc, acc)
        else:
            n = 0
            for t in range(W):
                for k in range(J):
                    if mask3d[t, k]:
                        t_[n], k_[n] = t, k
                        n += 1
            r = np.empty((n, 3))
            bs, sc = np.empty((1, n), np.int64), np.empty((1, n))
            for q in range(n):
                t, k = t_[q], k_[q]
                for i in range(3):
                    r[q, i] = (x[t, k, i] - obs3d[t, k, i]) / s3d
                bs[0, q] = (t * J + k) * 3
            h = _huber_scale(r, huber)
            _scale_rows(r, h)
            for q in range(n):
                sc[0, q] = h[q] / s3d
            _scalar_term(ab, g, ld, band, r, bs, sc, acc)
    # bone lengths and branch rigidity
    nb_, npair = bone_child.shape[0], pairs.shape[0]
    tb, tg = np.empty(W * nb_, np.int64), np.empty(W * nb_)
    ch, pa = np.empty(W * nb_, np.int64), np.empty(W * nb_, np.int64)
    for t in range(W):
        for i in range(nb_):
            tb[t * nb_ + i], ch[t * nb_ + i], pa[t * nb_ + i] = t, bone_child[i], bone_parent[i]
            tg[t * nb_ + i] = lengths[bone_child[i]]
    _dist(ab, g, ld, band, x, tb, ch, pa, tg, sbone, acc, J)
    tb, tg = np.empty(W * npair, np.int64), np.empty(W * npair)
    ch, pa = np.empty(W * npair, np.int64), np.empty(W * npair, np.int64)
    for t in range(W):
        for i in range(npair):
            tb[t * npair + i], ch[t * npair + i], pa[t * npair + i] = t, pairs[i, 0], pairs[i, 1]
            tg[t * npair + i] = pair_d[i]
    _dist(ab, g, ld, band, x, tb, ch, pa, tg, sbone, acc, J)
    # acceleration (constant J^T J: the gradient only)
    if W >= 3:
        n, s = (W - 2) * J, 1.0 / sacc
        r = np.empty((n, 3))
        bs, sc = np.empty((3, n), np.int64), np.empty((3, n))
        for t in range(1, W - 1):
            for k in range(J):
                q = (t - 1) * J + k
                for i in range(3):
                    r[q, i] = (x[t + 1, k, i] - 2 * x[t, k, i] + x[t - 1, k, i]) * s
                bs[0, q], bs[1, q], bs[2, q] = ((t - 1) * J + k) * 3, (t * J + k) * 3, ((t + 1) * J + k) * 3
                sc[0, q], sc[1, q], sc[2, q] = s, -2 * s, s
        _scalar_grad(ab, g, ld, band, r, bs, sc, acc)
    # the pelvis's turn per frame (off at sigma 0)
    if W >= 2 and spelvis > 0:
        lh, rh = hips[0], hips[1]
        n, s = W - 1, 1.0 / spelvis
        r = np.empty((n, 3))
        bs, sc = np.empty((4, n), np.int64), np.empty((4, n))
        for q in range(n):
            t = q + 1
            for i in range(3):
                r[q, i] = ((x[t, lh, i] - x[t, rh, i]) - (x[t - 1, lh, i] - x[t - 1, rh, i])) * s
            bs[0, q], bs[1, q] = (t * J + lh) * 3, (t * J + rh) * 3
            bs[2, q], bs[3, q] = ((t - 1) * J + lh) * 3, ((t - 1) * J + rh) * 3
            sc[0, q], sc[1, q], sc[2, q], sc[3, q] = 1.0 * 1.0 * s, 1.0 * -1.0 * s, -1.0 * 1.0 * s, -1.0 * -1.0 * s
        _scalar_term(ab, g, ld, band, r, bs, sc, acc)
    # weak velocity prior (constant J^T J)
    if W >= 2:
        n, s = (W - 1) * J, 1.0 / svel
        r = np.empty((n, 3))
        bs, sc = np.empty((2, n), np.int64), np.empty((2, n))
        for t in range(1, W):
            for k in range(J):
                q = (t - 1) * J + k
                for i in range(3):
                    r[q, i] = (x[t, k, i] - x[t - 1, k, i]) * s
                bs[0, q], bs[1, q] = (t * J + k) * 3, ((t - 1) * J + k) * 3
                sc[0, q], sc[1, q] = s, -s
        _scalar_grad(ab, g, ld, band, r, bs, sc, acc)
    # an unobserved joint keeps its pose relative to the root
    if W >= 2 and shold > 0:
        n = 0
        for t in range(1, W):
            seen3d = False
            for k in range(J):
                seen3d |= mask3d[t, k]
            if not seen3d:
                continue
            for k in range(J):
                if not conf2d[t, k] <= 0 or mask3d[t, k] or k == root or k == torso[0] or k == torso[1]:
                    continue
                locked = False
                for f in range(4):
                    locked |= foot[f] == k and not zv[t, f] <= 0
                if locked:
                    continue
                t_[n], k_[n] = t, k
                n += 1
        if n:
            s = 1.0 / shold
            r = np.empty((n, 3))
            bs, sc = np.empty((4, n), np.int64), np.empty((4, n))
            for q in range(n):
                t, k = t_[q], k_[q]
                for i in range(3):
                    r[q, i] = ((x[t, k, i] - x[t, root, i]) - (x[t - 1, k, i] - x[t - 1, root, i])) * s
                bs[0, q], bs[1, q] = (t * J + k) * 3, (t * J + root) * 3
                bs[2, q], bs[3, q] = ((t - 1) * J + k) * 3, ((t - 1) * J + root) * 3
                sc[0, q], sc[1, q], sc[2, q], sc[3, q] = s, -s, -s, s
            _scalar_term(ab, g, ld, band, r, bs, sc, acc)
    # emitted frames stay near where they were emitted; locked emitted foot points exactly
    anyemit = False
    for t in range(W):
        anyemit |= emitted[t]
    if anyemit:
        sj = np.empty((W, J))
        for t in range(W):
            for k in range(J):
                sj[t, k] = (1.0 / semit if emitted[t] else 0.0) * 1.0
            if has_emit_foot:
                for f in range(4):
                    v = math.sqrt(emit_foot[t, f]) / semitf
                    u = sj[t, foot[f]]
                    sj[t, foot[f]] = u if (u >= v or u != u) else v
        n = 0
        for t in range(W):
            for k in range(J):
                if sj[t, k] > 0:
                    t_[n], k_[n] = t, k
                    n += 1
        r = np.empty((n, 3))
        bs, sc = np.empty((1, n), np.int64), np.empty((1, n))
        for q in range(n):
            t, k = t_[q], k_[q]
            s = sj[t, k]
            for i in range(3):
                r[q, i] = (x[t, k, i] - emit_m[t, k, i]) * s
            bs[0, q], sc[0, q] = (t * J + k) * 3, s
        _scalar_term(ab, g, ld, band, r, bs, sc, acc)
    # the torso's bending prior: rows (2W, 3), Spine's of every frame, then Chest's
    s = 1.0 / sbend
    inv = np.empty(3)
    for i in range(3):
        inv[i] = 1.0 / _nmax(lengths[rod[i + 1]], 1e-3)
    r = np.empty((2 * W, 3))
    bs, sc = np.empty((3, 2 * W), np.int64), np.empty((3, 2 * W))
    for kb in range(2):
        c0, c1, c2 = (-inv[kb]) * s, (inv[kb] + inv[kb + 1]) * s, (-inv[kb + 1]) * s
        for t in range(W):
            q = kb * W + t
            for i in range(3):
                p0, p1, p2 = x[t, rod[kb], i], x[t, rod[kb + 1], i], x[t, rod[kb + 2], i]
                r[q, i] = ((p1 - p0) * inv[kb] - (p2 - p1) * inv[kb + 1]) * s
            for i in range(3):
                bs[i, q] = (t * J + rod[kb + i]) * 3
            sc[0, q], sc[1, q], sc[2, q] = c0, c1, c2
    _scalar_term(ab, g, ld, band, r, bs, sc, acc)
    # frames without 3D: the hips-to-shoulders distances held at the rest pose's
    if strunk > 0:
        n = 0
        for t in range(W):
            seen3d = False
            for k in range(J):
                seen3d |= mask3d[t, k]
            if not seen3d:
                t_[n] = t
                n += 1
        if n:
            tb, tg = np.empty(4 * n, np.int64), np.empty(4 * n)
            ch, pa = np.empty(4 * n, np.int64), np.empty(4 * n, np.int64)
            for q in range(n):
                for i in range(4):
                    tb[4 * q + i], ch[4 * q + i], pa[4 * q + i] = t_[q], trunk_a[i], trunk_b[i]
                    tg[4 * q + i] = trunk_d[i]
            _dist(ab, g, ld, band, x, tb, ch, pa, tg, strunk, acc, J)
    if stage >= 2:
        _contact_terms(ab, g, ld, band, x, zref, obs3d, mask3d, any3d, zv, floor, floor_h, plane_n,
                       pen_h, pen_joints, zv_image, foot, root, w, acc, t_, k_)
        if spose1 > 0 and has_pose1 and any3d:
            nf = 0
            for t in range(W):
                seen3d = False
                for k in range(J):
                    seen3d |= mask3d[t, k]
                if seen3d:
                    t_[nf] = t
                    nf += 1
            P = pose1_joints.shape[0]
            n, s = nf * P, 1.0 / spose1
            r = np.empty((n, 3))
            bs, sc = np.empty((2, n), np.int64), np.empty((2, n))
            for a in range(nf):
                t = t_[a]
                for b in range(P):
                    q, k = a * P + b, pose1_joints[b]
                    for i in range(3):
                        r[q, i] = ((x[t, k, i] - x[t, root, i]) - (pose1[t, k, i] - pose1[t, root, i])) * s
                    bs[0, q], bs[1, q] = (t * J + k) * 3, (t * J + root) * 3
            h = _huber_scale(r, huber)
            _scale_rows(r, h)
            for q in range(n):
                sc[0, q] = h[q] * s
                sc[1, q] = -h[q] * s
            _scalar_term(ab, g, ld, band, r, bs, sc, acc)
    return acc[0], int(acc[1])
