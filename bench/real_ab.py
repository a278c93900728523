"""ReconNode options A/B on the real 4-camera take (live quality only): per configuration and
camera knowledge, pooled PA-MPJPE (and over raw), MPJPE, 2D px, skate, the median foot-height
|error| in contact and the body scale, all configurations in the same run (the baseline: `{}`,
the defaults); `--per-camera` adds each camera's PA-MPJPE (live / raw).

    .venv/bin/python bench/real_ab.py --cameras 1,2,3,4 --sources json,video \\
        --knowledge none,K,K+floor '{"default": {}, "no lift": {"foot_lift": false}}'
"""
from __future__ import annotations

import argparse
import json
import warnings

import numpy as np

from planted.offline import eval_real as E


def _mean(ms: list[dict], k: str) -> float:
    return sum(m[k][0] for m in ms) / max(sum(m[k][1] for m in ms), 1)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("configs", help='JSON {name: {ReconNode option: value}}')
    p.add_argument("--cameras", default="1,4")
    p.add_argument("--sources", default="json")
    p.add_argument("--knowledge", default="none,K")
    p.add_argument("--per-camera", action="store_true", help="also each camera's PA-MPJPE, live / raw")
    a = p.parse_args()
    warnings.filterwarnings("ignore", category=RuntimeWarning)   # NaN-aware statistics of missing points
    cams = tuple(int(c) - 1 for c in a.cameras.split(","))
    variant, base = E.MODES["live"]
    for name, extra in json.loads(a.configs).items():
        E.MODES = {"live": (variant, dict(base, **extra))}
        res = E.evaluate(cams=cams, sources=tuple(a.sources.split(",")), knowledge=tuple(a.knowledge.split(",")), log=None)
        for key, runs in res["runs"].items():
            ms, raw = runs["live"], [m for m in runs["raw"] if "pa_mpjpe" in m]
            dh = np.concatenate([np.asarray(m["dh"], float) for m in ms])
            pa = 1e3 * _mean(ms, "pa_mpjpe")
            vs_raw = f" ({pa / (1e3 * _mean(raw, 'pa_mpjpe')):.3f} raw)" if raw else ""
            print(f"{name:12s} {key[0]:5s} {key[1]:7s}: PA-MPJPE {pa:.2f} mm{vs_raw} | MPJPE {1e3 * _mean(ms, 'mpjpe'):.1f}"
                  f" | 2D {_mean(ms, 'px'):.2f} px | skate {1e3 * _mean(ms, 'skate'):.2f} mm/f"
                  f" | foot h |err| {1e3 * np.median(np.abs(dh)):.1f} mm"
                  f" | scale {np.nanmean([v for m in ms for v in m['scale']]):.3f}", flush=True)
            if a.per_camera:
                cells = []
                for c in cams:
                    live, r = res["pa"][(c, key[0], key[1], "live")], res["pa"].get((c, key[0], key[1], "raw"))
                    cells.append(f"cam{c + 1:02d} {1e3 * live:.1f}" + (f" / {1e3 * r:.1f}" if r is not None and np.isfinite(r) else ""))
                print(f"{'':12s} {'':13s}  " + " | ".join(cells), flush=True)


if __name__ == "__main__":
    main()
