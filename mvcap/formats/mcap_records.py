"""Bounded parsing of MCAP records and chunks, for :class:`~mvcap.formats.mcap_reader.McapReader`.

No length field is trusted for an allocation: a record must fit in what is left of its section and in
:data:`MAX_RECORD_BYTES`, and chunks are decompressed with an output bound (``zstandard.decompress``
would allocate whatever size a frame header claims). Structural problems raise :class:`_Corrupt`, which
the reader turns into a :class:`~mvcap.formats.mcap_reader.McapFormatError` naming the file.

References
----------
MCAP file format specification, https://mcap.dev/spec (records, chunks, summary section, footer).
"""

from __future__ import annotations

import io
import struct
import zlib
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any

import zstandard
from mcap.data_stream import ReadDataStream
from mcap.exceptions import EndOfFile
from mcap.records import Channel, Message, Metadata, Schema

__all__ = [
    "BULK_PROTOBUF_SCHEMAS",
    "MAGIC",
    "MAX_JSON_MESSAGE_BYTES",
    "MAX_MESSAGE_BYTES",
    "MAX_PROTOBUF_MESSAGE_BYTES",
    "MAX_RECORD_BYTES",
]

#: Largest record (or decompressed chunk) the reader loads into memory, bytes. Writers close a chunk at about
#: 1 MiB (rosbag2: 768 KiB), or after one message larger than that, so a chunk is at most a little over the
#: largest message; a chunk and the messages copied out of it then stay near 2 x 256 MiB.
MAX_RECORD_BYTES = 256 * 2**20
#: Largest message read, bytes: a 4K RGB raw image is 25 MB, an 8K JPEG 10-20 MB. A zstd chunk of 185 KB can
#: hold a 500 MiB message of zeros, so the cap is what bounds memory, not the file size.
MAX_MESSAGE_BYTES = 64 * 2**20
#: Largest JSON message decoded, bytes: mvcap's JSON messages (keypoints, points, stage outputs) are a few KB
#: per frame, and ``json`` needs up to ~20 bytes of memory per byte of input (``[[],[],...]``).
MAX_JSON_MESSAGE_BYTES = 16 * 2**20
#: Largest protobuf message decoded unless its schema carries bulk bytes (images, point clouds), bytes: two
#: bytes of wire can be an empty sub-message that costs ~100 bytes decoded (a 7 KB file held 400,000 of them),
#: while mvcap's own scenes, annotations and transforms are at most a few hundred KB.
MAX_PROTOBUF_MESSAGE_BYTES = 4 * 2**20
#: Schemas whose messages are mostly one bytes field, read up to MAX_MESSAGE_BYTES.
BULK_PROTOBUF_SCHEMAS = frozenset({"foxglove.CompressedImage", "foxglove.RawImage", "foxglove.PointCloud",
                                   "foxglove.CompressedVideo"})
MAGIC = b"\x89MCAP0\r\n"
_RECORD_HEADER = struct.Struct("<BQ")  # opcode, length of the record body
_MESSAGE_HEADER = struct.Struct("<HIQQ")  # channel id, sequence, log time, publish time
_FOOTER_BODY = struct.Struct("<QQI")  # summary start, summary offset start, summary CRC
_FOOTER_RECORD_SIZE = _RECORD_HEADER.size + _FOOTER_BODY.size


class _ExactStream(ReadDataStream):
    """A ReadDataStream that fails on short reads instead of returning fewer bytes."""

    def read(self, length: int) -> bytes:
        data = super().read(length)
        if len(data) != length:
            raise EndOfFile()
        return data


def _parse(record_type: Any, body: bytes) -> Any:
    return record_type.read(_ExactStream(io.BytesIO(body)))


class _Corrupt(Exception):
    """Internal: a structural problem, turned into McapFormatError naming the file."""


