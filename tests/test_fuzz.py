"""Property-based fuzzing of the input readers: any input gives a result or a one-line MvcapError, in bounded memory.

The session reader gets random bytes and mutations (truncations, bit flips, overwritten runs) of a valid small
session; the calibration, board and pipeline readers get arbitrary YAML/JSON trees, mutations of a valid
document, and arbitrary bytes as a file. A reader passes an example when it returns or raises an
:class:`~mvcap.errors.MvcapError` whose message is one line, and when Python's allocations while reading it peak
under :data:`MEMORY_BUDGET` (``tracemalloc``: numpy's arrays are counted, OpenCV's C++ buffers are not; the
subprocess checks of tests/test_limits.py cover those).

Hypothesis runs derandomized (a fixed seed) with a bounded number of examples per reader, so CI sees the same
examples every time and the file runs in well under a minute.
"""

from __future__ import annotations

import tempfile
import tracemalloc
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from mvcap.calibration.board import board_from_dict, load_board
from mvcap.errors import MvcapError
from mvcap.formats.rig_io import load_rig, rig_from_dict
from mvcap.formats.session import Session
from mvcap.pipeline.definition import load_pipeline, pipeline_from_dict, validate
from mvcap.sim.config import SimulationConfig
from mvcap.sim.simulate import simulate_session

#: Peak Python allocation allowed while reading one example, bytes.
MEMORY_BUDGET = 200 * 2**20

settings.register_profile(
    "mvcap-fuzz",
    derandomize=True,  # a fixed seed: every run tries the same examples
    max_examples=100,
    deadline=None,
    database=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large, HealthCheck.filter_too_much],
)
FUZZ = settings.get_profile("mvcap-fuzz")

PIPELINE = Path(__file__).resolve().parents[1] / "pipelines" / "hand_multicam.yaml"


def _accepts_or_refuses(read: Callable[[], Any]) -> None:
    """Run ``read``: it may return or raise a one-line MvcapError, never anything else, within the budget."""
    tracemalloc.start()
    try:
        read()
    except MvcapError as exc:
        message = str(exc)
        assert message and "\n" not in message, f"not one line: {message!r}"
        assert len(message) < 2000, f"{len(message)}-character message"
    finally:
        _, peak = tracemalloc.get_traced_memory()
        tracemalloc.stop()
    assert peak < MEMORY_BUDGET, f"peak {peak / 2**20:.0f} MiB"


# --------------------------------------------------------------------------------------------------
# Trees: what YAML or JSON can hold

_SCALARS = (
    st.none()
    | st.booleans()
    | st.integers(min_value=-(2**70), max_value=2**70)
    | st.floats(allow_nan=True, allow_infinity=True)
    | st.text(max_size=12)
)
TREES = st.recursive(
    _SCALARS,
    lambda children: st.lists(children, max_size=6) | st.dictionaries(st.text(max_size=8) | st.integers(), children,
                                                                      max_size=6),
    max_leaves=40,
)


def _paths(tree: Any, prefix: tuple = ()) -> Iterator[tuple]:
    yield prefix
    if isinstance(tree, dict):
        for key, value in tree.items():
            yield from _paths(value, (*prefix, key))
    elif isinstance(tree, list):
        for index, value in enumerate(tree):
            yield from _paths(value, (*prefix, index))


def _replaced(tree: Any, path: tuple, value: Any) -> Any:
    if not path:
        return value
    head, rest = path[0], path[1:]
    if isinstance(tree, dict):
        copy = dict(tree)
        if value is _DELETE and not rest:
            copy.pop(head, None)
        else:
            copy[head] = _replaced(tree[head], rest, value)
        return copy
    copy = list(tree)
    if value is _DELETE and not rest:
        del copy[head]
    else:
        copy[head] = _replaced(tree[head], rest, value)
    return copy


_DELETE = object()


@st.composite
def mutated(draw: st.DrawFn, document: Any) -> Any:
    """``document`` with one to three values replaced by arbitrary trees, deleted, or given an extra key."""
    for _ in range(draw(st.integers(1, 3))):
        paths = list(_paths(document))
        path = draw(st.sampled_from(paths))
        action = draw(st.sampled_from(["replace", "delete", "extra"]))
        if action == "delete" and path:
            document = _replaced(document, path, _DELETE)
        elif action == "extra":
            target = _get(document, path)
            if isinstance(target, dict):
                document = _replaced(document, path, {**target, draw(st.text(max_size=8)): draw(TREES)})
        else:
            document = _replaced(document, path, draw(TREES))
    return document


def _get(tree: Any, path: tuple) -> Any:
    for part in path:
        tree = tree[part]
    return tree


def _yaml_text(tree: Any) -> str:
    return yaml.safe_dump(tree, allow_unicode=True)


# --------------------------------------------------------------------------------------------------
# Valid documents to mutate


