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

The writer is :mod:`mvcap.formats.mcap_writer`, the reader :mod:`mvcap.formats.mcap_reader` and its
bounded record parsing :mod:`mvcap.formats.mcap_records`; this module gathers their public names.
"""

from __future__ import annotations

from mvcap.formats.mcap_reader import ChannelInfo, DecodedMessage, McapFormatError, McapReader, decode_all
from mvcap.formats.mcap_records import MAGIC, MAX_RECORD_BYTES
from mvcap.formats.mcap_writer import LIBRARY, McapWriter, nan_to_none

__all__ = [
    "LIBRARY",
    "MAGIC",
    "MAX_RECORD_BYTES",
    "ChannelInfo",
    "DecodedMessage",
    "McapFormatError",
    "McapReader",
    "McapWriter",
    "decode_all",
    "nan_to_none",
]
