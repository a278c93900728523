"""`planted eval real`: the single-camera pipeline against a 4-camera reference of a real take
(../shared/data/multiview/pose2sim_balancing: 4 calibrated 60 fps cameras, OpenPose BODY_25B
JSON per camera). docs/eval-real.md explains every figure.

1. Reference (models/triangulate.py): the participant is associated across views per frame,
   then triangulated with confidence weights and per-joint view rejection. Scoring camera c,
   the reference is triangulated from the OTHER three views (leave-one-out): the scored
   camera's detections never enter its reference.
2. Support surface and contacts from the reference (`reference_contacts`): the person stands on
   a raised deck, so the support level is the median over frames of the lowest still foot
   point (smoothed speed < 0.25 m/s), not the lab's z = 0; a foot point is in contact
   when it is within 5 cm of its own planted height and slower than 0.25 m/s (the training
   labels' rule, models/mocap.contact_labels).
3. Per camera, source (json: its own OpenPose detections of the associated participant;
   video: BlazePose on its video, cached under data-cache/eval-real/) and intrinsics (none:
   what the pipeline assumes; K: the calibration's; K+floor: also the camera height above the
   support surface and its pitch as ReconNode options), CleanupNode -> ContactNode -> ReconNode
   run directly, frame by frame, live and replay as `planted run --quality live|replay` sets
   them (nodes/recon.QUALITY: replay = the centred contact model and a lag in a longer window), each also with stage2=False (stage 1).
"""
from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from planted.nodes.recon import QUALITY
from planted.offline.real_metrics import contact_scores, raw_metrics, raw_px, run_metrics
from planted.offline.real_tables import (METHOD_ORDER, camera_table, contacts_table, joint_table, reference_table,
                                        run_table, summary)
from planted.offline.real_take import (TAKE_DIR, VIDEO_OFFSET, FPS, blazepose_video, load_take, masked, on_person,
                                      reference, video_kp3d, video_size)
from planted.stream.layout import BODY_25
from planted.stream.messages import Camera, Frame



def _frames(kp2d, kp3d, camera, source):
    for t in range(len(kp2d)):
        arrays = {"keypoints2d": np.asarray(kp2d[t], np.float32)}
        if kp3d is not None:
            arrays["keypoints3d"] = np.asarray(kp3d[t], np.float32)
        yield Frame(frame=t, t_ns=round(t * 1e9 / FPS), source=source, camera=camera, arrays=arrays)


def run_chain(kp2d, kp3d, camera, source, variant: str, recon_params: list[dict]):
    """CleanupNode -> ContactNode(variant) once, then one ReconNode per params dict.
    Returns (contacts (F, 4) probabilities, states (F, 4), [per params: dict of outputs])."""
    from planted.nodes.cleanup import CleanupNode
    from planted.nodes.contacts import ContactNode
    from planted.nodes.recon import ReconNode
    clean, cont = CleanupNode(), ContactNode(variant=variant)
    cont.setup()
    staged = []
    for f in _frames(kp2d, kp3d, camera, source):
        for g in clean.process(f):
            staged += cont.process(g)
    for g in clean.flush():
        staged += cont.process(g)
    staged += cont.flush()
    F = len(kp2d)
    prob, state = np.full((F, 4), np.nan), np.zeros((F, 4), bool)
    for g in staged:
        if "contacts" in g.arrays:
            prob[g.frame], state[g.frame] = g["contacts"], g["contact_state"]
    outs = []
    for p in recon_params:
        node = ReconNode(**p)
        o = {"world": np.full((F, 25, 3), np.nan), "cam": np.full((F, 25, 3), np.nan), "floor": None, "ms": [],
             "K": None}

        def keep(frames):
            for g in frames:
                if "joints" not in g.arrays:
                    continue
                names = g.meta.get("joint_names", BODY_25)
                idx = [list(names).index(n) for n in BODY_25]      # BODY_25 joints by name
                j = g["joints"].astype(np.float64)
                o["world"][g.frame] = j[idx]
                o["cam"][g.frame] = node.floor.to_camera(j)[idx]
                o["floor"] = g.meta.get("floor")
                o["K"] = node._camera(g)[0]                        # (fx, fy, cx, cy) it used
        for g in staged:
            t0 = time.perf_counter()
            out = node.process(g.copy())
            o["ms"].append((time.perf_counter() - t0) * 1e3)
            keep(out)
        keep(node.flush())
        outs.append(o)
    return prob, state, outs


