"""Progress bars for the commands (tqdm), one rule for all of them: drawn on stderr, and only when stdout is
a terminal, so a pipe, a log file or a ``--json`` consumer never sees one."""

from __future__ import annotations

import sys

from tqdm import tqdm


def stdout_is_terminal() -> bool:
    isatty = getattr(sys.stdout, "isatty", None)
    return bool(isatty and isatty())


def progress_bar(total: int | None, label: str, enabled: bool = True, unit: str = "it") -> tqdm:
    """A tqdm bar of ``total`` steps (None: a counter without an end): ``with progress_bar(n, "basin radius")
    as bar: ... bar.update()``. ``enabled=False`` (library callers, tests) or a stdout that is not a terminal
    makes every call a no-op."""
    return tqdm(total=total, desc=label, unit=unit, file=sys.stderr, disable=not (enabled and stdout_is_terminal()),
                mininterval=0.2, dynamic_ncols=True, leave=True)
