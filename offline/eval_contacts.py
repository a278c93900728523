"""`planted eval contacts`: contact AP like the paper's Table 1, Table 2 and Figure 4.

    planted eval contacts                 # full tables (sets are built once, then cached)
    planted eval contacts --quick         # a few clips per split, seconds (CI)
    planted eval contacts --write docs/contacts-results.md

Every method is scored on the same frames: the labelled frame has at least 14 frames of
its take before it and 7 after (so every window size and anchor fits), and AP for a foot
point counts only frames where that point is inside the image. AP is the area under the
precision-recall steps (sklearn's definition); mAP is the mean over the four foot points.

Methods: the velocity-threshold heuristic (speed of the foot keypoint between the last two
frames, in leg lengths per second: contact when below a threshold tuned for F1 on the train
split; its AP uses the negated speed as the score), and the ONNX models in models/ and
data-cache/models/ (retrain commands: models/CONTACT_MODEL.md). Also: contact-state changes
per second on the real OpenPose sequence ../shared/data/openpose/pose2sim_balancing_cam01_body25b.
"""
from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from planted.kinematics.contact_input import CONTACT_KEYPOINTS
from planted.stream.layout import FOOT_POINT_INDEX, FOOT_POINT_JOINTS
from planted.stream.paths import OPENPOSE_POSE2SIM, REPO, SHARED_DATA

EXTRA = REPO / "data-cache" / "models"
VIDEOS = SHARED_DATA / "video"
OPENPOSE_SEQ = OPENPOSE_POSE2SIM
FOOT_IN_WINDOW = [CONTACT_KEYPOINTS.index(n) for n in FOOT_POINT_JOINTS]   # l toe, l heel, r toe, r heel
MARGIN = (14, 7)
FIG4_T = (3, 5, 7, 9, 11, 15)


def average_precision(y_true: np.ndarray, score: np.ndarray) -> float:
    """AP as the sum over recall steps of precision (sklearn's definition), ties grouped."""
    y = np.asarray(y_true, bool).ravel()
    s = np.asarray(score, np.float64).ravel()
    n_pos = int(y.sum())
    if n_pos == 0:
        return float("nan")
    order = np.argsort(-s, kind="stable")
    s, y = s[order], y[order]
    tp = np.cumsum(y)
    fp = np.cumsum(~y)
    last = np.r_[np.flatnonzero(np.diff(s)), len(s) - 1]          # end of each tie group
    tp, fp = tp[last], fp[last]
    prec = tp / (tp + fp)
    rec = tp / n_pos
    return float(np.sum(np.diff(np.r_[0.0, rec]) * prec))


def eval_rows(s) -> np.ndarray:
    """Labelled rows every method is scored on (see the module docstring)."""
    ok = (s.pos >= MARGIN[0]) & (s.pos < s.length[s.take] - MARGIN[1])
    return np.flatnonzero(ok)


def ap_table(y: np.ndarray, score: np.ndarray, vis: np.ndarray) -> np.ndarray:
    """(N, 4) labels, scores, visibility -> (5,) AP per point and mAP."""
    ap = [average_precision(y[vis[:, j], j], score[vis[:, j], j]) for j in range(4)]
    return np.array(ap + [np.nanmean(ap)])


# ---- the heuristic ------------------------------------------------------------------------
def heuristic_speed(s, rows: np.ndarray, raw: bool = False) -> np.ndarray:
    """(N, 4) speed of each foot keypoint between frames row-1 and row, in leg lengths per
    second (the window normalisation of planted.nodes.contacts over the last 7 frames); a keypoint
    missing in either frame gets 1e6 (no contact)."""
    from planted.kinematics.contact_input import window_features
    from . import synth
    T = 7
    out = np.empty((len(rows), 4))
    for i in range(0, len(rows), 20000):
        r = rows[i:i + 20000]
        x, _, _ = synth.batch(s, r - (T - 1), T, T - 1, True, raw)
        a, b = x[:, -1, FOOT_IN_WINDOW], x[:, -2, FOOT_IN_WINDOW]
        v = np.linalg.norm(a[..., :2] - b[..., :2], axis=-1) * s.fps[s.take[r]][:, None]
        out[i:i + 20000] = np.where((a[..., 2] > 0) & (b[..., 2] > 0), v, 1e6)
    return out


def tune_threshold(speed: np.ndarray, y: np.ndarray) -> float:
    """Speed threshold with the best F1 over all four points (train split)."""
    best, thr = -1.0, 1.0
    for t in np.geomspace(0.05, 10, 80):
        pred = speed < t
        tp = (pred & y).sum()
        f1 = 2 * tp / max(pred.sum() + y.sum(), 1)
        if f1 > best:
            best, thr = f1, float(t)
    return thr


