"""Writing MCAP files atomically and deterministically: :class:`McapWriter`.

:class:`McapWriter` writes JSON (``jsonschema``) and protobuf messages, raw pass-through messages
and metadata records. The file appears at its final path only when it is closed cleanly; the output
is a pure function of the calls made (no wall-clock time, a fixed library string), so identical
calls give byte-identical files.

References
----------
MCAP file format specification, https://mcap.dev/spec.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path
from typing import IO, Any

import numpy as np
from mcap.writer import CompressionType, Writer
from mcap_protobuf.schema import build_file_descriptor_set

from mvcap import __version__
from mvcap.files import atomic_path

__all__ = ["LIBRARY", "McapWriter", "nan_to_none"]

#: The ``library`` string of every file mvcap writes (no build- or time-dependent parts).
LIBRARY = f"mvcap/{__version__}"
_MAX_TIME_NS = 2**64 - 1
_COMPRESSIONS = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}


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
