"""Progress bars for someone watching a terminal; a log gets the one line per epoch or stage printed anyway."""
from __future__ import annotations

import sys

from tqdm import tqdm


def progress_bar(iterable=None, *, enabled: bool = True, **options) -> tqdm:
    """A tqdm bar, drawn only when ``enabled`` and stdout is a terminal (never hundreds of frames in a log)."""
    return tqdm(iterable, disable=not (enabled and sys.stdout.isatty()), **options)
