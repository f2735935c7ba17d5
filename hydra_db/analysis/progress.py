"""A minimal progress bar on stderr for the analysis commands (no dependency, no global state)."""

from __future__ import annotations

import sys
import time
from typing import IO


class Progress:
    """``with Progress(total, "basin radius") as bar: ... bar.advance()``.

    Redraws at most every ``min_interval`` seconds so a tight loop is not slowed by terminal writes.
    ``enabled=False`` makes every call a no-op (used by library callers and tests).
    """

    def __init__(self, total: int, label: str, stream: IO[str] | None = None, enabled: bool = True,
                 min_interval: float = 0.2, width: int = 30) -> None:
        self.total = max(int(total), 0)
        self.label = label
        self.stream = sys.stderr if stream is None else stream
        self.enabled = enabled
        self.min_interval = min_interval
        self.width = width
        self.done = 0
        self._start = time.perf_counter()
        self._last_draw = -float("inf")
        # On a terminal the bar redraws in place; in a log file only the final line is written.
        self._tty = bool(getattr(self.stream, "isatty", lambda: False)())

    def __enter__(self) -> "Progress":
        self._draw(force=True)
        return self

    def __exit__(self, *exc) -> None:
        self._draw(force=True, final=True)
        if self.enabled:
            self.stream.write("\n")
            self.stream.flush()

    def advance(self, n: int = 1) -> None:
        self.done += n
        self._draw()

    def _draw(self, force: bool = False, final: bool = False) -> None:
        if not self.enabled or (not self._tty and not final):
            return
        now = time.perf_counter()
        if not force and now - self._last_draw < self.min_interval and self.done < self.total:
            return
        self._last_draw = now
        frac = self.done / self.total if self.total else 1.0
        filled = int(round(self.width * min(frac, 1.0)))
        elapsed = now - self._start
        eta = elapsed / frac - elapsed if 0 < frac < 1 else 0.0
        self.stream.write(f"{chr(13) if self._tty else ''}{self.label}: [{'#' * filled}{'.' * (self.width - filled)}] "
                          f"{self.done}/{self.total} {elapsed:6.1f}s elapsed, {eta:6.1f}s left")
        self.stream.flush()