# ---- ONNX models --------------------------------------------------------------------------
def model_info(path: Path) -> dict:
    """The training settings stored in the ONNX metadata (read with onnxruntime: no onnx needed)."""
    from planted.nodes.contacts import open_session
    meta = dict(open_session(path).get_modelmeta().custom_metadata_map)
    for k in ("window_frames", "label_offset", "lookahead_frames"):
        meta[k] = int(meta[k])
    meta["cleanup"] = meta.get("cleanup", "true") == "true"
    return meta


def model_scores(path: Path, s, rows: np.ndarray, raw: bool | None = None, bs: int = 4096) -> np.ndarray:
    from planted.nodes.contacts import open_session
    from . import synth
    info = model_info(path)
    sess = open_session(path, threads=1)
    T, off = info["window_frames"], info["label_offset"]
    conf = info["channels"] == "xy+conf"
    raw = (not info["cleanup"]) if raw is None else raw
    out = np.empty((len(rows), 4), np.float32)
    for i in range(0, len(rows), bs):
        x, _, _ = synth.batch(s, rows[i:i + bs] - off, T, off, conf, raw)
        out[i:i + bs] = sess.run(None, {"keypoints": x})[0]
    return out


def find_model(name: str) -> Path | None:
    for d in (REPO / "models", EXTRA):
        p = d / f"{name}.onnx"
        if p.exists():
            return p
    return None


def novel_group(key: str) -> str:
    """Novel-split group of a take from its clip key (b<N>_<content>_<style>_<take>)."""
    parts = key.split("_")
    if parts[0] == "ri" or len(parts) < 4:
        return "other"
    return "walk-back (any style)" if parts[1] == "walk-back" else f"style {parts[2]} (other content)"


def novel_breakdown(s, rows: np.ndarray, scored: dict) -> list[str]:
    """AP per foot point on the novel split, by group (walk-back content vs the held-out styles)."""
    groups = np.array([novel_group(str(k)) for k in s.keys])[s.take[rows]]
    y, vis = s.contacts[rows], s.foot_visible[rows]
    out = ["", "#### Novel split by content (frames scored per group in brackets)", "",
           "| method | group | LT | LH | RT | RH | mAP |", "|---|---|---|---|---|---|---|"]
    for name, sc in scored.items():
        if "confidence" in name:            # the C = 3 ablation: Table 1 is enough
            continue
        for g in sorted(set(groups)):
            m = groups == g
            ap = ap_table(y[m], sc["novel"][m], vis[m])
            out.append(f"| {name} | {g} ({int(m.sum())}) | " + " | ".join(f"{x:.3f}" for x in ap) + " |")
    return out


# ---- real OpenPose sequence: flicker --------------------------------------------------------
def load_pose2sim(folder: Path = OPENPOSE_SEQ):
    """(F, 25, 3) BODY_25 keypoints of the participant (the person with the largest, most
    confident lower body in frame 0, then the nearest to the previous choice), t_ns at 60 fps."""
    from planted.stream.layout import to_body25
    files = sorted(folder.glob("*.json"))
    seq, prev = [], None
    for f in files:
        people = json.loads(f.read_text()).get("people", [])
        cands = [to_body25(np.array(p["pose_keypoints_2d"], np.float32).reshape(-1, 3), "BODY_25B") for p in people]
        if not cands:
            seq.append(np.zeros((25, 3), np.float32))
            continue
        def mid(k):
            ok = k[:, 2] > 0
            return k[ok, :2].mean(0) if ok.any() else np.zeros(2)
        if prev is None:
            pick = max(cands, key=lambda k: np.ptp(k[k[:, 2] > 0, 1]) * k[:, 2].mean() if (k[:, 2] > 0).sum() > 2 else 0)
        else:
            pick = min(cands, key=lambda k: np.linalg.norm(mid(k) - prev))
        prev = mid(pick)
        seq.append(pick)
    kp = np.stack(seq)
    return kp, np.round(np.arange(len(kp)) * 1e9 / 60).astype(np.int64)


