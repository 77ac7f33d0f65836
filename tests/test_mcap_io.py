"""Tests of mvcap.formats.mcap_io: deterministic atomic writing, guarded reading, error paths."""

from __future__ import annotations

import gc
import hashlib
import json
import struct
import tracemalloc
import zlib
from pathlib import Path

import numpy as np
import pytest
import zstandard
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
from google.protobuf.timestamp_pb2 import Timestamp
from mcap.data_stream import RecordBuilder
from mcap.records import Channel, Chunk, Footer, Header, Message, Schema
from mcap.writer import CompressionType, IndexType, Writer

from mvcap.formats.mcap_io import (
    LIBRARY,
    MAGIC,
    MAX_RECORD_BYTES,
    McapFormatError,
    McapReader,
    McapWriter,
    decode_all,
    nan_to_none,
)

SCHEMA = {"type": "object", "properties": {"i": {"type": "integer"}}, "required": ["i"]}


def write_sample(path: Path, compression: str = "zstd", chunk_size: int = 300) -> None:
    """Two topics written out of log-time order across many small chunks, plus metadata."""
    with McapWriter(path, compression=compression, chunk_size=chunk_size) as writer:
        writer.add_metadata("run", {"seed": "7", "note": "ünïcode"})
        for i in range(40):
            # /a goes backwards in time, /img forwards: chunks overlap in time.
            writer.write_json(
                "/a", "test.A", SCHEMA, {"i": i, "x": nan_to_none([1.5, np.nan])}, 5_000 - 100 * i
            )
            image = CompressedImage(
                timestamp=Timestamp(seconds=i), frame_id="cam", data=bytes([i]) * i, format="png"
            )
            writer.write_protobuf("/img", image, 1_000 + 100 * i, publish_time_ns=7)
        writer.add_metadata("late", {"k": "v"})


def sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def test_round_trip_json_protobuf_metadata(tmp_path: Path) -> None:
    path = tmp_path / "sample.mcap"
    write_sample(path)
    reader = McapReader(path)
    assert reader.indexed
    assert reader.library == LIBRARY
    assert [tuple(c) for c in reader.channels()] == [
        ("/a", "test.A", "jsonschema", "json", 40),
        ("/img", "foxglove.CompressedImage", "protobuf", "protobuf", 40),
    ]
    assert reader.metadata() == {"run": {"seed": "7", "note": "ünïcode"}, "late": {"k": "v"}}
    assert reader.time_range() == (1_000, 5_000)

    messages = list(reader.iter_messages())
    times = [m.log_time_ns for m in messages]
    assert len(messages) == 80
    assert times == sorted(times)
    json_messages = [m for m in messages if m.topic == "/a"]
    assert [m.message["i"] for m in json_messages] == list(range(39, -1, -1))
    assert json_messages[0].message["x"] == [1.5, None]
    images = [m for m in messages if m.topic == "/img"]
    assert [bytes(m.message.data) for m in images] == [bytes([i]) * i for i in range(40)]
    assert images[3].message.format == "png" and images[3].message.timestamp.seconds == 3
    assert images[3].log_time_ns == 1_300

    # The JSON schema carries its title and round-trips.
    schema, channel, message = next(reader.iter_raw("/a"))
    assert json.loads(schema.data) == {"title": "test.A", **SCHEMA}
    assert channel.message_encoding == "json" and message.log_time == 1_100
    raw_image = next(reader.iter_raw("/img"))[2]
    assert raw_image.publish_time == 7 and raw_image.sequence == 0


def test_topic_and_time_filters(tmp_path: Path) -> None:
    path = tmp_path / "sample.mcap"
    write_sample(path)
    reader = McapReader(path)
    selected = list(reader.iter_messages(["/img"], start_ns=1_500, end_ns=2_000))
    assert [m.log_time_ns for m in selected] == [1_500, 1_600, 1_700, 1_800, 1_900]
    assert {m.topic for m in selected} == {"/img"}
    assert list(reader.iter_messages("/nothing")) == []
    times = reader.log_times()
    assert times["/a"].tolist() == [1_100 + 100 * i for i in range(40)]
    assert times["/img"].tolist() == [1_000 + 100 * i for i in range(40)]


