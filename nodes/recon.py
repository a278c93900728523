"""Motion reconstruction with zero-velocity foot contacts (the paper's step 4; Zou et al.,
WACV 2020, Sec. 4), as a causal receding horizon.

Reads  keypoints2d (25, 3) px + confidence (with frame.camera intrinsics), keypoints3d
       (25, 3) camera frame (BlazePose world landmarks placed by a translation fit, or
       OAK-D depth), contact_state (4,) bool or contacts (4,) probabilities (nodes/contacts.py,
       FOOT_POINTS order); each may be absent.
Emits  the frame t - lag (lag = 0 live) with
         joints    (J, 3) float32 world frame: metres, Y up, floor at y = 0, J = 27: the 25
                   BODY_25 joints, then the torso's Spine and Chest (meta["joint_names"] =
                   kinematics/skeleton.NAMES; pick joints by name)
         rotations (J, 4) float32 local rotations of kinematics/skeleton (FK reproduces `joints`)
         root      (7,)    float32 MidHip position + world rotation
         bone_lengths (J,) float32 the person's bone lengths (kinematics/skeleton: offsets =
                   rest_offsets(bone_lengths); fk(rotations, root[:3], bone_lengths) = joints)
       and meta: lag_frames (+= lag), floor {source, height_m, pitch_deg, roll_deg},
       recon {stage, person, observed_2d, observed_3d, intrinsics, lengths, locks, fk_err_mm, ...}.

Per frame: the window of the last W frames (camera-frame joint positions) is shifted by one
frame, the newest frame is initialised from its observation (or the previous frame), then
  stage 1 (SFV-like)  `iterations` LM steps on reprojection, 3D consistency, bone lengths,
                      smoothness and closeness of already emitted frames (nodes/_solver.py);
  stage 2             if any foot point is locked (or below the floor), `iterations2` more
                      steps from the stage-1 result with zero velocity for foot points locked
                      in two consecutive frames (w_zv), a floor term and no penetration.
Foot locks (`foot_lock`): auto = the contact states decide; always = every foot point is
a lock candidate; never = no lock, no floor (jumps, dance, water); ground = no lock, feet
never below the floor. A lock ramps in and out over `lock_blend_frames` (no pops when a
constraint switches) and releases when the foot is `lock_radius_m` away from where it locked.
Bone lengths come from the 3D keypoints of the first `shape_s` seconds (median, left/right
symmetric), are refined slowly until `refine_s`, then held (the paper's constant shape).
Parts: nodes/_recon_input.py (reading a frame, the camera), _recon_init.py (a new row),
_recon_locks.py (lock weights), _solver.py (the window problem), _floor.py (world frame
and floor), _shape.py (bone lengths).
"""
from __future__ import annotations

import collections
import dataclasses
import time

import numpy as np

from planted.kinematics import skeleton as sk
from planted.nodes import _solver as S
from planted.nodes._floor import FloorEstimate, FootLift, upright
from planted.nodes._recon_init import InitMixin, body_up
from planted.nodes._recon_input import InputMixin
from planted.nodes._recon_locks import LockMixin
from planted.nodes._recon_options import ReconOptions
from planted.nodes._shape import Lengths as _Lengths
from planted.nodes.base import Node
from planted.stream.calibration import load as load_calibration
from planted.stream.layout import FOOT_POINT_INDEX, INDEX
from planted.stream.messages import Frame

