"""A dependency-free progress bar with a time estimate, written to stderr."""

from __future__ import annotations

import sys
import time


class Progress:
    """``with Progress(total, "label") as p: ... p.advance()`` — redraws at most 10 times a second."""

    def __init__(self, total: int, label: str = "", stream=None, enabled: bool = True, width: int = 28):
        self.total = max(int(total), 1)
        self.label = label
        self.stream = stream or sys.stderr
        self.enabled = enabled
        self.width = width
        self.done = 0
        self.start = time.monotonic()
        self._last = 0.0
        self.suffix = ""

    def __enter__(self) -> Progress:
        self._draw(force=True)
        return self

    def __exit__(self, *exc) -> None:
        self._draw(force=True)
        if self.enabled:
            self.stream.write("\n")
            self.stream.flush()

    def advance(self, n: int = 1, suffix: str | None = None) -> None:
        self.done += n
        if suffix is not None:
            self.suffix = suffix
        self._draw()

    def _draw(self, force: bool = False) -> None:
        if not self.enabled:
            return
        now = time.monotonic()
        if not force and now - self._last < 0.1 and self.done < self.total:
            return
        self._last = now
        frac = min(self.done / self.total, 1.0)
        filled = int(round(frac * self.width))
        elapsed = now - self.start
        eta = (elapsed / self.done * (self.total - self.done)) if self.done else float("nan")
        eta_s = "--:--" if eta != eta else _fmt(eta)
        bar = "#" * filled + "-" * (self.width - filled)
        self.stream.write(
            f"\r{self.label} [{bar}] {self.done}/{self.total} {_fmt(elapsed)} elapsed, ETA {eta_s} {self.suffix}"
        )
        self.stream.flush()


def _fmt(seconds: float) -> str:
    seconds = int(seconds)
    h, rem = divmod(seconds, 3600)
    m, s = divmod(rem, 60)
    return f"{h}:{m:02d}:{s:02d}" if h else f"{m:02d}:{s:02d}"
