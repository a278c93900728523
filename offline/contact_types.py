"""Contact quality per motion type, on the takes `planted eval recon --per-type` reconstructs.

    planted eval contacts --by-type                       # the shipped causal and centred models
    planted eval contacts --by-type --extra A.onnx        # and more model files, same takes

Each take: one clip of the split through one virtual camera with the detector noise
(`eval_recon.make_obs`, the same seeds as `planted eval recon`), then the live clean-up and
ContactNode frame by frame (its probabilities, the missing-evidence pull to 0.5 and its
hysteresis). Per motion type and model: AP of the probabilities and recall / precision / F1
of the states against the mocap labels, over the frames where the foot point is inside the
image (an unseen foot point has no evidence to score); `p=0.5 %` is the share of true
contact frames whose probability sits at 0.5 +- 0.02 (the model's "no evidence").
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from planted.stream.layout import FOOT_POINT_INDEX
from .eval_contacts import average_precision


def scores(y: np.ndarray, state: np.ndarray, p: np.ndarray, vis: np.ndarray) -> dict:
    """(N, 4) labels, states, probabilities, visibility -> AP, recall, precision, F1, p=0.5 share."""
    y, s, p = y[vis], state[vis], p[vis]
    tp, fp, fn = int((s & y).sum()), int((s & ~y).sum()), int((~s & y).sum())
    rec, prec = tp / max(tp + fn, 1), tp / max(tp + fp, 1)
    return {"ap": average_precision(y, p), "recall": rec, "precision": prec,
            "f1": 2 * rec * prec / max(rec + prec, 1e-9), "p05": float((np.abs(p[y] - 0.5) < 0.02).mean()) if y.any() else 0.0,
            "frames": int(vis.any(1).sum()) if vis.ndim > 1 else int(vis.sum())}


def evaluate(split: str, per_type: int, max_frames: int, models: list[tuple], seed: int = 0,
             types=None) -> dict:
    """{type: {model name: scores}} over per_type takes of each motion type. models: (name,
    ONNX path or None, variant[, ContactNode params])."""
    from . import synth
    from .eval_recon import MOTION_TYPES, make_obs, motion_type, run_cleanup, run_contacts, select_clips
    acc: dict = {}
    for clip, cam in select_clips(synth.split_lists()[split], None, per_type):
        kind = motion_type(clip)
        if types and kind not in types:
            continue
        obs = make_obs(clip, seed, max_frames, cam)
        clean = run_cleanup(obs)[:2]
        vis = obs.take.visible[:, FOOT_POINT_INDEX]
        for name, path, variant, *kw in models:
            st, p = run_contacts(obs, *clean, variant, path, **(kw[0] if kw else {}))
            a = acc.setdefault(kind, {}).setdefault(name, [[], [], [], []])
            for lst, v in zip(a, (obs.contacts, st, p, vis)):
                lst.append(v)
    table = {}
    for kind in MOTION_TYPES:
        if kind not in acc:
            continue
        table[kind] = {n: scores(*(np.concatenate(v) for v in a)) for n, a in acc[kind].items()}
    pooled = {}
    for name, *_ in models:
        parts = [np.concatenate(acc[k][name][i]) for k in acc for i in range(4)]
        pooled[name] = scores(*(np.concatenate(parts[i::4]) for i in range(4)))
    table["all"] = pooled
    return table


def format_table(table: dict, title: str) -> str:
    lines = [title, "| type | model | AP | recall | precision | F1 | p=0.5 % |", "|---|---|---:|---:|---:|---:|---:|"]
    for kind, per in table.items():
        for name, s in per.items():
            lines.append(f"| {kind} | {name} | {s['ap']:.3f} | {s['recall']:.3f} | {s['precision']:.3f} | "
                         f"{s['f1']:.3f} | {100 * s['p05']:.0f} |")
    return "\n".join(lines)


def run(args) -> int:
    models = [("causal", None, "causal"), ("centred", None, "centred")]
    models += [(f"`{p}`", Path(p), "centred" if "centred" in Path(p).stem else "causal") for p in args.extra or []]
    for split in args.splits.split(","):
        t = evaluate(split, args.per_type, args.max_frames, models)
        print(format_table(t, f"\n{split}: contacts per motion type ({args.per_type} takes per type, "
                              f"{args.max_frames} frames at most; foot points inside the image)"), flush=True)
    return 0
