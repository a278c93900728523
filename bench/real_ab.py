"""ReconNode options A/B on the real 4-camera take (live quality only): per configuration and
camera knowledge, pooled PA-MPJPE, 2D px, skate and the median foot-height |error| in contact,
all configurations in the same run (the baseline: `{}`, the defaults).

    .venv/bin/python bench/real_ab.py --cameras 1,2,3,4 --sources json,video \\
        --knowledge none,K,K+floor '{"default": {}, "no lift": {"foot_lift": false}}'
"""
from __future__ import annotations

import argparse
import json

import numpy as np

from planted.offline import eval_real as E


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("configs", help='JSON {name: {ReconNode option: value}}')
    p.add_argument("--cameras", default="1,4")
    p.add_argument("--sources", default="json")
    p.add_argument("--knowledge", default="none,K")
    a = p.parse_args()
    cams = tuple(int(c) - 1 for c in a.cameras.split(","))
    variant, base = E.MODES["live"]
    for name, extra in json.loads(a.configs).items():
        E.MODES = {"live": (variant, dict(base, **extra))}
        res = E.evaluate(cams=cams, sources=tuple(a.sources.split(",")), knowledge=tuple(a.knowledge.split(",")), log=None)
        for key, runs in res["runs"].items():
            ms = runs["live"]

            def mean(k):
                return sum(m[k][0] for m in ms) / max(sum(m[k][1] for m in ms), 1)
            dh = np.concatenate([np.asarray(m["dh"], float) for m in ms])
            print(f"{name:12s} {key[0]:5s} {key[1]:7s}: PA-MPJPE {1e3 * mean('pa_mpjpe'):.1f} mm | 2D {mean('px'):.1f} px"
                  f" | skate {1e3 * mean('skate'):.1f} mm/f | foot h |err| median {1e3 * np.median(np.abs(dh)):.1f} mm",
                  flush=True)


if __name__ == "__main__":
    main()
