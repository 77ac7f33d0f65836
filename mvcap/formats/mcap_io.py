"""A small typed layer over the ``mcap`` library: atomic, deterministic writing and guarded reading.

Writing
-------
:class:`McapWriter` writes JSON (``jsonschema``) and protobuf messages, raw pass-through messages
and metadata records. The file appears at its final path only when it is closed cleanly; the output
is a pure function of the calls made (no wall-clock time, a fixed library string), so identical
calls give byte-identical files.

Reading
-------
:class:`McapReader` treats every file as untrusted. Opening it checks the magic bytes, then either
loads the summary section (validated: CRC, offsets inside the file) or, when the file has no usable
summary, scans the records from the start, which tells a complete but unindexed file from a
truncated one. No length field is trusted for an allocation: every record must fit in what is left
of the file and in :data:`MAX_RECORD_BYTES`, and chunks are decompressed with an output bound
(``zstandard.decompress`` would allocate whatever size a frame header claims). Messages are streamed
in log-time order one chunk at a time (chunks whose time ranges overlap are merged), so memory
stays bounded by the largest set of time-overlapping chunks, not by the file size.

References
----------
MCAP file format specification, https://mcap.dev/spec (records, chunks, summary section, footer).
"""

from __future__ import annotations

import heapq
import io
import json
import logging
import struct
import zlib
from collections.abc import Callable, Iterable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any, NamedTuple

import numpy as np
import zstandard
from mcap.data_stream import ReadDataStream
from mcap.exceptions import EndOfFile, McapError
from mcap.opcode import Opcode
from mcap.records import Channel, ChunkIndex, Header, Message, Metadata, MetadataIndex, Schema, Statistics
from mcap.writer import CompressionType, Writer
from mcap_protobuf.decoder import DecoderFactory as ProtobufDecoderFactory
from mcap_protobuf.schema import build_file_descriptor_set

from mvcap import __version__
from mvcap.errors import MvcapError
from mvcap.files import atomic_path

__all__ = [
    "LIBRARY",
    "MAX_RECORD_BYTES",
    "ChannelInfo",
    "DecodedMessage",
    "McapFormatError",
    "McapReader",
    "McapWriter",
    "decode_all",
    "nan_to_none",
]

log = logging.getLogger("mvcap.formats.mcap_io")

#: The ``library`` string of every file mvcap writes (no build- or time-dependent parts).
LIBRARY = f"mvcap/{__version__}"
#: Largest record (or decompressed chunk) the reader loads into memory, bytes.
MAX_RECORD_BYTES = 512 * 2**20
MAGIC = b"\x89MCAP0\r\n"
_RECORD_HEADER = struct.Struct("<BQ")  # opcode, length of the record body
_MESSAGE_HEADER = struct.Struct("<HIQQ")  # channel id, sequence, log time, publish time
_FOOTER_BODY = struct.Struct("<QQI")  # summary start, summary offset start, summary CRC
_FOOTER_RECORD_SIZE = _RECORD_HEADER.size + _FOOTER_BODY.size
_MAX_TIME_NS = 2**64 - 1
_COMPRESSIONS = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}


class McapFormatError(MvcapError):
    """An MCAP file is missing, empty, not MCAP, truncated or corrupt; the message names the file."""


class ChannelInfo(NamedTuple):
    """One channel of a file, as returned by :meth:`McapReader.channels`."""

    topic: str
    schema_name: str
    schema_encoding: str
    message_encoding: str
    message_count: int


class DecodedMessage(NamedTuple):
    """One message from :meth:`McapReader.iter_messages`: a dict for JSON, a protobuf object otherwise."""

    topic: str
    log_time_ns: int
    message: Any


def nan_to_none(array: np.ndarray | float) -> Any:
    """Nested Python lists of an array with every NaN replaced by ``None`` (JSON ``null``).

    Parameters
    ----------
    array : array_like, any shape
        Numbers; integer and boolean arrays are returned as plain lists.

    Returns
    -------
    nested : list (or scalar for a 0-d input)
        Python floats/ints/bools, ``None`` where the input is NaN.
    """
    values = np.asarray(array)
    if values.dtype.kind in "biu":
        return values.tolist()
    values = values.astype(np.float64)
    as_objects = values.astype(object)
    as_objects[np.isnan(values)] = None
    return as_objects.tolist()


def _check_time(value: int, what: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer):
        raise TypeError(f"{what} must be an integer number of nanoseconds, got {value!r}")
    value = int(value)
    if not 0 <= value <= _MAX_TIME_NS:
        raise ValueError(f"{what} must be in [0, 2**64), got {value}")
    return value


def _check_string_map(data: Mapping[str, str], what: str) -> dict[str, str]:
    if not all(isinstance(key, str) and isinstance(value, str) for key, value in data.items()):
        raise TypeError(f"{what} must map str to str")
    return dict(data)


# --------------------------------------------------------------------------------------------------
# Writing


class _Aborted(Exception):
    """Thrown into the atomic-path context to make it discard the temporary file."""


