"""Messages as comparable trees: protobuf to dicts, bytes as digests, numeric lists as arrays, leaf paths.

JSON messages are compared as decoded; protobuf messages after conversion to a dict of every descriptor
field (:class:`_ProtobufConverter`); ``bytes`` as a length and SHA-256 digest (:class:`_Blob`), and a
``foxglove.CompressedImage``'s data, when images are compared by their pixels, also kept (:class:`_Image`).
Long lists of numbers (or of equal-shape rows of them) become :class:`_NumericBlock` arrays, compared at once.
"""

from __future__ import annotations

import hashlib
import itertools
import json
import math
import re
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np
from google.protobuf.descriptor import Descriptor, FieldDescriptor
from google.protobuf.message import Message as ProtobufMessage

from mvcap.errors import MvcapError
from mvcap.files import check_image
from mvcap.pipeline.diff.report import DiffError, _json_float

#: Most sub-messages compared in one protobuf message: each costs ~2.7 KB as a comparable tree, so this bounds a
#: message's tree near 300 MB; mvcap's largest (a calibration's board scene) holds a few thousand.
MAX_MESSAGE_ELEMENTS = 100_000
_EXACT_FLOAT_INT = 2**53  # integers up to this magnitude convert to float64 without rounding
_IDENTIFIER = re.compile(r"[A-Za-z_][A-Za-z0-9_]*")
_ABSENT = object()  # a field missing on one side of a pair


@dataclass(frozen=True)
class _Blob:
    """A bytes field, reduced to what equality needs (so that held messages stay small)."""

    size: int
    sha256: str

    @classmethod
    def of(cls, data: bytes) -> _Blob:
        return cls(len(data), hashlib.sha256(data).hexdigest())

    def __str__(self) -> str:
        return f"<{self.size} bytes sha256:{self.sha256[:16]}>"


@dataclass(frozen=True)
class _Image(_Blob):
    """The ``data`` of a ``foxglove.CompressedImage``, kept (compressed) to compare its pixels when asked."""

    data: bytes = field(repr=False, compare=False)

    @classmethod
    def of(cls, data: bytes) -> _Image:
        return cls(len(data), hashlib.sha256(data).hexdigest(), bytes(data))

    def pixels(self) -> np.ndarray | None:
        """The decoded image (H, W[, C]) as int16, None if it does not decode."""
        try:
            check_image(self.data, "image")  # a header declaring gigapixels is not decoded (docs/limits.md)
            image = cv2.imdecode(np.frombuffer(self.data, np.uint8), cv2.IMREAD_UNCHANGED)
        except (cv2.error, MvcapError):
            return None
        return None if image is None else image.astype(np.int16)


def image_mean_difference(a: _Image, b: _Image) -> float:
    """Mean absolute difference of two images' pixel values (levels); inf if either fails or sizes differ."""
    x, y = a.pixels(), b.pixels()
    if x is None or y is None or x.shape != y.shape:
        return math.inf
    return float(np.mean(np.abs(x - y)))


class _ProtobufConverter:
    """Protobuf message -> dict of every descriptor field (cached field plans per message type)."""

    _SCALAR, _MESSAGE, _BYTES, _ENUM = range(4)

    def __init__(self, keep_images: bool = False) -> None:
        self._plans: dict[Descriptor, list[tuple[str, bool, bool, int, Any]]] = {}
        self._budget = 0  # sub-messages still allowed in the message being converted
        self.keep_images = keep_images  # CompressedImage data as _Image (decodable), not only its digest

    def _plan(self, descriptor: Descriptor) -> list[tuple[str, bool, bool, int, Any]]:
        plan = self._plans.get(descriptor)
        if plan is None:
            plan = []
            for field_descriptor in descriptor.fields:
                value_field = field_descriptor
                is_map = (
                    field_descriptor.is_repeated
                    and field_descriptor.message_type is not None
                    and field_descriptor.message_type.GetOptions().map_entry
                )
                if is_map:
                    value_field = field_descriptor.message_type.fields_by_name["value"]
                optional = field_descriptor.has_presence and not field_descriptor.is_repeated
                plan.append(
                    (field_descriptor.name, field_descriptor.is_repeated, optional, *self._kind(value_field), is_map)
                )
            self._plans[descriptor] = plan
        return plan

    def _kind(self, field_descriptor: FieldDescriptor) -> tuple[int, Any]:
        if field_descriptor.type in (FieldDescriptor.TYPE_MESSAGE, FieldDescriptor.TYPE_GROUP):
            return self._MESSAGE, None
        if field_descriptor.type == FieldDescriptor.TYPE_BYTES:
            return self._BYTES, None
        if field_descriptor.type == FieldDescriptor.TYPE_ENUM:
            return self._ENUM, field_descriptor.enum_type
        return self._SCALAR, None

    def convert(self, message: ProtobufMessage) -> dict[str, Any]:
        """The message as a dict; unset fields with presence are left out, map keys sorted."""
        self._budget = MAX_MESSAGE_ELEMENTS
        result: dict[str, Any] = {}
        if self.keep_images and message.DESCRIPTOR.full_name == "foxglove.CompressedImage":
            result = self._convert_fields(message)
            result["data"] = _Image.of(message.data)
            return result
        return self._convert_fields(message)

    def _convert_fields(self, message: ProtobufMessage) -> dict[str, Any]:
        result: dict[str, Any] = {}
        for name, repeated, optional, kind, extra, is_map in self._plan(message.DESCRIPTOR):
            if optional and not message.HasField(name):
                continue
            value = getattr(message, name)
            if is_map:
                result[name] = {str(key): self._value(kind, extra, value[key]) for key in sorted(value)}
            elif repeated:
                if kind == self._SCALAR:
                    result[name] = list(value)
                else:
                    result[name] = [self._value(kind, extra, item) for item in value]
            else:
                result[name] = self._value(kind, extra, value)
        return result

    def _value(self, kind: int, extra: Any, value: Any) -> Any:
        if kind == self._MESSAGE:
            self._budget -= 1
            if self._budget < 0:
                raise DiffError(f"a message holds more than {MAX_MESSAGE_ELEMENTS} sub-messages "
                                f"({value.DESCRIPTOR.full_name}): too many to compare (docs/limits.md)")
            return self._convert_fields(value)
        if kind == self._BYTES:
            return _Blob.of(value)
        if kind == self._ENUM:
            enum_value = extra.values_by_number.get(value)
            return enum_value.name if enum_value is not None else value
        return value


