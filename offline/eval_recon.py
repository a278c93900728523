"""`planted eval recon`: foot skate, joint error and smoothness like the paper's Table 3
(Zou et al. 2020), on real mocap seen through virtual cameras. Metrics: docs/metrics.md.

Per clip of the test and novel splits (models/mocap.py, the contact model's split): one
virtual camera and detector-like 2D noise (models/synth.py), and 3D keypoints with the
errors of BlazePose world landmarks placed by a translation fit (`Noise3D`: body-scale and
depth error per take, a fixed per-joint bias, correlated jitter of a few cm). The streaming
nodes run directly, frame by frame: CleanupNode -> ContactNode -> ReconNode. Methods:
    raw            the 3D keypoints as observed (missing joints hold their last value)
    oneeuro        the same after the clean-up node (gap fill + OneEuro)
    stage1         ReconNode with stage2=False (SFV-like: no contact term)
    two-stage      ReconNode with the contact model's states (the product)
    two-stage-gt   ReconNode with ground-truth contact states (upper bound)
raw and oneeuro are put in the world through the true camera (which favours them);
ReconNode outputs are used as emitted, in the world frame of their own floor estimate.
"""
from __future__ import annotations

import argparse
import time
import zlib
from dataclasses import dataclass

import numpy as np

from planted.offline import mocap, synth
from planted.nodes.cleanup import CleanupNode
from planted.stream.layout import BODY_25, FOOT_POINT_INDEX, INDEX
from planted.stream.messages import Frame

ROOT = INDEX["MidHip"]
METHODS = ("raw", "oneeuro", "stage1", "two-stage", "two-stage-gt")
# Optional methods: the true floor given as options (camera_height_m, camera_pitch_deg), the
# frames without intrinsics (a 60-degree camera assumed), the replay quality mode.
GIVEN = ("given-floor", "no-intrinsics")
REPLAY = ("replay",)
MOTION_TYPES = ("walk", "turn", "backwards", "run", "dash", "idle", "gesture")


def motion_type(clip: mocap.Clip) -> str:
    """The clip's kind of motion, from the content field of its file name (ReActIdle: idle)."""
    c = clip.content
    if c == "idle":
        return "idle"
    if c == "walk-back":
        return "backwards"
    if c.startswith("walk-turn"):
        return "turn"
    if c.startswith("walk"):
        return "walk"
    return c if c in ("run", "dash") else "gesture"


