"""Metrics of `planted eval real` against the reference (models/real_take.py); definitions in
docs/eval-real.md. Per run: sums and counts (medians: the values), pooled over cameras by `pool`."""
from __future__ import annotations

import numpy as np

from planted.offline.eval_contacts import average_precision
from planted.offline.real_take import Reference
from planted.stream.layout import FOOT_POINT_INDEX, INDEX

# Segments for the body-scale ratio (BODY_25 names; independent of the skeleton's joint set).
SEGMENTS = [("RShoulder", "RElbow"), ("RElbow", "RWrist"), ("LShoulder", "LElbow"), ("LElbow", "LWrist"),
            ("RHip", "RKnee"), ("RKnee", "RAnkle"), ("LHip", "LKnee"), ("LKnee", "LAnkle"),
            ("RShoulder", "LShoulder"), ("RHip", "LHip"), ("Neck", "MidHip")]
SEG = np.array([[INDEX[a], INDEX[b]] for a, b in SEGMENTS])


def pa_errors(pred: np.ndarray, ref: np.ndarray, min_joints: int = 8, per_joint: bool = False) -> np.ndarray:
    """Per frame similarity-Procrustes mean joint error (m) over joints finite in both; NaN where
    fewer than min_joints. pred, ref: (F, J, 3). per_joint: (F, J) errors instead."""
    out = np.full(ref.shape[:2] if per_joint else len(ref), np.nan)
    for f in range(len(ref)):
        ok = np.isfinite(pred[f]).all(-1) & np.isfinite(ref[f]).all(-1)
        if ok.sum() < min_joints:
            continue
        a, b = pred[f, ok] - pred[f, ok].mean(0), ref[f, ok] - ref[f, ok].mean(0)
        u, s, vt = np.linalg.svd(a.T @ b)
        d = np.sign(np.linalg.det(u @ vt))
        u[:, -1] *= d
        s[-1] *= d
        aligned = (s.sum() / max((a ** 2).sum(), 1e-12)) * a @ (u @ vt)
        e = np.linalg.norm(aligned - b, axis=-1)
        if per_joint:
            out[f, ok] = e
        else:
            out[f] = e.mean()
    return out


def rel_errors(pred_cam: np.ndarray, ref_cam: np.ndarray) -> np.ndarray:
    """MPJPE with MidHip subtracted from both, camera frame, no alignment (F,) m."""
    r = INDEX["MidHip"]
    e = np.linalg.norm((pred_cam - pred_cam[:, r:r + 1]) - (ref_cam - ref_cam[:, r:r + 1]), axis=-1)
    with np.errstate(all="ignore"):
        return np.nanmean(np.where(np.isfinite(e), e, np.nan), 1)


def segment_scale(pred: np.ndarray, ref: np.ndarray) -> float:
    """Median over frames of the summed SEGMENTS lengths, predicted / reference."""
    def total(x):
        L = np.linalg.norm(x[:, SEG[:, 0]] - x[:, SEG[:, 1]], axis=-1)
        return np.nanmedian(L, 0)
    a, b = total(pred), total(ref)
    ok = np.isfinite(a) & np.isfinite(b)
    return float(a[ok].sum() / b[ok].sum()) if ok.any() else float("nan")


def run_metrics(world_up: np.ndarray, cam: np.ndarray, ref: Reference, view, offset: int,
                world_is_lab: bool = False, K=None, scored: np.ndarray | None = None) -> dict:
    """Sums and counts, pooled later. world_up: (F, 25, 3) in the output's world frame (Y up,
    floor y = 0), or the lab frame (Z up) when world_is_lab (raw input through the true camera).
    cam: (F, 25, 3) camera frame; K: (fx, fy, cx, cy) the run projected with (default: the
    calibration's). Frame f of the run is reference frame f - offset. scored: (25,) bool, the
    joints PA-MPJPE and MPJPE average over (those the raw input has: BlazePose has no small
    toes, and an output scored on joints its input lacks is not compared like with like);
    the per-joint table keeps every joint."""
    F = min(len(cam) - offset, len(ref.X_m))
    cam, world_up = cam[offset:offset + F], world_up[offset:offset + F]
    X = ref.X_m[:F]
    ref_cam = X @ view.R.T + view.t_m
    m = {}
    paj = pa_errors(cam, ref_cam, per_joint=True)                      # (F, 25)
    m["pa_joint"] = (np.nansum(paj, 0), np.isfinite(paj).sum(0))
    cam_s = cam if scored is None else np.where(scored[:, None], cam, np.nan)
    if scored is not None:
        paj = pa_errors(cam_s, ref_cam, per_joint=True)
    with np.errstate(all="ignore"):
        pa = np.nanmean(paj, 1)
    m["pa_mpjpe"] = (np.nansum(pa), np.isfinite(pa).sum())
    rel = rel_errors(cam_s, ref_cam)
    m["mpjpe"] = (np.nansum(rel), np.isfinite(rel).sum())
    # 2D: the output projected through the intrinsics it used vs the reference projected (px).
    c = view.camera
    fx, fy, cx, cy = K if K is not None else (c.fx, c.fy, c.cx, c.cy)
    with np.errstate(all="ignore"):
        uv = np.stack([fx * cam[..., 0] / cam[..., 2] + cx, fy * cam[..., 1] / cam[..., 2] + cy], -1)
        uv_ref = view.project(np.nan_to_num(X))
        e2 = np.linalg.norm(uv - np.where(np.isfinite(X).all(-1)[..., None], uv_ref, np.nan), axis=-1)
    m["px"] = (np.nansum(e2), np.isfinite(e2).sum())
    feet = world_up[:, FOOT_POINT_INDEX]
    if world_is_lab:
        horiz, height = feet[..., :2], feet[..., 2] - ref.support_m
    else:
        horiz, height = feet[..., [0, 2]], feet[..., 1]
    con = ref.contacts[:F]
    pair = con[1:] & con[:-1]
    step = np.linalg.norm(np.diff(horiz, axis=0), axis=-1)
    ok = pair & np.isfinite(step)
    m["skate"] = (step[ok].sum(), ok.sum())
    dh = height - ref.height_m[:F]
    okh = con & np.isfinite(dh)
    m["dh"] = list(dh[okh])                       # medians need the values
    m["scale"] = [segment_scale(cam, ref_cam)]
    return m