LOCK_MODES = ("auto", "always", "never", "ground")
_FEET_LR = np.array([[INDEX[s + n] for n in ("Heel", "BigToe", "SmallToe")] for s in "LR"])   # (2, 3)
# Quality modes (`planted run/demo --quality`): node parameters by node name. live: the
# defaults (causal contact model, lag 0). replay: the centred contact model (3 frames of
# look-ahead) and a reconstruction that emits frame t - 12 from a 24-frame window (0.4 s
# at 30 fps; docs/recon.md measures lags 6, 12, 20).
# A given floor sizes the body (ReconNode._size_from_floor): the median of the last
# SIZE_SAMPLES implied sizes, first from SIZE_MIN of them at once, then by at most SIZE_STEP a frame.
# Until then the lift alone holds the feet of a wrongly sized body on the floor, off its 2D: a
# run (test split, 90 frames, 3D 10 % small) collects 30 samples only by frame 39. SIZE_MIN 30 /
# 10 with the lift restarted when sized: foot height 27.5 / 21.3 mm, 2D 5.31 / 4.64 px (the
# floor estimated: 27.0 / 4.94); real take video K+floor live 22.7 / 21.0 mm, 36.1 / 34.5 px
# (docs/eval-real.md). The old note: 8 points taken from a run's first stance sized it 1.15.
SIZE_SAMPLES, SIZE_MIN, SIZE_STEP = 120, 10, 0.002
# Where a given floor puts the foot points in contact (the lift, the size). Physically about
# 2 cm (the median height of a BODY_25 foot point in contact on the mocap, 10-90 %: 0.5-3.2
# cm); measured, live foot height |error| on a given floor, 0 / 1 / 2 cm: real take (video
# K+floor; its support is the lowest still foot point's level) 28.7 / 22.4 / 18.2 mm (K alone
# 21.7), synthetic novel split (2 per type, 150 frames) 10.0 / 11.7 / 19.4 (estimated
# floor 13.0). 1 cm is the compromise.
GIVEN_FOOT_M = 0.01
GIVEN_LIFT = {"rate": 0.1, "max_step_m": 0.01}
QUALITY = {"live": {}, "replay": {"contacts": {"variant": "centred"}, "recon": {"lag": 12, "window": 24}}}


@dataclasses.dataclass
class _Row:
    frame: Frame
    uv: np.ndarray            # (J, 2) px
    conf: np.ndarray          # (J,)
    obs3d: np.ndarray         # (J, 3) camera frame
    mask3d: np.ndarray        # (J,) bool
    contact: np.ndarray       # (4,) lock target in [0, 1] (contact state x confidence, lock mode)
    evidence: np.ndarray      # (4,) the contact model's target before the lock mode: fits the floor
    lock: np.ndarray          # (4,) lock weight in [0, 1]
    person: bool
    emitted: bool = False
    emit_cam: np.ndarray | None = None


