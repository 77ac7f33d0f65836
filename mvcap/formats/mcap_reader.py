"""Reading MCAP files defensively: :class:`McapReader` and :func:`decode_all`.

:class:`McapReader` treats every file as untrusted. Opening it checks the magic bytes, then either
loads the summary section (validated: CRC, offsets inside the file) or, when the file has no usable
summary, scans the records from the start, which tells a complete but unindexed file from a
truncated one. Every record is read with the bounds of :mod:`mvcap.formats.mcap_records`. Messages are
streamed in log-time order one chunk at a time (chunks whose time ranges overlap are merged), so memory
stays bounded by the largest set of time-overlapping chunks, not by the file size. JSON messages decode
with ``json``, protobuf ones with the FileDescriptorSet schema embedded in the file.

References
----------
MCAP file format specification, https://mcap.dev/spec (records, chunks, summary section, footer).
"""

from __future__ import annotations

import heapq
import json
import logging
import struct
import zlib
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path
from typing import IO, Any, NamedTuple

import numpy as np
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.records import Channel, ChunkIndex, Header, Message, Metadata, MetadataIndex, Schema, Statistics
from mcap_protobuf.decoder import DecoderFactory as ProtobufDecoderFactory

from mvcap.errors import MvcapError
from mvcap.formats.mcap_records import (
    _FOOTER_BODY,
    _FOOTER_RECORD_SIZE,
    _MESSAGE_HEADER,
    _RECORD_HEADER,
    BULK_PROTOBUF_SCHEMAS,
    MAGIC,
    MAX_JSON_MESSAGE_BYTES,
    MAX_PROTOBUF_MESSAGE_BYTES,
    MAX_RECORD_BYTES,
    _Block,
    _Corrupt,
    _Index,
    _iter_chunk_records,
    _parse,
    _parse_chunk,
    _parse_message,
)

__all__ = ["ChannelInfo", "DecodedMessage", "McapFormatError", "McapReader", "decode_all"]

log = logging.getLogger("mvcap.formats.mcap_reader")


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

    def _load_block(self, handle: IO[bytes], block: _Block, channel_ids: set[int] | None = None) -> list[Message]:
        """The messages of a block; with ``channel_ids``, only theirs are copied out (others cost no memory)."""
        opcode, body = self._read_record_at(handle, block.offset, block.offset + block.length)
        if block.is_chunk:
            if opcode != Opcode.CHUNK:
                raise _Corrupt(f"the chunk index points at a non-chunk record at byte {block.offset}")
            records = _parse_chunk(body).records
            del body  # the compressed copy is no longer needed while the messages are copied out
            messages = []
            for inner, start, end in _iter_chunk_records(records):
                if inner != Opcode.MESSAGE:
                    continue
                if channel_ids is not None and end - start >= _MESSAGE_HEADER.size:
                    channel_id = _MESSAGE_HEADER.unpack_from(records, start)[0]
                    if channel_id in self._index.channels and channel_id not in channel_ids:
                        continue
                messages.append(_parse_message(records, start, end))
            return messages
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
                        messages = self._load_block(handle, block, channel_ids)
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
        if channel.message_encoding == "json" and len(message.data) > MAX_JSON_MESSAGE_BYTES:
            raise McapFormatError(
                f"{self.path}: the JSON message on {channel.topic!r} at log time {message.log_time} has "
                f"{len(message.data)} bytes, more than the {MAX_JSON_MESSAGE_BYTES}-byte limit (docs/limits.md)"
            )
        if (channel.message_encoding == "protobuf" and len(message.data) > MAX_PROTOBUF_MESSAGE_BYTES
                and (schema is None or schema.name not in BULK_PROTOBUF_SCHEMAS)):
            raise McapFormatError(
                f"{self.path}: the protobuf message on {channel.topic!r} at log time {message.log_time} has "
                f"{len(message.data)} bytes, more than the {MAX_PROTOBUF_MESSAGE_BYTES}-byte limit (docs/limits.md)"
            )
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
