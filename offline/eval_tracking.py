"""`planted eval tracking`: does the performer stay the same person? (docs/pose.md, issue 12)

Runs BlazePose over a video twice in the same command: `before` (the region follows whatever
the landmark model or the best-scoring detection gives, as before tracking) and `after` (the
performer's track, nodes/pose.py), then the standard clean-up -> contacts -> reconstruction
chain on each. Per run it prints:

  frames with the performer, lost frames, declared performer changes (a new track id);
  silent switches: jumps of the 2D hip above 0.5 body sizes (no person moves that fast:
    0.5 x 1.7 m in 1/30 s is 25 m/s) or of the 3D root above 1 m, within one track id,
    between a frame and the last one with the performer at most 3 frames before;
  the largest one-frame jump of the 2D hip (px and body sizes), of BlazePose's 3D root
    (keypoints3d MidHip, m) and of the reconstruction's root (joints MidHip, m), between
    consecutive frames that both have the performer and the same track id.
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import cv2
import numpy as np

from planted.nodes import tracking
from planted.stream.layout import INDEX
from planted.stream.messages import Camera, Frame
from planted.stream.paths import SHARED_DATA

FPS = 30
VIDEO = SHARED_DATA / "video" / "sports2d_demo.mp4"
HIP = INDEX["MidHip"]
SWITCH_SIZES = 0.5


# -- synthetic people (also the tests' fixtures) -------------------------------------------
# A standing person, BODY_25, in units of body height: x right of the hips, y up from the feet.
_SHAPE = {"Nose": (0, .93), "Neck": (0, .82), "RShoulder": (-.12, .81), "RElbow": (-.15, .64),
          "RWrist": (-.16, .48), "LShoulder": (.12, .81), "LElbow": (.15, .64), "LWrist": (.16, .48),
          "MidHip": (0, .53), "RHip": (-.06, .53), "RKnee": (-.06, .29), "RAnkle": (-.06, .05),
          "LHip": (.06, .53), "LKnee": (.06, .29), "LAnkle": (.06, .05), "REye": (-.02, .95),
          "LEye": (.02, .95), "REar": (-.05, .94), "LEar": (.05, .94), "LBigToe": (.09, 0),
          "LSmallToe": (.11, 0), "LHeel": (.05, .01), "RBigToe": (-.09, 0), "RSmallToe": (-.11, 0),
          "RHeel": (-.05, .01)}


def person(x_px: float, height_px: float, feet_y_px: float = 900.0, rng=None) -> np.ndarray:
    """(25, 3) keypoints of a standing person whose hips are at x_px."""
    kp = np.zeros((25, 3), np.float32)
    for name, (u, v) in _SHAPE.items():
        kp[INDEX[name]] = (x_px + u * height_px, feet_y_px - v * height_px, 0.9)
    if rng is not None:
        kp[:, :2] += rng.normal(0, 0.005 * height_px, (25, 2))       # detector noise
    return kp


def crossing(rng, occlude=(45, 75), frames=150) -> list[list[np.ndarray]]:
    """A (the performer, 400 px tall) walks right across the take; B (480 px, nearer the
    camera, a passer-by) walks left from frame 20 until it leaves the image, passing in front
    of A at frame 60; A is hidden behind B for `occlude` (1 s)."""
    out = []
    for f in range(frames):
        a = person(300 + 10 * f, 400, 880, rng)
        b = person(1900 - 25 * (f - 20), 480, 950, rng)
        people = [] if occlude[0] <= f < occlude[1] else [a]
        if f >= 20 and hips_x(b) > 0:
            people.append(b)
        rng.shuffle(people)                                           # detection order means nothing
        out.append(people)
    return out


def write_openpose(folder, seq) -> None:
    """seq[f] = the frame's people, (25, 3) BODY_25 each -> an OpenPose JSON folder (version 1.3)."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    for f, people in enumerate(seq):
        doc = {"version": 1.3, "people": [{"person_id": [-1], "pose_keypoints_2d": p.ravel().tolist()}
                                          for p in people]}
        (folder / f"take_{f:06d}_keypoints.json").write_text(json.dumps(doc))

