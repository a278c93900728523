"""Optimiser node latency: ReconNode.process() per frame at W = 16 and W = 32 (one thread),
against a plain scipy.optimize.least_squares on the very same window problems, in one run.

    .venv/bin/python bench/recon.py [--frames 300] [--windows 16,32]

Input: a real Bandai walk through a virtual camera with detector-like 2D noise and
BlazePose-like 3D noise (offline/eval_recon.py), ground-truth contact states (so stage 2
runs whenever a foot is planted), after the clean-up node. Reported: p50 / p99 / max of the
node's per-frame time after a warm-up, then for a sample of the node's own stage-2 window
problems: our banded Gauss-Newton step (nodes/_solver.solve, the iteration budget the node
uses) vs scipy least_squares (trf, the same analytic sparse Jacobian, lsmr, the same number
of Jacobian evaluations) and least_squares with a sparsity pattern and finite differences.
Both reach the cost printed (mean over the sample, lower is better).
"""
from __future__ import annotations

import os

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_v] = "1"

import argparse  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402



def _stats(ms: np.ndarray) -> str:
    return f"p50 {np.percentile(ms, 50):6.2f}  p99 {np.percentile(ms, 99):6.2f}  max {ms.max():6.2f} [ms]"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=300, help="frames of the clip to run")
    ap.add_argument("--windows", default="16,32")
    ap.add_argument("--sample", type=int, default=12, help="window problems timed against scipy")
    ap.add_argument("--clip", default="b2_walk_normal_001")
    a = ap.parse_args(argv)

    import scipy.optimize as so
    from planted.offline import eval_recon as E, mocap
    from planted.nodes import _solver as S
    from planted.kinematics import skeleton as sk
    from planted.nodes.recon import ReconNode

    clip = next((c for c in mocap.clip_index() if c.key == a.clip), None)
    if clip is None or not clip.path.exists():
        print(f"bench/recon.py: clip {a.clip} not found under {mocap.MOCAP_ROOT}", file=sys.stderr)
        return 1
    obs = E.make_obs(clip, 0, a.frames)
    k2, k3, _ = E.run_cleanup(obs)
    frames = list(E._frames(obs, k2, k3, obs.contacts))
    print(f"clip {clip.key}: {len(frames)} frames at {obs.take.fps:.0f} fps, one thread; "
          f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")

    for W in (int(w) for w in a.windows.split(",")):
        # Baseline in the same run: stage 2 over the whole window (the node before stage2_frames).
        base = ReconNode(window=W, stage2_frames=0)
        tb = []
        for f in frames:
            t0 = time.perf_counter()
            base.process(f)
            tb.append(time.perf_counter() - t0)
        node = ReconNode(window=W)
        captured = []
        real_solve = S.solve

        def spy(x0, pb, stage, iterations, **kw):
            if stage == 2 and len(captured) < 4 * a.sample:
                L = np.array(pb.lengths_m)            # the projection with this frame's lengths
                captured.append((x0.copy(), pb, iterations,
                                 lambda x, L=L: sk.retract(x, L, feet_first=True), kw.get("free_from", 0)))
            return real_solve(x0, pb, stage, iterations, **kw)
        ts = []
        import planted.nodes.recon as R
        R.S.solve = spy
        try:
            for f in frames:
                t0 = time.perf_counter()
                node.process(f)
                ts.append(time.perf_counter() - t0)
        finally:
            R.S.solve = real_solve
        ms = np.array(ts[2 * W:]) * 1e3                 # after the window has filled, warm
        print(f"\nW = {W}: ReconNode.process  {_stats(ms)}  (frames {len(ms)}; stage 2 moves the newest "
              f"{node.stage2_frames} frames)")
        print(f"  baseline, stage 2 on all {W} frames  {_stats(np.array(tb[2 * W:]) * 1e3)}")

        probs = captured[len(captured) // 4::3][:a.sample]
        ours, ls_an, ls_fd, c_ours, c_an, c_fd = [], [], [], [], [], []
        left_out = 0
        for x0, pb, iters, proj, free in probs:
            fun = lambda v: S.residuals(v.reshape(x0.shape), pb, 2)          # noqa: E731
            pattern = S.jacobian(x0, pb, 2) != 0
            t0 = time.perf_counter()
            try:
                r_fd = so.least_squares(fun, x0.ravel(), jac_sparsity=pattern, method="trf", tr_solver="lsmr",
                                        max_nfev=iters + 1)
            except IndexError:
                # The residual set changed with x (the tie's gate, the floor's active set): a
                # fixed sparsity pattern cannot take such a problem; left out of all three.
                left_out += 1
                continue
            t_fd = time.perf_counter() - t0
            t0 = time.perf_counter()
            x, _ = S.solve(x0, pb, 2, iters, project=proj)
            ours.append(time.perf_counter() - t0)
            c_ours.append(S.cost(x, pb, 2))
            jac = lambda v: S.jacobian(v.reshape(x0.shape), pb, 2)           # noqa: E731
            t0 = time.perf_counter()
            r = so.least_squares(fun, x0.ravel(), jac=jac, method="trf", tr_solver="lsmr",
                                 max_nfev=iters + 1, x_scale="jac")
            ls_an.append(time.perf_counter() - t0)
            c_an.append(S.cost(r.x.reshape(x0.shape), pb, 2))
            ls_fd.append(t_fd)
            c_fd.append(S.cost(r_fd.x.reshape(x0.shape), pb, 2))
        if ours:
            print(f"  same {len(ours)} stage-2 window problems ({probs[0][1].W} frames, all free here), "
                  f"{probs[0][2]} step(s) each" + (f" ({left_out} left out: residual set changes with x)"
                                                   if left_out else "") + ":")
            for name, t, c in (("banded GN (nodes/_solver)", ours, c_ours),
                               ("least_squares trf, analytic sparse J", ls_an, c_an),
                               ("least_squares trf, jac_sparsity + FD", ls_fd, c_fd)):
                print(f"    {name:38s} {_stats(np.array(t) * 1e3)}  cost {np.mean(c):10.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
