"""Stage timing and progress on stderr (the only place photostereo talks while working)."""

from __future__ import annotations

import sys
import time
from contextlib import contextmanager


class Progress:
    """Reports stages and their wall times on stderr unless quiet; keeps the timings."""

    def __init__(self, quiet: bool = False, stream=None):
        self.quiet = quiet
        self.stream = stream or sys.stderr
        self.timings: dict[str, float] = {}

    def say(self, message: str) -> None:
        if not self.quiet:
            print(f"photostereo: {message}", file=self.stream, flush=True)

    @contextmanager
    def stage(self, name: str, what: str):
        """Time a stage; print ``what`` when it starts and its wall time when it ends."""
        self.say(f"{what} ...")
        start = time.perf_counter()
        yield self
        self.timings[name] = time.perf_counter() - start
        self.say(f"{what}: {self.timings[name]:.2f} s")

    def fraction(self, label: str):
        """A ``callback(done, total)`` that prints percentages at most every 10%."""
        last = [-1]

        def report(done: int, total: int) -> None:
            pct = int(100 * done / max(total, 1)) // 10 * 10
            if pct != last[0]:
                last[0] = pct
                self.say(f"  {label} {pct}%")

        return report