def hips_x(kp):
    return kp[INDEX["MidHip"], 0]


def _crossings(seeds: int):
    """(name, occluded frames, one crossing per noise draw) with and without the occlusion."""
    for name, occ in (("crossing", (0, 0)), ("crossing + 1 s occlusion", (45, 75))):
        yield name, occ, [crossing(np.random.default_rng(seed), occlude=occ) for seed in range(seeds)]


def _tracker() -> tracking.Tracker:
    return tracking.Tracker(FPS, image_wh=(1920, 1080))


def synthetic(seeds: int = 20) -> dict:
    """The crossing (with and without a 1 s occlusion) over `seeds` noise draws, live tracker:
    identity switches (a frame on B) and the share of A's visible frames given as A."""
    out = {}
    for name, occ, seqs in _crossings(seeds):
        switches = right = visible = 0
        for seq in seqs:
            perf = tracking.Performer(_tracker())
            for f, people in enumerate(seq):
                k, _, _ = perf.step(people)
                on_a = k is not None and abs(hips_x(people[k]) - (300 + 10 * f)) < 10
                switches += k is not None and not on_a
                a_there = not occ[0] <= f < occ[1]
                visible += a_there
                right += a_there and on_a
        out[name] = {"switches": int(switches), "right_share": float(right / visible)}
    return out


def synthetic_people(seeds: int = 20) -> dict:
    """The same crossings with --people 2 (tracking.Crowd, live): both captured; an identity
    switch is a track that is given as A in one frame and as B in another (frames where the
    two hips are within 30 px are either); and the share of frames each visible person is
    captured in."""
    out = {}
    for name, _, seqs in _crossings(seeds):
        name += ", --people 2"
        switches = got = visible = 0
        for seq in seqs:
            crowd = tracking.Crowd(_tracker(), 2)
            who: dict[int, set] = {}
            for f, people in enumerate(seq):
                xa, xb = 300 + 10 * f, 1900 - 25 * (f - 20)
                visible += len(people)
                for _, track, k, _ in crowd.step(people):
                    if k is None:
                        continue
                    got += 1
                    x = hips_x(people[k])
                    if abs(xa - xb) >= 30:
                        who.setdefault(track, set()).add("A" if abs(x - xa) < abs(x - xb) else "B")
            switches += sum(len(v) - 1 for v in who.values())
        out[name] = {"switches": int(switches), "right_share": float(got / visible)}
    return out


def camera_crossing(frames: int = 60, scale: float = 0.6) -> dict:
    """Real images through the camera front-end with --people 2 (nodes/pose_people.py): the
    tai chi performer (a 640x720 crop of the take, scaled by `scale`) twice on a grey 1280x720
    frame; A walks left to right, B (mirrored, lower: nearer) right to left in front of A,
    covering A for about a third of the take. An identity switch is a track given as A in one
    frame and as B in another (while their centres are 60 px apart or more); also the frames A
    is captured in, of those A is not covered by B (centres at least 0.8 crop widths apart)."""
    from planted.nodes.pose import BlazePose
    from planted.nodes.pose_people import MultiPose
    from planted.stream.paths import TAIJI_VIDEO
    cap = cv2.VideoCapture(str(TAIJI_VIDEO))
    mp = MultiPose(BlazePose("full"), 2)
    cw, ch = int(640 * scale), int(720 * scale)
    cam = Camera.from_fov(1280, 720, 60.0)
    who: dict[int, set] = {}
    states: dict[int, list] = {}
    a_free = a_got = 0
    for f in range(frames):
        ok, img = cap.read()
        if not ok:
            break
        crop = cv2.resize(img[:, 320:960], (cw, ch), interpolation=cv2.INTER_AREA)
        canvas = np.full((720, 1280, 3), 40, np.uint8)
        xa = int(100 + (1280 - cw - 200) * f / (frames - 1))
        xb = int(1280 - cw - 100 - (1280 - cw - 200) * f / (frames - 1))
        canvas[720 - ch - 60:720 - 60, xa:xa + cw] = crop
        canvas[720 - ch:, xb:xb + cw] = cv2.flip(crop, 1)
        ca, cb = xa + cw / 2, xb + cw / 2
        free = abs(ca - cb) >= 0.8 * cw
        a_free += free
        for _, track, r, state in mp(canvas, cam)[0]:
            states.setdefault(track, []).append(state)
            if r is None:
                continue
            x = r.keypoints2d[HIP, 0] if r.keypoints2d[HIP, 2] > 0 else tracking.root_px(r.keypoints2d)[0]
            name = "A" if abs(x - ca) < abs(x - cb) else "B"
            a_got += free and name == "A"
            if abs(ca - cb) >= 60:
                who.setdefault(track, set()).add(name)
    cap.release()
    return {"switches": sum(len(v) - 1 for v in who.values()), "tracks": len(states),
            "a_share": a_got / max(a_free, 1),
            "a_states": {s: sum(st.count(s) for t, st in states.items() if who.get(t) == {"A"})
                         for s in ("new", "tracked", "lost", "reacquired")},
            "stats": dict(mp.stats)}