def select_clips(clips: list, max_clips: int | None, per_type: int = 0) -> list[tuple]:
    """(clip, camera) pairs. max_clips: every k-th clip. per_type: up to that many runs per
    motion type, evenly spaced over the type's clips; a type with fewer clips repeats them
    with other virtual cameras (camera k > 0)."""
    clips = sorted(clips, key=lambda c: c.key)
    if not per_type:
        if max_clips and len(clips) > max_clips:
            clips = clips[:: int(np.ceil(len(clips) / max_clips))]
        return [(c, 0) for c in clips]
    out = []
    for kind in MOTION_TYPES:
        group = [c for c in clips if motion_type(c) == kind]
        if not group:
            continue
        if len(group) >= per_type:
            pick = np.linspace(0, len(group) - 1, per_type).round().astype(int)
            out += [(group[i], 0) for i in pick]
        else:
            out += [(group[k % len(group)], k // len(group)) for k in range(per_type)]
    return out


@dataclass(frozen=True)
class Noise3D:
    """3D keypoint errors, sampled per take (standard deviations)."""
    scale: float = 0.05         # body size (BlazePose world landmarks are scale-normalised)
    depth: float = 0.08         # relative error of the root's distance (translation fit)
    bias_m: float = 0.015       # fixed per joint per take
    jitter_m: float = 0.02      # per frame per axis, AR(1)
    rho: float = 0.6
    root_jitter_m: float = 0.03


@dataclass
class Obs:
    key: str
    take: synth.Take
    kp3d: np.ndarray            # (F, 25, 3) float32 camera frame, missing rows zero
    gt_cam: np.ndarray          # (F, 25, 3) float64
    gt_world: np.ndarray        # (F, 25, 3) float64
    contacts: np.ndarray        # (F, 4) bool


def noisy_3d(gt_cam: np.ndarray, present: np.ndarray, rng, p: Noise3D = Noise3D()) -> np.ndarray:
    F = len(gt_cam)
    root = gt_cam[:, ROOT:ROOT + 1]
    rel = (gt_cam - root) * (1 + rng.normal(0, p.scale))
    e = np.zeros((F, 25, 3))
    step = rng.normal(0, p.jitter_m * np.sqrt(1 - p.rho ** 2), (F, 25, 3))
    e[0] = rng.normal(0, p.jitter_m, (25, 3))
    for t in range(1, F):
        e[t] = p.rho * e[t - 1] + step[t]
    root_obs = root * (1 + rng.normal(0, p.depth)) + rng.normal(0, p.root_jitter_m, (F, 1, 3))
    out = root_obs + rel + rng.normal(0, p.bias_m, (25, 3)) + e
    return np.where(present[..., None], out, 0).astype(np.float32)


def make_obs(clip: mocap.Clip, seed: int, max_frames: int, camera: int = 0) -> Obs:
    """One take of `clip`: camera 0, 1, ... are different virtual cameras and noise."""
    data = mocap.load_clip(clip)
    n = min(len(data.body25_m), max_frames)
    data = mocap.ClipData(data.clip, data.fps, data.body25_m[:n], data.feet_m[:n], data.contacts[:n], data.floor_y)
    key = [seed, zlib.crc32(clip.key.encode())] + ([camera] if camera else [])
    rng = np.random.default_rng(key)
    take = synth.make_take(data, rng)
    gt_cam = take.kp3d_cam_m.astype(np.float64)
    kp3d = noisy_3d(gt_cam, take.kp2d[..., 2] > 0, rng)
    return Obs(clip.key, take, kp3d, gt_cam, data.body25_m.astype(np.float64), data.contacts[:n])


def _frames(obs: Obs, kp2d, kp3d, contact_state=None, intrinsics: bool = True, variant: str | None = None):
    """contact_state: (F, 4) bool, or a pair (states (F, 4) bool, probabilities (F, 4)): the
    contact model's, meta contacts_variant = `variant` (default "causal"; ContactNode says which
    it is, and ReconNode's lock_onset acts on causal contacts only). intrinsics=False: frames
    carry no camera (the node assumes one)."""
    probs, meta = None, {}
    if isinstance(contact_state, tuple):
        contact_state, probs = contact_state
        meta = {"contacts_variant": variant or "causal"}
    for t in range(len(kp2d)):
        arrays = {"keypoints2d": np.asarray(kp2d[t], np.float32), "keypoints3d": np.asarray(kp3d[t], np.float32)}
        if contact_state is not None:
            arrays["contact_state"] = np.asarray(contact_state[t], bool)
        if probs is not None:
            arrays["contacts"] = np.asarray(probs[t], np.float32)
        yield Frame(frame=t, t_ns=int(obs.take.t_ns[t]), source=f"synth:{obs.key}",
                    camera=obs.take.cam.camera if intrinsics else None, arrays=arrays, meta=dict(meta))


def run_cleanup(obs: Obs):
    node, k2, k3, ts = CleanupNode(), [], [], []
    for f in _frames(obs, obs.take.kp2d, obs.kp3d):
        t0 = time.perf_counter()
        out = node.process(f)
        ts.append(time.perf_counter() - t0)
        k2 += [g["keypoints2d"] for g in out]
        k3 += [g["keypoints3d"] for g in out]
    for g in node.flush():
        k2.append(g["keypoints2d"])
        k3.append(g["keypoints3d"])
    return np.array(k2), np.array(k3), float(np.mean(ts))


CONTACT_MODELS: dict = {}     # variant -> ONNX file (`--contact-model`); default models/contact_<variant>.onnx


def run_contacts(obs: Obs, kp2d, kp3d, variant: str = "causal", model=None, **node_params):
    """(F, 4) states and probabilities of ContactNode over one take; model: an ONNX file
    (default: `--contact-model`'s, else the shipped one)."""
    from planted.nodes.contacts import ContactNode
    node = ContactNode(variant=variant, model=str(model) if model else CONTACT_MODELS.get(variant), **node_params)
    node.setup()
    out = []
    for f in _frames(obs, kp2d, kp3d):
        out += node.process(f)
    out += node.flush()
    return np.array([g["contact_state"] for g in out], bool), np.array([g["contacts"] for g in out], np.float32)


def body25_joints(g) -> np.ndarray:
    """(25, 3) float64: a frame's `joints` in BODY_25 order, picked by meta["joint_names"]
    (the reconstruction's skeleton has torso joints too; metrics stay over BODY_25)."""
    names = list(g.meta.get("joint_names") or BODY_25)
    return g["joints"].astype(np.float64)[[names.index(n) for n in BODY_25]]


def run_recon(obs: Obs, k2d, k3d, contact_state=None, intrinsics: bool = True, variant: str | None = None,
              **params):
    """ReconNode over the take (variant: the contact model's, see `_frames`). Returns world joints (F, 25, 3) as emitted (the BODY_25
    joints, picked by name), camera-frame joints (F, 25, 3), per-frame seconds, lag."""
    from planted.nodes.recon import ReconNode
    node = ReconNode(**params)
    world, cam, ts = [], [], []

    def keep(out):
        for g in out:
            if "joints" not in g.arrays:
                world.append(np.full((25, 3), np.nan))
                cam.append(np.full((25, 3), np.nan))
                continue
            j = body25_joints(g)
            world.append(j)
            cam.append(node.floor.to_camera(j))
    for f in _frames(obs, k2d, k3d, contact_state, intrinsics, variant):
        t0 = time.perf_counter()
        out = node.process(f)
        ts.append(time.perf_counter() - t0)
        keep(out)
    keep(node.flush())
    return np.array(world), np.array(cam), np.array(ts), node.lag


def _hold(kp3d: np.ndarray) -> np.ndarray:
    """Missing rows (all zero) hold the last observed value (the first observed before it)."""
    x = kp3d.astype(np.float64).copy()
    ok = np.any(kp3d != 0, axis=-1)
    for j in range(x.shape[1]):
        idx = np.flatnonzero(ok[:, j])
        if not len(idx):
            x[:, j] = np.nan
            continue
        fill = np.maximum.accumulate(np.where(ok[:, j], np.arange(len(x)), -1))
        fill = np.where(fill < 0, idx[0], fill)
        x[:, j] = x[fill, j]
    return x


def _procrustes(p: np.ndarray, g: np.ndarray) -> np.ndarray:
    """Per frame similarity alignment of p (F, J, 3) to g."""
    mp, mg = p.mean(1, keepdims=True), g.mean(1, keepdims=True)
    a, b = p - mp, g - mg
    u, s, vt = np.linalg.svd(np.swapaxes(a, 1, 2) @ b)
    d = np.sign(np.linalg.det(u @ vt))
    u[:, :, -1] *= d[:, None]
    s[:, -1] *= d
    R = u @ vt
    scale = s.sum(1) / np.maximum((a ** 2).sum((1, 2)), 1e-12)
    return scale[:, None, None] * a @ R + mg


def take_metrics(obs: Obs, world: np.ndarray, cam: np.ndarray) -> dict:
    """Sums and counts for pooling over takes (see docs/metrics.md)."""
    ok = np.isfinite(cam).all((1, 2))
    g, gw = obs.gt_cam, obs.gt_world
    pr, gr = cam - cam[:, ROOT:ROOT + 1], g - g[:, ROOT:ROOT + 1]
    out = {}
    e = np.linalg.norm(pr - gr, axis=-1).mean(1)
    out["mpjpe"] = (e[ok].sum(), ok.sum())
    pa_j = np.linalg.norm(_procrustes(cam[ok], g[ok]) - g[ok], axis=-1)          # (F', 25)
    out["pa_mpjpe"] = (pa_j.mean(1).sum(), ok.sum())
    out["pa_joint"] = (pa_j.sum(0), ok.sum())                                     # per joint
    cw = (cam - obs.take.cam.t_cw) @ obs.take.cam.R_cw
    ew = np.linalg.norm(cw - gw, axis=-1).mean(1)
    out["world_mpjpe"] = (ew[ok].sum(), ok.sum())
    a_ok = ok[2:] & ok[1:-1] & ok[:-2]
    acc = lambda x: x[2:] - 2 * x[1:-1] + x[:-2]    # noqa: E731
    ea = np.linalg.norm(acc(pr) - acc(gr), axis=-1).mean(1)
    out["accel"] = (ea[a_ok].sum(), a_ok.sum())
    feet = world[:, FOOT_POINT_INDEX]
    step = np.linalg.norm(np.diff(feet[..., [0, 2]], axis=0), axis=-1)         # (F-1, 4)
    con = obs.contacts[1:] & obs.contacts[:-1] & ok[1:, None] & ok[:-1, None]
    out["skate"] = (step[con].sum(), con.sum())
    out["skate_2mm"] = ((step[con] > 0.002).sum(), con.sum())
    c = obs.contacts & ok[:, None]
    dh = feet[..., 1] - gw[:, FOOT_POINT_INDEX, 1]
    out["float"] = (np.maximum(dh[c], 0).sum(), c.sum())
    out["pen"] = (np.maximum(-dh[c], 0).sum(), c.sum())
    # The same after the first 2 s (the floor estimate and the world frame have settled).
    late = c & (obs.take.t_ns - obs.take.t_ns[0] >= 2e9)[:, None]
    out["float_2s"] = (np.maximum(dh[late], 0).sum(), late.sum())
    out["pen_2s"] = (np.maximum(-dh[late], 0).sum(), late.sum())
    # Values pooled by their median (arrays, not sums): foot height error during contact,
    # the camera's height and pitch as the output's world frame has them, minus the truth.
    out["_dh"] = np.abs(dh[c])
    h, pitch = camera_in_world(world, cam)
    true_h, true_pitch = true_camera(obs.take.cam)
    settled = ok & (obs.take.t_ns - obs.take.t_ns[0] >= 2e9)
    out["_cam_h"] = np.abs(h[settled] - true_h)
    out["_cam_pitch"] = np.abs(pitch[settled] - true_pitch)
    return out


def true_camera(cam) -> tuple[float, float]:
    """A virtual camera's height above the floor (m) and pitch below the horizon (deg)."""
    centre = -cam.t_cw @ cam.R_cw
    return float(centre[1]), float(np.degrees(np.arcsin(-cam.R_cw[2, 1])))


def true_roll(cam) -> float:
    """A virtual camera's roll about its optical axis (deg), as ReconNode's camera_roll_deg
    means it: the world up (Y) in camera coordinates, turned from straight up towards +x."""
    up = cam.R_cw[:, 1]
    return float(np.degrees(np.arctan2(up[0], -up[1])))


def camera_in_world(world: np.ndarray, cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per frame, the camera's height (m) and pitch (deg) in a method's world frame, from
    its joints in both frames (F, 25, 3): world = cam @ A + b, rigid (Kabsch). NaN where the
    frame has no joints."""
    F = len(world)
    h, pitch = np.full(F, np.nan), np.full(F, np.nan)
    ok = np.isfinite(cam).all((1, 2)) & np.isfinite(world).all((1, 2))
    if not ok.any():
        return h, pitch
    c, w = cam[ok], world[ok]
    mc, mw = c.mean(1, keepdims=True), w.mean(1, keepdims=True)
    u, _, vt = np.linalg.svd(np.swapaxes(c - mc, 1, 2) @ (w - mw))
    d = np.sign(np.linalg.det(u @ vt))
    u[:, :, -1] *= d[:, None]
    A = u @ vt                                        # (N, 3, 3): world = cam @ A + b
    b = mw[:, 0] - (mc @ A)[:, 0]
    h[ok] = b[:, 1]                                   # the camera centre (cam = 0) is at b
    pitch[ok] = np.degrees(np.arcsin(np.clip(-A[:, 2, 1], -1, 1)))
    return h, pitch


def method_outputs(obs: Obs, method: str, clean=None, states=None, params=None, centred=None):
    """(world, cam, seconds per frame (F,), lag) for one method (raw, oneeuro: their mean
    time on every frame). states: the causal contact model's (states, probabilities);
    centred: the centred model's (replay)."""
    params = params or {}
    if method in ("raw", "oneeuro"):
        k3 = obs.kp3d if method == "raw" else clean[1]
        cam = _hold(k3)
        world = (cam - obs.take.cam.t_cw) @ obs.take.cam.R_cw
        return world, cam, np.full(len(cam), 0.0 if method == "raw" else clean[2]), 0
    if method == "stage1":
        return run_recon(obs, clean[0], clean[1], None, stage2=False, **params)
    if method == "two-stage":
        return run_recon(obs, clean[0], clean[1], states, **params)
    if method == "given-floor":
        h, pitch = true_camera(obs.take.cam)
        return run_recon(obs, clean[0], clean[1], states, camera_height_m=h, camera_pitch_deg=pitch,
                         camera_roll_deg=true_roll(obs.take.cam), **params)
    if method == "no-intrinsics":
        return run_recon(obs, clean[0], clean[1], states, intrinsics=False, **params)
    if method == "replay":
        from planted.nodes.recon import QUALITY
        return run_recon(obs, clean[0], clean[1], centred, variant="centred", **{**params, **QUALITY["replay"]["recon"]})
    return run_recon(obs, clean[0], clean[1], obs.contacts, **params)


def _pool(records: list[dict]) -> dict:
    """Per-take metric dicts -> pooled values: sums / counts, medians for the arrays."""
    r = {}
    for k in records[0] if records else ():
        if k.startswith("_"):
            v = np.concatenate([rec[k] for rec in records])
            r[k[1:]] = float(np.median(v)) if len(v) else float("nan")
        else:
            s = sum(np.asarray(rec[k][0], np.float64) for rec in records)     # pa_joint: (25,)
            n = sum(int(rec[k][1]) for rec in records)
            r[k] = s / n if n else np.full(np.shape(s), np.nan)
    return r


def evaluate(split: str, quick: bool, max_frames: int, max_clips: int | None, seed: int = 0,
             methods=METHODS, params=None, log=print, per_type: int = 0) -> dict:
    """Pooled metrics per method; table["_types"][motion type][method] the same per type."""
    runs = select_clips(synth.split_lists(quick)[split], max_clips, per_type)
    recs = {m: [] for m in methods}
    kinds = []
    times = {m: [] for m in methods}
    lags = {m: 0 for m in methods}
    n_frames, frames_by_type = 0, {}
    for i, (clip, camera) in enumerate(runs):
        obs = make_obs(clip, seed, max_frames, camera)
        n_frames += len(obs.gt_cam)
        kind = motion_type(clip)
        kinds.append(kind)
        frames_by_type[kind] = frames_by_type.get(kind, 0) + len(obs.gt_cam)
        clean = run_cleanup(obs)
        live = set(methods) & {"two-stage", *GIVEN}
        states = run_contacts(obs, clean[0], clean[1]) if live else None
        centred = run_contacts(obs, clean[0], clean[1], "centred") if "replay" in methods else None
        for m in methods:
            world, cam, ts, lag = method_outputs(obs, m, clean, states, params, centred)
            recs[m].append(take_metrics(obs, world, cam))
            times[m] += list(ts)
            lags[m] = lag
        if log and (i + 1) % 10 == 0:
            log(f"  {split}: {i + 1}/{len(runs)} clips")
    table = {}
    for m in methods:
        r = _pool(recs[m])
        t = np.array(times[m]) * 1e3
        r.update(lag=lags[m], ms=float(t.mean()), ms_p99=float(np.percentile(t, 99)))
        table[m] = r
    types = {}
    for kind in MOTION_TYPES:
        idx = [i for i, k in enumerate(kinds) if k == kind]
        if idx:
            types[kind] = {m: _pool([recs[m][i] for i in idx]) for m in methods}
            types[kind]["_info"] = {"clips": len(idx), "frames": frames_by_type[kind]}
    table["_info"] = {"clips": len(runs), "frames": n_frames}
    table["_types"] = types
    return table


def _contact_speed(frames) -> tuple | None:
    """Frames (a pose source's) -> clean-up -> contacts -> ReconNode. Foot-point image speed
    (px/frame) during detected contact (contact_state on in both frames) for the raw
    detections, after clean-up and for the reconstruction projected back into the image.
    Returns (frames, contact share, raw, clean, recon) or None."""
    from planted.nodes.contacts import ContactNode
    from planted.nodes.recon import ReconNode
    clean, contacts, recon = CleanupNode(), ContactNode(), ReconNode()
    contacts.setup()
    raw_px, clean_px, rec_px, state = [], [], [], []
    for f in frames:
        raw = f.get("keypoints2d")
        for g in clean.process(f):
            for h in contacts.process(g):
                for r in recon.process(h):
                    if "joints" not in r.arrays:
                        continue
                    (fx, fy, cx, cy), _ = recon._camera(r)
                    pc = recon.floor.to_camera(body25_joints(r))[FOOT_POINT_INDEX]
                    rec_px.append(np.c_[pc[:, 0] / pc[:, 2] * fx + cx, pc[:, 1] / pc[:, 2] * fy + cy])
                    clean_px.append(h["keypoints2d"][FOOT_POINT_INDEX])
                    raw_px.append(raw[FOOT_POINT_INDEX] if raw is not None and raw.shape[0] == 25 else np.zeros((4, 3)))
                    state.append(h["contact_state"])
    if len(state) < 3:
        return None
    st = np.array(state)
    on = st[1:] & st[:-1]

    def speed(px, conf=None):
        v = np.linalg.norm(np.diff(np.asarray(px)[..., :2], axis=0), axis=-1)
        ok = on if conf is None else on & (conf[1:] > 0) & (conf[:-1] > 0)
        return float(v[ok].mean()) if ok.any() else float("nan")
    rc, cc = np.array(raw_px), np.array(clean_px)
    return len(st), float(on.mean()), speed(rc, rc[..., 2]), speed(cc, cc[..., 2]), speed(rec_px)


def real_videos(max_frames: int = 300, log=print) -> list[tuple]:
    """The real videos in ../shared/data/video: BlazePose (nodes/camera.VideoSource, fast),
    keypoint frames cached under data-cache/recon-video/ (the pose model is the slow part),
    then `_contact_speed`."""
    import pickle
    from pathlib import Path
    from planted.nodes.camera import VideoSource
    root = mocap.MOCAP_ROOT.parent / "video"
    cache = Path(__file__).resolve().parents[1] / "data-cache" / "recon-video"
    rows = []
    for path in sorted(root.glob("*.mp4")):
        cf = cache / f"{path.stem}-{max_frames}.pkl"
        if cf.exists():
            frames = pickle.loads(cf.read_bytes())
        else:
            src = VideoSource(str(path), fast=True, max_frames=max_frames)
            src.setup()
            try:
                frames = list(src.frames())
            finally:
                src.teardown()
            cache.mkdir(parents=True, exist_ok=True)
            cf.write_bytes(pickle.dumps(frames))
        res = _contact_speed(frames)
        if res is not None:
            rows.append((path.stem,) + res)
        if log:
            log(f"  {path.stem}: {len(frames)} frames")
    return rows


def real_openpose(log=print) -> list[tuple]:
    """The real OpenPose sequences in ../shared/data/openpose (no ground truth), through
    `_contact_speed`."""
    from planted.nodes.openpose_source import OpenPoseSource
    rows = []
    root = mocap.MOCAP_ROOT.parent / "openpose"
    for d in sorted(p for p in root.iterdir() if p.is_dir()):
        src_dir = next((q for q in d.iterdir() if q.is_dir()), None)
        if src_dir is None:
            continue
        res = _contact_speed(OpenPoseSource(str(src_dir), fast=True).frames())
        if res is not None:
            rows.append((d.name,) + res)
        if log:
            log(f"  {d.name}: {res[0] if res else 0} frames")
    return rows


COLUMNS = (("skate", "skate mm/f", 1e3), ("skate_2mm", ">2mm %", 100), ("mpjpe", "MPJPE", 1e3),
           ("pa_mpjpe", "PA-MPJPE", 1e3), ("world_mpjpe", "W-MPJPE", 1e3), ("accel", "accel mm/f2", 1e3),
           ("float", "float mm", 1e3), ("pen", "pen mm", 1e3), ("float_2s", "float>2s", 1e3),
           ("pen_2s", "pen>2s", 1e3), ("dh", "foot h mm", 1e3), ("cam_h", "cam h mm", 1e3),
           ("cam_pitch", "pitch deg", 1), ("lag", "lag f", 1), ("ms", "ms/frame", 1),
           ("ms_p99", "p99 ms", 1))


def format_table(table: dict, title: str) -> str:
    """The metrics table; PA/raw: the method's PA-MPJPE over the raw 3D keypoints' (target <= 0.95)."""
    info = table.get("_info", {})
    raw = table.get("raw", {}).get("pa_mpjpe", float("nan"))
    lines = [f"{title}: {info.get('clips', '?')} clips, {info.get('frames', '?')} frames",
             "| method | " + " | ".join(c[1] for c in COLUMNS) + " | PA/raw |",
             "|---|" + "---:|" * (len(COLUMNS) + 1)]
    for m, r in table.items():
        if m.startswith("_"):
            continue
        cells = [f"{r[k] * s:.1f}" if k not in ("lag",) else f"{int(r[k])}" for k, _, s in COLUMNS]
        lines.append(f"| {m} | " + " | ".join(cells) + f" | {r['pa_mpjpe'] / raw:.3f} |")
    return "\n".join(lines)


_SIDED = ("Shoulder", "Elbow", "Wrist", "Hip", "Knee", "Ankle", "Heel", "BigToe", "SmallToe", "Eye", "Ear")
_CENTRE = ("MidHip", "Neck", "Nose")


def format_joint_table(table: dict, title: str) -> str:
    """Per-joint PA-MPJPE [mm], left / right side by side (a bias shows as a lopsided pair),
    and R/L: the right side's mean over the left's (1 within noise)."""
    lines = [f"{title}: per-joint PA-MPJPE [mm], left / right",
             "| method | " + " | ".join(_SIDED) + " | " + " | ".join(_CENTRE) + " | R/L |",
             "|---|" + "---:|" * (len(_SIDED) + len(_CENTRE) + 1)]
    for m, r in table.items():
        if m.startswith("_") or "pa_joint" not in r:
            continue
        e = np.asarray(r["pa_joint"]) * 1e3
        left = np.array([e[INDEX["L" + n]] for n in _SIDED])
        right = np.array([e[INDEX["R" + n]] for n in _SIDED])
        cells = [f"{a:.0f} / {b:.0f}" for a, b in zip(left, right)] + [f"{e[INDEX[n]]:.0f}" for n in _CENTRE]
        lines.append(f"| {m} | " + " | ".join(cells) + f" | {right.mean() / left.mean():.2f} |")
    return "\n".join(lines)


def format_types(table: dict, title: str) -> str:
    """Per motion type: skate of every method side by side (and the product's reduction
    below raw), median foot-height error during contact, camera height / pitch error."""
    types = table.get("_types", {})
    methods = [m for m in table if not m.startswith("_")]
    recon = [m for m in methods if m not in ("raw", "oneeuro")]
    head = (["type", "clips", "frames"] + [f"skate {m}" for m in methods] + ["two-stage vs raw"]
            + [f"foot h {m}" for m in ["raw"] + recon if m in methods]
            + [f"cam h mm {m}" for m in recon] + [f"pitch deg {m}" for m in recon])
    lines = [f"{title} by motion type: skate mm/frame during true contact; foot h: median |height"
             " error| of foot points in true contact, mm; cam h / pitch: mean |error| of the camera"
             " height and pitch in the output's world frame (frames after 2 s)",
             "| " + " | ".join(head) + " |", "|---|" + "---:|" * (len(head) - 1)]
    for kind, rows in types.items():
        info = rows["_info"]
        red = 1 - rows["two-stage"]["skate"] / rows["raw"]["skate"] if {"raw", "two-stage"} <= set(rows) else np.nan
        cells = ([kind, str(info["clips"]), str(info["frames"])] + [f"{rows[m]['skate'] * 1e3:.1f}" for m in methods]
                 + [f"{100 * red:.0f} %"] + [f"{rows[m]['dh'] * 1e3:.0f}" for m in ["raw"] + recon if m in methods]
                 + [f"{rows[m]['cam_h'] * 1e3:.0f}" for m in recon] + [f"{rows[m]['cam_pitch']:.1f}" for m in recon])
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def configure(p: argparse.ArgumentParser) -> None:
    p.add_argument("--quick", action="store_true", help="a few short clips per split (CI, seconds)")
    p.add_argument("--splits", default="test,novel", help="comma-separated: test, novel")
    p.add_argument("--max-frames", type=int, default=300, help="frames per clip at most")
    p.add_argument("--max-clips", type=int, default=40, help="clips per split at most (evenly spaced)")
    p.add_argument("--window", type=int, default=None, help="ReconNode window (default: the node's)")
    p.add_argument("--lag", type=int, default=0, help="ReconNode lag in frames")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--per-type", type=int, default=0, metavar="N",
                   help="N runs per motion type (walk, turn, backwards, run, dash, idle, gesture) instead of "
                        "--max-clips; a type with fewer clips is seen by more virtual cameras")
    p.add_argument("--given", action="store_true",
                   help="also the product with the true floor given (camera_height_m, camera_pitch_deg) "
                        "and without intrinsics")
    p.add_argument("--replay", action="store_true",
                   help="also the replay quality mode (centred contact model, look-ahead)")
    p.add_argument("--param", action="append", default=[], metavar="KEY=VALUE",
                   help="a ReconNode option for every reconstruction run (repeatable), e.g. sigma_tie_m=0: "
                        "an A/B is this command with and without it")
    p.add_argument("--contact-model", action="append", default=[], metavar="VARIANT=FILE",
                   help="another ONNX contact model, e.g. causal=data-cache/models/x.onnx")
    p.add_argument("--real", action="store_true", help="also the real OpenPose sequences (image foot speed)")
    p.add_argument("--videos", action="store_true",
                   help="also the real videos (BlazePose; keypoints cached under data-cache/recon-video)")


def _recon_params(items: list[str]) -> dict:
    """["sigma_tie_m=0", "stage2=false"] -> ReconNode keyword arguments (names checked)."""
    import dataclasses
    from planted.nodes.recon import ReconNode
    from planted.stream.graphs import parse_value
    from planted.stream.errors import ConfigError
    names = {f.name for f in dataclasses.fields(ReconNode.Options)}
    out = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or key not in names:
            raise ConfigError(f"eval recon: --param {item!r}: want KEY=VALUE with KEY a recon option")
        low = value.lower()
        out[key] = parse_value(low if low in ("true", "false") else value)     # as `planted run --param`
    return out


def run(args) -> int:
    import os
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    params = {"lag": args.lag}
    if args.window:
        params["window"] = args.window
    params.update(_recon_params(args.param))
    from planted.stream.errors import ConfigError
    for kv in getattr(args, "contact_model", None) or []:
        variant, sep, path = kv.partition("=")
        if variant not in ("causal", "centred") or not sep:
            raise ConfigError(f"eval recon: --contact-model {kv!r}: give causal=FILE or centred=FILE")
        CONTACT_MODELS[variant] = path
    max_frames = min(args.max_frames, 60) if args.quick else args.max_frames
    max_clips = 2 if args.quick else args.max_clips
    for split in args.splits.split(","):
        t0 = time.perf_counter()
        methods = METHODS + (REPLAY if args.replay else ()) + (GIVEN if args.given else ())
        table = evaluate(split, args.quick, max_frames, max_clips, args.seed, methods, params,
                         per_type=args.per_type)
        print(format_table(table, f"{split} split (seed {args.seed}, lag {args.lag})"))
        print()
        print(format_joint_table(table, f"{split} split"))
        print(format_types(table, f"{split} split"))
        print(f"({time.perf_counter() - t0:.0f} s)\n", flush=True)
    if args.real:
        print("real OpenPose sequences: foot-point image speed during detected contact [px/frame]")
        print("| sequence | frames | contact share | raw detections | after clean-up | reconstruction |")
        print("|---|---:|---:|---:|---:|---:|")
        for name, n, share, a, b, c in real_openpose(log=None):
            print(f"| {name} | {n} | {share:.2f} | {a:.2f} | {b:.2f} | {c:.2f} |")
    if args.videos:
        print("\nreal videos (BlazePose, fast): foot-point image speed during detected contact [px/frame]")
        print("| video | frames | contact share | raw detections | after clean-up | reconstruction |")
        print("|---|---:|---:|---:|---:|---:|")
        for name, n, share, a, b, c in real_videos(args.max_frames, log=None):
            print(f"| {name} | {n} | {share:.2f} | {a:.2f} | {b:.2f} | {c:.2f} |")
    return 0
