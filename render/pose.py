"""What the preview shows of one frame: BODY_25 points (and the reconstruction's torso joints)
in the world frame, bones, foot contacts.

The preview draws whatever a frame carries, best first:
    joints (J, 3)       world metres, Y up, floor y = 0, names in meta["joint_names"]; the
                        skeleton's Spine and Chest, when there, draw the trunk bent through them
    keypoints3d (25, 3) camera metres (x right, y down, z forward), rotated 180 deg about x
                        into a Y-up frame (the performer faces +Z) and lifted so the lowest
                        foot point sits on y = 0
    nothing             the floor alone
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from planted.stream.layout import BODY_25, FOOT_POINT_INDEX, K25

# The points a view holds: BODY_25, then the torso joints of kinematics/skeleton (by name).
NAMES = tuple(BODY_25) + ("Spine", "Chest")
INDEX = {n: i for i, n in enumerate(NAMES)}
# BODY_25 bones as (parent, child) index pairs (the OpenPose limb list, head included), then
# the trunk through the torso joints; Neck-MidHip is drawn only when they are missing.
BONES = np.array([
    (1, 8), (1, 2), (1, 5), (2, 3), (3, 4), (5, 6), (6, 7), (8, 9), (9, 10), (10, 11),
    (8, 12), (12, 13), (13, 14), (1, 0), (0, 15), (15, 17), (0, 16), (16, 18),
    (14, 19), (19, 20), (14, 21), (11, 22), (22, 23), (11, 24),
    (8, 25), (25, 26), (26, 1),
])
_STRAIGHT_TRUNK = 0                           # BONES row of Neck-MidHip
# Left side (+X for a performer facing +Z) is drawn bluish, right side orange, centre grey.
_SIDE = np.array([0 if n in ("Nose", "Neck", "MidHip", "Spine", "Chest") else (1 if n.startswith("L") else 2)
                  for n in NAMES])


@dataclass
class PoseView:
    """points_m: (P, 3) world metres in NAMES order (BODY_25, then Spine, Chest); present: (P,) bool;
    contact: (4,) bool or None (FOOT_POINTS order); what: 'joints' | 'keypoints3d' | 'none'."""
    points_m: np.ndarray
    present: np.ndarray
    contact: np.ndarray | None
    what: str

    @property
    def feet_m(self) -> np.ndarray:
        """(4, 3) foot points (l toe, l heel, r toe, r heel)."""
        return self.points_m[FOOT_POINT_INDEX]

    @property
    def feet_present(self) -> np.ndarray:
        return self.present[FOOT_POINT_INDEX]


def camera_to_world(kp3d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """kp3d: (25, 3) camera metres, zero rows missing -> ((25, 3) Y-up metres, (25,) present)."""
    present = kp3d[:, 2] > 0
    pts = kp3d.astype(np.float64) * np.array([1.0, -1.0, -1.0])
    if present.any():
        feet = present[FOOT_POINT_INDEX]
        low = pts[FOOT_POINT_INDEX][feet, 1].min() if feet.any() else pts[present, 1].min()
        pts[:, 1] -= low
        # Centre the body on the origin in x/z so the default camera sees it.
        pts[:, [0, 2]] -= pts[present][:, [0, 2]].mean(axis=0)
    return np.where(present[:, None], pts, 0.0), present


def joints_to_body25(joints: np.ndarray, names) -> tuple[np.ndarray, np.ndarray]:
    """joints: (J, 3) with names (J,) -> ((P, 3), (P,) present) in NAMES order (BODY_25, then
    the torso joints); unknown names ignored."""
    pts = np.zeros((len(NAMES), 3))
    present = np.zeros(len(NAMES), bool)
    for j, name in enumerate(names or BODY_25[:len(joints)]):
        i = INDEX.get(name)
        if i is not None and j < len(joints):
            pts[i] = joints[j]
            present[i] = True
    return pts, present


def pose_from_frame(frame) -> PoseView:
    """Best available pose of a planted.stream.messages.Frame (see the module docstring)."""
    contact = frame.get("contact_state")
    contact = None if contact is None else np.asarray(contact, bool)
    joints = frame.get("joints")
    if joints is not None:
        pts, present = joints_to_body25(joints, frame.meta.get("joint_names"))
        return PoseView(pts, present, contact, "joints")
    kp3d = frame.get("keypoints3d")
    pad = len(NAMES) - K25
    if kp3d is not None and kp3d.shape[0] == K25 and (kp3d[:, 2] > 0).any():
        pts, present = camera_to_world(kp3d)
        return PoseView(np.r_[pts, np.zeros((pad, 3))], np.r_[present, np.zeros(pad, bool)], contact, "keypoints3d")
    return PoseView(np.zeros((len(NAMES), 3)), np.zeros(len(NAMES), bool), contact, "none")


def bone_segments(view: PoseView) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Bones whose two ends are present -> a (B, 3), b (B, 3), side (B,) 0 centre/1 left/2 right."""
    ok = view.present[BONES[:, 0]] & view.present[BONES[:, 1]]
    ok[_STRAIGHT_TRUNK] &= not (view.present[INDEX["Spine"]] and view.present[INDEX["Chest"]])
    bones = BONES[ok]
    return view.points_m[bones[:, 0]], view.points_m[bones[:, 1]], _SIDE[bones[:, 1]]


def joint_sides() -> np.ndarray:
    return _SIDE
