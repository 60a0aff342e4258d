"""The one progress convention (dependency-free).

A long library function takes ``progress_factory(desc, total)`` and reports through the bar it
returns: ``bar.update(k=1)`` as work is done, ``bar.close()`` at the end (a bar is also a
context manager). Library code never prints: its default factory is :func:`silent`. The
commands pass :class:`Progress`, a bar on stderr shown only on a terminal (unless forced).
"""
from __future__ import annotations

import sys
import time


class Progress:
    """A text bar on ``stream`` (stderr): ``desc: [####      ] n/total rate/s``. ``enabled``:
    None shows it only when the stream is a terminal."""

    def __init__(self, desc: str, total: int, stream=None, enabled: bool | None = None):
        self.total = max(int(total), 0)
        self.desc = desc
        self.n = 0
        self.stream = stream or sys.stderr
        self.enabled = self.stream.isatty() if enabled is None else enabled
        self.t0 = time.perf_counter()
        self._last = 0.0
        self._closed = False

    def update(self, k: int = 1) -> None:
        self.n += k
        now = time.perf_counter()
        if self.enabled and (now - self._last > 0.2 or self.n >= self.total):
            self._last = now
            frac = min(1.0, self.n / self.total) if self.total else 1.0
            bar = "#" * int(30 * frac)
            rate = self.n / max(now - self.t0, 1e-9)
            self.stream.write(f"\r{self.desc}: [{bar:<30}] {self.n}/{self.total} {rate:.1f}/s")
            if self.n >= self.total:
                self.stream.write("\n")
                self._closed = True
            self.stream.flush()

    def close(self) -> None:
        """End the bar's line (once; a bar that reached its total has ended it)."""
        if self.enabled and not self._closed:
            self.stream.write("\n")
            self.stream.flush()
        self._closed = True

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
        return False


class _Silent:
    def update(self, k: int = 1) -> None:
        pass

    def close(self) -> None:
        pass

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False


def silent(desc: str, total: int) -> _Silent:
    """The library's default ``progress_factory``: reports nothing."""
    return _Silent()
