"""Progress bars that stay readable in CI logs."""

from __future__ import annotations

import sys
from typing import Any

from tqdm.auto import tqdm


def progress_bar(total: int, enabled: bool, unit: str, desc: str) -> Any:
    """A tqdm bar; redrawn at most every 10 s when stderr is not a terminal (a log file gets a line per redraw)."""
    interactive = hasattr(sys.stderr, "isatty") and sys.stderr.isatty()
    return tqdm(total=total, disable=not enabled, unit=unit, desc=desc, mininterval=0.1 if interactive else 10.0,
                dynamic_ncols=interactive)
