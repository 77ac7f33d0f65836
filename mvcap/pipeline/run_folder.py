"""Run folders: their default place, input hashes, the up-to-date check, and atomic replacement."""

from __future__ import annotations

import hashlib
from pathlib import Path

from mvcap import __version__
from mvcap.errors import MvcapError
from mvcap.files import read_yaml
from mvcap.outputs import replace_dir, temporary_dir
from mvcap.pipeline.definition import Pipeline

__all__ = [
    "default_run_dir",
    "file_sha256",
    "replace_dir",
    "run_is_up_to_date",
    "temporary_run_dir",
]


def file_sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with path.open("rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def default_run_dir(session_path: Path) -> Path:
    return Path("runs") / session_path.stem


def run_is_up_to_date(run_dir: Path, input_hash: str, pipeline: Pipeline) -> bool:
    manifest = run_dir / "manifest.yaml"
    if not manifest.is_file():
        return False
    try:
        document = read_yaml(manifest, "run manifest")  # bounded: the folder may hold anything (docs/limits.md)
    except MvcapError:
        return False
    return (isinstance(document, dict) and document.get("input_sha256") == input_hash
            and document.get("config_hash") == pipeline.config_hash
            and document.get("mvcap_version") == __version__ and not document.get("interrupted"))


def _folder_sha256(folder: Path) -> str:
    digest = hashlib.sha256()
    for path in sorted(p for p in folder.rglob("*") if p.is_file()):
        digest.update(path.relative_to(folder).as_posix().encode() + b"\0" + file_sha256(path).encode())
    return digest.hexdigest()


def temporary_run_dir(run_dir: Path) -> Path:
    """A fresh temporary sibling of ``run_dir`` to write the run into (:func:`mvcap.outputs.temporary_dir`)."""
    return temporary_dir(run_dir)
