"""The cohort progress bar: subjects done (of all inputs), failed, the fitting rate and the time left.

On a terminal it redraws one line (at most 5 times a second); in a log file (a batch job's
output) it writes a full line at every 10 % and at most every 30 s otherwise, so logs stay short.
"""

from __future__ import annotations

import sys
import time

__all__ = ["Progress", "format_duration"]


def format_duration(seconds: float) -> str:
    """``75.2`` -> ``"1m15s"``; ``4000`` -> ``"1h06m"``; ``3.2`` -> ``"3.2s"``."""
    s = max(float(seconds), 0.0)
    if s < 60:
        return f"{s:.1f}s"
    if s < 3600:
        return f"{int(s // 60)}m{int(s % 60):02d}s"
    return f"{int(s // 3600)}h{int(s % 3600 // 60):02d}m"


class Progress:
    """Progress of a cohort run.

    Parameters
    ----------
    total : int
        All inputs of the run.
    resumed : int
        Inputs already complete (counted as done from the start, not in the rate).
    stream : file, default sys.stderr
    enabled : bool
        False: print nothing.
    """

    def __init__(self, total: int, *, resumed: int = 0, stream=None, enabled: bool = True, width: int = 24):
        self.total, self.done, self.failed, self.resumed = int(total), int(resumed), 0, int(resumed)
        self.stream = stream if stream is not None else sys.stderr
        self.enabled = enabled
        self.width = width
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self.t0 = time.perf_counter()
        self._last_draw = 0.0
        self._last_decile = -1

    @property
    def fitted(self) -> int:
        return self.done - self.resumed

    def rate(self) -> float:
        """Subjects fitted (ok or failed) per second since the start, resumed ones not counted."""
        dt = time.perf_counter() - self.t0
        return self.fitted / dt if dt > 0 else 0.0

    def line(self) -> str:
        filled = int(self.width * self.done / max(self.total, 1))
        bar = "#" * filled + "-" * (self.width - filled)
        r = self.rate()
        left = self.total - self.done
        eta = f", {format_duration(left / r)} left" if r > 0 and left else ""
        failed = f", {self.failed} failed" if self.failed else ""
        return f"jaxmesh cc [{bar}] {self.done}/{self.total} done{failed}, {r:.2f} subjects/s{eta}"

    def update(self, ok: bool) -> None:
        self.done += 1
        self.failed += 0 if ok else 1
        self._draw(final=self.done >= self.total)

    def start(self) -> None:
        self._draw(final=self.done >= self.total, force=True)

    def _draw(self, *, final: bool, force: bool = False) -> None:
        if not self.enabled:
            return
        now = time.perf_counter()
        if self.tty:
            if final or force or now - self._last_draw >= 0.2:
                self.stream.write("\r" + self.line() + ("\n" if final else ""))
                self.stream.flush()
                self._last_draw = now
            return
        decile = int(10 * self.done / max(self.total, 1))
        if final or force or decile > self._last_decile or now - self._last_draw >= 30:
            self.stream.write(self.line() + "\n")
            self.stream.flush()
            self._last_draw, self._last_decile = now, decile
