"""`bvh:FILE` sink: the reconstructed motion as a BVH file, written at the end of the stream.

Reads: joints (J, 3) world metres with meta["joint_names"] (kinematics/skeleton.NAMES: BODY_25
and the torso's Spine, Chest), and rotations (J, 4) local w,x,y,z in the kinematics/skeleton
convention when present (else they come from skeleton.ik(joints)). Frames with the 25 BODY_25
joints only (recordings made before the torso) get Spine and Chest on the straight
MidHip-Neck line (skeleton.complete_torso). Hierarchy: the tree of kinematics/skeleton (root
MidHip; MidHip -> Spine -> Chest -> Neck, shoulders on the Chest), each OFFSET =
skeleton.rest_offsets (T-pose, facing +Z, left = +X) of the bone lengths estimated as the
median over the clip; End Sites 5 cm past each leaf. Units centimetres, Y up.
Channels (kinematics/bvh.make_skeleton): the root has Xposition Yposition Zposition Zrotation
Xrotation Yrotation, every other joint Zrotation Xrotation Yrotation, intrinsic, degrees
(R = Rz Rx Ry). Frame Time = the median source-timestamp step (or 1/fps when given).

When bone lengths vary over the clip (the reconstruction refines them in its first
seconds), every joint also gets Xposition Yposition Zposition (its offset that frame, the
kinematics/bvh meaning), so the file still reproduces each frame; `bone_positions="never"` keeps
the plain layout.

Frames arrive in order. A frame with no `joints` (no person seen yet: the reconstruction has
nothing to show) is not bad input: it is counted in counters["no_pose"] and left out; a frame
whose joints do not include the BODY_25 set is rejected (counted, logged).

A BVH can only be written once the whole clip is known, so every frame taken goes at once
to a spool on disk, OUT.bvh.part (fixed-size binary records, see SPOOL; nothing is held in
memory during the run, ~1.5 KB a frame on disk), read back and removed when the BVH is
saved. A sink restarted by the supervisor (restart_count > 0) after a kill goes on with
the spool (dropping a half-written last record): OUT.bvh then holds the whole take. If the
crashed one had saved OUT.bvh already (its teardown ran), the restarted one writes the rest
to the next numbered file, OUT.1.bvh. Either way one log line. When the whole run was
killed (the parent too), `planted recover OUT.bvh.part` writes OUT.bvh from the spool.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from planted.kinematics import bvh, quat, skeleton as sk
from planted.stream.errors import ConfigError
from planted.stream.layout import BODY_25
from planted.stream.options import REQUIRED, RunOptions, option
from .base import FileSink

log = logging.getLogger("planted")
END_SITE_M = 0.05
# one frame in the spool: its index and t_ns, joints (J, 3) m and rotations (J, 4) (has_rot 0: none), little-endian
SPOOL = np.dtype([("frame", "<i8"), ("t_ns", "<i8"), ("joints", "<f8", (sk.J, 3)), ("rot", "<f8", (sk.J, 4)),
                  ("has_rot", "u1")])


def skeleton_arrays(frame):
    """(joints (J, 3) float64, rotations (J, 4) or None) in kinematics/skeleton order, picked
    by meta["joint_names"], or None (no joints, or not all of BODY_25). A frame with the
    BODY_25 joints but no torso joints (recorded before them) gets Spine and Chest on its
    straight MidHip-Neck line and no rotations (its rotations were of the torso-less tree)."""
    joints = frame.get("joints")
    if joints is None or joints.ndim != 2 or joints.shape[1] != 3:
        return None
    names = list(frame.meta.get("joint_names") or sk.NAMES[:len(joints)])
    if len(names) != len(joints):
        return None
    joints = np.asarray(joints, np.float64)
    rot = frame.get("rotations")
    rot = None if rot is None or rot.shape[0] != len(names) else np.asarray(rot, np.float64)
    if tuple(names) == sk.NAMES:               # the reconstruction's own order: every live frame
        return joints, rot
    if not set(BODY_25) <= set(names):
        return None
    if not set(sk.NAMES) <= set(names):
        return sk.complete_torso(joints[[names.index(n) for n in BODY_25]]), None
    order = [names.index(n) for n in sk.NAMES]
    return joints[order], None if rot is None else rot[order]


def depth_first() -> np.ndarray:
    """Skeleton joint indices in depth-first order from MidHip: the order of a BVH file's joints
    (HIERARCHY and MOTION columns), so the written skeleton is indexed in that order."""
    out = []

    def visit(j):
        out.append(j)
        for c in sk.CHILDREN[j]:
            visit(c)
    visit(sk.ROOT)
    return np.array(out)


DFS = depth_first()


def build_skeleton(lengths_m: np.ndarray) -> bvh.Skeleton:
    """The BVH hierarchy for bone lengths (J,) in metres, joints in DFS order (see DFS)."""
    offsets = sk.rest_offsets(lengths_m)[DFS]
    offsets[0] = 0.0                                  # the root's position is all in its channels
    where = {int(j): k for k, j in enumerate(DFS)}
    parents = np.array([-1 if sk.PARENTS[j] < 0 else where[int(sk.PARENTS[j])] for j in DFS])
    ends = {k: sk.REST_DIRS[j] * END_SITE_M for k, j in enumerate(DFS) if not sk.CHILDREN[j]}
    return bvh.make_skeleton([sk.NAMES[j] for j in DFS], parents, offsets, "ZXY", ends)


def motion_arrays(joints_m: np.ndarray, rotations: np.ndarray | None, bone_positions: str = "auto",
                  tol_m: float = 0.5e-3):
    """joints_m (F, J, 3), rotations (F, J, 4) or None (skeleton order) -> (skeleton, lrot,
    lpos, fk error (F,) m), the last three in the skeleton's (DFS) joint order.

    Bone lengths: the clip's median goes into the OFFSETs. When a bone's length varies over
    the clip by more than tol_m (the reconstruction refines lengths during its first
    seconds), bone_positions="auto" also gives every joint position channels carrying that
    frame's offset, so FK still reproduces every frame; "never" keeps the plain layout (the
    error is then reported), "always" forces them.
    The frames' own rotations are used when they reproduce the joints at least as well as
    IK from the joints does; otherwise IK."""
    per_frame = sk.bone_lengths(joints_m)                     # (F, J)
    lengths = np.median(per_frame, axis=0)
    varies = float(np.abs(per_frame - lengths).max()) > tol_m
    use_pos = bone_positions == "always" or (bone_positions == "auto" and varies)
    fk_lengths = per_frame if use_pos else lengths
    root = joints_m[:, sk.ROOT]
    cands = []
    if rotations is not None:
        cands.append(quat.normalize(rotations))
    cands.append(sk.ik(joints_m, fk_lengths)[0])
    best = None
    for lrot in cands:
        err = np.linalg.norm(sk.fk(lrot, root, fk_lengths) - joints_m, axis=-1).max(axis=-1)
        if best is None or err.max() < best[1].max() - 1e-9:
            best = (lrot, err)
    lrot, err = best
    skel = build_skeleton(lengths)
    lpos = np.broadcast_to(skel.offsets_m, lrot.shape[:2] + (3,)).copy()
    if use_pos:
        skel.channels = [bvh.POS_CHANNELS + c[-3:] if k else c for k, c in enumerate(skel.channels)]
        lpos = sk.rest_offsets(per_frame)[:, DFS]
    lpos[:, 0] = root
    return skel, lrot[:, DFS], lpos, err


@dataclass(frozen=True)
class BvhSinkOptions:
    path: str = option(REQUIRED, "output .bvh (.bvh.gz compresses); its folder must exist (bvh:FILE)")
    fps: float | None = option(None, "force the Frame Time to 1/fps (default: the median step of the "
                                     "source timestamps; the run's --fps does not set it)", "frames/s")
    bone_positions: str = option("auto", "position channels on every joint: auto = when bone lengths "
                                         "vary over the clip (FK then reproduces every frame)",
                                 choices=("auto", "always", "never"))


class BvhSink(FileSink):
    """path -- output .bvh (.bvh.gz compresses); fps -- force the frame rate (default: from
    the source timestamps); bone_positions -- "auto" | "always" | "never": position channels
    on every joint when bone lengths vary over the clip (see motion_arrays)."""
    kind, make_folder = "bvh", False
    Options = BvhSinkOptions
    reads = (("joints",),)

    def __init__(self, path: str, fps: float | None = None, bone_positions: str = "auto", **params):
        super().__init__(**params)
        if bone_positions not in ("auto", "always", "never"):
            raise ConfigError(f"bvh: bone_positions must be auto, always or never, not {bone_positions!r}")
        self.path = Path(path)
        self.fps = fps
        self.bone_positions = bone_positions
        self.n_spooled = 0                            # frames in the spool (this take, all incarnations)
        self.written = False
        self.max_fk_error_m = 0.0
        self.out = self.path                          # OUT.k.bvh after a restart that found OUT.bvh saved
        self.spool_path = self.path.with_name(self.path.name + ".part")
        self._spool = None

    @classmethod
    def from_spec(cls, arg: str, run: RunOptions = RunOptions(), **params) -> "BvhSink":
        if not arg:
            raise ConfigError("bvh sink needs a file: bvh:OUT.bvh")
        if not (arg.endswith(".bvh") or arg.endswith(".bvh.gz")):
            raise ConfigError(f"bvh:{arg}: the file name must end in .bvh or .bvh.gz")
        return cls(arg, **params)

    @staticmethod
    def per_track_spec(arg: str, track: int, slot: int) -> str:
        """--people N: one file per track, OUT.trackID.bvh beside OUT.bvh (stream/people.py)."""
        p = Path(arg)
        stem, ext = (p.name[:-7], ".bvh.gz") if p.name.endswith(".bvh.gz") else (p.stem, p.suffix)
        return str(p.with_name(f"{stem}.track{track}{ext}"))

    def setup(self) -> None:
        if self.restart_count > 0 and self.spool_path.is_file():
            n = self._load_spool()
            log.warning("bvh: restart %d: took back %d frames from %s; %s gets the whole take",
                        self.restart_count, n, self.spool_path, self.out)
        else:
            self.out = self.target()       # OUT.k.bvh when the crashed one had saved OUT.bvh
            self.spool_path.unlink(missing_ok=True)
        self._spool = open(self.spool_path, "ab", buffering=0)    # unbuffered: each record on disk at once

    def _load_spool(self) -> int:
        """Frames of the crashed incarnation; a half-written last record is cut off."""
        size = self.spool_path.stat().st_size
        n = size // SPOOL.itemsize
        if size != n * SPOOL.itemsize:
            with open(self.spool_path, "r+b") as fh:
                fh.truncate(n * SPOOL.itemsize)
        self.n_spooled = n
        return n

    def write(self, frame) -> None:
        if "joints" not in frame.arrays:
            self.counters["no_pose"] += 1
            return
        got = skeleton_arrays(frame)
        if got is None:
            self.reject(f"bvh #{frame.frame}", "no BODY_25 joints in the frame; not in the BVH")
            return
        if self._spool is None:             # written to without setup() (a test, a script)
            self._spool = open(self.spool_path, "ab", buffering=0)
        rec = np.zeros((), SPOOL)
        rec["frame"], rec["t_ns"], rec["joints"] = int(frame.frame), int(frame.t_ns), got[0]
        if got[1] is not None:
            rec["rot"], rec["has_rot"] = got[1], 1
        self._spool.write(rec.tobytes())
        self.n_spooled += 1

    def last_written(self) -> int | None:
        """The frame index of the spool's last whole record (-1: empty); None once the BVH
        was saved (its teardown ran: the stream had ended)."""
        if self.written or not self.spool_path.is_file():
            return None
        recs = self._spooled()
        return int(recs["frame"][-1]) if len(recs) else -1

    def frame_time_s(self, t_ns: np.ndarray | None = None) -> float:
        """1/fps when given, else the median positive step of t_ns (the spool's when None)."""
        if self.fps:
            return 1.0 / float(self.fps)
        if t_ns is None:
            t_ns = self._spooled()["t_ns"]
        if len(t_ns) > 1:
            dt = np.diff(np.asarray(t_ns, np.int64))
            dt = dt[dt > 0]
            if len(dt):
                return float(np.median(dt)) * 1e-9
        return 1.0 / 30.0

    def _spooled(self) -> np.ndarray:
        """(N,) SPOOL records on disk (whole records only)."""
        if not self.spool_path.is_file():
            return np.zeros(0, SPOOL)
        n = self.spool_path.stat().st_size // SPOOL.itemsize
        return np.fromfile(self.spool_path, SPOOL, count=n)

    def save(self) -> Path | None:
        if self._spool is not None:
            self._spool.flush()
        recs = self._spooled()
        if not len(recs):
            log.warning("bvh: no frames with joints; %s not written", self.path)
            return None
        joints = recs["joints"]
        rots = recs["rot"] if recs["has_rot"].all() else None
        skel, lrot, lpos, err = motion_arrays(joints, rots, self.bone_positions)
        if len(skel.channels[1]) == 6:
            self.counters["bone_position_channels"] = 1
            log.info("bvh: bone lengths vary over the clip; joints carry position channels")
        bvh.write_bvh(self.out, skel, lrot, lpos, self.frame_time_s(recs["t_ns"]))
        self._drop_spool()
        self.max_fk_error_m = float(err.max())
        self.counters["frames_written"] = len(joints)
        self.counters["fk_error_max_um"] = int(round(self.max_fk_error_m * 1e6))
        self.written = True
        log.info("bvh: %d frames -> %s (FK max error %.2f mm)", len(joints), self.out,
                 self.max_fk_error_m * 1e3)
        return self.out

    def _drop_spool(self) -> None:
        """The BVH holds the spool's frames now."""
        if self._spool is not None:
            self._spool.close()
            self._spool = None
        self.spool_path.unlink(missing_ok=True)

    def flush(self) -> list:
        if not self.written:
            self.save()
        return []

    def teardown(self) -> None:
        if not self.written and self.n_spooled:    # interrupted: keep what arrived
            self.save()
        if not self.n_spooled:                     # nothing to keep (no frame, or all rejected)
            self._drop_spool()
        elif self._spool is not None:              # not saved (it failed): the spool keeps the frames
            self._spool.close()
            self._spool = None