def test_two_iterators_at_once(tmp_path: Path) -> None:
    path = tmp_path / "sample.mcap"
    write_sample(path)
    reader = McapReader(path)
    pairs = list(zip(reader.iter_messages("/a"), reader.iter_messages("/img"), strict=True))
    assert [(a.log_time_ns, b.log_time_ns) for a, b in pairs[:2]] == [(1_100, 1_000), (1_200, 1_100)]


@pytest.mark.parametrize("compression", ["zstd", "lz4", "none"])
def test_identical_calls_give_identical_bytes(tmp_path: Path, compression: str) -> None:
    write_sample(tmp_path / "one.mcap", compression)
    write_sample(tmp_path / "two.mcap", compression)
    assert sha256(tmp_path / "one.mcap") == sha256(tmp_path / "two.mcap")
    assert decode_all(tmp_path / "one.mcap") == 80


def test_raw_pass_through_is_lossless(tmp_path: Path) -> None:
    source = tmp_path / "sample.mcap"
    write_sample(source)
    copy = tmp_path / "copy.mcap"
    reader = McapReader(source)
    with McapWriter(copy) as writer:
        for schema, channel, message in reader.iter_raw():
            writer.write_raw(
                channel.topic,
                schema.name,
                schema.encoding,
                schema.data,
                channel.message_encoding,
                message.data,
                message.log_time,
                message.publish_time,
            )
    original = [(s.data, c.topic, m.data, m.log_time) for s, c, m in McapReader(source).iter_raw()]
    copied = [(s.data, c.topic, m.data, m.log_time) for s, c, m in McapReader(copy).iter_raw()]
    assert copied == original


def test_channel_metadata_and_schemaless_raw(tmp_path: Path) -> None:
    path = tmp_path / "x.mcap"
    with McapWriter(path) as writer:
        writer.write_json("/a", "A", {"type": "object"}, {}, 1, channel_metadata={"unit": "px"})
        writer.write_raw("/blob", "", "", b"", "json", b'{"k": 1}', 2)
    reader = McapReader(path)
    assert reader.channel_metadata("/a") == {"unit": "px"}
    assert reader.channel_metadata("/missing") == {}
    assert [m.message for m in reader.iter_messages("/blob")] == [{"k": 1}]
    assert reader.channels()[1].schema_name == ""


def test_writer_rejects_bad_input(tmp_path: Path) -> None:
    with McapWriter(tmp_path / "x.mcap") as writer:
        with pytest.raises(ValueError, match="nan_to_none"):
            writer.write_json("/a", "A", {}, {"x": float("nan")}, 0)
        with pytest.raises(ValueError, match="title"):
            writer.write_json("/a", "A", {"title": "B"}, {}, 0)
        with pytest.raises(ValueError, match="2\\*\\*64"):
            writer.write_json("/a", "A", {}, {}, -1)
        writer.write_json("/a", "A", {}, {}, 0)
        with pytest.raises(ValueError, match="another schema"):
            writer.write_json("/a", "Other", {}, {}, 0)
        with pytest.raises(TypeError):
            writer.add_metadata("m", {"k": 1})  # type: ignore[dict-item]
    with pytest.raises(ValueError, match="compression"):
        McapWriter(tmp_path / "y.mcap", compression="gzip")
    assert not (tmp_path / "y.mcap").exists()


def test_nan_to_none() -> None:
    assert nan_to_none(np.array([[1.0, np.nan], [np.nan, 2.5]])) == [[1.0, None], [None, 2.5]]
    assert nan_to_none(np.float64("nan")) is None
    assert nan_to_none(np.array([1, 2], dtype=np.int64)) == [1, 2]
    value = nan_to_none(np.array([0.1 + 0.2]))[0]
    assert type(value) is float and value == 0.1 + 0.2  # full precision, plain Python float
    assert json.dumps(nan_to_none(np.array([np.nan, 3.0])), allow_nan=False) == "[null, 3.0]"