def run_people(path, n: int, max_frames: int | None = None) -> dict:
    """The standard graph with --people n on the video (direct mode, lossless, a JSON-lines
    sink) -> per track: frames captured, lost, largest 2D hip jump (body sizes) and largest
    reconstructed root jump (m) between frames at most 3 apart."""
    import json
    import tempfile
    from planted.stream import graphs
    from planted.stream.runner import run_graph
    with tempfile.TemporaryDirectory() as tmp:
        params = {"source": {"max_frames": max_frames}} if max_frames else {}
        g = graphs.standard_graph(f"video:{path}", [f"jsonl:{tmp}/f.jsonl"], params, people=n)
        t0 = time.perf_counter()
        run_graph(g, "direct", True)
        wall_s = time.perf_counter() - t0
        lines = [json.loads(x) for x in open(f"{tmp}/f.jsonl").read().splitlines()[1:]]
    per: dict[int, dict] = {}
    for x in lines:
        m = x.get("meta", {})
        if "track" not in m:
            continue
        p = per.setdefault(m["track"], {"slot": m.get("slot"), "frames": [], "lost": 0, "hip": {}, "root": {}})
        p["frames"].append(x["frame"])
        p["lost"] += m.get("tracking") == "lost"
        kp = np.array(x["keypoints2d"], float)
        if kp[HIP, 2] > 0:
            p["hip"][x["frame"]] = (kp[HIP, :2], tracking.size_px(kp) if tracking.box(kp) is not None else np.nan)
        if x.get("joints") and m.get("recon", {}).get("person", True):
            p["root"][x["frame"]] = np.array(x["joints"]["MidHip"])
    out = {}
    for t, p in sorted(per.items()):
        def steps(d):
            fr = sorted(d)
            return [(a, b) for a, b in zip(fr, fr[1:]) if b - a <= 3]
        hip = [np.hypot(*(p["hip"][b][0] - p["hip"][a][0])) / p["hip"][a][1] for a, b in steps(p["hip"])]
        root = [float(np.linalg.norm(p["root"][b] - p["root"][a])) for a, b in steps(p["root"])]
        out[t] = {"slot": p["slot"], "first": min(p["frames"]), "last": max(p["frames"]),
                  "captured": len(p["frames"]) - p["lost"], "lost": p["lost"],
                  "hip2d_sizes": float(np.nanmax(hip)) if hip else 0.0,
                  "recon_root_m": max(root) if root else 0.0}
    return {"tracks": out, "frames": len({x["frame"] for x in lines}), "fps": len({x["frame"] for x in lines}) / wall_s}


