"""A dependency-free progress bar for the CLI (stderr only; silent when not a terminal
unless forced)."""
from __future__ import annotations

import sys
import time


class Progress:
    def __init__(self, total: int, desc: str, stream=None, enabled: bool | None = None):
        self.total = max(int(total), 0)
        self.desc = desc
        self.n = 0
        self.stream = stream or sys.stderr
        self.enabled = self.stream.isatty() if enabled is None else enabled
        self.t0 = time.perf_counter()
        self._last = 0.0

    def update(self, k: int = 1) -> None:
        self.n += k
        now = time.perf_counter()
        if self.enabled and (now - self._last > 0.2 or self.n >= self.total):
            self._last = now
            frac = self.n / self.total if self.total else 1.0
            bar = "#" * int(30 * frac)
            rate = self.n / max(now - self.t0, 1e-9)
            self.stream.write(f"\r{self.desc}: [{bar:<30}] {self.n}/{self.total} {rate:.1f}/s")
            if self.n >= self.total:
                self.stream.write("\n")
            self.stream.flush()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        if self.enabled and self.n < self.total:
            self.stream.write("\n")
        return False
