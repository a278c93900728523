"""ReconNode's typed options (planted.stream.options): the names ReconNode.__init__ takes, each
with its default, unit and a tuning note; the solver weights (nodes/_solver.Weights) are
added from that dataclass, so a new weight is an option at once. docs/recon.md explains the
measured effect of the main ones; `planted params recon` prints this table.
"""
from __future__ import annotations

import dataclasses
import re

from planted.nodes import _solver as S
from planted.stream.options import option

LOCK_MODES = ("auto", "always", "never", "ground")


@dataclasses.dataclass(frozen=True)
class _ReconCore:
    window: int = option(16, "frames in the optimisation window (docs/recon.md: 16)", "frames")
    lag: int = option(0, "emit frame t - lag: more context, more delay; < window - 2", "frames")
    iterations: int = option(1, "stage-1 LM steps per frame (the window slides: each frame gets W x this)")
    iterations2: int = option(1, "stage-2 (zero velocity) LM steps per frame")
    stage2: bool = option(True, "false: stage 1 only (the SFV-like baseline, no foot locks)")
    stage1_frames: int = option(4, "with stage 2 on, stage 1 moves only this many newest frames", "frames")
    stage2_frames: int = option(6, "stage 2 moves only this many newest frames (at least lag + 2; 0: all)",
                                "frames")
    behind: str = option("off", "live (not --fast): stage1 = a frame that reaches recon `behind_ms` after its capture "
                                "gets stage 1 on the newest frames only (one solve, no foot locks on that frame), "
                                "counted `behind`; docs/speed.md measures its cost", choices=("off", "stage1"))
    behind_ms: float = option(35.0, "with `behind`: the age (capture -> recon) that makes a frame late (0: every "
                                    "frame, to measure what the policy costs)", "ms")
    foot_lock: str = option("auto", "auto: contacts decide; always; never (jumps, dance, water): no lock, "
                                    "no floor; ground: no lock, feet kept above the floor", choices=LOCK_MODES)
    lock_blend_frames: int = option(1, "frames for a lock to ramp fully in (1: at once; a run's stance is 4-6 frames)", "frames")
    release_frames: int = option(1, "frames for a lock to ramp out when contact ends (1: at once)", "frames")
    lock_radius_m: float = option(0.15, "a locked foot point this far from its observation releases", "m")
    lock_warmup: int = option(2, "frames of a stream before any lock may start", "frames")
    lock_wait: int = option(0, "locks wait for the first floor fit at most this long (0: no wait)", "frames")
    lock_speed_m: float = option(0.0, "also release when the detection moved this far over 2 frames "
                                      "(0: off)", "m")
    relock_frames: int = option(6, "after a release, no re-lock of that point for this long", "frames")
    lock_unseen: bool = option(True, "a lock may start on an unseen (occluded, outside) foot point when "
                                     "its contact state says so")
    lock_onset: bool = option(True, "a lock whose foot point hardly moved since the frame before is held to that "
                                    "frame too (a dash's 2-frame stance found on its 2nd frame); causal contacts only")
    onset_radius_m: float = option(0.05, "lock_onset: 'hardly moved' is less than this in the image, at its depth", "m")
    onset_speed_mps: float = option(1.5, "lock_onset only while the body moves at least this fast (0: always; "
                                         "a standing person lost pose with it)", "m/s")
    prob_span: float = option(0.0, "lock strength ramps from p = 0.5 to 0.5 + prob_span (0: the state alone: a "
                                   "partial lock hardly holds a run's 2-4-frame stance)")
    contact_threshold: float = option(0.5, "probability threshold when only contacts (no contact_state) arrive")
    zv_space: str = option("world", "zero velocity in 3D (world) or in the image (the paper's 2D variant)",
                           choices=("world", "image"))
    w_zv: float = option(0.5, "zero-velocity weight (paper: 0.5)")
    kp3d: str = option("auto", "use of 3D keypoints: camera (absolute, depth), relative (shape and a coarse "
                               "root), off; auto picks", choices=("auto", "camera", "relative", "off"))
    floor_terms: str = option("auto", "floor and no-penetration terms: auto = only with a floor from "
                                      "options or depth", choices=("auto", "on", "off"))
    foot_lift: bool = option(True, "the emitted body moves along the floor normal so that its feet in contact rest "
                                   "on the floor (the pose and the foot speeds along it are unchanged)")
    limb_3d_gate: float = option(0.2, "a limb pair whose 3D projects onto the other side's 2D is swapped back "
                                       "(depth reflected: read facing the other way), a limb whose 3D still lies "
                                       "this share of the body's 2D height off its 2D is dropped (0: off)")
    camera_height_m: float | None = option(None, "the floor given: camera height above it (else fitted)", "m")
    camera_pitch_deg: float | None = option(None, "the floor given: camera pitch (else fitted)", "deg")
    camera_roll_deg: float | None = option(None, "the floor given: camera roll about its optical axis (else 0 "
                                                 "with a given floor)", "deg")
    shape_s: float = option(2.0, "bone lengths estimated over the first shape_s of 3D keypoints", "s")
    refine_s: float = option(10.0, "bone lengths refined slowly until refine_s, then held", "s")
    body_scale: float = option(1.0, "default bone lengths times this, until 3D keypoints give lengths")
    reset_gap_s: float = option(1.0, "a timestamp gap longer than this restarts the window", "s")
    image_width: int | None = option(None, "image size when frames carry no intrinsics (with image_height; "
                                           "a 60-degree camera over it)", "px")
    image_height: int | None = option(None, "image height, with image_width", "px")
    calibration: str | None = option(None, "camera calibration file (FILE or FILE:NAME, docs/formats.md): its "
                                           "intrinsics win over the frames' (planted run --camera)")


def _weight_notes() -> dict[str, str]:
    """'name -- note' lines of the Weights docstring (continuation lines joined)."""
    notes, last = {}, None
    for line in (S.Weights.__doc__ or "").splitlines():
        m = re.match(r"\s*(\w+)\s+--\s+(.*)", line)
        if m:
            last = m.group(1)
            notes[last] = m.group(2).strip()
        elif last and line.strip():
            notes[last] += " " + line.strip()
    return notes


def _weights_fields() -> list:
    notes = _weight_notes()
    return [(f.name, float, option(f.default, notes.get(f.name, "solver weight (nodes/_solver.Weights)"),
                                   "m" if f.name.endswith("_m") else ""))
            for f in dataclasses.fields(S.Weights) if f.name != "w_zv"]


ReconOptions = dataclasses.make_dataclass("ReconOptions", _weights_fields(), bases=(_ReconCore,), frozen=True)
ReconOptions.__module__ = __name__
ReconOptions.__doc__ = "ReconNode's options (the solver weights last)."
