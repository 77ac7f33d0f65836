"""Shared helpers for benchmark scripts: timing medians and updating one section of results.md."""

from __future__ import annotations

import os
import platform
import re
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

RESULTS = Path(__file__).with_name("results.md")


def median_time(function: Callable[[], object], repeats: int = 7, number: int = 10) -> tuple[float, float]:
    """Median and spread (min-max) of the per-call time in seconds over ``repeats`` blocks of ``number`` calls."""
    function()  # warm-up (caches, lazy imports)
    samples = []
    for _ in range(repeats):
        start = time.perf_counter()
        for _ in range(number):
            function()
        samples.append((time.perf_counter() - start) / number)
    samples_array = np.array(samples)
    return float(np.median(samples_array)), float(samples_array.max() - samples_array.min())


def machine() -> str:
    return f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}"


def update_section(name: str, markdown: str) -> None:
    """Replace the ``name`` section of results.md (between its markers), appending it if absent."""
    begin, end = f"<!-- {name}:begin -->", f"<!-- {name}:end -->"
    block = f"{begin}\n{markdown.rstrip()}\n{end}"
    header = "# Benchmark results\n\nEach section is written by the script it names; re-run it to refresh.\n"
    text = RESULTS.read_text() if RESULTS.exists() else header
    pattern = re.compile(re.escape(begin) + r".*?" + re.escape(end), re.DOTALL)
    text = pattern.sub(lambda _: block, text) if pattern.search(text) else text.rstrip() + "\n\n" + block + "\n"
    RESULTS.write_text(text)


def table(header: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(row) + " |" for row in rows]
    return "\n".join(lines)
