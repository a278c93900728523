"""Ground-contact detection (the paper's step 3; Zou et al., WACV 2020, Sec. 3.1).

Reads  keypoints2d (25, 3) BODY_25 [x px, y px, confidence] (after clean-up), frame, t_ns.
Emits  the same frame plus
         contacts       (4,) float32  contact probabilities, FOOT_POINTS order
                                      (left toe, left heel, right toe, right heel)
         contact_state  (4,) bool     the same through hysteresis
       and meta: contacts_warmup (True while the window is not yet full: the first T-1
       frames, or after a reset), contacts_quality (fraction of window keypoints present),
       contacts_variant, contacts_window, contacts_stride; "centred" adds lag_frames.

The model (models/contact_causal.onnx, models/contact_centred.onnx; model card:
models/CONTACT_MODEL.md) reads a window of T frames of the lower-body keypoints in
CONTACT_KEYPOINTS (present in BODY_25 and BlazePose), normalised by `window_features` (both in
planted.kinematics.contact_input, the model's input contract).
causal: the window ends at the current frame (zero look-ahead, the live default).
centred: the window is centred on the labelled frame, so output lags by T // 2 steps;
flush() emits the held tail with the window padded by repeating the last frame.

Frame rate: the window rows are `stride` frames apart, stride = round(input fps / 30) from
the stream's own timestamps (the model saw 24-30 fps), so at 60 fps the window still spans
about 0.2 s. The lag of "centred" is (T - 1 - T // 2) * stride frames.

Gaps: lost frames (a jump in frame index) enter the window as missing rows; missing
keypoints give the model less to go on, so its probabilities are pulled towards 0.5 in
proportion to what is missing (`contacts_quality`), and 0.5 sits between the hysteresis
thresholds: a state holds through a gap instead of flickering. A t_ns step over
reset_gap_s restarts the window (warm-up again). Nothing here raises on bad input.
"""
from __future__ import annotations

import collections
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from planted.kinematics.contact_input import CONTACT_IDX, window_features
from planted.nodes.base import Node
from planted.stream.layout import K25, to_body25
from planted.stream.messages import Frame
from planted.stream.options import option
from planted.stream.paths import MODELS_DIR

MODELS = MODELS_DIR


class Hysteresis:
    """Per-point on/off thresholds plus a minimum time in each state (frames), no look-ahead:
    a state switches as soon as its threshold is crossed, then holds for min_frames."""

    def __init__(self, on: float = 0.6, off: float = 0.4, min_frames: int = 2, n: int = 4):
        if not 0 <= off <= on <= 1:
            raise ValueError(f"need 0 <= off <= on <= 1, got on={on}, off={off}")
        self.on, self.off, self.min_frames, self.n = on, off, int(min_frames), n
        self.reset()

    def reset(self) -> None:
        self.state = np.zeros(self.n, bool)
        self.age = np.full(self.n, 1 << 30)

    def __call__(self, p: np.ndarray) -> np.ndarray:
        free = self.age >= self.min_frames
        new = np.where(self.state, ~(p < self.off), p > self.on)
        switch = free & (new != self.state)
        self.state = np.where(switch, new, self.state)
        self.age = np.where(switch, 1, self.age + 1)
        return self.state.copy()


def open_session(path, threads: int = 1):
    """A CPU onnxruntime session as every model here runs (pose and contacts): `threads`
    intra-op (not spinning), sequential, warnings off."""
    import onnxruntime as ort
    so = ort.SessionOptions()
    so.intra_op_num_threads = threads
    so.inter_op_num_threads = 1
    so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    so.log_severity_level = 3
    # with threads > 1, pool threads sleep between runs instead of spinning: a spinning pool
    # burnt 22 ms of CPU per pose frame against 13 (docs/speed.md, live headroom)
    so.add_session_config_entry("session.intra_op.allow_spinning", "0")
    return ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])


