"""Progress of a dry run over simulated seconds: a live bar on a terminal, whole lines elsewhere (a log, CI)."""

from __future__ import annotations

import sys
import time


class Progress:
    """``start(total)`` then ``show(done, note)`` (in ``unit``s) and ``close()``. On a terminal a tqdm
    bar; otherwise a line at every tenth of the total, and at least every ``every_s`` seconds."""

    def __init__(self, label: str = "dry run", stream=None, every_s: float = 30.0, unit: str = "variants") -> None:
        self.label, self.stream, self.every_s, self.unit = label, stream or sys.stderr, every_s, unit
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self._bar = None
        self.total, self.done = 0.0, 0.0

    def start(self, total: float) -> None:
        self.total, self.done = max(float(total), 1e-9), 0.0
        self._next_frac, self._t_last = 0.1, time.monotonic()
        if self.tty:
            from tqdm import tqdm

            self._bar = tqdm(total=round(self.total, 1), unit=f" {self.unit}", desc=self.label, file=self.stream)

    def show(self, done: float, note: str = "") -> None:
        done = min(float(done), self.total)
        if done <= self.done:
            return
        if self._bar is not None:
            self._bar.update(round(done - self.done, 2))
            self._bar.set_postfix_str(note)
        else:
            frac = done / self.total
            now = time.monotonic()
            if frac >= self._next_frac or now - self._t_last >= self.every_s:
                print(f"{self.label}: {100 * frac:3.0f}% of {self.total:.0f} {self.unit}" + (f" ({note})" if note else ""),
                      file=self.stream, flush=True)
                self._next_frac = (int(frac * 10) + 1) / 10
                self._t_last = now
        self.done = done

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()
            self._bar = None