# --------------------------------------------------------------------------------------------------
# Atomicity and closing


def leftovers(directory: Path) -> list[str]:
    return sorted(p.name for p in directory.iterdir())


def test_exception_inside_with_leaves_no_file(tmp_path: Path) -> None:
    path = tmp_path / "out.mcap"
    with pytest.raises(RuntimeError, match="boom"), McapWriter(path) as writer:
        writer.write_json("/a", "A", {}, {"i": 1}, 0)
        raise RuntimeError("boom")
    assert leftovers(tmp_path) == []


def test_existing_file_survives_a_failed_rewrite(tmp_path: Path) -> None:
    path = tmp_path / "out.mcap"
    write_sample(path)
    before = sha256(path)
    with pytest.raises(KeyboardInterrupt), McapWriter(path) as writer:
        writer.write_json("/a", "A", {}, {"i": 1}, 0)
        raise KeyboardInterrupt
    assert sha256(path) == before
    assert leftovers(tmp_path) == ["out.mcap"]


def test_file_appears_only_on_close(tmp_path: Path) -> None:
    path = tmp_path / "out.mcap"
    writer = McapWriter(path)
    writer.write_json("/a", "A", {}, {"i": 1}, 5)
    assert not path.exists()
    writer.close()
    writer.close()  # idempotent
    assert path.exists() and leftovers(tmp_path) == ["out.mcap"]
    assert [m.message for m in McapReader(path).iter_messages()] == [{"i": 1}]
    with pytest.raises(RuntimeError, match="closed"):
        writer.write_json("/a", "A", {}, {"i": 2}, 6)
    aborted = McapWriter(tmp_path / "aborted.mcap")
    aborted.write_json("/a", "A", {}, {"i": 1}, 5)
    aborted.abort()
    assert leftovers(tmp_path) == ["out.mcap"]


def test_abandoned_writer_leaves_no_temporary_file(tmp_path: Path) -> None:
    writer = McapWriter(tmp_path / "out.mcap")
    writer.write_json("/a", "A", {}, {"i": 1}, 5)
    assert len(leftovers(tmp_path)) == 1  # the temporary file
    del writer
    gc.collect()
    assert leftovers(tmp_path) == []


