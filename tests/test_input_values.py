"""Input values validated at read, and a batch that reports a bad session as one row.

Keypoints of ``1e400`` (JSON's inf) or far outside any image, scores outside [0, 1] and a keypoint message naming
another camera are refused by the session reader with one line naming the file, the topic and the field; a
replayed run whose topic has 5 points instead of 21 is refused naming the run file and the topic. In a batch
(``mvcap process a.mcap b.mcap ...``) such a session is one FAILED row of the summary and exit 1, and the other
sessions are still processed (the inf once aborted every later session with a traceback).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from mvcap.errors import MvcapError
from mvcap.formats.session import Session, SessionError
from mvcap.pipeline.runner import process_session
from mvcap.pipeline.stages import POINTS3D
from mvcap.sim.simulate import SimulationConfig, simulate_session
from tests.hostile_mcap import assert_one_line_error, cli, files_under, rewrite_mcap

N_FRAMES = 4


@pytest.fixture(scope="module")
def folder(tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("inputs")
    simulate_session(folder / "good.mcap", SimulationConfig(n_frames=N_FRAMES, seed=4))
    return folder


def _edited_keypoints(folder: Path, name: str, change: Any) -> Path:
    """A copy of the good session whose first cam0 keypoint message is changed (``change`` gives its JSON text)."""
    target = folder / name
    if not target.exists():
        rewrite_mcap(folder / "good.mcap", target,
                     edit=lambda topic, index, message: change(message).encode()
                     if topic == "/cam0/keypoints2d" and index == 0 else None)
    return target


def _first_detected(message: dict) -> int:
    return next(i for i, row in enumerate(message["points"]) if row is not None)


def _raw_point(text: str):
    def change(message: dict) -> str:
        message["points"][_first_detected(message)] = "@"
        return json.dumps(message).replace('"@"', text)
    return change


def _set(key: str, value: Any, row: bool = True):
    def change(message: dict) -> str:
        if row:
            message[key][_first_detected(message)] = value
        else:
            message[key] = value
        return json.dumps(message)
    return change


HOSTILE = {
    "inf.mcap": (_raw_point("[1e400, 10.0]"), "'points' must be finite numbers or null, got inf"),
    "minus_inf.mcap": (_raw_point("[10.0, -1e400]"), "'points' must be finite numbers or null, got -inf"),
    "nan.mcap": (_raw_point("[NaN, 10.0]"), "'points' must be finite numbers or null, got nan"),
    "huge.mcap": (_raw_point("[1e300, 10.0]"), "'points' must lie in [-1e+07, 1e+07], got 1e+300"),
    "score_high.mcap": (_set("scores", 1.5), "'scores' must lie in [0, 1], got 1.5"),
    "score_negative.mcap": (_set("scores", -0.1), "'scores' must lie in [0, 1], got -0.1"),
    "score_inf.mcap": (lambda m: json.dumps(m | {"scores": ["@"] + m["scores"][1:]}).replace('"@"', "1e999"),
                       "'scores' must be finite numbers or null, got inf"),
    "other_camera.mcap": (_set("camera", "cam1", row=False), "'camera' is 'cam1', not 'cam0' (the topic's)"),
    "frame_huge.mcap": (_set("frame", 10**30, row=False), "'frame' must be an integer in [0, 2^63)"),
}


@pytest.mark.parametrize("name", sorted(HOSTILE))
def test_the_reader_refuses_a_bad_value_naming_file_topic_and_field(folder: Path, name: str) -> None:
    change, fragment = HOSTILE[name]
    path = _edited_keypoints(folder, name, change)
    with pytest.raises(SessionError) as caught:
        for _ in Session.open(path).iter_frames():
            pass
    message = str(caught.value)
    assert message.startswith(f"{path}: /cam0/keypoints2d at log time ") and fragment in message, message


@pytest.mark.parametrize("name", ["inf.mcap", "score_high.mcap", "other_camera.mcap"])
def test_process_gives_one_line_and_no_run(folder: Path, tmp_path: Path, name: str) -> None:
    path = _edited_keypoints(folder, name, HOSTILE[name][0])
    result = cli("process", str(path), "-o", str(tmp_path / "run"))
    assert_one_line_error(result, str(path), HOSTILE[name][1])
    assert files_under(tmp_path) == set()


def test_null_and_boundary_values_still_pass(folder: Path) -> None:
    path = _edited_keypoints(folder, "boundary.mcap", lambda m: json.dumps(
        m | {"scores": [0.0, 1.0, *m["scores"][2:]], "points": [None, [-5.0, 1e7], *m["points"][2:]]}))
    frame = next(Session.open(path).iter_frames())
    assert np.isnan(frame.points[0, 0]).all() and frame.points[0, 1].tolist() == [-5.0, 1e7]


@pytest.mark.parametrize("jobs", ["1", "2"])
def test_a_bad_session_in_a_batch_is_one_row(folder: Path, tmp_path: Path, jobs: str) -> None:
    bad = _edited_keypoints(folder, "inf.mcap", HOSTILE["inf.mcap"][0])
    score = _edited_keypoints(folder, "score_high.mcap", HOSTILE["score_high.mcap"][0])
    batch = tmp_path / "batch"
    batch.mkdir()
    names = ["a_good.mcap", "b_inf.mcap", "c_good.mcap", "d_score.mcap"]
    for name, source in zip(names, [folder / "good.mcap", bad, folder / "good.mcap", score], strict=True):
        (batch / name).write_bytes(source.read_bytes())
    result = cli("process", *(str(batch / n) for n in names), "-o", str(tmp_path / "runs"), "-j", jobs)
    assert result.returncode == 1, result.stderr
    assert "Traceback" not in result.stderr and "Traceback" not in result.stdout
    rows = {line.split()[0]: line for line in result.stdout.splitlines() if line.startswith(str(batch))}
    assert set(rows) == {str(batch / n) for n in names}, result.stdout
    assert "FAILED" in rows[str(batch / "b_inf.mcap")] and "must be finite" in rows[str(batch / "b_inf.mcap")]
    assert "FAILED" in rows[str(batch / "d_score.mcap")] and "'scores' must lie in [0, 1]" in rows[
        str(batch / "d_score.mcap")]
    for good in ("a_good", "c_good"):
        assert " ok " in rows[str(batch / f"{good}.mcap")]
        assert (tmp_path / "runs" / good / "hand.csv").is_file()
    assert not (tmp_path / "runs" / "b_inf").exists() and not (tmp_path / "runs" / "d_score").exists()
    assert "4 sessions, 2 failed" in result.stdout


def test_a_bad_override_in_a_batch_is_one_line_before_any_work(folder: Path, tmp_path: Path) -> None:
    from mvcap.pipeline.definition import DEFAULT_PIPELINE

    result = cli("process", str(folder / "good.mcap"), str(_edited_keypoints(folder, "inf.mcap", HOSTILE[
        "inf.mcap"][0])), "--pipeline", str(DEFAULT_PIPELINE), "--set", "ik.bits=0", "-o", str(tmp_path / "runs"))
    assert_one_line_error(result, "ik.bits (ga) must be an integer in [1, 20], got 0")
    assert files_under(tmp_path) == set()


# ------------------------------------------------------------------------------------------------ replayed topics


@pytest.fixture(scope="module")
def run(folder: Path) -> Path:
    process_session(folder / "good.mcap", folder / "run", show_progress=False)
    return folder / "run"


def test_a_replayed_topic_with_5_points_instead_of_21_is_refused(run: Path, tmp_path: Path) -> None:
    received = tmp_path / "received" / "run.mcap"
    received.parent.mkdir()

    def edit(topic: str, index: int, message: Any) -> bytes | None:
        if topic != POINTS3D.topic or index != 1:
            return None
        return json.dumps(message | {"points": message["points"][:5]}).encode()

    rewrite_mcap(run / "run.mcap", received, edit=edit)
    before = files_under(tmp_path)
    result = cli("replay", str(received), "--stage", "solve", "-o", str(tmp_path / "replayed"))
    assert_one_line_error(result, str(received), f"messages on {POINTS3D.topic} do not match",
                          "points has shape (5, 3), not (21, 3)")
    assert files_under(tmp_path) == before


@pytest.mark.parametrize(("change", "fragment"), [
    (lambda m: m | {"points": m["points"][:5]}, "points has shape (5, 3), not (21, 3)"),
    (lambda m: m | {"points": [[1.0, 2.0]] * 21}, "points has shape (21, 2), not (21, 3)"),
    (lambda m: m | {"n_views": [2] * 22}, "n_views has shape (22,), not (21,)"),
    (lambda m: m | {"inlier_views": [[1] * 4] * 21}, "inlier_views must hold true or false"),
    (lambda m: m | {"frame": 10**30}, "int"),
    (lambda m: m | {"cameras": ["cam0"]}, "names other than the run's 4 cameras"),
    (lambda m: {k: v for k, v in m.items() if k != "covariance"}, "'covariance'"),
])
def test_topic_batches_are_checked_against_the_declaration(run: Path, change: Any, fragment: str) -> None:
    from mvcap.formats.mcap_io import McapReader

    messages = [m for _, _, m in McapReader(run / "run.mcap").iter_messages([POINTS3D.topic])]
    assert POINTS3D.batch(messages, 4, "run.mcap")["points"].shape == (N_FRAMES, 21, 3)
    with pytest.raises(MvcapError) as caught:
        POINTS3D.batch([messages[0], change(messages[1])], 4, "x/run.mcap")
    message = str(caught.value)
    assert message.startswith(f"x/run.mcap: messages on {POINTS3D.topic} do not match") and fragment in message, \
        message
    infinite = json.loads(json.dumps(messages[0]))
    infinite["points"][_first_detected(infinite)][0] = float("inf")  # what JSON's 1e999 decodes to
    with pytest.raises(MvcapError, match="points holds an infinite number"):
        POINTS3D.batch([infinite], 4, "x/run.mcap")
