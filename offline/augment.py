"""Honest augmentation of training mocap for the contact model (train split only).

Every augmentation acts on the world-frame BODY_25 joints of one clip, before the virtual
camera, so the 2D keypoints, noise and clean-up are produced exactly as for real takes;
the contact labels are recomputed from the augmented foot points with the same rule
(`mocap.contact_labels`), so they stay the ground truth of the motion actually shown.

    reverse(b25_m)              time reversal: a forward walk becomes a backward walk
                                (height and speed per frame are unchanged, so are labels)
    mirror(b25_m)               world X negated and left/right joints swapped (labels swap sides)
    scale_bones(b25_m, c, rng)  per-take body size and limb proportions, planted feet kept planted
    resample(b25_m, fps, fps2)  another capture rate (linear interpolation in time)
    speed_up(b25_m, factor)     the same motion performed `factor` times faster (same frame rate)
    augmented_set(clips, n, seed) -> synth.SynthSet    n random augmented takes per clip (cached)
    fast_set(clips, n, seed) -> synth.SynthSet         n more per run/dash clip, sped up (cached)

Fast motion (`fast_set`): the train split holds 9 dash clips (778 frames, 1 % of the train
frames) and 123 runs; a dash's stance lasts 2-3 frames at 30 fps and its runner is small
in the image (the camera stands back to keep the long path in view). The fast set adds
takes of the run and (4x as many) dash clips only, each also sped up by U(1.0, 1.4) with probability
0.7 (a run played faster is a faster run: shorter stances, the same stride length), with
the other augmentations as above; labels are recomputed from the sped-up foot points.

Frame rate, as the live node sees it: a stream at f fps is cleaned at f fps, then the
contact node reads every `stride = round(f / 30)`-th frame (nodes/contacts.py). The set
does the same: each take is rendered at f ~ U(20, 60) fps (or the clip's own rate), detected
and cleaned at f, then subsampled by that stride with a random phase. The model thus sees
20-45 fps windows (45-60 fps streams arrive as 22.5-30 fps), the node's distribution.
"""
from __future__ import annotations

import hashlib

import numpy as np

from planted.stream.layout import BODY_25, FOOT_POINT_INDEX, INDEX
from . import mocap, synth
from .mocap import Clip, ClipData

AUG_VERSION = 1
# Left/right swap of BODY_25 (names starting with L <-> R); labels (lt, lh, rt, rh) -> (rt, rh, lt, lh).
MIRROR = np.array([INDEX[("R" + n[1:]) if n[0] == "L" else ("L" + n[1:]) if n[0] == "R" else n] for n in BODY_25])
MIRROR_FEET = np.array([2, 3, 0, 1])
# Kinematic tree (child, parent, segment) in BODY_25 names, parents before children.
# Both sides of a segment share one scale (people are nearly symmetric).
TREE = [("LHip", "MidHip", "pelvis"), ("RHip", "MidHip", "pelvis"),
        ("LKnee", "LHip", "thigh"), ("RKnee", "RHip", "thigh"),
        ("LAnkle", "LKnee", "shin"), ("RAnkle", "RKnee", "shin"),
        ("LHeel", "LAnkle", "foot"), ("LBigToe", "LAnkle", "foot"), ("LSmallToe", "LAnkle", "foot"),
        ("RHeel", "RAnkle", "foot"), ("RBigToe", "RAnkle", "foot"), ("RSmallToe", "RAnkle", "foot"),
        ("Neck", "MidHip", "torso"),
        ("LShoulder", "Neck", "shoulders"), ("RShoulder", "Neck", "shoulders"),
        ("LElbow", "LShoulder", "upper_arm"), ("RElbow", "RShoulder", "upper_arm"),
        ("LWrist", "LElbow", "forearm"), ("RWrist", "RElbow", "forearm"),
        ("Nose", "Neck", "head"), ("LEye", "Neck", "head"), ("REye", "Neck", "head"),
        ("LEar", "Neck", "head"), ("REar", "Neck", "head")]