def run_pose(path, gate: bool, max_frames: int | None = None) -> dict:
    """BlazePose over the video -> per frame kp2d (F, 25, 3), kp3d (F, 25, 3), track (F,), state."""
    from planted.nodes.pose import BlazePose
    cap = cv2.VideoCapture(str(path))
    fps = float(cap.get(cv2.CAP_PROP_FPS) or 30.0)
    pose = BlazePose("full", fps=fps)
    pose.gate = gate
    kp2, kp3, track, state, ms = [], [], [], [], []
    cam = None
    while max_frames is None or len(kp2) < max_frames:
        ok, img = cap.read()
        if not ok:
            break
        cam = cam or Camera.from_fov(img.shape[1], img.shape[0], 60.0)
        t0 = time.perf_counter()
        r = pose(img, cam)
        ms.append((time.perf_counter() - t0) * 1e3)
        kp2.append(r.keypoints2d), kp3.append(r.keypoints3d), track.append(r.track), state.append(r.tracking)
    cap.release()
    return {"kp2d": np.array(kp2), "kp3d": np.array(kp3), "track": np.array(track), "state": state,
            "fps": fps, "camera": cam, "ms": np.array(ms), "stats": dict(pose.stats)}


def run_recon(run: dict) -> np.ndarray:
    """The standard chain (clean-up, causal contacts, reconstruction) -> root (F, 3) m, NaN where
    a frame came out without joints."""
    from planted.nodes.cleanup import CleanupNode
    from planted.nodes.contacts import ContactNode
    from planted.nodes.recon import ReconNode
    F = len(run["kp2d"])
    clean, cont, rec = CleanupNode(), ContactNode(), ReconNode()
    cont.setup()
    root = np.full((F, 3), np.nan)

    def keep(frames):
        for g in frames:
            if "joints" in g.arrays and g.meta.get("recon", {}).get("person", True):
                root[g.frame] = g["joints"][list(g.meta.get("joint_names", [])).index("MidHip")]

    def down(frames):
        for g in frames:
            for h in cont.process(g):
                keep(rec.process(h))

    for t in range(F):
        f = Frame(frame=t, t_ns=round(t * 1e9 / run["fps"]), source="eval:tracking", camera=run["camera"],
                  arrays={"keypoints2d": run["kp2d"][t].astype(np.float32),
                          "keypoints3d": run["kp3d"][t].astype(np.float32)},
                  meta={"tracking": run["state"][t], "track": int(run["track"][t])})
        down(clean.process(f))
    down(clean.flush())
    for h in cont.flush():
        keep(rec.process(h))
    keep(rec.flush())
    return root


def _pairs(have: np.ndarray, track: np.ndarray, max_gap: int = 3) -> tuple[np.ndarray, np.ndarray]:
    """(earlier, later) frame indices: each frame with the performer and the one before it that
    had them, at most max_gap frames back, with the same track id (a keypoint missing for a
    frame or two must not hide a switch)."""
    idx = np.flatnonzero(have)
    if len(idx) < 2:
        return np.zeros(0, int), np.zeros(0, int)
    a, b = idx[:-1], idx[1:]
    ok = (b - a <= max_gap) & (track[a] == track[b])
    return a[ok], b[ok]


def jumps(run: dict, root_recon: np.ndarray | None) -> dict:
    kp2, kp3, tr = run["kp2d"], run["kp3d"], run["track"]
    a, b = _pairs(kp2[:, HIP, 2] > 0, tr)
    sizes = np.array([tracking.size_px(k) if tracking.box(k) is not None else np.nan for k in kp2])
    d2 = np.linalg.norm(kp2[b, HIP, :2] - kp2[a, HIP, :2], axis=1)
    d2s = d2 / sizes[a]
    a3, b3 = _pairs(kp3[:, HIP, 2] > 0, tr)
    d3 = np.linalg.norm(kp3[b3, HIP] - kp3[a3, HIP], axis=1)
    out = {"frames": len(kp2), "with_person": int((kp2[:, :, 2] > 0).any(1).sum()),
           "lost": sum(s == "lost" for s in run["state"]),
           "changes": max(0, sum(s == "new" for s in run["state"]) - 1),
           "switches": int((d2s > SWITCH_SIZES).sum() + ((d3 > 1.0) & ~np.isin(b3, b[d2s > SWITCH_SIZES])).sum()),
           "switch_frames": sorted(set(b[d2s > SWITCH_SIZES].tolist()) | set(b3[d3 > 1.0].tolist())),
           "hip2d_px": float(d2.max()) if len(d2) else 0.0, "hip2d_sizes": float(np.nanmax(d2s)) if len(d2) else 0.0,
           "root3d_m": float(d3.max()) if len(d3) else 0.0,
           "root3d_at": int(b3[np.argmax(d3)]) if len(d3) else -1,
           "pose_ms_p50": float(np.percentile(run["ms"], 50))}
    if root_recon is not None:
        fin = np.isfinite(root_recon).all(1)
        ar, br = _pairs(fin, tr)
        dr = np.linalg.norm(root_recon[br] - root_recon[ar], axis=1)
        out["recon_root_m"] = float(dr.max()) if len(dr) else 0.0
        out["recon_root_at"] = int(br[np.argmax(dr)]) if len(dr) else -1
    return out