class ReconNode(InputMixin, InitMixin, LockMixin, Node):
    """Receding-horizon two-stage reconstruction; see the module docstring.

    window            -- W frames in the optimisation window (16: see docs/recon.md)
    lag               -- emit frame t - lag (0 live); must be < window - 2
    iterations        -- stage-1 LM steps per frame (the window slides, so each frame gets W x this)
    iterations2       -- stage-2 LM steps per frame
    stage2            -- False: stage 1 only (the SFV-like baseline). Contact states still
                         lock feet for the emitted frame's leg IK: the eval's stage-1 row
                         gives it no contacts (offline/eval_recon.py); an A/B must too
    stage1_frames     -- with stage 2 on: stage 1 moves only this many newest frames
    lock_unseen       -- a lock may start on a foot point that is not seen (outside the image,
                         occluded) when its contact state says so (the window's estimate is
                         held; measured: test skate 4.2 -> 3.0 mm/frame, MPJPE better)
    stage2_frames     -- stage 2 moves only this many newest frames (at least lag + 2; the
                         older ones are emitted already and held, as context; 0 = all)
    floor_terms       -- auto: the floor and no-penetration terms only with a floor from
                         options or depth (a floor fitted to reconstructed feet inherits their
                         depth error and pulls the legs); on; off
    foot_lock         -- auto | always | never | ground
    lock_blend_frames -- frames for a lock to ramp fully in
    release_frames    -- frames for a lock to ramp out when contact ends (1: at once; the
                         foot is already moving then, and smoothness prevents a pop)
    lock_radius_m     -- a locked foot point further than this from its lock releases
    zv_space          -- world (3D zero velocity) | image (the paper's 2D variant)
    w_zv              -- zero-velocity weight (paper 0.5)
    kp3d              -- auto | camera (absolute: depth) | relative (shape only + coarse root) | off
    foot_lift         -- the emitted body moves along the floor normal so that its feet in
                         contact rest on the floor (nodes/_floor.FootLift; meta floor.lift_m)
    limb_3d_gate      -- a limb pair's 3D read mirrored against its 2D is swapped back, a limb's
                         3D this share of the body's 2D height off its 2D dropped (_gate_3d; 0: off)
    camera_height_m, camera_pitch_deg, camera_roll_deg -- the floor given as options (else
                         fitted; roll 0 when not given)
    shape_s, refine_s -- bone lengths: estimated over shape_s, refined until refine_s, then held
    body_scale        -- default bone lengths times this (used until 3D keypoints give lengths)
    contact_threshold -- probability threshold when only `contacts` (no `contact_state`) arrives
    reset_gap_s       -- a timestamp gap longer than this restarts the window
    image_width, image_height -- the image size when frames carry no intrinsics (a 60-degree
                         camera over it); else chosen once from the first frame's keypoints
    calibration       -- a camera calibration file (`FILE` or `FILE:NAME`, stream/calibration.py;
                         `planted run --camera`): its intrinsics replace the frames' and its
                         distortion is taken out of the 2D keypoints
    sigma_* / damping -- solver weights (nodes/_solver.Weights)
    """
    Options = ReconOptions                # every name __init__ takes (tests/test_options.py)
    reads = (("keypoints2d", "keypoints3d"), ("contact_state", "contacts"))
    emits = ("joints", "rotations", "root", "bone_lengths")

    def __init__(self, window: int = 16, lag: int = 0, iterations: int = 1, iterations2: int = 1,
                 stage2: bool = True, foot_lock: str = "auto", lock_blend_frames: int = 1, release_frames: int = 1,
                 lock_radius_m: float = 0.15, lock_warmup: int = 2, zv_space: str = "world", w_zv: float = 0.5,
                 kp3d: str = "auto", camera_height_m: float | None = None,
                 camera_pitch_deg: float | None = None, shape_s: float = 2.0, refine_s: float = 10.0,
                 body_scale: float = 1.0, contact_threshold: float = 0.5, reset_gap_s: float = 1.0,
                 stage1_frames: int = 4, floor_terms: str = "auto", prob_span: float = 0.0,
                 relock_frames: int = 6, lock_wait: int = 0, lock_speed_m: float = 0.0,
                 image_width: int | None = None, image_height: int | None = None, stage2_frames: int = 6,
                 lock_unseen: bool = True, calibration: str | None = None,
                 foot_lift: bool = True, lock_onset: bool = True, onset_radius_m: float = 0.05,
                 onset_speed_mps: float = 1.5, camera_roll_deg: float | None = None, limb_3d_gate: float = 0.2,
                 behind: str = "off", behind_ms: float = 35.0, **params):
        wfields = {f.name for f in dataclasses.fields(S.Weights)}
        wparams = {k: float(params.pop(k)) for k in list(params) if k in wfields}
        super().__init__(**params)
        if foot_lock not in LOCK_MODES:
            raise ValueError(f"foot_lock must be one of {', '.join(LOCK_MODES)}, not {foot_lock!r}")
        if zv_space not in ("world", "image"):
            raise ValueError(f"zv_space must be 'world' or 'image', not {zv_space!r}")
        if kp3d not in ("auto", "camera", "relative", "off"):
            raise ValueError(f"kp3d must be auto, camera, relative or off, not {kp3d!r}")
        self.W, self.lag = int(window), int(lag)
        if self.W < 3 or not 0 <= self.lag <= self.W - 3:
            raise ValueError(f"need window >= 3 and 0 <= lag <= window - 3 (window {window}, lag {lag})")
        self.iterations, self.iterations2 = int(iterations), int(iterations2)
        self.stage1_frames = max(int(stage1_frames), 1)
        self.stage2_frames = max(int(stage2_frames or self.W), self.lag + 2)
        if floor_terms not in ("auto", "on", "off"):
            raise ValueError(f"floor_terms must be auto, on or off, not {floor_terms!r}")
        self.floor_terms = floor_terms
        self.prob_span, self.relock_frames = float(prob_span), int(relock_frames)
        self.lock_wait = int(lock_wait)
        self.lock_speed_m = float(lock_speed_m)
        self.lock_unseen = bool(lock_unseen)
        self.stage2, self.foot_lock = bool(stage2), foot_lock
        self.blend = max(int(lock_blend_frames), 1)
        self.blend_out = max(int(release_frames), 1)
        self.lock_radius_m, self.zv_image = float(lock_radius_m), zv_space == "image"
        self.lock_warmup = int(lock_warmup)
        self.kp3d_mode, self.contact_threshold = kp3d, float(contact_threshold)
        self.reset_gap_ns = int(reset_gap_s * 1e9)
        self.weights = S.Weights(w_zv=float(w_zv), **wparams)
        self.floor = FloorEstimate(camera_height_m, camera_pitch_deg, camera_roll_deg=camera_roll_deg)
        self.lift = None if not foot_lift else FootLift(**(GIVEN_LIFT if camera_height_m is not None else {}))
        self.lock_onset, self.onset_radius_m = bool(lock_onset), float(onset_radius_m)
        self.onset_speed_mps = float(onset_speed_mps)
        self.limb_3d_gate = float(limb_3d_gate)
        if behind not in ("off", "stage1"):
            raise ValueError(f"behind must be off or stage1, not {behind!r}")
        self.behind, self.behind_ns = behind, int(float(behind_ms) * 1e6)
        self._lengths_args = (shape_s, refine_s, body_scale)
        self.lengths = _Lengths(*self._lengths_args)
        self.last_track = -1
        self.given_foot_m = GIVEN_FOOT_M if camera_height_m is not None else 0.0
        self.size_samples: list[float] = []      # body sizes a given floor implies (_size_from_floor)
        self.sized = False
        if (image_width is None) != (image_height is None):
            raise ValueError("give both image_width and image_height, or neither")
        # The assumed camera (no intrinsics in the frames): chosen once per stream.
        self.cam_guess = None if image_width is None else np.array([float(image_width), float(image_height)])
        self.calib = None if calibration is None else load_calibration(calibration)
        self.reset()

    # -- state ----------------------------------------------------------------------------
    def reset(self) -> None:
        self.rows: collections.deque[_Row] = collections.deque()
        self.x: np.ndarray | None = None            # (len(rows), J, 3) camera frame
        self.far_count = np.zeros(4, int)
        self.blocked = np.zeros(4, int)
        self.frames_seen = 0
        self.last_t = None
        self.start_ns = None                        # the first frame since the (re)start
        self.use_floor = False                      # floor terms in the current window problem
        if getattr(self, "lift", None) is not None:
            self.lift.reset()

    # -- the window problem -----------------------------------------------------------------
    def _problem(self, cam, rel3d) -> S.Problem:
        rows, W = self.rows, len(self.rows)
        emitted = np.array([r.emitted for r in rows])
        lock = np.array([r.lock for r in rows])
        zv = np.zeros((W, 4))
        zv[1:] = np.minimum(lock[1:], lock[:-1])
        emit_foot = lock * emitted[:, None]
        if self.lock_onset and cam is not None and W > 1 and self._fast_enough_for_onset():
            onset = self._late_onset(lock, cam)
            zv[1:] = np.where(onset, lock[1:], zv[1:])
            # The frame before is shown already: hold its foot point as a locked emitted one
            # (1 mm, not 2 cm), so that the new frame comes to it; else both met halfway in the
            # window and the shown foot still slid (dash skate 14.6 -> 12.9 mm/frame, test).
            emit_foot[:-1] = np.where(onset & emitted[:-1, None], np.maximum(emit_foot[:-1], lock[1:]), emit_foot[:-1])
        # A given floor sizes the body instead (_size_from_floor): its floor terms cost
        # PA-MPJPE and skate on the real take (video K+floor live 81.7 / 2.4 without them,
        # 82.0 / 2.5 with).
        trusted = self.floor.source == "depth" or self.floor_terms == "on"
        use_floor = (self.floor.known and self.foot_lock != "never" and self.floor_terms != "off"
                     and (trusted or self.foot_lock == "ground"))
        self.use_floor = use_floor
        return S.Problem(
            W=W, uv_px=np.array([r.uv for r in rows]), conf2d=np.array([r.conf for r in rows]),
            cam=cam, zref_m=np.maximum(self.x[:, sk.ROOT, 2], 0.3),
            obs3d_m=np.array([r.obs3d for r in rows]), mask3d=np.array([r.mask3d for r in rows]),
            rel3d=rel3d, lengths_m=self.lengths.value,
            emit_m=np.array([r.emit_cam if r.emitted else np.zeros((sk.J, 3)) for r in rows]),
            emitted=emitted, emit_foot=emit_foot, zv=zv,
            floor=lock * use_floor,         # never / ground: every lock is 0, so are these
            plane=self.floor.plane, penetration=use_floor, zv_image=self.zv_image,
            weights=self.weights)

    def _fast_enough_for_onset(self) -> bool:
        """lock_onset only while the body moves at least onset_speed_mps (0: always): the
        held onset is for the short stances of fast motion; a person standing (idle) lost
        pose with it (test idle PA-MPJPE 32.8 -> 34.9 mm)."""
        if self.onset_speed_mps <= 0:
            return True
        v = self._root_velocity()
        return v is not None and float(np.linalg.norm(v)) >= self.onset_speed_mps

    def _late_onset(self, lock: np.ndarray, cam) -> np.ndarray:
        """(W - 1, 4) bool: a lock starts at t while its foot point's detection hardly moved
        since t - 1 (under `onset_radius_m` at its depth): the foot was down already, the
        contact model saw it a frame late (a dash's 2-frame stance found on its 2nd frame),
        so frame t is held to t - 1 too. A foot still coming down (its lock on time) moves
        more and keeps the plain rule, or it would be held where it was in the air. Only for
        contacts from the causal model (meta contacts_variant): the centred model and contact
        states from elsewhere (labels) are on time, and holding their first frame to the one
        before holds the foot where it was in the air (a run with true contacts: PA-MPJPE
        45.8 -> 49.9 mm, skate 1.8 -> 3.2 mm/frame). With a lag (`--quality replay`) the
        centred model's too: its short stances still start late on a dash, and the frame before
        is not shown yet (3 runs per type, 200 frames, replay dash skate novel / test 17.8 / 16.1
        -> 10.1 / 14.1 mm/frame, pooled 1.63 / 1.27 -> 1.52 / 1.19, PA-MPJPE and foot height
        unchanged)."""
        rows = self.rows
        # Live, only where the frame has 3D keypoints: from 2D alone the body's depth wanders
        # from frame to frame, and a foot held to the shown frame before pins it there (real take,
        # OpenPose JSON, live PA-MPJPE none / K 156.1 / 150.7 mm so, 178.0 / 192.4 with the onset
        # in every frame). With a lag the frame before was solved with look-ahead: replay keeps
        # it (144.0 / 139.0 against 155.1 / 144.1 without).
        late = ("causal", "centred") if self.lag > 0 else ("causal",)
        held = np.array([r.frame.meta.get("contacts_variant") in late and (self.lag > 0 or r.mask3d.any())
                         for r in rows])
        start = (lock[:-1] == 0) & (lock[1:] > 0) & held[1:, None]
        if not start.any():
            return start
        fx, fy = cam[0], cam[1]
        uv = np.array([r.uv[FOOT_POINT_INDEX] for r in rows])                # (W, 4, 2)
        seen = np.array([r.conf[FOOT_POINT_INDEX] > 0 for r in rows])       # (W, 4)
        z = np.maximum(self.x[:, FOOT_POINT_INDEX, 2], 0.1)                   # (W, 4)
        d = np.hypot((uv[1:, :, 0] - uv[:-1, :, 0]) / fx, (uv[1:, :, 1] - uv[:-1, :, 1]) / fy) * z[1:]
        return start & seen[1:] & seen[:-1] & (d < self.onset_radius_m)

    def _project(self, x: np.ndarray, start: int = 0) -> np.ndarray:
        """(W, J, 3) -> the nearest pose the skeleton can take (FK of the IK, same frame)."""
        lock = np.array([r.lock for r in list(self.rows)[start:]]).reshape(-1, 4)
        if len(lock) != len(x):                     # initialisation: no rows for it yet
            lock = np.zeros((len(x), 4))
        toe = lock[:, [0, 2]] > lock[:, [1, 3]]              # FOOT_POINTS: l toe, l heel, r toe, r heel
        # Only a leg with a locked foot point reaches its foot by IK; a free leg keeps its
        # knee direction (IK of a nearly straight leg amplifies hip-to-heel error into the knee).
        held = np.maximum(lock[:, [0, 2]], lock[:, [1, 3]]) > 0
        if self.use_floor:                          # and a foot the floor terms hold up
            n, d = self.floor.plane
            held = held | (x[:, _FEET_LR] @ np.asarray(n) + d < 0.02).any(-1)
        return sk.retract(x, self.lengths.value, feet_first=held, toe_anchor=toe)

    # -- per frame --------------------------------------------------------------------------
    def _late(self, frame: Frame) -> bool:
        """Live, with `behind` on: the frame reached recon behind_ms or more after its first hop
        (the capture instant of a camera-like source), so it gets one solve (counted)."""
        if self.behind == "off" or self.fast:
            return False
        if self.behind_ns > 0 and not (frame.hops and time.monotonic_ns() - int(frame.hops[0][1]) >= self.behind_ns):
            return False
        self.counters["behind"] += 1
        return True

    def process(self, frame: Frame) -> list[Frame]:
        late = self._late(frame)
        out: list[Frame] = []
        if self.last_t is not None and (frame.t_ns - self.last_t > self.reset_gap_ns or frame.t_ns < self.last_t):
            out += self.flush()                  # a gap or a seek: finish, restart (lengths kept)
            self.reset()
            if not self.floor.held(frame.t_ns):
                self.floor.reset()
        track = frame.meta.get("track", -1)      # another performer (nodes/tracking.py): start over
        if track >= 0 and self.last_track >= 0 and track != self.last_track:
            out += self.flush()
            self.reset()
            self.lengths = _Lengths(*self._lengths_args)
            self.size_samples, self.sized = [], False
        self.last_track = track if track >= 0 else self.last_track
        self.last_t = frame.t_ns
        self.start_ns = frame.t_ns if self.start_ns is None else self.start_ns
        uv, conf, obs3, m3, contact, evidence, person, has_contacts = self._observe(frame)
        cam, intr = self._camera(frame)
        rel3d = self._rel3d(frame)
        if rel3d and m3.any():
            obs3, m3 = self._gate_3d(uv, conf, obs3, m3, cam)
        obs3_measured = obs3                     # the lengths are measured at the 3D keypoints' own size
        # A given floor sizes the body, unless the 3D keypoints are metric (OAK-D depth)
        sized = self.floor.source == "options" and (not m3.any() or rel3d)
        if sized:                                # their shape at the floor's size: the same image
            obs3 = np.where(m3[:, None], obs3 * self.lengths.gain, obs3)
        cam_used = cam if (frame.camera is not None or (conf > 0).any()) else None
        if not person and self.x is None:
            g = frame.copy()
            g.meta["recon"] = {"person": False, "status": "no person seen yet"}
            g.meta["lag_frames"] = int(g.meta.get("lag_frames", 0)) + self.lag
            self.counters["no_person"] += 1
            return out + [g]
        if person:
            self.lengths.update(obs3_measured if m3.any() else None, m3, frame.t_ns)
        x_new = self._init_row(uv, conf, obs3, m3, cam_used, rel3d) if person else self.x[-1].copy()
        row = _Row(frame, uv, conf, obs3, m3, contact if person else np.zeros(4),
                   evidence if person else np.zeros(4), np.zeros(4), person)
        self.frames_seen += 1
        self.rows.append(row)
        self.x = x_new[None] if self.x is None else np.concatenate([self.x, x_new[None]])
        if len(self.rows) > self.W:
            self.rows.popleft()
            self.x = self.x[1:]
        if person:
            up = upright(body_up(x_new), self._root_velocity())
            if len(self.rows) == 1:
                self.floor.bootstrap(x_new[FOOT_POINT_INDEX], up)
            self.floor.update_prior(up)
        # The world frame turns about a planted foot of the frame emitted last (t - 1 - lag):
        # with a lag the newest frame's foot is not the one shown, and turning about it slid the
        # shown planted foot (replay dash skate test 9.6 -> 2.4 mm/frame, docs/recon.md). Its
        # clock is the emitted frames' too, as the floor fits' (they add emitted frames): by the
        # newest frame's, the world frame left its young phase `lag` frames before the fits did
        # and followed their last young changes at the slow rate (replay world 2-4 degrees behind
        # the estimate for seconds).
        k = len(self.rows) - 2 - self.lag
        prev = self.rows[k] if k >= 0 else None
        planted = None if prev is None else prev.lock >= 1.0
        self.floor.step(self.x[k, FOOT_POINT_INDEX[planted]].mean(0) if planted is not None and planted.any() else None,
                        self.rows[max(k + 1, 0)].frame.t_ns)
        pb = self._problem(cam_used, rel3d)
        x, stage = self._solve(pb, row, cam_used, rel3d, late)
        if not np.isfinite(x).all():
            self.counters["solver_fallback"] += 1
            x = np.concatenate([self.x[:-1], self.x[-2:-1] if len(self.x) > 1 else self.x[-1:]])
        self.x = x
        if person and sized:
            self._size_from_floor(row)
        self.counters["frames"] += 1
        e = len(self.rows) - 1 - self.lag
        if e >= 0 and not self.rows[e].emitted:
            out.append(self._emit(e, stage, intr if cam_used is not None else "none", has_contacts))
        return out

    def _lift_young(self, t_ns: int) -> bool:
        """The lift moves fast (FootLift young_rate) while the floor is young, and on a given
        floor for as long after a (re)start (`young_s`): the body's size is still settling
        there (_size_from_floor), and at the slow rate the feet of a run sat 27 mm off the given
        floor against 12 mm on the estimated one (tests/test_recon_feet.py, a small body)."""
        if self.floor.given:
            return self.start_ns is not None and t_ns - self.start_ns < self.floor.young_ns
        return self.floor.young(t_ns)

    def _size_from_floor(self, row: _Row) -> None:
        """A given floor fixes the body's size. From one camera the body is known only up to
        a scale about the camera centre (its bone lengths set its depth: BlazePose's bodies
        are ~8 % small on the real take, the default lengths a guess), and a body too small
        stands too near, its planted feet above the floor. Scaling the window about the
        camera centre by q (positions, the 3D keypoints, the bone lengths, what was emitted)
        keeps every 2D projection and the pose: the solve is the same problem at another
        size. A foot point p in contact lies GIVEN_FOOT_M above the floor (n . p + d = that)
        at q = (GIVEN_FOOT_M - d) / (n . p); q times the current size, over the last
        SIZE_SAMPLES such points, is the body's size. The first estimate (from SIZE_MIN
        points: a few stances; a run's first stance alone gave 1.15-1.21 against about 1.0
        after) is taken at once, later ones approached by at most SIZE_STEP a frame; the
        world origin slides so that a planted foot keeps its world x, z meanwhile.
        Before: the 3D keypoints were moved along the root's ray at their own size, the body
        lifted vertically onto the floor (off its 2D: 37 -> 64 px on the real take), and the
        floor terms bent the legs of a body standing at the wrong depth (docs/eval-real.md)."""
        lock = row.contact >= 0.5
        n, d = self.floor.plane
        if lock.any() and d > 0:
            h = self.x[-1, FOOT_POINT_INDEX[lock]] @ n                 # (P,) < 0: below the camera
            ok = h < -0.05
            self.size_samples.extend(self.lengths.gain * np.clip((self.given_foot_m - d) / h[ok], 0.5, 2.0))
            del self.size_samples[:-SIZE_SAMPLES]
        if len(self.size_samples) < SIZE_MIN:
            return
        target = float(np.median(self.size_samples))
        g = self.lengths.gain
        new = target if not self.sized else g + float(np.clip(target - g, -SIZE_STEP, SIZE_STEP))
        if not self.sized and self.lift is not None:
            # the lift held the feet of the body at its wrong size on the floor; sized, they stand
            # on it (GIVEN_FOOT_M above): the lift starts again from there
            self.lift.reset()
        self.sized = True
        q = new / g
        if q == 1.0:
            return
        self.lengths.gain = new
        planted = row.lock >= 1.0            # the pivot: a planted foot keeps its world x, z
        pivot = self.x[-1, FOOT_POINT_INDEX[planted]].mean(0) if planted.any() else self.x[-1, sk.ROOT]
        self.floor.keep_in_place(pivot, q * pivot)
        self.x = self.x * q
        for r in self.rows:
            r.obs3d = r.obs3d * q
            if r.emit_cam is not None:
                r.emit_cam = r.emit_cam * q

    def _root_velocity(self, frames: int = 8) -> np.ndarray | None:
        """(3,) m/s: the window's root over its last `frames` rows (camera frame), or None."""
        k = min(frames, len(self.rows))
        dt_s = (self.rows[-1].frame.t_ns - self.rows[-k].frame.t_ns) * 1e-9 if k > 1 else 0.0
        if dt_s <= 0:
            return None
        return (self.x[-1, sk.ROOT] - self.x[-k, sk.ROOT]) / dt_s

    def _contacts_active(self, pb: S.Problem, x: np.ndarray) -> bool:
        return bool(pb.zv[1:].any() or pb.floor.any() or (
            pb.penetration and (x[:, S.PEN_JOINTS] @ pb.plane[0] + pb.plane[1] < 0).any()))

    def _solve(self, pb: S.Problem, row: _Row, cam, rel3d, late: bool = False):
        """Stage 1, then stage 2 when a contact term is active. With stage 2 on, stage 1
        only moves the newest `stage1_frames` (onto their observations, older frames held)
        and stage 2 then re-optimises the whole window: one full-window solve per frame.
        Without active contact terms, stage 1 runs on the whole window and is the output,
        exactly as with stage2=False. A late frame (`behind`) gets one solve: stage 1 on the
        newest frames only. (Stage 2 alone from the new row's initialisation was measured too
        and dropped: with every frame late PA-MPJPE 38.7 -> 91.3 mm, skate 1.7 -> 7.7 mm/frame,
        novel split: the paper's two stages are needed, docs/speed.md.)"""
        W = len(self.rows)
        two = self.stage2 and self.foot_lock != "never" and not late
        k = min(self.stage1_frames, W)
        if (two or late) and W > k + 2:
            s0 = W - k - 2                      # two held frames carry the smoothness terms
            xs, _ = S.solve(self.x[s0:], pb.rows(s0), 1, self.iterations, project=self._project_rows(s0),
                            free_from=2)
            x1 = np.concatenate([self.x[:s0], xs])
        else:
            x1 = None
        self._update_locks(row, (x1 if x1 is not None else self.x)[-1], cam)
        if two:
            pb = self._problem(cam, rel3d)
            x1 = self.x if x1 is None else x1
            if self.weights.sigma_pose1_m > 0:
                pb.pose1_m = x1                  # stage 2 keeps stage 1's root-relative pose
            if self._contacts_active(pb, x1):
                k2 = self.stage2_frames
                if W <= k2 + 2:
                    return S.solve(x1, pb, 2, self.iterations2, project=self._project)[0], 2
                s0 = W - k2 - 2                 # older frames are emitted: held, as context
                xs, _ = S.solve(x1[s0:], pb.rows(s0), 2, self.iterations2, project=self._project_rows(s0),
                                free_from=2)
                return np.concatenate([x1[:s0], xs]), 2
        if late and x1 is not None:             # one solve: stage 1 on the newest frames
            return x1, 1
        x, _ = S.solve(self.x, pb, 1, self.iterations, project=self._project)
        return x, 1

    def _project_rows(self, start: int, held: int = 2):
        """The projection of the sub-window rows[start:]. Its first `held` frames are the
        solver's held ones (free_from), which it puts back after projecting: they are left
        as they are (retract works frame by frame, so the others get the same values)."""
        def project(x: np.ndarray) -> np.ndarray:
            x[held:] = self._project(x[held:], start + held)
            return x
        return project

    def _emit(self, e: int, stage: int, intr: str, has_contacts: bool) -> Frame:
        row = self.rows[e]
        # Every solver step ends in a retraction with the current lengths, so the window is a
        # pose of the skeleton: the rotations of its IK reproduce it by FK (fk_err_mm).
        joints = self.floor.to_world(self.x[e])
        if self.lift is not None and self.foot_lock != "never":
            # on a given floor a foot point in contact lies GIVEN_FOOT_M above it (a fitted
            # floor passes through the foot points themselves). Before the first fit too: the
            # guess (under the first frame's lowest foot) is what is shown, and a dash's first
            # fit can take 20-50 frames (its feet 0.1-0.4 m off the shown floor meanwhile).
            feet_h = joints[FOOT_POINT_INDEX[row.contact >= 0.5], 1] - self.given_foot_m
            joints[:, 1] -= self.lift.update(feet_h, young=self._lift_young(row.frame.t_ns))
        lrot, root = sk.ik(joints, self.lengths.value)
        row.emitted, row.emit_cam = True, self.x[e].copy()
        fk_err = float(np.abs(sk.bone_lengths(joints)[sk.BONES] - self.lengths.value[sk.BONES]).max())
        floor_from = row.evidence if self.foot_lock == "ground" else row.contact
        if floor_from.max() >= 0.5 and self.floor.source != "options":
            pts = self.x[e, FOOT_POINT_INDEX[floor_from >= 0.5]]
            self.floor.add(pts, row.frame.t_ns, "depth" if not self._rel3d(row.frame) else "contacts")
        g = row.frame.copy()
        g.arrays["joints"] = joints.astype(np.float32)
        g.arrays["rotations"] = lrot.astype(np.float32)
        g.arrays["root"] = np.r_[joints[sk.ROOT], lrot[sk.ROOT]].astype(np.float32)
        g.arrays["bone_lengths"] = self.lengths.value.astype(np.float32)
        g.meta["joint_names"] = list(sk.NAMES)
        g.meta["lag_frames"] = int(g.meta.get("lag_frames", 0)) + self.lag
        g.meta["floor"] = self.floor.info()
        if self.lift is not None:
            g.meta["floor"]["lift_m"] = round(self.lift.value_m, 4)
        g.meta["recon"] = {
            "stage": stage, "person": row.person, "observed_2d": int((row.conf > 0).sum()),
            "observed_3d": int(row.mask3d.sum()), "intrinsics": intr, "contacts_in": has_contacts,
            "lengths": self.lengths.state, "locks": [round(float(v), 3) for v in row.lock],
            "fk_err_mm": round(1e3 * fk_err, 2), "window": len(self.rows),
        }
        if not row.person:
            g.meta["recon"]["status"] = "no person in this frame: pose carried by the window"
        self.counters["emitted"] += 1
        return g

    def flush(self) -> list[Frame]:
        out = []
        for e, row in enumerate(self.rows):
            if not row.emitted:
                out.append(self._emit(e, 2 if self.stage2 else 1, "frame", False))
        return out
