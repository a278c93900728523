"""Train the contact TCN on synthetic detections of real mocap and export it to ONNX.

    .venv/bin/python -m planted.models.train_contact --variant causal  --seconds 320 --augment 6   # models/contact_causal.onnx
    .venv/bin/python -m planted.models.train_contact --variant centred --seconds 320 --augment 6   # models/contact_centred.onnx
    .venv/bin/python -m planted.models.train_contact --variant causal --conf --out data-cache/models/causal_conf.onnx
    .venv/bin/python -m planted.models.train_contact --variant causal --raw  --out data-cache/models/causal_raw.onnx
    .venv/bin/python -m planted.models.train_contact --variant causal --T 3 --out data-cache/models/causal_T3.onnx

Training data: planted.offline.synth.standard_set("train") (Bandai + ReActIdle train clips through
virtual cameras, detector noise and the clean-up node; --raw skips the clean-up), plus
--augment N augmented takes per Bandai train clip (offline/augment.py: time reversal,
mirroring, body proportions, 20-60 fps read at the node's stride; train clips only). Model
selection: best val mAP. The budget is wall-clock (--seconds); the learning rate follows a
cosine over it, so a run always ends annealed. torch runs on CPU with --threads threads.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch

from planted.offline import synth
from planted.models.contact_net import ContactTCN
from planted.models.export_contact import export, save_checkpoint
from planted.offline.eval_contacts import MARGIN, ap_table
from planted.kinematics.contact_input import CONTACT_KEYPOINTS
from planted.stream.layout import FOOT_POINTS
from planted.stream.paths import REPO


def label_offset(variant: str, T: int) -> int:
    return T - 1 if variant == "causal" else T // 2


def evaluate(model, s, starts, T, off, use_conf, raw, bs=8192) -> tuple[float, np.ndarray]:
    model.eval()
    ps, ys, vs = [], [], []
    with torch.no_grad():
        for i in range(0, len(starts), bs):
            x, y, v = synth.batch(s, starts[i:i + bs], T, off, use_conf, raw)
            ps.append(model(torch.from_numpy(x)).numpy())
            ys.append(y)
            vs.append(v)
    p, y, v = map(np.concatenate, (ps, ys, vs))
    ap = ap_table(y, p, v)                                  # per point, then mAP
    return float(ap[-1]), ap[:4]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--variant", choices=["causal", "centred"], default="causal")
    ap.add_argument("--T", type=int, default=7, help="window frames")
    ap.add_argument("--conf", action="store_true", help="confidence as an extra input channel")
    ap.add_argument("--raw", action="store_true", help="train on detections without clean-up")
    ap.add_argument("--seconds", type=float, default=240, help="training wall-clock budget")
    ap.add_argument("--steps", type=int, default=0,
                    help="a budget in steps instead of seconds (the same run on a busy machine; 0: --seconds)")
    ap.add_argument("--augment", type=int, default=6,
                    help="extra augmented takes per Bandai train clip (offline/augment.py; 0 = none)")
    ap.add_argument("--fast", type=int, default=0,
                    help="extra augmented takes per run/dash train clip, sped up x1-1.4 (offline/augment.fast_set; 0 = none)")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--batch", type=int, default=512)
    ap.add_argument("--lr", type=float, default=3e-3)
    ap.add_argument("--width", type=int, default=64)
    ap.add_argument("--blocks", type=int, default=3)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--quick", action="store_true", help="few clips (smoke test)")
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    rng = np.random.default_rng(args.seed)
    out = args.out or REPO / "models" / f"contact_{args.variant}.onnx"
    T, K, C = args.T, len(CONTACT_KEYPOINTS), 3 if args.conf else 2
    off = label_offset(args.variant, T)

    t0 = time.time()
    tr, va = synth.standard_set("train", args.quick), synth.standard_set("val", args.quick)
    if args.augment > 0:
        from planted.offline import augment
        clips = [c for c in synth.split_lists(args.quick)["train"] if c.dataset != "reactidle"]
        tr = synth.concat([tr, augment.augmented_set(clips, args.augment)])
    if args.fast > 0:
        from planted.offline import augment
        clips = [c for c in synth.split_lists(args.quick)["train"] if c.dataset != "reactidle"]
        tr = synth.concat([tr, augment.fast_set(clips, args.fast)])
    tr_starts = tr.windows(T, off)
    # keep windows whose labelled frame shows some of the legs (else the label is unknowable)
    lab = tr_starts + off
    tr_starts = tr_starts[tr.foot_visible[lab].any(1)]
    va_starts = va.windows(T, off, margin=MARGIN)          # the frames eval contacts scores
    print(f"data: {len(tr_starts)} train windows, {len(va_starts)} val, {time.time() - t0:.0f} s", flush=True)

    model = ContactTCN(T, K, C, args.width, args.blocks)
    n_par = sum(p.numel() for p in model.parameters())
    print(f"model: T={T} K={K} C={C} variant={args.variant} label_offset={off} params={n_par}", flush=True)
    opt = torch.optim.AdamW(model.parameters(), lr=args.lr, weight_decay=1e-4)
    lossf = torch.nn.BCEWithLogitsLoss()
    best, best_state, step, t_train = -1.0, None, 0, time.time()
    next_eval = 30.0
    while True:
        el = time.time() - t_train
        done = step / args.steps if args.steps else el / args.seconds
        if done >= 1.0:
            break
        for g in opt.param_groups:
            g["lr"] = args.lr * 0.5 * (1 + np.cos(np.pi * min(done, 1.0)))
        model.train()
        b = rng.choice(tr_starts, args.batch)
        x, y, _ = synth.batch(tr, b, T, off, args.conf, args.raw)
        loss = lossf(model.logits(torch.from_numpy(x)), torch.from_numpy(y))
        opt.zero_grad()
        loss.backward()
        opt.step()
        step += 1
        if el > next_eval or (step >= args.steps if args.steps else time.time() - t_train > args.seconds):
            next_eval += 30.0
            sub = va_starts if len(va_starts) < 60000 else va_starts[::max(1, len(va_starts) // 60000)]
            m, aps = evaluate(model, va, sub, T, off, args.conf, args.raw)
            if m > best:
                best, best_state = m, {k: v.clone() for k, v in model.state_dict().items()}
            print(f"  {el:6.0f} s step {step} loss {loss.item():.4f} val mAP {m:.4f} {np.round(aps, 3)}", flush=True)
    model.load_state_dict(best_state)
    m, aps = evaluate(model, va, va_starts, T, off, args.conf, args.raw)
    print(f"best val mAP {m:.4f} per point {np.round(aps, 4)} after {step} steps", flush=True)
    meta = {"variant": args.variant, "window_frames": T, "lookahead_frames": T - 1 - off,
            "label_offset": off, "keypoints": list(CONTACT_KEYPOINTS), "channels": "xy+conf" if args.conf else "xy",
            "cleanup": not args.raw, "val_map": round(m, 4), "steps": step, "params": n_par,
            "outputs": list(FOOT_POINTS),
            "licence": "CC BY-NC 4.0 (trained on the Bandai Namco Research Motion dataset)",
            "command": "python -m planted.models.train_contact " + " ".join(argv if argv is not None else sys.argv[1:])}
    export(model, out, meta)
    save_checkpoint(model, REPO / "data-cache" / "models" / f"{out.stem}.pt", meta,
                    dict(T=T, K=K, C=C, width=args.width, blocks=args.blocks))
    print(f"wrote {out} ({out.stat().st_size / 1024:.0f} KiB)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