class McapWriter:
    """Write an MCAP file atomically and deterministically.

    Parameters
    ----------
    path : path
        Final location. Data goes to a temporary file beside it, renamed onto ``path`` by
        :meth:`close`; :meth:`abort` (or an exception inside ``with``) removes it instead.
    profile : str
        MCAP header profile ("" for none).
    compression : {"zstd", "lz4", "none"}
        Chunk compression.
    chunk_size : int
        Uncompressed bytes after which a chunk is closed.

    Notes
    -----
    :meth:`close` always produces a valid, indexed file of what was written so far. It is safe to
    call from a signal handler: if the handler interrupts a write, the file is finished right after
    that write completes, and later writes raise ``RuntimeError`` (test :attr:`closed`).
    Write messages in roughly increasing log time: readers merge chunks whose time ranges overlap
    in memory.
    """

    def __init__(
        self,
        path: str | Path,
        *,
        profile: str = "",
        compression: str = "zstd",
        chunk_size: int = 1024 * 1024,
    ) -> None:
        if compression not in _COMPRESSIONS:
            raise ValueError(f"compression must be one of {', '.join(_COMPRESSIONS)}, got {compression!r}")
        self.path = Path(path)
        self._atomic = atomic_path(self.path)
        self._temporary = self._atomic.__enter__()
        self._closed = False
        self._busy = False
        self._close_requested = False
        self._schemas: dict[tuple[str, str, bytes], int] = {}
        self._protobuf_schemas: dict[str, bytes] = {}
        self._channels: dict[str, tuple[int, int, str]] = {}  # topic -> channel id, schema id, encoding
        self._sequences: dict[int, int] = {}
        try:
            self._stream: IO[bytes] = open(self._temporary, "wb")  # closed in close() / abort()
            self._writer = Writer(self._stream, chunk_size=chunk_size, compression=_COMPRESSIONS[compression])
            self._writer.start(profile=profile, library=LIBRARY)
        except BaseException:
            self._discard()
            raise

    # -- lifecycle ---------------------------------------------------------------------------------

    @property
    def closed(self) -> bool:
        """True once the file has been finished (or discarded), or a close is pending."""
        return self._closed or self._close_requested

    def __enter__(self) -> McapWriter:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: object) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()

    def __del__(self) -> None:
        # An abandoned writer never produced its file; do not leave the temporary one behind.
        if not getattr(self, "_closed", True):
            self._discard()

    def close(self) -> None:
        """Finish the file (summary, footer) and rename it onto :attr:`path`. Idempotent."""
        if self._closed:
            return
        if self._busy:  # called from a signal handler in the middle of a write
            self._close_requested = True
            return
        self._closed = True
        try:
            self._writer.finish()
            self._stream.close()
        except BaseException:
            self._discard()
            raise
        self._atomic.__exit__(None, None, None)

    def abort(self) -> None:
        """Discard the file: nothing appears at :attr:`path`. Idempotent."""
        if self._closed:
            return
        self._closed = True
        self._discard()

    def _discard(self) -> None:
        self._closed = True
        stream = getattr(self, "_stream", None)
        if stream is not None:
            stream.close()
        try:
            self._atomic.__exit__(_Aborted, _Aborted(), None)
        except _Aborted:
            pass

    def _begin(self) -> None:
        if self.closed:
            raise RuntimeError(f"{self.path}: writer is closed")
        self._busy = True

    def _end(self) -> None:
        self._busy = False
        if self._close_requested:
            self._close_requested = False
            self.close()

    # -- registration ------------------------------------------------------------------------------

    def _schema_id(self, name: str, encoding: str, data: bytes) -> int:
        if not name and not encoding and not data:
            return 0  # schemaless channel
        key = (name, encoding, bytes(data))
        if key not in self._schemas:
            self._schemas[key] = self._writer.register_schema(name=name, encoding=encoding, data=bytes(data))
        return self._schemas[key]

    def _channel_id(
        self, topic: str, schema_id: int, message_encoding: str, metadata: Mapping[str, str] | None
    ) -> int:
        if not isinstance(topic, str) or not topic:
            raise ValueError(f"topic must be a non-empty string, got {topic!r}")
        registered = self._channels.get(topic)
        if registered is not None:
            if registered[1:] != (schema_id, message_encoding):
                raise ValueError(f"topic {topic!r} is already registered with another schema or encoding")
            return registered[0]
        channel_metadata = _check_string_map(metadata or {}, f"channel metadata of {topic!r}")
        channel_id = self._writer.register_channel(
            topic=topic, message_encoding=message_encoding, schema_id=schema_id, metadata=channel_metadata
        )
        self._channels[topic] = (channel_id, schema_id, message_encoding)
        return channel_id

    def _add_message(
        self, channel_id: int, data: bytes, log_time_ns: int, publish_time_ns: int | None
    ) -> None:
        log_time = _check_time(log_time_ns, "log_time_ns")
        publish_time = (
            log_time if publish_time_ns is None else _check_time(publish_time_ns, "publish_time_ns")
        )
        sequence = self._sequences.get(channel_id, 0)
        self._sequences[channel_id] = (sequence + 1) % 2**32
        self._writer.add_message(
            channel_id=channel_id, log_time=log_time, data=data, publish_time=publish_time, sequence=sequence
        )

    # -- writing -----------------------------------------------------------------------------------

    def write_json(
        self,
        topic: str,
        schema_name: str,
        schema: Mapping[str, Any],
        obj: Any,
        log_time_ns: int,
        publish_time_ns: int | None = None,
        *,
        channel_metadata: Mapping[str, str] | None = None,
    ) -> None:
        """Write a JSON message; the JSON schema and channel are registered on first use of a topic.

        Parameters
        ----------
        topic, schema_name : str
        schema : dict
            A JSON schema; its ``title`` must be ``schema_name`` (added when absent).
        obj : JSON-serialisable
            Serialised compactly; NaN and infinity are rejected (use :func:`nan_to_none`).
        log_time_ns, publish_time_ns : int
            Nanoseconds; the publish time defaults to the log time.
        channel_metadata : dict of str to str, optional
            Stored on the channel when it is registered.
        """
        if schema.get("title", schema_name) != schema_name:
            raise ValueError(
                f"JSON schema title {schema.get('title')!r} differs from schema name {schema_name!r}"
            )
        schema = {"title": schema_name, **schema}
        try:
            data = json.dumps(obj, separators=(",", ":"), allow_nan=False).encode("utf-8")
        except ValueError as exc:
            raise ValueError(
                f"message for {topic!r} is not valid JSON ({exc}); convert NaN with nan_to_none"
            ) from exc
        schema_data = json.dumps(schema, separators=(",", ":"), allow_nan=False).encode("utf-8")
        self._begin()
        try:
            schema_id = self._schema_id(schema_name, "jsonschema", schema_data)
            channel_id = self._channel_id(topic, schema_id, "json", channel_metadata)
            self._add_message(channel_id, data, log_time_ns, publish_time_ns)
        finally:
            self._end()

    def write_protobuf(
        self,
        topic: str,
        message: Any,
        log_time_ns: int,
        publish_time_ns: int | None = None,
        *,
        channel_metadata: Mapping[str, str] | None = None,
    ) -> None:
        """Write a protobuf message; its FileDescriptorSet schema is registered once per message type."""
        descriptor = message.DESCRIPTOR
        schema_data = self._protobuf_schemas.get(descriptor.full_name)
        if schema_data is None:
            schema_data = build_file_descriptor_set(type(message)).SerializeToString(deterministic=True)
            self._protobuf_schemas[descriptor.full_name] = schema_data
        data = message.SerializeToString(deterministic=True)
        self._begin()
        try:
            schema_id = self._schema_id(descriptor.full_name, "protobuf", schema_data)
            channel_id = self._channel_id(topic, schema_id, "protobuf", channel_metadata)
            self._add_message(channel_id, data, log_time_ns, publish_time_ns)
        finally:
            self._end()

    def write_raw(
        self,
        topic: str,
        schema_name: str,
        schema_encoding: str,
        schema_data: bytes,
        message_encoding: str,
        data: bytes,
        log_time_ns: int,
        publish_time_ns: int | None = None,
        *,
        channel_metadata: Mapping[str, str] | None = None,
    ) -> None:
        """Copy a message as is (e.g. the records from :meth:`McapReader.iter_raw`).

        An empty schema name, encoding and data give a schemaless channel.
        """
        self._begin()
        try:
            schema_id = self._schema_id(schema_name, schema_encoding, schema_data)
            channel_id = self._channel_id(topic, schema_id, message_encoding, channel_metadata)
            self._add_message(channel_id, bytes(data), log_time_ns, publish_time_ns)
        finally:
            self._end()

    def add_metadata(self, name: str, data: Mapping[str, str]) -> None:
        """Write a metadata record ``name`` with string keys and values."""
        metadata = _check_string_map(data, f"metadata {name!r}")
        self._begin()
        try:
            self._writer.add_metadata(name=name, data=metadata)
        finally:
            self._end()