SEGMENTS = sorted({s for _, _, s in TREE})
# Body size (stature ~ 1.5-1.9 m around the capture actors' ~1.7 m) and per-segment
# proportion ranges (segment length / stature varies by a few per cent between adults).
SIZE_RANGE = (0.88, 1.12)
SEGMENT_RANGE = (0.93, 1.07)
FPS_RANGE = (20.0, 60.0)
SPEED_RANGE = (1.0, 1.4)


def reverse(b25_m: np.ndarray) -> np.ndarray:
    """(F, 25, 3) -> the same take played backwards (timestamps are rebuilt increasing)."""
    return b25_m[::-1].copy()


def mirror(b25_m: np.ndarray) -> np.ndarray:
    """(F, 25, 3) -> its mirror image in the world X = 0 plane, left and right joints swapped."""
    out = b25_m[:, MIRROR].copy()
    out[..., 0] *= -1
    return out


def scale_bones(b25_m: np.ndarray, contacts: np.ndarray, rng: np.random.Generator,
                size: float | None = None, seg: dict | None = None) -> np.ndarray:
    """(F, 25, 3) with contacts (F, 4) -> a differently proportioned person doing the same motion.

    The world (root path, heights) scales by `size`; each segment's vector is scaled by
    size * seg[segment], rebuilt down the tree from MidHip. A per-frame translation then puts
    the foot points that are in contact back where the scaled original had them (the mean
    over the contact points; interpolated over frames without contact), so planted feet stay
    planted instead of sliding with the changed leg geometry.
    """
    size = float(rng.uniform(*SIZE_RANGE)) if size is None else size
    seg = seg or {s: float(rng.uniform(*SEGMENT_RANGE)) for s in SEGMENTS}
    ref = b25_m.astype(np.float64) * size
    out = ref.copy()
    for child, parent, s in TREE:
        c, p = INDEX[child], INDEX[parent]
        out[:, c] = out[:, p] + seg[s] * (ref[:, c] - ref[:, p])
    feet_ref, feet_new = ref[:, FOOT_POINT_INDEX], out[:, FOOT_POINT_INDEX]
    w = contacts.astype(np.float64)                                          # (F, 4)
    n = w.sum(1)
    has = n > 0
    if has.any():
        d = ((feet_ref - feet_new) * w[..., None]).sum(1) / np.maximum(n, 1)[:, None]   # (F, 3)
        t = np.arange(len(out))
        d = np.stack([np.interp(t, t[has], d[has, k]) for k in range(3)], -1)
    else:                                   # never in contact (a jump): keep the lowest point's height
        d = np.zeros((len(out), 3))
        d[:, 1] = feet_ref[..., 1].min(1) - feet_new[..., 1].min(1)
    return (out + d[:, None]).astype(np.float32)


def resample(b25_m: np.ndarray, fps: float, new_fps: float) -> np.ndarray:
    """(F, 25, 3) at fps -> (F2, 25, 3) at new_fps over the same duration (linear in time)."""
    F = len(b25_m)
    u = np.arange(0.0, (F - 1) / fps + 1e-9, 1.0 / new_fps) * fps            # source frame index
    i0 = np.minimum(np.floor(u).astype(int), F - 2)
    w = (u - i0)[:, None, None]
    return ((1 - w) * b25_m[i0] + w * b25_m[i0 + 1]).astype(np.float32)


def speed_up(b25_m: np.ndarray, factor: float) -> np.ndarray:
    """(F, 25, 3) -> (F / factor, 25, 3): the motion `factor` times faster at the same frame rate."""
    return resample(b25_m, 1.0, 1.0 / factor)


def relabel(clip: Clip, b25_m: np.ndarray, fps: float) -> ClipData:
    """New ClipData: floor re-estimated and subtracted, labels recomputed (same rule as mocap)."""
    b25, feet, labels, _ = mocap.grounded(b25_m, fps)
    return ClipData(clip, fps, b25, feet, labels, 0.0)


