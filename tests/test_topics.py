"""Typed topics: schema, messages and their exact inverse (what replay relies on)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from mvcap.errors import MvcapError
from mvcap.pipeline.topics import Field, TopicSpec, concat_batches, slice_batch

SPEC = TopicSpec(
    "/demo/points", "mvcap.Demo", "test topic",
    (
        Field("points", ("C", 21, 2), "float", "pixels", nullable=True),
        Field("count", (21,), "int", "views"),
        Field("ok", (), "bool", "flag"),
        Field("error", (), "float", "a scalar per frame", nullable=True),
        Field("trace", ("*",), "float", "ragged"),
    ),
    per_camera_names=True,
)


def make_batch(rng: np.random.Generator, n: int = 5) -> dict[str, np.ndarray]:
    points = rng.normal(size=(n, 3, 21, 2)) * 1e3
    points[1, 2, 7] = np.nan
    trace = np.full((n, 4), np.nan)
    for i in range(n):
        trace[i, : i % 4 + 1] = rng.normal(size=i % 4 + 1)
    error = rng.random(n)
    error[2] = np.nan
    return {"frame": np.arange(n), "timestamp_ns": 10**18 + np.arange(n) * 33_333_333, "points": points,
            "count": rng.integers(0, 4, size=(n, 21)), "ok": rng.random(n) > 0.5, "error": error, "trace": trace}


def test_messages_round_trip_exactly_through_json():
    batch = make_batch(np.random.default_rng(0))
    messages = [json.loads(json.dumps(m)) for _, m in SPEC.messages(batch, ["a", "b", "c"])]
    assert messages[1]["points"][2][7] == [None, None] and messages[0]["cameras"] == ["a", "b", "c"]
    assert len(messages[0]["trace"]) == 1 and len(messages[3]["trace"]) == 4  # padding not written
    back = SPEC.batch(messages, n_cameras=3)
    for name, values in batch.items():
        np.testing.assert_array_equal(back[name], values)  # bit-exact, NaN where null
    assert back["points"].dtype == np.float64 and back["count"].dtype == np.int64


def test_log_time_is_the_frame_time():
    batch = make_batch(np.random.default_rng(1))
    times = [t for t, _ in SPEC.messages(batch, ["a", "b", "c"])]
    assert times == batch["timestamp_ns"].tolist()


def test_schema_describes_every_field():
    schema = SPEC.json_schema()
    assert schema["title"] == "mvcap.Demo"
    assert set(schema["required"]) == {"frame", "timestamp_ns", "cameras", "points", "count", "ok", "error", "trace"}
    points = schema["properties"]["points"]
    assert points["type"] == "array" and points["items"]["items"]["minItems"] == 2
    assert points["items"]["items"]["items"]["type"] == ["number", "null"]


def test_malformed_messages_raise_one_clear_error():
    batch = make_batch(np.random.default_rng(2))
    messages = [m for _, m in SPEC.messages(batch, ["a", "b", "c"])]
    del messages[2]["count"]
    with pytest.raises(MvcapError, match=r"run.mcap: messages on /demo/points do not match mvcap.Demo"):
        SPEC.batch(messages, n_cameras=3, source="run.mcap")


def test_slice_and_concat():
    batch = make_batch(np.random.default_rng(3), n=6)
    parts = [slice_batch(batch, slice(0, 2)), slice_batch(batch, slice(2, 6))]
    parts[0]["trace"] = parts[0]["trace"][:, :2]  # ragged widths differ between batches
    joined = concat_batches(parts)
    np.testing.assert_array_equal(joined["points"], batch["points"])
    np.testing.assert_array_equal(joined["trace"][:2, :2], batch["trace"][:2, :2])
    assert np.all(np.isnan(joined["trace"][:2, 2:]))
