"""The command line: version, help of every subcommand, and one-line errors with exit code 2."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from mvcap import __version__
from mvcap.cli import build_parser, main

REPO = Path(__file__).resolve().parents[1]


def run(*args: str, cwd: Path | None = None) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "mvcap.cli", *args], capture_output=True, text=True, cwd=cwd, timeout=120
    )


def subcommands() -> list[str]:
    parser = build_parser()
    action = next(a for a in parser._actions if a.dest == "command")
    return sorted(action.choices)


def test_version():
    result = run("--version")
    assert result.returncode == 0
    assert result.stdout.strip() == f"mvcap {__version__}"


@pytest.mark.parametrize("command", subcommands())
def test_every_subcommand_has_help(command, capsys):
    with pytest.raises(SystemExit) as exit_info:
        main([command, "--help"])
    assert exit_info.value.code == 0
    assert "usage: mvcap " + command in capsys.readouterr().out


def one_error_line(result: subprocess.CompletedProcess, *fragments: str) -> None:
    assert result.returncode == 2, result.stderr
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1, result.stderr  # one line, no traceback
    for fragment in fragments:
        assert fragment in lines[0]


def test_info_on_bad_files(tmp_path: Path):
    text = tmp_path / "notes.mcap"
    text.write_text("this is not an mcap file\n")
    one_error_line(run("info", str(text)), "notes.mcap")
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    one_error_line(run("info", str(empty)), "empty.mcap", "empty")
    truncated = tmp_path / "truncated.mcap"
    data = (REPO / "sample_logs" / "demo.mcap").read_bytes()
    truncated.write_bytes(data[: len(data) // 2])
    one_error_line(run("info", str(truncated)), "truncated.mcap", "truncated")
    one_error_line(run("info", str(tmp_path / "missing.mcap")), "missing.mcap")


def test_info_on_a_session_without_cameras(tmp_path: Path):
    from mvcap.formats.mcap_io import McapWriter

    path = tmp_path / "nocams.mcap"
    with McapWriter(path) as writer:
        writer.write_json("/other", "x.Thing", {"title": "x.Thing", "type": "object"}, {"a": 1}, 1)
    one_error_line(run("info", str(path)), "nocams.mcap", "no camera topics")


def test_info_describes_the_sample():
    result = run("info", str(REPO / "sample_logs" / "demo.mcap"))
    assert result.returncode == 0, result.stderr
    assert "4" in result.stdout and "360 multi-view frames" in result.stdout
    assert "Ground truth yes" in result.stdout


def test_simulate_then_info(tmp_path: Path):
    out = tmp_path / "s.mcap"
    result = run("simulate", "-o", str(out), "--frames", "20", "--cameras", "3", "--seed", "7")
    assert result.returncode == 0, result.stderr
    assert out.exists() and (tmp_path / "s.log").exists()  # a log beside the output
    info = run("info", str(out), "--json")
    assert info.returncode == 0 and '"cam2"' in info.stdout


def test_simulate_bad_values(tmp_path: Path):
    one_error_line(run("simulate", "-o", str(tmp_path / "x.mcap"), "--cameras", "1"), "camera")
    one_error_line(run("simulate", "-o", str(tmp_path / "x.mcap"), "--outlier-fraction", "1.5"), "outlier")
    rig = REPO / "calib" / "sample_rig_truth.yaml"
    one_error_line(run("simulate", "-o", str(tmp_path / "x.mcap"), "--rig", str(rig), "--cameras", "3"), "--cameras")
    one_error_line(run("simulate", "-o", str(tmp_path / "x.mcap"), "--rig", str(tmp_path / "nope.yaml")), "nope.yaml")
    assert not (tmp_path / "x.mcap").exists()
