"""Fabricated poses from the body model (kinematics/skeleton FK), for tests, benches and demos
of the preview/VMC/BVH sinks before real reconstruction output is at hand.

walk_frames(n) is a stylised walk in place-ish (legs and arms swing, the body moves +Z,
feet on the floor), with contact_state from foot height and speed, so the preview's
green/red markers and trails have something to show.
"""
from __future__ import annotations

import numpy as np

from planted.kinematics import quat, skeleton as sk
from planted.stream.layout import FOOT_POINT_INDEX
from planted.stream.messages import Frame

X, Y, Z = np.eye(3)


def ground(pos_m: np.ndarray) -> np.ndarray:
    """Lift (..., J, 3) so the lowest foot point is at y = 0 (per frame)."""
    low = pos_m[..., FOOT_POINT_INDEX, 1].min(axis=-1)
    return pos_m - low[..., None, None] * Y


def pose_frame(lrot: np.ndarray, root_pos_m, i: int = 0, t_ns: int = 0,
               contact=None, lengths_m=sk.DEFAULT_LENGTHS_M, source: str = "test:pose") -> Frame:
    """A Frame with joints/rotations/root from FK of lrot (J, 4); joints lifted to the floor."""
    pos = sk.fk(lrot, np.asarray(root_pos_m, float), lengths_m)
    lift = pos[FOOT_POINT_INDEX, 1].min()
    pos = pos - lift * Y
    root = np.concatenate([pos[sk.ROOT], lrot[sk.ROOT]]).astype(np.float32)
    arrays = {"joints": pos.astype(np.float32), "rotations": np.asarray(lrot, np.float32), "root": root}
    if contact is not None:
        arrays["contact_state"] = np.asarray(contact, bool)
    return Frame(frame=i, t_ns=t_ns, source=source, arrays=arrays,
                 meta={"joint_names": list(sk.NAMES)})


def tpose_frame(contact=(True, True, False, False)) -> Frame:
    """The rest T-pose standing on the floor, facing +Z; contacts as given."""
    return pose_frame(quat.identity((sk.J,)), np.zeros(3), contact=contact, source="test:tpose")


def walk_lrot(phase_rad: float) -> np.ndarray:
    """(J, 4) local rotations of a stylised walk at gait phase phase_rad."""
    lrot = quat.identity((sk.J,))
    s = np.sin(phase_rad)

    def put(name, axis, ang):
        lrot[sk.INDEX[name]] = quat.mul(lrot[sk.INDEX[name]], quat.from_axis_angle(axis, ang))

    put("LHip", X, -0.45 * s)                 # flexion: the leg swings forward (+Z)
    put("RHip", X, 0.45 * s)
    put("LKnee", X, 0.6 * max(0.0, np.sin(phase_rad + 1.2)))
    put("RKnee", X, 0.6 * max(0.0, -np.sin(phase_rad + 1.2)))
    put("LShoulder", Z, -1.2)                 # arms down from the T-pose
    put("RShoulder", Z, 1.2)
    put("LShoulder", X, 0.3 * s)
    put("RShoulder", X, -0.3 * s)
    put("LElbow", Y, -0.3)
    put("RElbow", Y, 0.3)
    put("MidHip", Y, 0.1 * s)                 # pelvis yaw
    put("Chest", Y, -0.1 * s)                 # the thorax counter-rotates
    put("Nose", X, 0.15)
    return quat.normalize(lrot)


def walk_frames(n: int, fps: float = 30.0, speed_mps: float = 0.0, cycle_s: float = 1.1,
                source: str = "test:walk") -> list[Frame]:
    """n frames of walk_lrot with contact_state: a foot point is in contact when it is
    within 3 cm of the floor and slower than 0.3 m/s (hysteresis-free, for tests)."""
    ts = np.arange(n) / fps
    lrot = np.stack([walk_lrot(2 * np.pi * t / cycle_s) for t in ts])
    root = np.c_[np.zeros(n), np.zeros(n), speed_mps * ts]
    pos = ground(sk.fk(lrot, root, sk.DEFAULT_LENGTHS_M))
    feet = pos[:, FOOT_POINT_INDEX]
    vel = np.r_[np.zeros((1, 4)), np.linalg.norm(np.diff(feet, axis=0), axis=-1) * fps]
    contact = (feet[..., 1] < 0.03) & (vel < 0.3)
    frames = []
    for i in range(n):
        r = np.concatenate([pos[i, sk.ROOT], lrot[i, sk.ROOT]]).astype(np.float32)
        frames.append(Frame(frame=i, t_ns=int(round(ts[i] * 1e9)), source=source,
                            arrays={"joints": pos[i].astype(np.float32),
                                    "rotations": lrot[i].astype(np.float32), "root": r,
                                    "contact_state": contact[i]},
                            meta={"joint_names": list(sk.NAMES)}))
    return frames
