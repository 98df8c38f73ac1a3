"""Atomic file writes: results of long runs are either there whole or not at all.

Every writer of the toolkit's results (leaderboard cells, tuned gain sets, RL checkpoints,
reports, figures) goes through ``atomic_write``: the data go to a temporary file beside the
target, which is then renamed over it (``os.replace``, atomic on one filesystem), so an
interrupted run never leaves a truncated file that a resumed run would trust.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any


def atomic_write(path: str | Path, data: str | bytes | Callable[[Path], None]) -> None:
    """Write ``data`` to ``path`` atomically.

    Parameters
    ----------
    path : str or Path
    data : str, bytes, or callable
        Text (UTF-8), bytes, or a function that writes the file at the path it is given (for
        writers that take a file name, such as ``model.save`` or ``fig.savefig``).
    """
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    try:
        if callable(data):
            data(tmp)
        else:
            tmp.write_bytes(data.encode() if isinstance(data, str) else data)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def atomic_write_json(path: str | Path, doc: Any, indent: int | None = 1) -> None:
    """``atomic_write`` of ``json.dumps(doc, indent=indent)``."""
    atomic_write(path, json.dumps(doc, indent=indent))
