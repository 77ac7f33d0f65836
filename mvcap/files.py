"""Atomic file output, and bounded reads of the files a user hands in.

Writes: a result is either complete at its final path or absent (:func:`atomic_path`).

Reads: every limit that keeps a small hostile file from costing gigabytes lives here (``docs/limits.md``
lists them and why): text and YAML files are size-capped before reading (:data:`MAX_YAML_BYTES`,
:data:`MAX_TEXT_BYTES`); YAML is safe-loaded and its aliases may not expand it past :data:`MAX_YAML_NODES`
nodes (:func:`parse_yaml`); an image's dimensions are read from its header bytes and checked against
:data:`MAX_IMAGE_PIXELS`, and against the size the rig expects, before it is decoded (:func:`check_image`).
"""

from __future__ import annotations

import contextlib
import os
import struct
import tempfile
from collections.abc import Iterator
from pathlib import Path

import yaml

from mvcap.errors import MvcapError

__all__ = [
    "MAX_IMAGE_FILE_BYTES",
    "MAX_IMAGE_PIXELS",
    "MAX_TEXT_BYTES",
    "MAX_YAML_BYTES",
    "MAX_YAML_NODES",
    "atomic_path",
    "atomic_write_bytes",
    "atomic_write_text",
    "check_file_size",
    "check_image",
    "image_header",
    "parse_yaml",
    "read_image_bytes",
    "read_text",
    "read_yaml",
]

#: Largest YAML file read (calibrations, boards, pipelines), bytes. A 256-camera calibration is about 150 KB;
#: PyYAML needs about 35 bytes of memory per byte of text, so this keeps a YAML read under ~150 MB.
MAX_YAML_BYTES = 4 * 2**20
#: Largest number of nodes (scalars, lists, mappings) a YAML document may hold once its aliases are expanded.
#: A 256-camera calibration has about 10,000; an alias bomb ("a billion laughs") has billions.
MAX_YAML_NODES = 1_000_000
#: Largest other text file read (e.g. a video's timestamps: one line per frame, ~16 MB for ten hours at 30 fps).
MAX_TEXT_BYTES = 64 * 2**20
#: Largest image decoded, pixels (2**25: 8K UHD, 7680x4320, fits). Decoded as 8-bit BGR that is at most 100 MB;
#: the worst case (16-bit RGBA PNG kept unchanged) 268 MB.
MAX_IMAGE_PIXELS = 2**25
#: Largest image file read, bytes (an 8K 16-bit PNG of pure noise is about 200 MB; camera images are far smaller).
MAX_IMAGE_FILE_BYTES = 256 * 2**20


