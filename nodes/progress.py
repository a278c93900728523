"""`progress[:TOTAL]` sink: a one-line progress bar on stderr, for long replays and the demo."""
from __future__ import annotations

import sys
import time

from dataclasses import dataclass

from planted.stream.options import RunOptions, option

from .base import Sink


@dataclass(frozen=True)
class ProgressOptions:
    total: int = option(0, "frames expected (progress:TOTAL): a bar; 0 a counter", "frames")
    hz: float = option(10.0, "redraws per second at most (stderr is not free)", "Hz")
    width: int = option(30, "bar width", "characters")


class ProgressSink(Sink):
    """Redraws at most `hz` times a second; a bar when the total is known, a counter otherwise."""
    takes_people = True             # writes a people frame itself (stream/people.py)
    Options = ProgressOptions

    def __init__(self, total: int = 0, hz: float = 10.0, width: int = 30, **params):
        super().__init__(**params)
        self.total, self.period_s, self.width = int(total), 1.0 / hz, int(width)
        self.seen = 0
        self._t0 = self._last = 0.0

    @classmethod
    def from_spec(cls, arg: str, run: RunOptions = RunOptions(), **params) -> "ProgressSink":
        return cls(**({"total": int(arg)} if arg else {}), **params)

    def write(self, frame) -> None:
        now = time.monotonic()
        if self.seen == 0:
            self._t0 = self._last = now     # first frame: start the clock, draw from the next
        self.seen += 1
        if now - self._last >= self.period_s:
            self._last = now
            self._draw(now)

    def _draw(self, now: float) -> None:
        fps = self.seen / max(now - self._t0, 1e-9)
        if self.total:
            done = min(self.seen / self.total, 1.0)
            fill = int(round(done * self.width))
            bar = f"[{'#' * fill}{'.' * (self.width - fill)}] {self.seen}/{self.total}"
        else:
            bar = f"{self.seen} frames"
        sys.stderr.write(f"\r{bar}  {fps:5.1f} fps ")
        sys.stderr.flush()

    def teardown(self) -> None:
        if self.seen:
            self._draw(time.monotonic())
            sys.stderr.write("\n")
            sys.stderr.flush()