def augment_clip(data: ClipData, rng: np.random.Generator, p_reverse=0.5, p_mirror=0.5, p_scale=0.8,
                 p_fps=0.7, p_speed=0.0) -> tuple[ClipData, int, dict]:
    """One random augmented version of a clip: (ClipData at the stream rate, stride, what was done)."""
    b25, fps, how = data.body25_m, data.fps, {}
    if rng.random() < p_scale:
        b25 = scale_bones(b25, data.contacts, rng)
        how["scale"] = True
    if rng.random() < p_reverse:
        b25 = reverse(b25)
        how["reverse"] = True
    if rng.random() < p_mirror:
        b25 = mirror(b25)
        how["mirror"] = True
    if p_speed and rng.random() < p_speed:
        f = float(rng.uniform(*SPEED_RANGE))
        b25 = speed_up(b25, f)
        how["speed"] = round(f, 2)
    if rng.random() < p_fps:
        new = float(rng.uniform(*FPS_RANGE))
        b25, fps = resample(b25, fps, new), new
        how["fps"] = round(new, 1)
    stride = int(np.clip(round(fps / 30.0), 1, 8))            # as ContactNode(stride="auto")
    return relabel(data.clip, b25, fps), stride, how


def fast_set(clips: list[Clip], per_clip: int, seed: int = 31, cache: bool = True,
             dash_factor: int = 4) -> synth.SynthSet:
    """per_clip more augmented takes of each run clip among `clips` and dash_factor x per_clip
    of each dash clip (9 dashes against 123 runs in the train split), sped up with probability
    0.7 (see the module docstring). Cached in data-cache/synth."""
    tag = f"|fast{SPEED_RANGE}"
    runs = [c for c in clips if c.content == "run"]
    dashes = [c for c in clips if c.content == "dash"]
    parts = [augmented_set(runs, per_clip, seed, cache, p_speed=0.7, tag_extra=tag)] if runs else []
    if dashes:
        parts.append(augmented_set(dashes, per_clip * dash_factor, seed, cache, p_speed=0.7, tag_extra=tag))
    return synth.concat(parts) if len(parts) > 1 else parts[0]


def augmented_set(clips: list[Clip], per_clip: int, seed: int = 21, cache: bool = True, lanes: int = 64,
                  p_speed: float = 0.0, tag_extra: str = "") -> synth.SynthSet:
    """per_clip augmented takes of each clip (seeded per clip and take), rendered, detected and
    cleaned at the stream rate, then subsampled by the node's stride. Cached in data-cache/synth."""
    noise = synth.NoiseParams()
    tag = "|".join(sorted(c.key for c in clips)) + f"|aug{per_clip}|{seed}|{noise}|{AUG_VERSION}|{synth.SYNTH_VERSION}|{mocap.CACHE_VERSION}" + tag_extra
    cp = synth.CACHE / f"aug_{hashlib.sha1(tag.encode()).hexdigest()[:16]}.npz"
    if cache and cp.exists():
        return synth.SynthSet.load(cp)
    takes, strides = [], []
    for c in clips:
        data = mocap.load_clip(c)
        for i in range(per_clip):
            h = int(hashlib.sha1(f"{c.key}|aug{i}|{seed}".encode()).hexdigest()[:12], 16)
            rng = np.random.default_rng(h)
            aug, stride, _ = augment_clip(data, rng, p_speed=p_speed)
            if len(aug.body25_m) < 16 * stride:
                continue
            takes.append(synth.make_take(aug, rng, noise))
            strides.append((stride, int(rng.integers(stride))))
    cleaned = synth.clean_takes([t.kp2d for t in takes], [t.t_ns for t in takes], lanes=lanes)
    sub = [slice(ph, None, st) for st, ph in strides]
    s = synth.SynthSet.from_takes([c[s] for c, s in zip(cleaned, sub)], [t.kp2d[s] for t, s in zip(takes, sub)],
                                  [t.contacts[s] for t, s in zip(takes, sub)],
                                  [t.visible[s][:, FOOT_POINT_INDEX] for t, s in zip(takes, sub)],
                                  [t.key for t in takes], [t.fps / st for t, (st, _) in zip(takes, strides)])
    if cache:
        s.save(cp)
    return s