def _decompress(compression: str, data: bytes, size: int) -> bytes:
    """Decompress a chunk to exactly ``size`` bytes, never producing more than ``size + 1``."""
    if size > MAX_RECORD_BYTES:
        raise _Corrupt(f"a chunk declares {size} uncompressed bytes, more than the {MAX_RECORD_BYTES} limit")
    if compression == "":
        output = data
    elif compression == "zstd":
        try:
            reader = zstandard.ZstdDecompressor().stream_reader(io.BytesIO(data))
            pieces: list[bytes] = []
            produced = 0
            while produced <= size:
                piece = reader.read(size + 1 - produced)
                if not piece:
                    break
                pieces.append(piece)
                produced += len(piece)
            output = b"".join(pieces)
        except zstandard.ZstdError as exc:
            raise _Corrupt(f"a zstd chunk does not decompress ({exc})") from exc
    elif compression == "lz4":
        try:
            import lz4.frame
        except ImportError as exc:
            raise _Corrupt("lz4-compressed chunks need the lz4 package (pip install lz4)") from exc
        try:
            output = lz4.frame.LZ4FrameDecompressor().decompress(data, max_length=size + 1)
        except RuntimeError as exc:
            raise _Corrupt(f"an lz4 chunk does not decompress ({exc})") from exc
    else:
        raise _Corrupt(f"unsupported chunk compression {compression!r}")
    if len(output) != size:
        raise _Corrupt(f"a chunk decompresses to {len(output)} bytes instead of the declared {size}")
    return output


@dataclass
class _ParsedChunk:
    start_ns: int
    end_ns: int
    records: bytes  # decompressed chunk content


def _parse_chunk(body: bytes, validate_crc: bool = True) -> _ParsedChunk:
    head = struct.Struct("<QQQII")  # start, end, uncompressed size, CRC, compression string length
    if len(body) < head.size:
        raise _Corrupt("a chunk record is shorter than its header")
    start, end, size, crc, name_length = head.unpack_from(body)
    position = head.size
    if name_length > len(body) - position - 8:
        raise _Corrupt("a chunk record's compression name runs past its end")
    try:
        compression = body[position : position + name_length].decode("utf-8")
    except UnicodeDecodeError as exc:
        raise _Corrupt("a chunk record's compression name is not UTF-8") from exc
    position += name_length
    (data_length,) = struct.unpack_from("<Q", body, position)
    position += 8
    if data_length > len(body) - position:
        raise _Corrupt("a chunk record's data runs past its end")
    records = _decompress(compression, body[position : position + data_length], size)
    if validate_crc and crc != 0 and zlib.crc32(records) != crc:
        raise _Corrupt("a chunk fails its CRC check")
    return _ParsedChunk(start, end, records)


def _iter_chunk_records(records: bytes) -> Iterator[tuple[int, int, int]]:
    """Yield ``(opcode, body start, body end)`` of the records inside a decompressed chunk."""
    position = 0
    while position < len(records):
        if len(records) - position < _RECORD_HEADER.size:
            raise _Corrupt("a record inside a chunk is cut off")
        opcode, length = _RECORD_HEADER.unpack_from(records, position)
        position += _RECORD_HEADER.size
        if length > len(records) - position:
            raise _Corrupt("a record inside a chunk runs past the chunk's end")
        yield opcode, position, position + length
        position += length


def _parse_message(records: bytes, start: int, end: int) -> Message:
    if end - start < _MESSAGE_HEADER.size:
        raise _Corrupt("a message record is shorter than its header")
    channel_id, sequence, log_time, publish_time = _MESSAGE_HEADER.unpack_from(records, start)
    size = end - start - _MESSAGE_HEADER.size
    if size > MAX_MESSAGE_BYTES:
        raise _Corrupt(
            f"a message at log time {log_time} has {size} bytes, more than the {MAX_MESSAGE_BYTES}-byte limit "
            "(docs/limits.md)"
        )
    return Message(
        channel_id=channel_id,
        sequence=sequence,
        log_time=log_time,
        publish_time=publish_time,
        data=bytes(records[start + _MESSAGE_HEADER.size : end]),
    )


@dataclass
class _Block:
    """A unit of message data read at once: a chunk, or one top-level (unchunked) message."""

    offset: int  # file offset of the record's opcode byte
    length: int  # whole record, header included
    start_ns: int
    end_ns: int
    channel_ids: frozenset[int] | None  # None: not known without reading the block
    message_index_offsets: dict[int, int] = field(default_factory=dict)
    is_chunk: bool = True


@dataclass
class _Index:
    profile: str = ""
    library: str = ""
    schemas: dict[int, Schema] = field(default_factory=dict)
    channels: dict[int, Channel] = field(default_factory=dict)
    message_counts: dict[int, int] = field(default_factory=dict)
    blocks: list[_Block] = field(default_factory=list)
    metadata_offsets: list[tuple[int, int]] = field(default_factory=list)  # summary mode: offset, length
    metadata: list[Metadata] = field(default_factory=list)  # scan mode
    start_ns: int | None = None
    end_ns: int | None = None
    indexed: bool = True  # False when built by scanning the file
