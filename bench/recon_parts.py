"""What the parts of one window problem cost (nodes/_solver, kinematics/skeleton), and what
the torso joints add: min over repeats, one thread.

    .venv/bin/python bench/recon_parts.py [--frames 8] [--repeat 200]

A stage-2 problem of `--frames` frames (the node's stage-2 size: 6 free + 2 held) on a
noisy pose with 2D and root-relative 3D on the 25 BODY_25 joints and every foot point
locked. Printed: terms, normal equations, the banded Cholesky solve, the retraction and IK,
and the torso's own bending term; the baselines in the same run: the banded Cholesky of the
25-joint layout (75 unknowns per frame, band 150) on a matrix of the same kind, and the
numpy versions of the compiled parts (nodes/_assembly.py, kinematics/_retract.py, _ik.py), and
the terms built in numpy with the compiled assembly (`normal_equations_terms`).
"""
from __future__ import annotations

import os

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_v] = "1"

import argparse  # noqa: E402
import timeit  # noqa: E402

import numpy as np  # noqa: E402
import scipy.linalg as sla  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=8)
    ap.add_argument("--repeat", type=int, default=200)
    a = ap.parse_args(argv)
    from planted.kinematics import quat, skeleton as sk
    from planted.nodes import _solver as S

    rng = np.random.default_rng(0)
    W, K = a.frames, 25
    lrot = quat.normalize(np.array([1.0, 0, 0, 0]) + rng.normal(0, 0.1, (W, sk.J, 4)))
    x = sk.fk(lrot, np.array([0.0, 0.2, 3.0]) + rng.normal(0, 0.01, (W, 3)), sk.DEFAULT_LENGTHS_M)
    uv = np.stack([x[..., 0] / x[..., 2] * 1000 + 640, x[..., 1] / x[..., 2] * 1000 + 360], -1)
    obs, m3, c2 = np.zeros((W, sk.J, 3)), np.zeros((W, sk.J), bool), np.zeros((W, sk.J))
    obs[:, :K] = x[:, :K] + rng.normal(0, 0.02, (W, K, 3))
    m3[:, :K], c2[:, :K] = True, 0.9
    pb = S.Problem.empty(W, uv_px=uv, conf2d=c2, cam=(1000.0, 1000.0, 640.0, 360.0), zref_m=x[:, sk.ROOT, 2],
                         obs3d_m=obs, mask3d=m3, rel3d=True, zv=np.r_[np.zeros((1, 4)), np.ones((W - 1, 4))])

    def best_us(f):
        return 1e6 * min(timeit.repeat(f, number=1, repeat=a.repeat))

    def chol_us(nv):
        n, band = W * nv, 2 * nv
        ab = rng.normal(0, 0.01, (band + 1, n))
        ab[0] = band + 1.0                                  # diagonally dominant: SPD
        g = rng.normal(size=n)
        return best_us(lambda: sla.cho_solve_banded((sla.cholesky_banded(ab, lower=True, check_finite=False), True),
                                                    g, check_finite=False))

    tm = S._torso_term(x, pb)
    index = S._hessian_index(tm, W * S.NV)          # cached by the solver's assembly plan
    rows = [("terms (all)", best_us(lambda: S.terms(x, pb, 2))),
            ("normal equations (all terms; built and assembled compiled)", best_us(lambda: S.normal_equations(x, pb, 2))),
            ("  baseline: terms in numpy, compiled assembly", best_us(lambda: S.normal_equations_terms(x, pb, 2))),
            ("  baseline: the numpy assembly", best_us(lambda: S.normal_equations_numpy(x, pb, 2))),
            ("  of which the torso bending term", best_us(lambda: S._torso_term(x, pb))
             + best_us(lambda: S._pair_values(tm, index))),
            (f"banded Cholesky solve, {S.NV} unknowns/frame, band {S.BAND}", chol_us(S.NV)),
            (f"  baseline: 25 joints, 75 unknowns/frame, band 150", chol_us(75)),
            ("retraction (skeleton.retract, both legs by IK; compiled)",
             best_us(lambda: sk.retract(x, sk.DEFAULT_LENGTHS_M, feet_first=np.ones((W, 2), bool)))),
            ("  baseline: skeleton.retract_numpy",
             best_us(lambda: sk.retract_numpy(x, sk.DEFAULT_LENGTHS_M, feet_first=np.ones((W, 2), bool)))),
            ("IK of one frame (skeleton.ik; compiled)", best_us(lambda: sk.ik(x[0]))),
            ("  baseline: skeleton.ik_numpy", best_us(lambda: sk.ik_numpy(x[0])))]
    pairs, _ = sk.branch_pairs(sk.DEFAULT_LENGTHS_M)
    print(f"{W}-frame stage-2 problem, J = {sk.J} joints ({len(sk.BONES)} bones, {len(pairs)} branch pairs "
          f"per frame); load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores; min of {a.repeat}")
    for name, us in rows:
        print(f"  {name:<62s} {us:8.1f} us")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