@contextlib.contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; rename it onto ``path`` when the block succeeds.

    On an exception (including KeyboardInterrupt) the temporary file is removed and ``path`` is
    left as it was.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    handle, name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(handle)
    temporary = Path(name)
    os.chmod(temporary, 0o666 & ~_umask())  # mkstemp makes 0600; outputs get the user's usual mode
    try:
        yield temporary
        os.replace(temporary, path)
    except BaseException:
        temporary.unlink(missing_ok=True)
        raise


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def atomic_write_bytes(path: str | Path, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically."""
    with atomic_path(path) as temporary:
        temporary.write_bytes(data)


def atomic_write_text(path: str | Path, text: str) -> None:
    """Write UTF-8 ``text`` to ``path`` atomically."""
    atomic_write_bytes(path, text.encode("utf-8"))


def check_file_size(path: Path, limit: int, what: str, error: type[MvcapError]) -> None:
    """Refuse a file larger than ``limit`` bytes before reading it."""
    try:
        size = path.stat().st_size
    except OSError as exc:
        raise error(f"{path}: cannot read {what} ({exc.strerror or exc})") from exc
    if size > limit:
        raise error(f"{path}: {size} bytes, more than the {limit}-byte limit for a {what} file (docs/limits.md)")


def read_text(
    path: str | Path, what: str, error: type[MvcapError] = MvcapError, max_bytes: int = MAX_TEXT_BYTES
) -> str:
    """Read a UTF-8 text file, raising ``error`` with one line naming the file and ``what`` it should hold.

    A file over ``max_bytes`` bytes is refused before it is read.
    """
    path = Path(path)
    if path.is_dir():
        raise error(f"{path}: is a folder, not a {what} file")
    check_file_size(path, max_bytes, what, error)
    try:
        with open(path, "rb") as handle:
            data = handle.read(max_bytes + 1)  # the file may have grown since stat()
    except OSError as exc:
        raise error(f"{path}: cannot read {what} ({exc.strerror or exc})") from exc
    if len(data) > max_bytes:
        raise error(f"{path}: more than the {max_bytes}-byte limit for a {what} file (docs/limits.md)")
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise error(f"{path}: not a UTF-8 text file (a {what} file is text)") from exc


class _BoundedLoader(yaml.SafeLoader):
    """``yaml.SafeLoader`` that refuses documents whose aliases expand past :data:`MAX_YAML_NODES` nodes."""

    def compose_document(self) -> yaml.Node:
        node = super().compose_document()
        _count_expanded_nodes(node)
        return node


class _TooLarge(yaml.YAMLError):
    """Internal: the document is over a limit (the message says which)."""


def _children(node: yaml.Node) -> list[yaml.Node]:
    if isinstance(node, yaml.SequenceNode):
        return list(node.value)
    if isinstance(node, yaml.MappingNode):
        return [part for pair in node.value for part in pair]
    return []


def _count_expanded_nodes(root: yaml.Node) -> int:
    """Nodes of the document with every alias expanded; raises :class:`_TooLarge` over the limit or on a cycle.

    Iterative (a deep document must not exhaust the stack) and memoised per node, so an alias bomb is counted
    in time proportional to its text, not to its expansion.
    """
    counts: dict[int, int] = {}
    open_nodes: set[int] = set()
    stack: list[tuple[yaml.Node, bool]] = [(root, False)]
    while stack:
        node, children_done = stack.pop()
        key = id(node)
        if children_done:
            open_nodes.discard(key)
            total = 1 + sum(counts[id(child)] for child in _children(node))
            if total > MAX_YAML_NODES:
                raise _TooLarge(f"more than {MAX_YAML_NODES} values once its aliases are expanded")
            counts[key] = total
            continue
        if key in counts:
            continue
        if key in open_nodes:
            raise _TooLarge("an alias refers to a node that contains it (a recursive structure)")
        open_nodes.add(key)
        stack.append((node, True))
        for child in _children(node):
            if id(child) in open_nodes:
                raise _TooLarge("an alias refers to a node that contains it (a recursive structure)")
            if id(child) not in counts:
                stack.append((child, False))
    return counts[id(root)]


def parse_yaml(text: str, source: str, error: type[MvcapError] = MvcapError) -> object:
    """Parse YAML text safely and within :data:`MAX_YAML_NODES`; errors are one line naming ``source``.

    The one YAML parser for user data: files (:func:`read_yaml`) and YAML held in other files (the pipeline
    and rig a run recorded).
    """
    if len(text) > MAX_YAML_BYTES:
        raise error(f"{source}: {len(text)} characters of YAML, more than the {MAX_YAML_BYTES} limit (docs/limits.md)")
    try:
        return yaml.load(text, Loader=_BoundedLoader)
    except _TooLarge as exc:
        raise error(f"{source}: YAML document too large: {exc} (docs/limits.md)") from exc
    except yaml.YAMLError as exc:
        where = getattr(exc, "problem_mark", None)
        at = f" at line {where.line + 1}" if where is not None else ""
        raise error(f"{source}: not valid YAML{at} ({exc.__class__.__name__})") from exc
    except RecursionError as exc:  # PyYAML composes recursively: a very deeply nested document
        raise error(f"{source}: YAML nested too deeply") from exc


def read_yaml(path: str | Path, what: str, error: type[MvcapError] = MvcapError) -> object:
    """Read a YAML file safely, within :data:`MAX_YAML_BYTES` and :data:`MAX_YAML_NODES`.

    ``what`` names the content for the message, e.g. ``"calibration"``; errors are ``error`` with one line
    naming the file.
    """
    text = read_text(path, what, error, max_bytes=MAX_YAML_BYTES)
    return parse_yaml(text, str(path), error)


# --------------------------------------------------------------------------------------------------
# Images: dimensions from the header bytes, before any decoding

_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
# JPEG start-of-frame markers (baseline, extended, progressive, lossless; Huffman and arithmetic coded).
_JPEG_SOF = {0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF}


def _jpeg_size(data: bytes) -> tuple[int, int] | None:
    position = 2
    while position + 4 <= len(data):
        if data[position] != 0xFF:
            return None
        marker = data[position + 1]
        if marker == 0xFF:  # fill byte
            position += 1
            continue
        if marker in (0x01, *range(0xD0, 0xD9)):  # markers without a length
            position += 2
            continue
        (length,) = struct.unpack_from(">H", data, position + 2)
        if marker in _JPEG_SOF:
            if length < 7 or position + 9 > len(data):
                return None
            height, width = struct.unpack_from(">HH", data, position + 5)
            return width, height
        if marker == 0xDA or length < 2:  # start of scan before any frame header
            return None
        position += 2 + length
    return None


def image_header(data: bytes) -> tuple[str, tuple[int, int] | None] | None:
    r"""The format and ``(width, height)`` an encoded image declares, read from its header bytes only.

    Returns
    -------
    header : tuple or None
        ``("jpeg" | "png" | "bmp", (width, height))``; the size is None when the header is cut off or
        malformed. None for other formats (OpenCV's own pixel limit then applies, see docs/limits.md).

    Examples
    --------
    >>> ihdr = b"\x00\x00\x00\x0dIHDR" + (640).to_bytes(4, "big") + (480).to_bytes(4, "big")
    >>> image_header(b"\x89PNG\r\n\x1a\n" + ihdr)
    ('png', (640, 480))
    """
    if data.startswith(_PNG_SIGNATURE):
        if len(data) < 24 or data[12:16] != b"IHDR":
            return "png", None
        width, height = struct.unpack_from(">II", data, 16)
        return "png", (width, height)
    if data.startswith(b"\xff\xd8"):
        return "jpeg", _jpeg_size(data)
    if data.startswith(b"BM") and len(data) >= 26:
        width, height = struct.unpack_from("<ii", data, 18)
        return "bmp", (abs(width), abs(height))
    return None


def check_image(
    data: bytes,
    where: str,
    error: type[MvcapError] = MvcapError,
    expected_size: tuple[int, int] | None = None,
) -> None:
    """Refuse an encoded image, before decoding it, whose header declares too many pixels or the wrong size.

    Parameters
    ----------
    data : bytes
        The encoded image (JPEG, PNG, BMP are checked; other formats are left to OpenCV's pixel limit).
    where : str
        Names the image in the message (a file, or a topic and time).
    error : type
        The MvcapError subclass raised.
    expected_size : (width, height), optional
        The size the rig says this camera's images have.
    """
    if len(data) > MAX_IMAGE_FILE_BYTES:
        raise error(f"{where}: {len(data)} bytes, more than the {MAX_IMAGE_FILE_BYTES}-byte image limit "
                    "(docs/limits.md)")
    header = image_header(data)
    if header is None:
        return
    kind, size = header
    if size is None:
        raise error(f"{where}: not a readable image (the {kind.upper()} header is cut off or malformed)")
    width, height = size
    if width <= 0 or height <= 0:
        raise error(f"{where}: the {kind.upper()} header declares an empty {width}x{height} image")
    if width * height > MAX_IMAGE_PIXELS:
        raise error(f"{where}: the {kind.upper()} header declares {width}x{height} pixels, more than the "
                    f"{MAX_IMAGE_PIXELS}-pixel limit (docs/limits.md)")
    if expected_size is not None and (width, height) != tuple(expected_size):
        raise error(f"{where}: a {width}x{height} image, but the camera's images are "
                    f"{expected_size[0]}x{expected_size[1]}")


def read_image_bytes(path: str | Path, error: type[MvcapError] = MvcapError) -> bytes:
    """An image file's bytes, refused over :data:`MAX_IMAGE_FILE_BYTES` (then check with :func:`check_image`)."""
    path = Path(path)
    check_file_size(path, MAX_IMAGE_FILE_BYTES, "image", error)
    try:
        return path.read_bytes()
    except OSError as exc:
        raise error(f"{path}: cannot read image ({exc.strerror or exc})") from exc
