"""A small progress line on stderr for long work (no dependency)."""

from __future__ import annotations

import sys
import time


class Progress:
    """``with Progress(total, 'simulations') as p: p.update(k)``; silent if disabled."""

    def __init__(self, total: int, label: str, enabled: bool = True, every: float = 0.5):
        self.total, self.label, self.enabled, self.every = total, label, enabled, every
        self.done = 0
        self.t0 = time.perf_counter()
        self._last = 0.0

    def update(self, k: int = 1, note: str = "") -> None:
        self.done += k
        if not self.enabled:
            return
        now = time.perf_counter()
        if now - self._last < self.every and self.done < self.total:
            return
        self._last = now
        frac = self.done / self.total if self.total else 1.0
        bar = "#" * int(24 * frac)
        msg = (f"\r{self.label}: [{bar:<24}] {self.done}/{self.total} "
               f"{now - self.t0:6.1f}s {note}")
        sys.stderr.write(msg[:120])
        sys.stderr.flush()

    def __enter__(self) -> Progress:
        return self

    def __exit__(self, *exc) -> None:
        if self.enabled and self.total:
            sys.stderr.write("\n")
            sys.stderr.flush()