# --------------------------------------------------------------------------------------------------
# Reading: bounded parsing helpers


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


class McapReader:
    """Read an MCAP file defensively and stream its messages in log-time order.

    Parameters
    ----------
    path : path
        The file. Opening it validates the structure (see the module docstring); the file itself
        is reopened for each query, so several iterators may run at once.

    Raises
    ------
    McapFormatError
        Missing or unreadable file, empty file, not MCAP (bad magic), truncated or corrupt, with
        one line naming the file.
    """

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        try:
            size = self.path.stat().st_size
        except FileNotFoundError as exc:
            raise McapFormatError(f"{self.path}: no such file") from exc
        except OSError as exc:
            raise McapFormatError(f"{self.path}: cannot read ({exc.strerror or exc})") from exc
        if self.path.is_dir():
            raise McapFormatError(f"{self.path}: is a directory, not an MCAP file")
        if size == 0:
            raise McapFormatError(f"{self.path}: empty file (0 bytes), not an MCAP recording")
        self._size = size
        with self._open() as handle:
            if handle.read(len(MAGIC)) != MAGIC:
                raise McapFormatError(
                    f"{self.path}: not an MCAP file (it does not start with the MCAP magic bytes)"
                )
            try:
                index = self._read_summary(handle)
                if index is None:
                    index = self._scan(handle)
            except _Corrupt as exc:
                raise McapFormatError(f"{self.path}: corrupt MCAP file: {exc}") from exc
        self._index = index
        self._protobuf = ProtobufDecoderFactory()
        self._decoders: dict[int, Callable[[bytes], Any]] = {}

    def _open(self) -> IO[bytes]:
        try:
            return open(self.path, "rb")  # callers close it
        except OSError as exc:
            raise McapFormatError(f"{self.path}: cannot read ({exc.strerror or exc})") from exc

    # -- opening: summary section ------------------------------------------------------------------

    def _read_record_at(self, handle: IO[bytes], offset: int, limit: int) -> tuple[int, bytes]:
        """Opcode and body of the record at ``offset``, which must end by ``limit``."""
        handle.seek(offset)
        head = handle.read(_RECORD_HEADER.size)
        if len(head) != _RECORD_HEADER.size:
            raise _Corrupt(f"the record at byte {offset} is cut off")
        opcode, length = _RECORD_HEADER.unpack(head)
        if length > limit - offset - _RECORD_HEADER.size:
            raise _Corrupt(f"the record at byte {offset} ({length} bytes) runs past its section")
        if length > MAX_RECORD_BYTES:
            raise _Corrupt(
                f"the record at byte {offset} has {length} bytes, more than the {MAX_RECORD_BYTES} limit"
            )
        body = handle.read(length)
        if len(body) != length:
            raise _Corrupt(f"the record at byte {offset} is cut off")
        return opcode, body

    def _read_header(self, handle: IO[bytes]) -> Header:
        opcode, body = self._read_record_at(handle, len(MAGIC), self._size)
        if opcode != Opcode.HEADER:
            raise _Corrupt("the first record is not a header")
        return _parse(Header, body)

    def _read_summary(self, handle: IO[bytes]) -> _Index | None:
        """The index from the summary section, or None when there is no usable one."""
        size = self._size
        footer_offset = size - len(MAGIC) - _FOOTER_RECORD_SIZE
        if footer_offset < 2 * len(MAGIC):
            return None
        handle.seek(footer_offset)
        tail = handle.read(_FOOTER_RECORD_SIZE + len(MAGIC))
        if tail[-len(MAGIC) :] != MAGIC:
            return None
        opcode, length = _RECORD_HEADER.unpack_from(tail)
        if opcode != Opcode.FOOTER or length != _FOOTER_BODY.size:
            return None
        summary_start, _, summary_crc = _FOOTER_BODY.unpack_from(tail, _RECORD_HEADER.size)
        if summary_start == 0 or not len(MAGIC) < summary_start <= footer_offset:
            return None
        if summary_crc != 0:
            handle.seek(summary_start)
            crc = 0
            remaining = footer_offset - summary_start
            while remaining:
                block = handle.read(min(remaining, 1 << 20))
                if not block:
                    return None
                crc = zlib.crc32(block, crc)
                remaining -= len(block)
            crc = zlib.crc32(tail[: _RECORD_HEADER.size + 16], crc)
            if crc != summary_crc:
                log.warning("%s: summary CRC mismatch; scanning the file instead", self.path)
                return None
        try:
            index = self._parse_summary(handle, summary_start, footer_offset)
        except (_Corrupt, McapError, struct.error, UnicodeDecodeError, ValueError) as exc:
            log.warning("%s: unusable summary section (%s); scanning the file instead", self.path, exc)
            return None
        if index is not None:
            index.indexed = True
        return index

    def _parse_summary(self, handle: IO[bytes], start: int, end: int) -> _Index | None:
        index = _Index()
        statistics: Statistics | None = None
        chunk_indexes: list[ChunkIndex] = []
        position = start
        while position < end:
            opcode, body = self._read_record_at(handle, position, end)
            position += _RECORD_HEADER.size + len(body)
            if opcode == Opcode.SCHEMA:
                schema = _parse(Schema, body)
                index.schemas[schema.id] = schema
            elif opcode == Opcode.CHANNEL:
                channel = _parse(Channel, body)
                index.channels[channel.id] = channel
            elif opcode == Opcode.STATISTICS:
                statistics = _parse(Statistics, body)
            elif opcode == Opcode.CHUNK_INDEX:
                chunk_indexes.append(_parse(ChunkIndex, body))
            elif opcode == Opcode.METADATA_INDEX:
                metadata_index = _parse(MetadataIndex, body)
                if (
                    not len(MAGIC)
                    <= metadata_index.offset
                    < metadata_index.offset + metadata_index.length
                    <= start
                ):
                    raise _Corrupt("a metadata index points outside the data section")
                index.metadata_offsets.append((metadata_index.offset, metadata_index.length))
        if statistics is None:
            return None  # message counts would need a scan anyway
        if statistics.message_count and not chunk_indexes:
            return None  # unchunked messages: only a scan finds them
        for channel in index.channels.values():
            if channel.schema_id != 0 and channel.schema_id not in index.schemas:
                raise _Corrupt(f"channel {channel.topic!r} refers to a missing schema")
        for chunk_index in chunk_indexes:
            chunk_end = chunk_index.chunk_start_offset + chunk_index.chunk_length
            if not len(MAGIC) <= chunk_index.chunk_start_offset < chunk_end <= start:
                raise _Corrupt("a chunk index points outside the data section")
            unknown = set(chunk_index.message_index_offsets) - set(index.channels)
            if unknown:
                raise _Corrupt(f"a chunk index refers to unknown channel ids {sorted(unknown)}")
            index.blocks.append(
                _Block(
                    offset=chunk_index.chunk_start_offset,
                    length=chunk_index.chunk_length,
                    start_ns=chunk_index.message_start_time,
                    end_ns=chunk_index.message_end_time,
                    channel_ids=frozenset(chunk_index.message_index_offsets) or None,
                    message_index_offsets=dict(chunk_index.message_index_offsets),
                )
            )
        index.message_counts = {
            cid: int(statistics.channel_message_counts.get(cid, 0)) for cid in index.channels
        }
        if statistics.message_count:
            index.start_ns, index.end_ns = statistics.message_start_time, statistics.message_end_time
        header = self._read_header(handle)
        index.profile, index.library = header.profile, header.library
        return index

    # -- opening: linear scan ----------------------------------------------------------------------

    def _truncated(self, detail: str) -> McapFormatError:
        return McapFormatError(
            f"{self.path}: truncated MCAP file ({detail}); the recording was probably not closed cleanly"
        )

    def _scan(self, handle: IO[bytes]) -> _Index:
        """Build the index by walking every record; raises McapFormatError when the file is cut off."""
        index = _Index(indexed=False)
        size = self._size
        position = len(MAGIC)
        records = 0
        handle.seek(position)
        while True:
            if position == size:
                raise self._truncated(f"no footer after {records} complete records, {size} bytes")
            head = handle.read(_RECORD_HEADER.size)
            if len(head) < _RECORD_HEADER.size:
                raise self._truncated(f"it ends inside the record at byte {position}")
            opcode, length = _RECORD_HEADER.unpack(head)
            available = size - position - _RECORD_HEADER.size
            if length > available:
                raise self._truncated(
                    f"the record at byte {position} needs {length} bytes but only {available} remain"
                )
            if records == 0 and opcode != Opcode.HEADER:
                raise _Corrupt("the first record is not a header")
            body_offset = position + _RECORD_HEADER.size
            if opcode == Opcode.FOOTER:
                handle.seek(body_offset + length)
                closing = handle.read(len(MAGIC) + 1)
                if len(closing) < len(MAGIC):
                    raise self._truncated("the closing magic bytes after the footer are missing")
                if closing != MAGIC:
                    raise _Corrupt("the footer is not followed by exactly the closing magic bytes")
                break
            if opcode == Opcode.MESSAGE:
                if length < _MESSAGE_HEADER.size:
                    raise _Corrupt(f"the message record at byte {position} is shorter than its header")
                channel_id, _, log_time, _ = _MESSAGE_HEADER.unpack(handle.read(_MESSAGE_HEADER.size))
                self._count_message(index, channel_id, log_time, f"the message at byte {position}")
                index.blocks.append(
                    _Block(
                        offset=position,
                        length=_RECORD_HEADER.size + length,
                        start_ns=log_time,
                        end_ns=log_time,
                        channel_ids=frozenset((channel_id,)),
                        is_chunk=False,
                    )
                )
            elif opcode in (Opcode.HEADER, Opcode.SCHEMA, Opcode.CHANNEL, Opcode.METADATA, Opcode.CHUNK):
                if length > MAX_RECORD_BYTES:
                    raise _Corrupt(f"the record at byte {position} has {length} bytes, more than the limit")
                body = handle.read(length)
                try:
                    self._scan_record(index, opcode, body, position, length)
                except (McapError, struct.error, UnicodeDecodeError, ValueError) as exc:
                    raise _Corrupt(
                        f"the record at byte {position} cannot be parsed ({exc or type(exc).__name__})"
                    ) from exc
            position = body_offset + length
            handle.seek(position)
            records += 1
        return index

    def _scan_record(self, index: _Index, opcode: int, body: bytes, position: int, length: int) -> None:
        if opcode == Opcode.HEADER:
            header = _parse(Header, body)
            index.profile, index.library = header.profile, header.library
        elif opcode == Opcode.SCHEMA:
            schema = _parse(Schema, body)
            index.schemas[schema.id] = schema
        elif opcode == Opcode.CHANNEL:
            self._add_channel(index, _parse(Channel, body))
        elif opcode == Opcode.METADATA:
            index.metadata.append(_parse(Metadata, body))
        elif opcode == Opcode.CHUNK:
            chunk = _parse_chunk(body)
            channel_ids: set[int] = set()
            for inner, start, end in _iter_chunk_records(chunk.records):
                if inner == Opcode.SCHEMA:
                    schema = _parse(Schema, chunk.records[start:end])
                    index.schemas[schema.id] = schema
                elif inner == Opcode.CHANNEL:
                    self._add_channel(index, _parse(Channel, chunk.records[start:end]))
                elif inner == Opcode.MESSAGE:
                    if end - start < _MESSAGE_HEADER.size:
                        raise _Corrupt(
                            f"a message in the chunk at byte {position} is shorter than its header"
                        )
                    channel_id, _, log_time, _ = _MESSAGE_HEADER.unpack_from(chunk.records, start)
                    self._count_message(
                        index, channel_id, log_time, f"a message in the chunk at byte {position}"
                    )
                    channel_ids.add(channel_id)
            if channel_ids:
                index.blocks.append(
                    _Block(
                        offset=position,
                        length=_RECORD_HEADER.size + length,
                        start_ns=chunk.start_ns,
                        end_ns=chunk.end_ns,
                        channel_ids=frozenset(channel_ids),
                    )
                )

    @staticmethod
    def _add_channel(index: _Index, channel: Channel) -> None:
        if channel.schema_id != 0 and channel.schema_id not in index.schemas:
            raise _Corrupt(f"channel {channel.topic!r} appears before its schema")
        index.channels[channel.id] = channel
        index.message_counts.setdefault(channel.id, 0)

    @staticmethod
    def _count_message(index: _Index, channel_id: int, log_time: int, where: str) -> None:
        if channel_id not in index.channels:
            raise _Corrupt(f"{where} refers to unknown channel id {channel_id}")
        index.message_counts[channel_id] += 1
        index.start_ns = log_time if index.start_ns is None else min(index.start_ns, log_time)
        index.end_ns = log_time if index.end_ns is None else max(index.end_ns, log_time)

    # -- queries -----------------------------------------------------------------------------------

    @property
    def profile(self) -> str:
        """The header's profile string."""
        return self._index.profile

    @property
    def library(self) -> str:
        """The header's library string (the writer's name)."""
        return self._index.library

    @property
    def size_bytes(self) -> int:
        return self._size

    @property
    def indexed(self) -> bool:
        """True when the file has a usable summary section (False: it was scanned)."""
        return self._index.indexed

    def channels(self) -> list[ChannelInfo]:
        """Every channel in id order: ``(topic, schema_name, schema_encoding, message_encoding, count)``."""
        result = []
        for channel_id in sorted(self._index.channels):
            channel = self._index.channels[channel_id]
            schema = self._index.schemas.get(channel.schema_id)
            result.append(
                ChannelInfo(
                    topic=channel.topic,
                    schema_name=schema.name if schema else "",
                    schema_encoding=schema.encoding if schema else "",
                    message_encoding=channel.message_encoding,
                    message_count=self._index.message_counts.get(channel_id, 0),
                )
            )
        return result

    def channel_metadata(self, topic: str) -> dict[str, str]:
        """The metadata of the (first) channel on ``topic``; empty when there is none."""
        for channel_id in sorted(self._index.channels):
            channel = self._index.channels[channel_id]
            if channel.topic == topic:
                return dict(channel.metadata)
        return {}

    def metadata(self) -> dict[str, dict[str, str]]:
        """Metadata records by name (a later record of the same name replaces an earlier one)."""
        if not self._index.indexed:
            return {record.name: dict(record.metadata) for record in self._index.metadata}
        result = {}
        with self._open() as handle:
            for offset, length in self._index.metadata_offsets:
                try:
                    opcode, body = self._read_record_at(handle, offset, offset + length)
                    if opcode != Opcode.METADATA:
                        raise _Corrupt(f"the metadata index points at a non-metadata record at byte {offset}")
                    record = _parse(Metadata, body)
                except (McapError, struct.error, UnicodeDecodeError) as exc:
                    raise McapFormatError(
                        f"{self.path}: corrupt MCAP file: bad metadata record at byte {offset}"
                    ) from exc
                except _Corrupt as exc:
                    raise McapFormatError(f"{self.path}: corrupt MCAP file: {exc}") from exc
                result[record.name] = dict(record.metadata)
        return result

    def time_range(self) -> tuple[int, int] | None:
        """``(first, last)`` message log time in nanoseconds, or None for a file without messages."""
        if self._index.start_ns is None or self._index.end_ns is None:
            return None
        return self._index.start_ns, self._index.end_ns

    def _channel_ids(self, topics: Iterable[str] | str | None) -> set[int] | None:
        if topics is None:
            return None
        wanted = {topics} if isinstance(topics, str) else set(topics)
        return {cid for cid, channel in self._index.channels.items() if channel.topic in wanted}

    def _load_block(self, handle: IO[bytes], block: _Block) -> list[Message]:
        opcode, body = self._read_record_at(handle, block.offset, block.offset + block.length)
        if block.is_chunk:
            if opcode != Opcode.CHUNK:
                raise _Corrupt(f"the chunk index points at a non-chunk record at byte {block.offset}")
            records = _parse_chunk(body).records
            return [
                _parse_message(records, start, end)
                for inner, start, end in _iter_chunk_records(records)
                if inner == Opcode.MESSAGE
            ]
        if opcode != Opcode.MESSAGE:
            raise _Corrupt(f"expected a message record at byte {block.offset}")
        return [_parse_message(body, 0, len(body))]

    def iter_raw(
        self,
        topics: Iterable[str] | str | None = None,
        start_ns: int | None = None,
        end_ns: int | None = None,
    ) -> Iterator[tuple[Schema | None, Channel, Message]]:
        """Stream ``(schema, channel, message)`` records in log-time order.

        Parameters
        ----------
        topics : str or iterable of str, optional
            Only these topics (all by default).
        start_ns, end_ns : int, optional
            Only messages with ``start_ns <= log_time < end_ns``.

        Notes
        -----
        Messages with equal log times keep their file order. Chunks are read one at a time, except
        that chunks whose time ranges overlap are held together to merge them.
        """
        channel_ids = self._channel_ids(topics)
        yield from self._iter_blocks(self._index.blocks, channel_ids, start_ns, end_ns)

    def _iter_blocks(
        self, blocks: list[_Block], channel_ids: set[int] | None, start_ns: int | None, end_ns: int | None
    ) -> Iterator[tuple[Schema | None, Channel, Message]]:
        blocks = sorted(
            (
                block
                for block in blocks
                if (channel_ids is None or block.channel_ids is None or block.channel_ids & channel_ids)
                and (start_ns is None or block.end_ns >= start_ns)
                and (end_ns is None or block.start_ns < end_ns)
            ),
            key=lambda block: (block.start_ns, block.offset),
        )
        index = self._index
        heap: list[tuple[int, int, int, Message]] = []
        next_block = 0
        with self._open() as handle:
            while next_block < len(blocks) or heap:
                # A block can only hold messages older than the heap's oldest if it starts earlier.
                while next_block < len(blocks) and (not heap or blocks[next_block].start_ns <= heap[0][0]):
                    block = blocks[next_block]
                    next_block += 1
                    try:
                        messages = self._load_block(handle, block)
                    except _Corrupt as exc:
                        raise McapFormatError(f"{self.path}: corrupt MCAP file: {exc}") from exc
                    for position, message in enumerate(messages):
                        if message.channel_id not in index.channels:
                            raise McapFormatError(
                                f"{self.path}: corrupt MCAP file: a message refers to unknown channel id "
                                f"{message.channel_id}"
                            )
                        if channel_ids is not None and message.channel_id not in channel_ids:
                            continue
                        if (start_ns is not None and message.log_time < start_ns) or (
                            end_ns is not None and message.log_time >= end_ns
                        ):
                            continue
                        heapq.heappush(heap, (message.log_time, block.offset, position, message))
                if heap:
                    message = heapq.heappop(heap)[3]
                    channel = index.channels[message.channel_id]
                    yield index.schemas.get(channel.schema_id), channel, message

    def _decoder(self, schema: Schema | None, channel: Channel) -> Callable[[bytes], Any]:
        decoder = self._decoders.get(channel.id)
        if decoder is not None:
            return decoder
        where = f"{self.path}: topic {channel.topic!r}"
        if channel.message_encoding == "json":
            decoder = json.loads
        elif channel.message_encoding == "protobuf":
            if schema is None or schema.encoding != "protobuf":
                raise McapFormatError(f"{where}: protobuf messages without a protobuf schema")
            try:
                decoder = self._protobuf.decoder_for("protobuf", schema)
            except Exception as exc:  # the descriptor machinery raises many types on bad input
                raise McapFormatError(f"{where}: schema {schema.name!r} cannot be loaded ({exc})") from exc
            if decoder is None:
                raise McapFormatError(f"{where}: no protobuf decoder for schema {schema.name!r}")
        else:
            raise McapFormatError(f"{where}: cannot decode message encoding {channel.message_encoding!r}")
        self._decoders[channel.id] = decoder
        return decoder

    def decode(self, schema: Schema | None, channel: Channel, message: Message) -> Any:
        """Decode one raw message with its channel's encoding and schema."""
        decoder = self._decoder(schema, channel)
        try:
            return decoder(message.data)
        except (ValueError, UnicodeDecodeError, RecursionError) as exc:  # JSONDecodeError is a ValueError
            kind = "JSON" if channel.message_encoding == "json" else "protobuf"
            raise McapFormatError(
                f"{self.path}: the message on {channel.topic!r} at log time {message.log_time} is not valid "
                f"{kind} ({type(exc).__name__})"
            ) from exc
        except Exception as exc:  # protobuf's DecodeError is not a ValueError
            raise McapFormatError(
                f"{self.path}: the message on {channel.topic!r} at log time {message.log_time} cannot be "
                f"decoded ({type(exc).__name__}: {exc})"
            ) from exc

    def iter_messages(
        self,
        topics: Iterable[str] | str | None = None,
        start_ns: int | None = None,
        end_ns: int | None = None,
    ) -> Iterator[DecodedMessage]:
        """Stream decoded messages ``(topic, log_time_ns, message)`` in log-time order.

        JSON messages decode to Python objects, protobuf messages to message objects built from the
        schema embedded in the file. Arguments as in :meth:`iter_raw`.
        """
        for schema, channel, message in self.iter_raw(topics, start_ns, end_ns):
            yield DecodedMessage(channel.topic, message.log_time, self.decode(schema, channel, message))

    def log_times(self, topics: Iterable[str] | str | None = None) -> dict[str, np.ndarray]:
        """Log times of every message per topic, sorted, shape (M,) int64 each.

        Uses the message indexes when the file has them (no chunk is decompressed), otherwise
        streams the messages.
        """
        channel_ids = self._channel_ids(topics)
        selected = set(self._index.channels) if channel_ids is None else channel_ids
        per_channel: dict[int, list[np.ndarray]] = {cid: [] for cid in selected}
        unindexed: list[_Block] = []
        with self._open() as handle:
            for block in self._index.blocks:
                if not block.message_index_offsets:
                    if block.channel_ids is None or block.channel_ids & selected:
                        unindexed.append(block)
                    continue
                for channel_id, offset in block.message_index_offsets.items():
                    if channel_id in selected:
                        per_channel[channel_id].append(self._read_message_index(handle, offset))
        if unindexed:
            times: dict[int, list[int]] = {cid: [] for cid in selected}
            for _, channel, message in self._iter_blocks(unindexed, selected, None, None):
                times[channel.id].append(message.log_time)
            for channel_id, values in times.items():
                per_channel[channel_id].append(np.array(values, dtype=np.uint64))
        result: dict[str, np.ndarray] = {}
        for channel_id in sorted(selected):
            topic = self._index.channels[channel_id].topic
            times = np.concatenate([*per_channel[channel_id], np.zeros(0, np.uint64)])
            if topic in result:
                times = np.concatenate([result[topic].astype(np.uint64), times])
            if times.size and times.max() > np.iinfo(np.int64).max:
                raise McapFormatError(f"{self.path}: topic {topic!r} has log times beyond 2**63 ns")
            result[topic] = np.sort(times.astype(np.int64), kind="stable")
        return result

    def _read_message_index(self, handle: IO[bytes], offset: int) -> np.ndarray:
        try:
            opcode, body = self._read_record_at(handle, offset, self._size)
            if opcode != Opcode.MESSAGE_INDEX or len(body) < 6:
                raise _Corrupt(f"the chunk index points at a non-message-index record at byte {offset}")
            (records_length,) = struct.unpack_from("<I", body, 2)
            if records_length > len(body) - 6 or records_length % 16:
                raise _Corrupt(f"the message index at byte {offset} is malformed")
        except _Corrupt as exc:
            raise McapFormatError(f"{self.path}: corrupt MCAP file: {exc}") from exc
        return np.frombuffer(body, dtype="<u8", count=records_length // 8, offset=6)[0::2].astype(np.uint64)


def _check_json_schema(reader: McapReader, schema: Schema | None, channel: Channel) -> list[str]:
    """The ``required`` keys of a channel's JSON schema, after checking it is a JSON object."""
    if schema is None or schema.encoding != "jsonschema":
        return []
    try:
        document = json.loads(schema.data)
    except (ValueError, UnicodeDecodeError) as exc:
        raise McapFormatError(f"{reader.path}: the JSON schema {schema.name!r} is not valid JSON") from exc
    if not isinstance(document, dict):
        raise McapFormatError(f"{reader.path}: the JSON schema {schema.name!r} is not a JSON object")
    required = document.get("required", [])
    return [key for key in required if isinstance(key, str)] if isinstance(required, list) else []


def decode_all(path: str | Path) -> int:
    """Decode every message of a file with the schema embedded in it.

    JSON schemas must be JSON objects and JSON messages must parse and carry their schema's
    ``required`` top-level keys; protobuf messages must parse with their FileDescriptorSet schema.

    Returns
    -------
    count : int
        Number of messages decoded (equal to the summary's message count).

    Raises
    ------
    McapFormatError
        On the first message (or schema) that cannot be decoded, or a count mismatch.
    """
    reader = McapReader(path)
    required: dict[int, list[str]] = {}
    count = 0
    for schema, channel, message in reader.iter_raw():
        decoded = reader.decode(schema, channel, message)
        if channel.message_encoding == "json":
            if channel.id not in required:
                required[channel.id] = _check_json_schema(reader, schema, channel)
            keys = required[channel.id]
            if keys and not (isinstance(decoded, dict) and all(key in decoded for key in keys)):
                raise McapFormatError(
                    f"{reader.path}: the message on {channel.topic!r} at log time {message.log_time} lacks "
                    f"required keys of schema {schema.name if schema else ''!r}"
                )
        count += 1
    expected = sum(info.message_count for info in reader.channels())
    if count != expected:
        raise McapFormatError(f"{reader.path}: decoded {count} messages but the summary counts {expected}")
    return count