# The product's two qualities (planted run --quality): (contact model variant, ReconNode params).
MODES = {q: (QUALITY[q].get("contacts", {}).get("variant", "causal"), dict(QUALITY[q].get("recon", {})))
         for q in ("live", "replay")}
# Camera knowledge given: none (the pipeline assumes a 60-degree camera), K (the calibration's
# intrinsics), K+floor (and the camera height above the support surface and pitch, as options).
INTRINSICS = ("none", "K", "K+floor")


def evaluate(cams=(0, 1, 2, 3), sources=("json", "video"), frames: int | None = None, log=print,
             knowledge=INTRINSICS) -> dict:
    take = load_take(frames=frames)
    ref_all = reference(take)
    refs = {c: reference(take, exclude=c) for c in cams}
    res = {"take": take, "ref_all": ref_all, "refs": refs, "runs": {}, "contacts": {}, "floor": {}, "cams": cams}
    for c in cams:
        view0, ref = take.views[c], refs[c]
        w, h = video_size(c)
        view = view0.for_image(w, h)
        true_h, true_pitch = view.floor_pose(ref.support_m)
        true_roll = view.roll_deg_from_extrinsics()
        for source in sources:
            ref = refs[c]
            if source == "json":
                kp2, offset, bp = take.kp25[c], 0, None
            else:
                bp = blazepose_video(c, None if frames is None else frames + VIDEO_OFFSET, log)
                kp2, offset = bp["kp2d"], VIDEO_OFFSET
                keep = on_person(kp2, ref, view, offset)
                res.setdefault("on_person", {})[c] = float(keep.mean())
                ref = masked(ref, keep)
            for intr in knowledge:
                key = (source, intr)
                # K: what `planted run --camera Calib.qca.txt:camNN` does (ReconNode's calibration
                # option: the intrinsics, and the distortion taken out of the 2D keypoints).
                given = {} if intr == "none" else {"calibration": f"{TAKE_DIR / 'Calib.qca.txt'}:{view.name}"}
                if intr == "K+floor":
                    given.update(camera_height_m=true_h, camera_pitch_deg=true_pitch, camera_roll_deg=true_roll)
                runs = res["runs"].setdefault(key, {m: [] for m in METHOD_ORDER})
                scored = None
                if source == "json":
                    camera, kp3 = None, None            # OpenPose JSON carries no intrinsics
                    runs["raw"].append(raw_px(kp2, ref, view, offset))
                else:
                    camera = Camera.from_fov(w, h, 60.0) if intr == "none" else view.camera
                    kp3 = video_kp3d(bp, camera)
                    scored = np.any(kp3 != 0, axis=(0, 2))      # BlazePose has no small toes
                    m = raw_metrics(kp3, ref, view, offset)
                    m.update(raw_px(kp2, ref, view, offset))
                    runs["raw"].append(m)
                for mode, (variant, base) in MODES.items():
                    prob, state, outs = run_chain(kp2, kp3, camera, f"{source}:cam{c + 1:02d}", variant,
                                                  [dict(stage2=False, **base, **given), dict(base, **given)])
                    if intr == "none":
                        res["contacts"].setdefault((source, mode), []).append(contact_scores(prob, state, ref, offset))
                    for name, o in zip((f"stage1 {mode}", mode), outs):
                        m = run_metrics(o["world"], o["cam"], ref, view, offset, K=o["K"], scored=scored)
                        fl = o["floor"] or {}
                        m["cam_h_err"] = fl.get("height_m", np.nan) - true_h
                        m["pitch_err"] = fl.get("pitch_deg", np.nan) - true_pitch
                        m["ms"] = o["ms"]
                        runs[name].append(m)
                        res["floor"][(c, source, intr, name)] = (fl.get("height_m", np.nan), fl.get("pitch_deg", np.nan),
                                                                 true_h, true_pitch, fl.get("source", "?"))
                        res.setdefault("pa", {})[(c, source, intr, name)] = m["pa_mpjpe"][0] / max(m["pa_mpjpe"][1], 1)
                    res.setdefault("pa", {})[(c, source, intr, "raw")] = (
                        runs["raw"][-1]["pa_mpjpe"][0] / max(runs["raw"][-1]["pa_mpjpe"][1], 1)
                        if "pa_mpjpe" in runs["raw"][-1] else np.nan)
            if log:
                log(f"  cam{c + 1:02d} {source}: done")
    return res


