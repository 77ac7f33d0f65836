"""Progress reporting and run log files.

On a terminal, long loops show a tqdm progress bar on stderr; otherwise (CI, pipes, notebooks that
redirect) they log a plain line every 10 %. Every command that writes outputs also writes a log file
next to them (:func:`log_to_file`).
"""

from __future__ import annotations

import contextlib
import logging
import sys
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import TypeVar

__all__ = ["log_to_file", "progress"]

T = TypeVar("T")
log = logging.getLogger("mvcap")


def progress(items: Iterable[T], total: int | None, description: str) -> Iterator[T]:
    """Iterate over ``items`` while reporting progress (bar on a TTY, log lines otherwise)."""
    if sys.stderr.isatty():
        from tqdm import tqdm

        yield from tqdm(items, total=total, desc=description, unit="frame", leave=False, dynamic_ncols=True)
        return
    step = max(1, (total or 0) // 10)
    count = 0
    for count, item in enumerate(items, start=1):
        yield item
        if total and count % step == 0 and count < total:
            log.info("%s: %d/%d (%d%%)", description, count, total, 100 * count // total)
    log.info("%s: %d done", description, count)


@contextlib.contextmanager
def log_to_file(path: str | Path, level: int = logging.INFO) -> Iterator[Path]:
    """Copy the ``mvcap`` logger's records into ``path`` for the duration of the block."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    handler = logging.FileHandler(path, mode="w", encoding="utf-8")
    handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
    handler.setLevel(level)
    log.addHandler(handler)
    previous = log.level
    if log.level == logging.NOTSET or log.level > level:
        log.setLevel(level)
    try:
        yield path
    finally:
        log.removeHandler(handler)
        handler.close()
        log.setLevel(previous)
