"""Progress where a person watches, lines where a log does: a progress bar redraws one line with carriage
returns, which a log file keeps as one ever longer line, so bars are drawn only on a terminal; elsewhere
the epoch lines and the one line each long step logs before it starts are the progress."""

from __future__ import annotations

import sys


def bars_shown(progress: bool = True) -> bool:
    """Whether to draw progress bars: asked for, and stderr (where tqdm draws) is a terminal."""
    return bool(progress) and sys.stderr.isatty()
