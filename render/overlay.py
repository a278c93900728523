"""Text overlay on the rendered image (cv2.putText on the read-back BGR pixels).

Shows render fps, input fps, per-hop latency (from Frame.hops, monotonic ns), contact
states and the frames the preview dropped (latest wins, so a slow preview never slows
the pipeline; the drops are counted here instead).
"""
from __future__ import annotations

import time

import cv2
import numpy as np

from planted.stream.layout import FOOT_POINTS

FONT = cv2.FONT_HERSHEY_SIMPLEX
SEP = "\t"                  # between the items of a line: where draw_text may wrap it
HUD_WIDTH = 0.36            # the HUD's widest line, as a share of the image width: the camera frames
                            # the person at the centre, so a HUD this narrow leaves their head free


def hop_latencies_ms(hops, now_ns: int | None = None) -> list[tuple[str, float]]:
    """[(node, ms since the previous hop)] plus ('preview', ms from the last hop to now)."""
    out = []
    for (_, t0), (name, t1) in zip(hops, hops[1:]):
        out.append((str(name), (int(t1) - int(t0)) * 1e-6))
    if hops:
        now_ns = time.monotonic_ns() if now_ns is None else now_ns
        out.append(("preview", (now_ns - int(hops[-1][1])) * 1e-6))
    return out


def _rate(fps: float | None) -> str:
    """A measured rate, or '--' before there is one (the first frames: nothing to time yet)."""
    return f"{fps:5.1f} fps" if fps else "   -- fps"


def overlay_lines(frame, stats: dict) -> list[str]:
    """The overlay text for one frame. stats: render_fps, input_fps, dropped, rendered, what."""
    lines = [SEP.join((f"frame {frame.frame}", f"t {frame.t_ns * 1e-9:.2f} s", f"[{stats.get('what', '-')}]")),
             SEP.join((f"render {_rate(stats.get('render_fps'))}", f"input {_rate(stats.get('input_fps'))}",
                       f"dropped {stats.get('dropped', 0)}"))]
    hops = hop_latencies_ms(frame.hops)
    if hops:
        lines.append(SEP.join(["latency ms", *(f"{n} {ms:.1f}" for n, ms in hops)]))
    if "tracks" in frame.meta:                   # --people N: a line per person (stream/people.py)
        for i, p in enumerate(frame.meta.get("persons", ())):
            c = frame.get(f"contact_state.{i}")
            on = [f"{n} {'ON' if v else 'off'}" for n, v in zip(FOOT_POINTS, c)] if c is not None else []
            lines.append(SEP.join([f"slot {p.get('slot', 0)}", f"track {p.get('track', -1)}",
                                   str(p.get('tracking', '-')), *on]))
        return lines
    if "tracking" in frame.meta:                 # the performer (nodes/tracking.py)
        lines.append(SEP.join((f"tracking {frame.meta['tracking']}", f"track {frame.meta.get('track', -1)}")))
    c = frame.get("contact_state")
    if c is not None:
        lines.append(SEP.join(["contact", *(f"{n} {'ON' if on else 'off'}" for n, on in zip(FOOT_POINTS, c))]))
    else:
        lines.append("contact  (no contact state)")
    return lines


def wrap(lines: list[str], scale: float, max_width_px: int) -> list[str]:
    """Lines of SEP-separated items -> display lines no wider than max_width_px where the
    items allow (an item wider than that keeps a line of its own); items joined by two spaces."""
    out = []
    for line in lines:
        cur = ""
        for item in line.split(SEP):
            joined = f"{cur}  {item}" if cur else item
            if cur and cv2.getTextSize(joined, FONT, scale, 1)[0][0] > max_width_px:
                out.append(cur)
                cur = "  " + item                 # a continuation, indented
            else:
                cur = joined
        out.append(cur)
    return out


def draw_text(img: np.ndarray, lines: list[str], scale: float | None = None) -> np.ndarray:
    """Draw lines top-left on a darkened box, in place, wrapped at their items to HUD_WIDTH of
    the image; the text scales with the image (0.5 at 720 rows, not under 0.42); returns img."""
    if not lines:
        return img
    if scale is None:
        scale = max(0.42, 0.5 * img.shape[0] / 720)
    lines = wrap(lines, scale, int(HUD_WIDTH * img.shape[1]))
    h = int(22 * scale / 0.5)
    w = max(cv2.getTextSize(t, FONT, scale, 1)[0][0] for t in lines) + 16
    box = img[4:8 + h * len(lines), 4:4 + w]
    box >>= 1                                    # darkened to half: the text stays readable
    for i, t in enumerate(lines):
        cv2.putText(img, t, (12, 4 + h * (i + 1) - 6), FONT, scale, (235, 235, 235), 1, cv2.LINE_AA)
    return img