def pool(ms: list[dict]) -> dict:
    out = {}
    for k in ("pa_mpjpe", "mpjpe", "px", "skate"):
        s, n = sum(m[k][0] for m in ms if k in m), sum(m[k][1] for m in ms if k in m)
        out[k] = s / n if n else float("nan")
    pj = [m["pa_joint"] for m in ms if "pa_joint" in m]
    with np.errstate(all="ignore"):
        out["pa_joint"] = sum(p[0] for p in pj) / sum(p[1] for p in pj) if pj else np.full(25, np.nan)
    dh = np.concatenate([np.asarray(m["dh"], float) for m in ms if "dh" in m] or [np.zeros(0)])
    out["dh_med"] = float(np.median(dh)) if len(dh) else float("nan")
    out["dh_abs"] = float(np.median(np.abs(dh))) if len(dh) else float("nan")
    sc = [v for m in ms for v in m.get("scale", [])]
    out["scale"] = float(np.nanmean(sc)) if sc else float("nan")
    for k in ("cam_h_err", "pitch_err"):
        v = [m[k] for m in ms if k in m and np.isfinite(m[k])]
        out[k] = float(np.mean(np.abs(v))) if v else float("nan")
    ms_ = [t for m in ms for t in m.get("ms", [])]
    out["ms"] = float(np.mean(ms_)) if ms_ else float("nan")
    out["p99"] = float(np.percentile(ms_, 99)) if ms_ else float("nan")
    return out


def contact_scores(prob: np.ndarray, state: np.ndarray, ref: Reference, offset: int) -> dict:
    F = min(len(prob) - offset, len(ref.contacts))
    p, s, y, d = prob[offset:offset + F], state[offset:offset + F], ref.contacts[:F], ref.defined[:F]
    ok = d & np.isfinite(p)
    return {"y": y[ok], "p": p[ok], "s": s[ok], "col": np.nonzero(ok)[1]}


def contact_table(rows: list[dict]) -> dict:
    y = np.concatenate([r["y"] for r in rows])
    p = np.concatenate([r["p"] for r in rows])
    s = np.concatenate([r["s"] for r in rows])
    col = np.concatenate([r["col"] for r in rows])
    ap = [average_precision(y[col == j], p[col == j]) for j in range(4)]
    tp, fp, fn = (s & y).sum(), (s & ~y).sum(), (~s & y).sum()
    f1 = 2 * tp / max(2 * tp + fp + fn, 1)
    return {"ap": ap, "map": float(np.nanmean(ap)), "f1": float(f1), "share": float(y.mean()), "n": len(y)}


def raw_metrics(kp3d: np.ndarray, ref: Reference, view, offset: int) -> dict:
    """The raw 3D keypoints (camera frame, missing rows held) put in the lab through the TRUE
    extrinsics (which favours them: a perfect floor and heading)."""
    from planted.offline.eval_recon import _hold
    cam = _hold(kp3d)
    lab = (cam - view.t_m) @ view.R
    return run_metrics(lab, cam, ref, view, offset, world_is_lab=True)


def raw_px(kp2d: np.ndarray, ref: Reference, view, offset: int) -> dict:
    """The raw 2D detections against the reference projected into this camera (px)."""
    F = min(len(kp2d) - offset, len(ref.X_m))
    k = kp2d[offset:offset + F]
    uv = view.project(np.nan_to_num(ref.X_m[:F]))
    e = np.linalg.norm(k[..., :2] - uv, axis=-1)
    ok = (k[..., 2] > 0) & np.isfinite(ref.X_m[:F]).all(-1)
    return {"px": (e[ok].sum(), ok.sum())}