def _valid_rig() -> dict:
    camera = {
        "image_size": [640, 480],
        "K": [[500.0, 0.0, 320.0], [0.0, 500.0, 240.0], [0.0, 0.0, 1.0]],
        "dist": [0.0, 0.0, 0.0, 0.0, 0.0],
        "R": [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
        "t": [0.0, 0.0, 1.0],
        "rms_px": 0.3,
    }
    return {"units": "m", "cameras": {"cam0": camera, "cam1": {**camera, "t": [0.3, 0.0, 1.0]}}}


VALID_BOARDS = [
    {"type": "chessboard", "inner_corners": [9, 6], "square_length": 0.025},
    {"type": "charuco", "squares": [5, 7], "square_length": 0.04, "marker_length": 0.03,
     "dictionary": "DICT_4X4_50"},
]
VALID_PIPELINE = yaml.safe_load(PIPELINE.read_text())


def _read_pipeline(tree: Any) -> None:
    pipeline = pipeline_from_dict(tree, "fuzz.yaml")
    validate(pipeline, "fuzz.yaml")


def _with_file(data: bytes, suffix: str, read: Callable[[Path], Any]) -> None:
    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / f"input{suffix}"
        path.write_bytes(data)
        _accepts_or_refuses(lambda: read(path))


# --------------------------------------------------------------------------------------------------
# Calibration


@FUZZ
@given(TREES)
def test_calibration_any_tree(tree: Any) -> None:
    _accepts_or_refuses(lambda: rig_from_dict(tree, "fuzz.yaml"))


@FUZZ
@given(mutated(_valid_rig()))
def test_calibration_mutated(tree: Any) -> None:
    _accepts_or_refuses(lambda: rig_from_dict(tree, "fuzz.yaml"))
    _with_file(_yaml_text(tree).encode(), ".yaml", load_rig)


@FUZZ
@given(st.binary(max_size=2000))
def test_calibration_any_bytes(data: bytes) -> None:
    _with_file(data, ".yaml", load_rig)


# --------------------------------------------------------------------------------------------------
# Board


@FUZZ
@given(TREES | st.sampled_from(VALID_BOARDS).flatmap(mutated))
def test_board_any_tree(tree: Any) -> None:
    _accepts_or_refuses(lambda: board_from_dict(tree, "board.yaml"))


@FUZZ
@given(st.binary(max_size=2000) | st.sampled_from(VALID_BOARDS).flatmap(mutated).map(lambda t: _yaml_text(t).encode()))
def test_board_file(data: bytes) -> None:
    _with_file(data, ".yaml", load_board)


# --------------------------------------------------------------------------------------------------
# Pipeline


@FUZZ
@given(TREES | mutated(VALID_PIPELINE))
def test_pipeline_any_tree(tree: Any) -> None:
    _accepts_or_refuses(lambda: _read_pipeline(tree))


@FUZZ
@given(st.binary(max_size=2000) | mutated(VALID_PIPELINE).map(lambda t: _yaml_text(t).encode()))
def test_pipeline_file(data: bytes) -> None:
    _with_file(data, ".yaml", lambda path: validate(load_pipeline(path), str(path)))


# --------------------------------------------------------------------------------------------------
# Session


@pytest.fixture(scope="module")
def session_bytes() -> bytes:
    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / "s.mcap"
        simulate_session(path, SimulationConfig(n_cameras=2, n_frames=3, seed=1))
        return path.read_bytes()


def _read_session(path: Path) -> None:
    session = Session.open(path)
    for frame in session.iter_frames():
        assert frame is not None


@st.composite
def session_mutation(draw: st.DrawFn, size: int) -> tuple[str, int, int]:
    kind = draw(st.sampled_from(["truncate", "flip", "overwrite"]))
    return kind, draw(st.integers(0, size - 1)), draw(st.integers(0, 255))


def _mutate(data: bytes, kind: str, offset: int, value: int) -> bytes:
    if kind == "truncate":
        return data[:offset]
    buffer = bytearray(data)
    if kind == "flip":
        buffer[offset] ^= 1 << (value % 8)
    else:  # a run of eight bytes set to one value: lengths and counts become huge or zero
        buffer[offset : offset + 8] = bytes([value]) * len(buffer[offset : offset + 8])
    return bytes(buffer)


def test_session_mutations(session_bytes: bytes) -> None:
    @settings(FUZZ, max_examples=300)
    @given(st.lists(session_mutation(len(session_bytes)), min_size=1, max_size=3))
    def check(mutations: list[tuple[str, int, int]]) -> None:
        data = session_bytes
        for kind, offset, value in mutations:
            data = _mutate(data, kind, min(offset, max(len(data) - 1, 0)), value) if data else data
        _with_file(data, ".mcap", _read_session)

    check()


@FUZZ
@given(st.binary(max_size=4000) | st.binary(max_size=4000).map(lambda tail: b"\x89MCAP0\r\n" + tail))
def test_session_any_bytes(data: bytes) -> None:
    _with_file(data, ".mcap", _read_session)


def test_the_valid_session_reads(session_bytes: bytes) -> None:
    # The mutations start from a readable session (otherwise every example would fail at the same place).
    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / "s.mcap"
        path.write_bytes(session_bytes)
        assert sum(1 for _ in Session.open(path).iter_frames()) == 3