def evaluate(path=VIDEO, max_frames: int | None = None, recon: bool = True, log=print,
             people: int = 2) -> dict:
    res = {"synthetic": {**synthetic(), **(synthetic_people() if people > 1 else {})}}
    log(f"synthetic (20 seeds): {res['synthetic']}")
    if people > 1:
        res["camera_crossing"] = camera_crossing()
        log(f"camera crossing, --people 2: {res['camera_crossing']}")
        res["people"] = run_people(path, people, max_frames)
        log(f"--people {people}: {res['people']}")
    for name, gate in (("before", False), ("after", True)):
        run = run_pose(path, gate, max_frames)
        res[name] = jumps(run, run_recon(run) if recon else None)
        log(f"{name}: {res[name]}")
    return res


def table(res: dict) -> str:
    rows = [("frames with the performer", "with_person", "{}"), ("lost frames (said so)", "lost", "{}"),
            ("declared performer changes (new track id)", "changes", "{}"),
            (f"silent switches (2D hip > {SWITCH_SIZES} body sizes or 3D root > 1 m, same id)", "switches", "{}"),
            ("largest 2D hip jump, px", "hip2d_px", "{:.0f}"), ("largest 2D hip jump, body sizes", "hip2d_sizes", "{:.2f}"),
            ("largest 3D root jump (keypoints3d), m", "root3d_m", "{:.2f}"),
            ("largest reconstructed root jump, same track, m", "recon_root_m", "{:.2f}"),
            ("pose p50, ms/frame", "pose_ms_p50", "{:.1f}")]
    lines = ["| measure | before | after |", "|---|---|---|"]
    for label, key, fmt in rows:
        if key in res["before"]:
            lines.append(f"| {label} | {fmt.format(res['before'][key])} | {fmt.format(res['after'][key])} |")
    lines += ["", "| synthetic, 20 seeds | identity switches (frames on B) | frames on A / A visible |", "|---|---|---|"]
    lines += [f"| {k} | {v['switches']} | {v['right_share']:.3f} |" for k, v in res["synthetic"].items()]
    if "camera_crossing" in res:
        cc = res["camera_crossing"]
        lines += [f"| camera crossing (real images, 60 frames), --people 2 | {cc['switches']} | "
                  f"{cc['a_share']:.3f} (A uncovered) |"]
    if "people" in res:
        pr = res["people"]
        lines += ["", f"--people: {pr['frames']} frames, {pr['fps']:.1f} frames/s end to end (direct mode, one core)", "",
                  "| track | slot | frames | captured | lost | largest 2D hip jump, body sizes | largest reconstructed root jump, m |",
                  "|---|---|---|---|---|---|---|"]
        lines += [f"| {t} | {v['slot']} | {v['first']}-{v['last']} | {v['captured']} | {v['lost']} | "
                  f"{v['hip2d_sizes']:.2f} | {v['recon_root_m']:.2f} |" for t, v in pr["tracks"].items()]
    return "\n".join(lines)


def configure(p: argparse.ArgumentParser) -> None:
    p.add_argument("--video", default=str(VIDEO), help="the video (default: the sports2d demo)")
    p.add_argument("--frames", type=int, default=None, help="only the first N frames")
    p.add_argument("--no-recon", action="store_true", help="pose only (skip the reconstruction chain)")
    p.add_argument("--people", type=int, default=2, help="also the crossings and the video with --people N "
                                                         "(default 2; 1 skips it)")


def run(args) -> int:
    res = evaluate(args.video, args.frames, not args.no_recon, people=args.people)
    print(table(res))
    return 0