@dataclass(frozen=True)
class ContactOptions:
    variant: str = option("causal", "causal: live, no lag; centred: a window around the frame "
                                    "(better AP, lags T - 1 - T // 2 steps)", choices=("causal", "centred"))
    model: str | None = option(None, "an ONNX file (default: models/contact_<variant>.onnx)")
    on: float = option(0.6, "hysteresis: probability that starts a contact (above off)")
    off: float = option(0.4, "hysteresis: probability that ends one; a wider on-off gap flickers less")
    min_frames: int = option(2, "a state is held at least this long after it switches", "frames")
    reset_gap_s: float = option(0.5, "a time step longer than this restarts the window", "s")
    stride: int | str = option("auto", "frames between window rows; auto: round(input fps / model_fps), "
                                       "so a 60 fps stream still spans ~0.2 s")
    model_fps: float = option(30.0, "the frame rate the model was trained at", "frames/s")
    threads: int = option(1, "onnxruntime intra-op threads (1: predictable latency on 2 cores)")


class ContactNode(Node):
    """Contact probabilities and states from a sliding window of 2D keypoints.

    variant      -- "causal" (live default, no lag) or "centred" (lags by T - 1 - T // 2 steps)
    model        -- ONNX path; default models/contact_<variant>.onnx
    on, off      -- hysteresis thresholds on the probability (on > off)
    min_frames   -- a state is held at least this many frames after it switches
    reset_gap_s  -- a time step longer than this restarts the window
    stride       -- frames between window rows; "auto": round(input fps / model_fps) from the
                    first time step (the model was trained at 24-30 fps, so a 60 fps stream
                    feeds it every second frame and the window still spans ~0.2 s)
    model_fps    -- the frame rate the model was trained at
    threads      -- onnxruntime intra-op threads (1: predictable latency on 2 cores)
    """
    MAX_STRIDE = 8
    Options = ContactOptions
    reads, emits = (("keypoints2d",),), ("contacts", "contact_state")

    def __init__(self, variant: str = "causal", model: str | None = None, on: float = 0.6,
                 off: float = 0.4, min_frames: int = 2, reset_gap_s: float = 0.5,
                 stride: int | str = "auto", model_fps: float = 30.0, threads: int = 1, **params):
        super().__init__(**params)
        if variant not in ("causal", "centred"):
            raise ValueError(f"variant must be 'causal' or 'centred', not {variant!r}")
        if stride != "auto" and not 1 <= int(stride) <= self.MAX_STRIDE:
            raise ValueError(f"stride must be 'auto' or 1..{self.MAX_STRIDE}, not {stride!r}")
        self.variant = variant
        self.model_path = Path(model) if model else MODELS / f"contact_{variant}.onnx"
        self.hyst = Hysteresis(on, off, min_frames)
        self.reset_gap_ns = int(reset_gap_s * 1e9)
        self.stride = None if stride == "auto" else int(stride)
        self.model_fps = float(model_fps)
        self.threads = int(threads)
        self.session = None

    def setup(self) -> None:
        if self.session is not None:
            return
        if not self.model_path.exists():
            from planted.stream.errors import ConfigError
            raise ConfigError(f"contact model not found: {self.model_path}")
        self.session = open_session(self.model_path, self.threads)
        inp = self.session.get_inputs()[0]
        self.input_name = inp.name
        _, self.T, _, C = inp.shape
        self.use_conf = C == 3
        # the labelled row: the last (causal) or window[T // 2] (centred)
        self.label_row = self.T - 1 if self.variant == "causal" else self.T // 2
        self.reset()

    @property
    def lag(self) -> int:
        """Frames of output delay: rows after the labelled one, times the stride."""
        return (self.T - 1 - self.label_row) * (self.stride or 1)

    def reset(self) -> None:
        self.rows: collections.deque = collections.deque(maxlen=(self.T - 1) * self.MAX_STRIDE + 1 if self.session else 1)
        self.held: collections.deque = collections.deque()      # centred: frames awaiting output
        self.last_frame = None
        self.last_t = None
        self.fresh = 0                                           # rows since the window (re)started
        self.hyst.reset()

    # -- per frame ------------------------------------------------------------------------
    def _keypoints(self, f: Frame) -> np.ndarray:
        kp = f.get("keypoints2d")
        where = f"{f.source or 'frame'} #{f.frame}"
        if kp is None:
            self.reject(where, "no keypoints2d: contacts computed from a missing row")
            return np.zeros((K25, 3), np.float32)
        if f.layout != "BODY_25":
            try:
                kp = to_body25(kp, f.layout)
            except (KeyError, ValueError) as e:
                self.reject(where, f"keypoints2d in layout {f.layout!r} unusable ({e}): treated as missing")
                return np.zeros((K25, 3), np.float32)
        if kp.shape != (K25, 3) or not np.isfinite(kp).all():
            self.reject(where, f"keypoints2d {list(kp.shape)} not a finite [25, 3]: treated as missing")
            return np.zeros((K25, 3), np.float32)
        return kp.astype(np.float32, copy=False)

    def _advance(self, f: Frame) -> list[Frame]:
        out = []
        if self.last_t is not None and (f.t_ns - self.last_t > self.reset_gap_ns or f.t_ns < self.last_t):
            out = self._drain()                         # a big gap: finish what is held, restart
            self.rows.clear()
            self.fresh = 0
            self.hyst.reset()
        elif self.last_frame is not None:
            if self.stride is None and f.t_ns > self.last_t:
                fps = 1e9 * max(f.frame - self.last_frame, 1) / (f.t_ns - self.last_t)
                self.stride = int(np.clip(round(fps / self.model_fps), 1, self.MAX_STRIDE))
            lost = min(f.frame - self.last_frame - 1, self.rows.maxlen)
            for _ in range(max(lost, 0)):               # lost frames are missing rows in the window
                self.rows.append(np.zeros((K25, 3), np.float32))
                self.fresh += 1
        self.last_frame, self.last_t = f.frame, f.t_ns
        return out

    def _window(self, pos: int) -> list[np.ndarray]:
        """T rows `stride` apart with the labelled row at rows[pos]; rows before the start
        (warm-up) or after the end (tail) repeat the nearest real row."""
        s = self.stride or 1
        idx = pos + (np.arange(self.T) - self.label_row) * s
        lo = max(0, len(self.rows) - self.fresh)         # rows of this session only
        idx = np.clip(idx, lo, len(self.rows) - 1)
        return [self.rows[i] for i in idx]

    def _infer(self, rows: list[np.ndarray]) -> tuple[np.ndarray, float]:
        win = np.stack(rows)
        x = window_features(win, self.use_conf)[None]
        p = self.session.run(None, {self.input_name: x})[0].reshape(4).astype(np.float32)
        q = float((win[:, CONTACT_IDX, 2] > 0).mean())
        # Missing evidence pulls towards 0.5 (between the thresholds: the state holds).
        w = np.clip((q - 0.3) / 0.5, 0.0, 1.0)
        return (0.5 + (p - 0.5) * w).astype(np.float32), q

    def _emit(self, f: Frame, rows: list[np.ndarray], warm: bool, tail: bool = False) -> Frame:
        p, q = self._infer(rows)
        g = f.copy()
        g.arrays["contacts"] = p
        g.arrays["contact_state"] = self.hyst(p)
        g.meta["contacts_warmup"] = bool(warm)
        g.meta["contacts_quality"] = round(q, 3)
        g.meta["contacts_variant"] = self.variant
        g.meta["contacts_window"] = int(self.T)
        g.meta["contacts_stride"] = int(self.stride or 1)
        if tail:
            g.meta["contacts_tail"] = True
        if self.lag:
            g.meta["lag_frames"] = int(g.meta.get("lag_frames", 0)) + self.lag
        self.counters["contacts"] += 1
        return g

    def _span(self) -> int:
        return (self.T - 1) * (self.stride or 1) + 1      # real rows a full window needs

    def process(self, frame: Frame) -> list[Frame]:
        if self.session is None:
            self.setup()
        kp = self._keypoints(frame)
        out = self._advance(frame)
        self.rows.append(kp)
        self.fresh += 1
        if self.variant == "causal":
            out.append(self._emit(frame, self._window(len(self.rows) - 1), self.fresh < self._span()))
            return out
        self.held.append((frame, self.fresh))
        while len(self.held) > self.lag:
            f, k = self.held.popleft()
            pos = len(self.rows) - 1 - len(self.held)
            out.append(self._emit(f, self._window(pos), k + self.lag < self._span()))
        return out

    def _drain(self) -> list[Frame]:
        """Centred: emit held frames, the window padded at the end (end of stream or a gap)."""
        out = []
        while self.held:
            f, k = self.held.popleft()
            pos = len(self.rows) - 1 - len(self.held)
            out.append(self._emit(f, self._window(pos), k + self.lag < self._span(), tail=True))
        return out

    def flush(self) -> list[Frame]:
        if self.session is None or not self.held:
            return []
        return self._drain()
