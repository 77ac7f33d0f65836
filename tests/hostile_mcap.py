"""Helpers for hostile-input tests: a copy of an MCAP file with some messages or metadata changed, and the CLI.

Not a test module: the tests of the parameter, file-name and input-value rules import it.
"""

from __future__ import annotations

import json
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

from mvcap.formats.mcap_io import McapReader, McapWriter

#: Edits a decoded JSON message of ``topic`` (its index among that topic's messages) into new bytes, or None.
MessageEdit = Callable[[str, int, Any], bytes | None]


def rewrite_mcap(source: Path, target: Path, edit: MessageEdit | None = None,
                 metadata: Callable[[str, dict[str, str]], dict[str, str]] | None = None) -> None:
    """Copy ``source`` to ``target`` record by record, with ``edit`` changing JSON messages and ``metadata`` records."""
    reader = McapReader(source)
    counts: dict[str, int] = {}
    with McapWriter(target, profile=reader.profile) as writer:
        for schema, channel, message in reader.iter_raw():
            data = message.data
            if edit is not None and channel.message_encoding == "json":
                index = counts.get(channel.topic, 0)
                counts[channel.topic] = index + 1
                changed = edit(channel.topic, index, json.loads(data))
                data = data if changed is None else changed
            writer.write_raw(channel.topic, schema.name if schema else "", schema.encoding if schema else "",
                             schema.data if schema else b"", channel.message_encoding, data, message.log_time,
                             message.publish_time, channel_metadata=dict(channel.metadata))
        for name, record in reader.metadata().items():
            writer.add_metadata(name, metadata(name, dict(record)) if metadata else record)


def cli(*args: str, cwd: Path | None = None) -> subprocess.CompletedProcess:
    """``mvcap -q ARGS`` (warnings and errors only on stderr, so an error is the one line there)."""
    return subprocess.run([sys.executable, "-m", "mvcap.cli", "-q", *args], capture_output=True, text=True,
                          timeout=600, cwd=cwd)


def assert_one_line_error(result: subprocess.CompletedProcess, *fragments: str, code: int = 2) -> str:
    """Exit ``code``, no traceback, one line on stderr holding every fragment; returns the line."""
    assert result.returncode == code, result.stderr
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in result.stderr, result.stderr
    for fragment in fragments:
        assert fragment in lines[0], lines[0]
    return lines[0]


def files_under(folder: Path) -> set[str]:
    """Every path under ``folder`` (relative), to show that a refused command wrote nothing."""
    return {p.relative_to(folder).as_posix() for p in folder.rglob("*")}