def test_close_from_a_signal_handler_during_a_write(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A close() that interrupts a write finishes the file right after that write."""
    path = tmp_path / "out.mcap"
    writer = McapWriter(path)
    writer.write_json("/a", "A", {}, {"i": 0}, 0)
    inner = writer._writer
    original = inner.add_message

    def interrupted_add_message(**kwargs: object) -> None:
        writer.close()  # what a SIGINT handler would do, arriving mid-write
        assert not path.exists()  # deferred: the write is still in progress
        original(**kwargs)

    monkeypatch.setattr(inner, "add_message", interrupted_add_message)
    writer.write_json("/a", "A", {}, {"i": 1}, 1)
    assert writer.closed and path.exists()
    assert [m.message["i"] for m in McapReader(path).iter_messages()] == [0, 1]
    assert decode_all(path) == 2


# --------------------------------------------------------------------------------------------------
# Files without a summary section


def write_unindexed(path: Path, use_chunking: bool) -> None:
    with path.open("wb") as stream:
        writer = Writer(
            stream,
            chunk_size=200,
            compression=CompressionType.LZ4,
            index_types=IndexType.NONE,
            repeat_channels=False,
            repeat_schemas=False,
            use_chunking=use_chunking,
            use_statistics=False,
            use_summary_offsets=False,
        )
        writer.start()
        schema = writer.register_schema("A", "jsonschema", b'{"type":"object"}')
        channel = writer.register_channel("/a", "json", schema)
        writer.add_metadata("m", {"k": "v"})
        for i in range(30):
            writer.add_message(
                channel, log_time=1000 - 10 * i if i < 15 else 10 * i, data=b'{"i":%d}' % i, publish_time=0
            )
        writer.finish()


@pytest.mark.parametrize("use_chunking", [True, False])
def test_file_without_summary_is_scanned(tmp_path: Path, use_chunking: bool) -> None:
    path = tmp_path / "unindexed.mcap"
    write_unindexed(path, use_chunking)
    reader = McapReader(path)
    assert not reader.indexed
    assert [tuple(c) for c in reader.channels()] == [("/a", "A", "jsonschema", "json", 30)]
    assert reader.metadata() == {"m": {"k": "v"}}
    times = [m.log_time_ns for m in reader.iter_messages()]
    assert times == sorted(1000 - 10 * i if i < 15 else 10 * i for i in range(30))
    assert reader.time_range() == (150, 1000)
    assert reader.log_times()["/a"].tolist() == times
    assert decode_all(path) == 30


# --------------------------------------------------------------------------------------------------
# Error paths: each raises McapFormatError with one line naming the file


def assert_format_error(path: Path, pattern: str) -> McapFormatError:
    with pytest.raises(McapFormatError, match=pattern) as caught:
        McapReader(path)
    message = str(caught.value)
    assert str(path) in message and "\n" not in message
    return caught.value


def test_missing_empty_and_not_mcap(tmp_path: Path) -> None:
    assert_format_error(tmp_path / "nope.mcap", "no such file")
    (tmp_path / "empty.mcap").write_bytes(b"")
    assert_format_error(tmp_path / "empty.mcap", "empty file")
    (tmp_path / "notes.mcap").write_text("time,u,v\n0,1,2\n")
    assert_format_error(tmp_path / "notes.mcap", "not an MCAP file")
    (tmp_path / "short.mcap").write_bytes(MAGIC[:5])
    assert_format_error(tmp_path / "short.mcap", "not an MCAP file")
    assert_format_error(tmp_path, "directory")


def test_every_truncation_is_reported(tmp_path: Path) -> None:
    source = tmp_path / "sample.mcap"
    write_sample(source, chunk_size=2000)
    data = source.read_bytes()
    cut = tmp_path / "cut.mcap"
    for length in range(len(MAGIC), len(data), 23):
        cut.write_bytes(data[:length])
        assert_format_error(cut, "truncated")


def test_garbage_after_magic_is_reported(tmp_path: Path) -> None:
    path = tmp_path / "garbage.mcap"
    path.write_bytes(MAGIC + bytes(range(256)) * 4)
    assert_format_error(path, "corrupt|truncated")


def test_huge_length_field_is_not_allocated(tmp_path: Path) -> None:
    """A record claiming 2**40 bytes (no footer) is reported without reading or allocating it."""
    builder = RecordBuilder()
    Header(profile="", library="x").write(builder)
    path = tmp_path / "huge.mcap"
    path.write_bytes(MAGIC + builder.end() + struct.pack("<BQ", 0x06, 2**40) + b"\0" * 1000)
    tracemalloc.start()
    try:
        assert_format_error(path, "truncated.*needs 1099511627776 bytes")
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 10 * 2**20


def complete_file(records: list[object]) -> bytes:
    """Magic, header, the given records, data end, an empty summary, footer and magic."""
    builder = RecordBuilder()
    Header(profile="", library="test").write(builder)
    for record in records:
        record.write(builder)  # type: ignore[attr-defined]
    builder.write(struct.pack("<BQI", 0x0F, 4, 0))  # DataEnd
    Footer(summary_start=0, summary_offset_start=0, summary_crc=0).write(builder)
    return MAGIC + builder.end() + MAGIC


def chunk_of(messages: bytes, declared_size: int, compression: str = "zstd", crc: int | None = None) -> Chunk:
    data = zstandard.compress(messages) if compression == "zstd" else messages
    return Chunk(
        compression=compression,
        data=data,
        message_start_time=0,
        message_end_time=0,
        uncompressed_crc=zlib.crc32(messages) if crc is None else crc,
        uncompressed_size=declared_size,
    )


def inner_records() -> bytes:
    builder = RecordBuilder()
    Schema(id=1, name="A", encoding="jsonschema", data=b"{}").write(builder)
    Channel(id=1, topic="/a", message_encoding="json", metadata={}, schema_id=1).write(builder)
    Message(channel_id=1, sequence=0, log_time=0, publish_time=0, data=b"{}").write(builder)
    return builder.end()


def test_chunk_declaring_a_huge_size_is_rejected(tmp_path: Path) -> None:
    path = tmp_path / "bomb.mcap"
    path.write_bytes(complete_file([chunk_of(inner_records(), MAX_RECORD_BYTES * 4)]))
    tracemalloc.start()
    try:
        assert_format_error(path, "corrupt.*more than the")
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 10 * 2**20


def test_chunk_with_wrong_size_or_crc_is_rejected(tmp_path: Path) -> None:
    records = inner_records()
    path = tmp_path / "bad.mcap"
    path.write_bytes(complete_file([chunk_of(records, len(records) + 1000)]))
    assert_format_error(path, "corrupt.*decompresses to")
    path.write_bytes(complete_file([chunk_of(records, len(records), compression="", crc=1234)]))
    assert_format_error(path, "corrupt.*CRC")
    path.write_bytes(complete_file([chunk_of(records, len(records), compression="brotli")]))
    assert_format_error(path, "corrupt.*unsupported chunk compression")
    path.write_bytes(complete_file([chunk_of(records, len(records))]))
    assert [m.message for m in McapReader(path).iter_messages()] == [{}]  # the well-formed variant reads


def test_corrupt_chunk_in_an_indexed_file_fails_on_reading(tmp_path: Path) -> None:
    path = tmp_path / "sample.mcap"
    write_sample(path, chunk_size=2000)
    data = bytearray(path.read_bytes())
    position = data.index(b"zstd") + 4 + 8 + 20  # inside the first chunk's compressed data
    data[position : position + 8] = b"\xff" * 8
    path.write_bytes(bytes(data))
    reader = McapReader(path)  # the summary is intact
    with pytest.raises(McapFormatError, match="corrupt"):
        list(reader.iter_messages())


def test_decode_all_reports_undecodable_messages(tmp_path: Path) -> None:
    path = tmp_path / "bad.mcap"
    with McapWriter(path) as writer:
        writer.write_raw("/a", "A", "jsonschema", b'{"type":"object"}', "json", b"{not json", 0)
    with pytest.raises(McapFormatError, match=r"'/a' at log time 0 is not valid JSON"):
        decode_all(path)

    with McapWriter(path) as writer:
        writer.write_json("/a", "A", SCHEMA, {"other": 1}, 0)
    with pytest.raises(McapFormatError, match="lacks required keys"):
        decode_all(path)

    with McapWriter(path) as writer:
        schema = FrameTransforms.DESCRIPTOR.full_name
        writer.write_raw("/tf", schema, "protobuf", b"\x01\x02garbage", "protobuf", b"", 0)
    with pytest.raises(McapFormatError, match="cannot be loaded"):
        decode_all(path)

    source = tmp_path / "image.mcap"
    with McapWriter(source) as writer:
        writer.write_protobuf("/img", CompressedImage(format="png"), 0)
    image_schema = next(McapReader(source).iter_raw())[0]
    with McapWriter(path) as writer:
        writer.write_raw(
            "/img", image_schema.name, "protobuf", image_schema.data, "protobuf", b"\xff\xff\xff", 3
        )
    with pytest.raises(McapFormatError, match=r"'/img' at log time 3 cannot be decoded"):
        decode_all(path)

    with McapWriter(path) as writer:
        writer.write_protobuf("/img", CompressedImage(format="png"), 0)
        writer.write_raw("/img2", "x", "ros1msg", b"int32 a", "ros1", b"\0\0\0\0", 1)
    with pytest.raises(McapFormatError, match="cannot decode message encoding 'ros1'"):
        decode_all(path)