def _is_number(value: Any) -> bool:
    kind = type(value)
    return kind is int or (kind is float and value == value)


def _is_null(value: Any) -> bool:
    return value is None or (type(value) is float and value != value)


@dataclass
class _NumericBlock:
    """A list of numbers, or of null or equal-shape rows of numbers; see :func:`_numeric_block`."""

    values: np.ndarray  # (N,) or (N, K) float64, NaN where null
    null_rows: np.ndarray  # (N,) bool: the whole row is null (always False for a 1-D block)
    columns: tuple[str, ...] | None = None  # field names when the rows are dicts (e.g. protobuf Point2)

    def compatible(self, other: _NumericBlock) -> bool:
        return self.values.shape == other.values.shape and self.columns == other.columns

    def index_path(self, index: tuple[int, ...]) -> tuple[int | str, ...]:
        """Path components of an element, e.g. ``(3, "x")`` for row 3 of a block of dicts."""
        if self.columns is None or len(index) < 2:
            return index
        return (index[0], self.columns[index[1]])


_NUMERIC_KINDS = frozenset((float, int, type(None)))


def _numbers_as_float(values: list, kinds: set[type]) -> np.ndarray | None:
    """float64 array of numbers/None (NaN); None when an integer would not convert exactly."""
    try:
        array = np.array(values, dtype=np.float64)
    except (OverflowError, ValueError, TypeError):
        return None
    if int in kinds and array.size and np.nanmax(np.abs(array), initial=0.0) > _EXACT_FLOAT_INT:
        return None  # possibly a large integer whose float64 difference would be rounded
    return array


def _numeric_block(value: list) -> _NumericBlock | None:
    """``value`` as numbers, when it is a list of numbers/nulls or of rows of them.

    Rows may be lists of one length or dicts with the same keys in the same order (such as
    ``{"x", "y"}`` points), and may be null. None otherwise (booleans, strings, ragged or nested
    rows, integers beyond 2**53): those take the exact leaf-by-leaf walk. Type checks run over
    ``map(type, ...)`` in C rather than per leaf in Python.
    """
    kinds = set(map(type, value))
    if kinds <= _NUMERIC_KINDS:
        array = _numbers_as_float(value, kinds)
        return None if array is None else _NumericBlock(array, np.zeros(len(value), dtype=bool))
    columns = None
    if kinds <= {list, type(None)}:
        rows = [row for row in value if row is not None]
    elif kinds <= {dict, type(None)}:
        dicts = [row for row in value if row is not None]
        layouts = set(map(tuple, dicts))
        if len(layouts) != 1:
            return None
        columns = layouts.pop()
        rows = [list(row.values()) for row in dicts]
    else:
        return None
    lengths = set(map(len, rows))
    if len(lengths) != 1:
        return None
    inner_kinds = set(map(type, itertools.chain.from_iterable(rows)))
    if not inner_kinds <= _NUMERIC_KINDS:
        return None
    width = lengths.pop()
    null_rows = np.fromiter((row is None for row in value), dtype=bool, count=len(value))
    if null_rows.any():
        empty = [None] * width
        filled = iter(rows)
        rows = [empty if row is None else next(filled) for row in value]
    array = _numbers_as_float(rows, inner_kinds)
    return None if array is None else _NumericBlock(array.reshape(len(value), width), null_rows, columns)


def _path_text(node: tuple | None, suffix: Sequence[int | str] = ()) -> str:
    """``points[3][2]``-style text of a path node ``(parent, component)`` plus trailing indexes."""
    components: list[str | int] = []
    while node is not None:
        node, component = node
        components.append(component)
    text = ""
    for component in [*reversed(components), *suffix]:
        if isinstance(component, str):
            if _IDENTIFIER.fullmatch(component):
                text += f".{component}" if text else component
            else:
                text += f"[{json.dumps(component)}]"
        else:
            text += f"[{component}]"
    return text or "(message)"


def _preview(value: Any) -> Any:
    """A short JSON-ready rendering of one side of a difference."""
    if value is _ABSENT:
        return "<absent>"
    if isinstance(value, _Blob):
        return str(value)
    if isinstance(value, dict):
        return f"{{{len(value)} fields}}"
    if isinstance(value, list):
        return f"[{len(value)} items]"
    if isinstance(value, str) and len(value) > 80:
        return value[:77] + "..."
    if isinstance(value, float) and not math.isfinite(value):
        return _json_float(value)
    return value