def configure(p: argparse.ArgumentParser) -> None:
    p.add_argument("--quick", action="store_true",
                   help="cam01, the JSON only, 30 frames, no K+floor configuration (CI, seconds)")
    p.add_argument("--cameras", default="1,2,3,4", help="cameras to score, 1-based (default all four)")
    p.add_argument("--sources", default="json,video", help="json (OpenPose), video (BlazePose; cached)")
    p.add_argument("--frames", type=int, default=None, help="the first N frames only")
    p.add_argument("--json", metavar="FILE", help="also write the figures as JSON (to compare runs)")


def run(args) -> int:
    import os
    import warnings
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    warnings.filterwarnings("ignore", category=RuntimeWarning)   # NaN-aware statistics of missing points
    if not (TAKE_DIR / "Calib.qca.txt").is_file():
        from planted.stream.errors import SourceError
        raise SourceError(f"no multi-view take at {TAKE_DIR}: lay ../shared beside the repository")
    from planted.stream.errors import ConfigError
    try:
        cams = (0,) if args.quick else tuple(int(c) - 1 for c in args.cameras.split(","))
    except ValueError:
        cams = (-1,)
    sources = ("json",) if args.quick else tuple(args.sources.split(","))
    if not all(0 <= c < 4 for c in cams) or not set(sources) <= {"json", "video"}:
        raise ConfigError(f"eval real: --cameras takes numbers 1-4 (got {args.cameras!r}), --sources json "
                          f"and/or video (got {args.sources!r})")
    if args.frames is not None and args.frames < 10:
        raise ConfigError(f"eval real: --frames {args.frames}: at least 10")
    frames = 30 if args.quick else args.frames
    t0 = time.perf_counter()
    res = evaluate(cams, sources, frames, log=lambda s: print(s, flush=True),
                   knowledge=INTRINSICS[:2] if args.quick else INTRINSICS)
    n = len(res["ref_all"].X_m)
    print(f"\nreference: {TAKE_DIR.name}, {n} frames at {FPS:.0f} fps, scored camera left out of its reference")
    print(reference_table(res))
    for (source, intr), runs in res["runs"].items():
        what = {"none": "no intrinsics (assumed)", "K": "the calibration's intrinsics",
                "K+floor": "intrinsics and the floor given (camera height above the support, pitch)"}[intr]
        print()
        print(run_table(runs, f"{source}, {what}: pooled over cameras {', '.join(f'cam{c + 1:02d}' for c in cams)}"))
    for (source, intr), runs in res["runs"].items():
        if intr == "K":
            print(f"\nper joint, {source}, the calibration's intrinsics: PA-MPJPE mm, left | right, pooled over cameras")
            print(joint_table(runs))
    print("\nper camera: PA-MPJPE mm, camera height m and pitch deg found (last frame) against the calibration")
    print(camera_table(res))
    print("\ncontacts against the reference's (zero velocity + height), frames of all scored cameras")
    print(contacts_table(res))
    if args.json:
        import json
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(summary(res), indent=1))
        print(f"\nfigures written to {args.json}")
    desc = "; ".join(f"{q}: {v} contacts, recon {p or 'defaults'}" for q, (v, p) in MODES.items())
    print(f"\n({time.perf_counter() - t0:.0f} s; --quality {desc})")
    return 0