def video_keypoints(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """BlazePose (the camera front-end, nodes/camera.py VideoSource) on a video file:
    (F, 25, 3) BODY_25 keypoints and t_ns. Cached in data-cache/video_kp/."""
    cache = REPO / "data-cache" / "video_kp" / f"{path.stem}.npz"
    if cache.exists():
        z = np.load(cache)
        return z["kp"], z["t_ns"]
    from planted.nodes.camera import VideoSource
    src = VideoSource(str(path), fast=True)
    src.setup()
    kp, t = [], []
    for f in src.frames():
        kp.append(f["keypoints2d"])
        t.append(f.t_ns)
    kp, t = np.stack(kp).astype(np.float32), np.array(t, np.int64)
    cache.parent.mkdir(parents=True, exist_ok=True)
    np.savez(cache, kp=kp, t_ns=t)
    return kp, t


def flicker_seq(kp: np.ndarray, t_ns: np.ndarray, threshold: float) -> dict:
    """Contact-state changes per second over a real sequence: ours (causal node with its
    hysteresis and frame-rate stride) vs the heuristic at its tuned threshold, after the
    same clean-up. kp: (F, 25, 3) BODY_25; t_ns: (F,)."""
    from planted.nodes.cleanup import clean_sequence
    from planted.kinematics.contact_input import window_features
    from planted.nodes.contacts import ContactNode
    from planted.stream.messages import Frame
    clean = clean_sequence(kp, t_ns)
    node = ContactNode(variant="causal")
    node.setup()
    states, probs = [], []
    for i, k in enumerate(clean):
        out = node.process(Frame(frame=i, t_ns=int(t_ns[i]), arrays={"keypoints2d": k}))[0]
        states.append(out["contact_state"])
        probs.append(out["contacts"])
    states, probs = np.array(states), np.array(probs)
    pairs = np.stack([clean[np.maximum(np.arange(len(clean)) - 1, 0)], clean], 1)       # (F, 2, 25, 3)
    feats = window_features(pairs, True)
    a, b = feats[:, -1, FOOT_IN_WINDOW], feats[:, -2, FOOT_IN_WINDOW]
    fps = 1e9 / np.median(np.diff(t_ns))
    v = np.where((a[..., 2] > 0) & (b[..., 2] > 0), np.linalg.norm(a[..., :2] - b[..., :2], axis=-1) * fps, np.inf)
    heur = v < threshold
    dur = (t_ns[-1] - t_ns[0]) / 1e9 + 1 / fps
    feet = (clean[:, FOOT_POINT_INDEX, 2] > 0).mean()

    def rate(st):
        return float(np.abs(np.diff(st.astype(int), axis=0)).sum() / dur)
    return {"frames": len(kp), "seconds": dur, "fps": fps, "ours": rate(states), "ours_no_hysteresis": rate(probs > 0.5),
            "heuristic": rate(heur), "ours_contact_frac": float(states.mean()),
            "heuristic_contact_frac": float(heur.mean()), "feet_present": float(feet)}


def flicker_table(threshold: float, videos: bool) -> list[str]:
    if find_model("contact_causal") is None:
        return []
    seqs = []
    if OPENPOSE_SEQ.is_dir():
        seqs.append(("pose2sim balancing (OpenPose BODY_25B JSON)", *load_pose2sim()))
    if videos:
        for name in ("pose2sim_balancing_cam01", "hybrik_taiji", "sports2d_demo"):
            p = VIDEOS / f"{name}.mp4"
            if p.exists():
                seqs.append((f"{name}.mp4 (BlazePose full)", *video_keypoints(p)))
    if not seqs:
        return []
    out = ["", "### Contact-state changes per second on real sequences (4 foot points summed; lower is steadier)", "",
           "| sequence | frames | fps | feet detected | TCN causal + hysteresis | TCN, p > 0.5 | velocity heuristic | contact frac. ours / heuristic |",
           "|---|---|---|---|---|---|---|---|"]
    for name, kp, t in seqs:
        r = flicker_seq(kp, t, threshold)
        out.append(f"| {name} | {r['frames']} | {r['fps']:.0f} | {r['feet_present']:.2f} | {r['ours']:.1f} | "
                   f"{r['ours_no_hysteresis']:.1f} | {r['heuristic']:.1f} | {r['ours_contact_frac']:.2f} / {r['heuristic_contact_frac']:.2f} |")
    return out


# ---- the command --------------------------------------------------------------------------
def configure(parser) -> None:
    parser.add_argument("--quick", action="store_true", help="a few clips per split (seconds; for CI)")
    parser.add_argument("--no-fig4", action="store_true", help="skip the window-size sweep")
    parser.add_argument("--videos", action="store_true",
                        help="also run BlazePose on ../shared/data/video for the flicker table (cached)")
    parser.add_argument("--extra", nargs="*", default=[], metavar="ONNX",
                        help="also score these model files in Table 1 and the novel breakdown")
    parser.add_argument("--write", type=Path, default=None, help="also write the tables to this markdown file")
    parser.add_argument("--by-type", action="store_true",
                        help="instead: AP, recall, precision, F1 of ContactNode per motion type on the takes "
                             "of `planted eval recon --per-type` (offline/contact_types.py)")
    parser.add_argument("--splits", default="novel,test", help="--by-type: splits")
    parser.add_argument("--per-type", type=int, default=3, help="--by-type: takes per motion type")
    parser.add_argument("--max-frames", type=int, default=200, help="--by-type: frames per take at most")


def _fmt(name: str, test: np.ndarray, novel: np.ndarray) -> str:
    f = lambda a: " | ".join(f"{x:.3f}" for x in a)   # noqa: E731
    return f"| {name} | {f(test)} | {f(novel)} |"


def run(args) -> int:
    if getattr(args, "by_type", False):
        from . import contact_types
        return contact_types.run(args)
    from . import synth
    t0 = time.time()
    quick = bool(getattr(args, "quick", False))
    sets = {n: synth.standard_set(n, quick) for n in ("train", "test", "novel")}
    rows = {n: eval_rows(s) for n, s in sets.items()}
    lab = {n: (s.contacts[rows[n]], s.foot_visible[rows[n]]) for n, s in sets.items()}
    lines = [f"Contact AP ({'quick: a few clips per split' if quick else 'full splits'}; frames scored: "
             f"test {len(rows['test'])}, novel {len(rows['novel'])}; per point LT LH RT RH, then mAP)", ""]
    head = "| method | test LT | LH | RT | RH | mAP | novel LT | LH | RT | RH | mAP |\n|---|" + "---|" * 10
    results = {}

    scored = {}

    def score(name, fn):
        scored[name] = {n: fn(n) for n in ("test", "novel")}
        results[name] = {n: ap_table(lab[n][0], scored[name][n], lab[n][1]) for n in ("test", "novel")}
        return _fmt(name, results[name]["test"], results[name]["novel"])

    # Heuristic, threshold tuned on train (cleaned and raw).
    thr = {}
    for raw in (False, True):
        tr = sets["train"]
        r = rows["train"]
        sp = heuristic_speed(tr, r, raw)
        thr[raw] = tune_threshold(sp, tr.contacts[r] & tr.foot_visible[r])
    heur = {n: -heuristic_speed(sets[n], rows[n]) for n in ("test", "novel")}    # Tables 1 and 2
    t1 = ["### Table 1: contact AP", "", head, score("velocity heuristic", heur.get)]
    for name, label in (("contact_causal", "TCN causal (T=7)"), ("contact_centred", "TCN centred (T=7)"),
                        ("causal_conf", "TCN causal + confidence input")):
        p = find_model(name)
        if p is not None:
            t1.append(score(label, lambda n, p=p: model_scores(p, sets[n], rows[n])))
    for path in getattr(args, "extra", None) or []:
        t1.append(score(f"`{path}`", lambda n, p=Path(path): model_scores(p, sets[n], rows[n])))
    t1 += ["", f"Heuristic threshold (tuned for F1 on train): {thr[False]:.3f} leg lengths/s "
               f"(without clean-up: {thr[True]:.3f})."]
    t1 += novel_breakdown(sets["novel"], rows["novel"], scored)
    t2 = ["", "### Table 2: with and without clean-up", "", head,
          score("heuristic, clean-up", heur.get),
          score("heuristic, no clean-up", lambda n: -heuristic_speed(sets[n], rows[n], raw=True))]
    pc, pr = find_model("contact_causal"), find_model("causal_raw")
    if pc is not None:
        t2.append(score("TCN causal, clean-up (trained and tested with)", lambda n: model_scores(pc, sets[n], rows[n])))
        t2.append(score("TCN causal trained with clean-up, tested without", lambda n: model_scores(pc, sets[n], rows[n], raw=True)))
    if pr is not None:
        t2.append(score("TCN causal, no clean-up (trained and tested without)", lambda n: model_scores(pr, sets[n], rows[n])))
    out = lines + t1 + t2
    if not getattr(args, "no_fig4", False):
        f4 = ["", "### Figure 4: mAP against window size T (causal; each model data-cache/models/causal_T<T>.onnx)", "",
              "| T | test mAP | novel mAP |", "|---|---|---|"]
        for T in FIG4_T:
            # same budget for every T: causal_T7 if it was trained like the others
            p = find_model(f"causal_T{T}") or (find_model("contact_causal") if T == 7 else None)
            if p is None:
                f4.append(f"| {T} | (model missing) | |")
                continue
            r = {n: ap_table(lab[n][0], model_scores(p, sets[n], rows[n]), lab[n][1])[-1] for n in ("test", "novel")}
            f4.append(f"| {T} | {r['test']:.3f} | {r['novel']:.3f} |")
        out += f4
    if not quick:
        out += flicker_table(thr[False], bool(getattr(args, "videos", False)))
    out += ["", f"({time.time() - t0:.0f} s)"]
    text = "\n".join(out)
    print(text)
    if getattr(args, "write", None):
        Path(args.write).write_text(text + "\n")
    return 0
