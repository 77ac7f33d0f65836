"""Tests of mvcap.calibration.bundle: camera graph, initialisation and bundle adjustment of a multi-camera rig.

Synthetic views project the board corners of sampled board poses into the sample rig
(calib/sample_rig_truth.yaml) and add isotropic Gaussian noise with an RMS 2D error of
``NOISE_RMS_PX`` (``NOISE_RMS_PX / sqrt(2)`` per axis). For a least-squares fit with N residual
components and P free parameters the expected RMS of the 2D residuals is
``NOISE_RMS_PX * sqrt(1 - P / N)``, which the tests check within 10 %.
"""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from mvcap.calibration.board import SAMPLE_BOARD, Board, detect_corners, load_board
from mvcap.calibration.bundle import ExtrinsicResult, calibrate_extrinsics, loss_weights
from mvcap.calibration.graph import BoardObservation, BundleError, CalibrationGraphError, camera_graph
from mvcap.formats.rig_io import load_rig
from mvcap.geometry.camera import Camera, Rig
from mvcap.sim.board_poses import sample_board_poses
from mvcap.sim.board_views import true_corner_pixels, visible_corners

ROOT = Path(__file__).resolve().parents[1]
TRUE_RIG = load_rig(ROOT / "calib" / "sample_rig_truth.yaml")
NOISE_RMS_PX = 0.05
N_POSES = 30
N_GROSS = 6
CHESSBOARD = Board(type="chessboard", inner_corners=(6, 4), square_length=0.035)


def _views(
    rig: Rig,
    board: Board,
    poses: np.ndarray,
    rng: np.random.Generator,
    *,
    n_gross: int = 0,
    full_only: bool = False,
) -> list[BoardObservation]:
    """Noisy corner detections of every pose in every camera that sees at least 6 corners."""
    observations = []
    for frame, pose in enumerate(poses):
        for camera in rig.cameras:
            visible = visible_corners(camera, board, pose)
            if visible.sum() < 6 or (full_only and not visible.all()):
                continue
            ids = np.flatnonzero(visible)
            pixels = true_corner_pixels(camera, board, pose)[ids]
            pixels = pixels + rng.normal(0.0, NOISE_RMS_PX / math.sqrt(2), pixels.shape)
            observations.append(BoardObservation(camera.name, frame, ids, pixels))
    for index in rng.choice(len(observations), size=n_gross, replace=False):
        view = observations[index]
        pixels = view.pixels.copy()
        pixels[rng.integers(len(pixels))] += rng.uniform(5.0, 20.0, 2) * rng.choice([-1.0, 1.0], 2)
        observations[index] = BoardObservation(view.camera, view.frame, view.ids, pixels)
    return observations


def _relative_poses(rig: Rig, reference: str) -> dict[str, np.ndarray]:
    """``T_camera<-reference`` (4, 4) of every camera."""

    def pose(camera: Camera) -> np.ndarray:
        out = np.eye(4)
        out[:3, :3], out[:3, 3] = camera.R, camera.t
        return out

    inverse = np.linalg.inv(pose(rig[reference]))
    return {name: pose(camera) @ inverse for name, camera in rig.items()}


def _pose_errors(estimated: Rig, truth: Rig) -> tuple[np.ndarray, np.ndarray]:
    """Centre errors (mm) and rotation errors (deg) of every camera, relative to the first camera."""
    reference = truth.names[0]
    true_poses, estimated_poses = _relative_poses(truth, reference), _relative_poses(estimated, reference)
    centres, angles = [], []
    for name in truth.names:
        a, b = true_poses[name], estimated_poses[name]
        centres.append(1000 * np.linalg.norm(a[:3, :3].T @ a[:3, 3] - b[:3, :3].T @ b[:3, 3]))
        cosine = (np.trace(a[:3, :3].T @ b[:3, :3]) - 1) / 2
        angles.append(math.degrees(math.acos(min(1.0, max(-1.0, cosine)))))
    return np.array(centres), np.array(angles)


def _expected_rms(result: ExtrinsicResult, n_free_intrinsics: int = 0) -> float:
    n_corners = sum(r.size for r in result.residuals.values())
    n_parameters = 6 * (len(result.rig) - 1) + 6 * len(result.board_poses) + n_free_intrinsics
    return NOISE_RMS_PX * math.sqrt(1 - n_parameters / (2 * n_corners))


def _rms(result: ExtrinsicResult) -> float:
    return float(np.sqrt(np.mean(np.concatenate(list(result.residuals.values())) ** 2)))


@pytest.fixture(scope="module")
def poses() -> np.ndarray:
    return sample_board_poses(TRUE_RIG, SAMPLE_BOARD, N_POSES, np.random.default_rng(7))


@pytest.fixture(scope="module")
def observations(poses: np.ndarray) -> list[BoardObservation]:
    return _views(TRUE_RIG, SAMPLE_BOARD, poses, np.random.default_rng(8), n_gross=N_GROSS)


@pytest.fixture(scope="module")
def result(observations: list[BoardObservation]) -> ExtrinsicResult:
    return calibrate_extrinsics(SAMPLE_BOARD, observations, TRUE_RIG)


# --------------------------------------------------------------------------------------------------
# Accuracy


def test_true_intrinsics_recover_the_rig(result: ExtrinsicResult) -> None:
    centres, angles = _pose_errors(result.rig, TRUE_RIG)
    assert centres.max() < 1.0, centres
    assert angles.max() < 0.05, angles
    assert result.rig.names == TRUE_RIG.names
    # The first camera is the world frame.
    assert np.array_equal(result.rig["cam0"].R, np.eye(3)) and np.array_equal(result.rig["cam0"].t, np.zeros(3))
    rms = _rms(result)
    assert abs(rms / _expected_rms(result) - 1) < 0.10, (rms, _expected_rms(result))
    assert result.cost_final < result.cost_initial
    assert result.iterations > 0


def test_gross_outliers_are_flagged_and_excluded(result: ExtrinsicResult) -> None:
    assert sum(result.n_outliers.values()) == N_GROSS
    # Inliers are Rayleigh-distributed with sigma = NOISE_RMS_PX / sqrt(2): beyond 8 sigma has odds e^-32.
    largest = max(r.max() for r in result.residuals.values())
    assert largest < 8 * NOISE_RMS_PX / math.sqrt(2)
    for name, camera in result.rig.items():
        assert camera.rms_px == pytest.approx(float(np.sqrt(np.mean(result.residuals[name] ** 2))))


def test_board_poses_are_recovered(result: ExtrinsicResult, poses: np.ndarray) -> None:
    # Truth in the world of the first camera.
    cam0 = np.eye(4)
    cam0[:3, :3], cam0[:3, 3] = TRUE_RIG["cam0"].R, TRUE_RIG["cam0"].t
    corners = np.c_[SAMPLE_BOARD.object_points(), np.ones(SAMPLE_BOARD.corner_count)]
    for frame, estimated in result.board_poses.items():
        true_corners = (cam0 @ poses[frame] @ corners.T).T[:, :3]
        estimated_corners = (estimated @ corners.T).T[:, :3]
        assert np.abs(estimated_corners - true_corners).max() < 1e-3


def test_pair_residuals_cover_the_shared_frames(result: ExtrinsicResult) -> None:
    assert set(result.pair_residuals) == set(result.graph.shared_frames)
    for (a, b), errors in result.pair_residuals.items():
        assert errors.size >= 2 * 6 * result.graph.shared_frames[(a, b)] - N_GROSS
        assert float(np.sqrt(np.mean(errors**2))) < 1.2 * NOISE_RMS_PX


def test_refined_intrinsics_recover_focal_length(observations: list[BoardObservation]) -> None:
    perturbed = {}
    for name, camera in TRUE_RIG.items():
        K = camera.K.copy()
        K[0, 0] *= 1.01
        K[1, 1] *= 1.01
        K[:2, 2] += 3.0
        perturbed[name] = camera.replace(K=K)
    fixed = calibrate_extrinsics(SAMPLE_BOARD, observations, perturbed)
    refined = calibrate_extrinsics(SAMPLE_BOARD, observations, perturbed, refine_intrinsics=True)
    for name, camera in TRUE_RIG.items():
        K = refined.rig[name].K
        assert abs(K[0, 0] / camera.K[0, 0] - 1) < 0.002
        assert abs(K[1, 1] / camera.K[1, 1] - 1) < 0.002
    centres, angles = _pose_errors(refined.rig, TRUE_RIG)
    assert centres.max() < 1.0 and angles.max() < 0.05, (centres, angles)
    # fx fy cx cy k1 k2 p1 p2 k3 of every camera are free (the sample rig has k3 != 0).
    expected = _expected_rms(refined, n_free_intrinsics=9 * len(TRUE_RIG))
    assert abs(_rms(refined) / expected - 1) < 0.10
    # With the wrong intrinsics held fixed the rig is visibly off: the refinement is what fixes it.
    assert _pose_errors(fixed.rig, TRUE_RIG)[0].max() > 3.0
    assert _rms(fixed) > 2 * expected


def test_sample_board_images_meet_the_acceptance() -> None:
    """calib/boards: detection, per-camera cv2.calibrateCamera, then the joint adjustment."""
    boards = ROOT / "calib" / "boards"
    board = load_board(boards / "board.yaml")
    noise_rms_px = 0.0525  # truth.yaml: corner_noise_rms_px, detection minus true corner
    observations = []
    for name in TRUE_RIG.names:
        for path in sorted((boards / name).glob("*.jpg")):
            ids, pixels = detect_corners(board, cv2.imread(str(path), cv2.IMREAD_GRAYSCALE))
            if ids.size:
                observations.append(BoardObservation(name, int(path.stem), ids, pixels))
    intrinsics = {}
    for name in TRUE_RIG.names:
        views = [o for o in observations if o.camera == name and o.ids.size >= 6]
        object_points = [board.object_points()[o.ids].astype(np.float32) for o in views]
        image_points = [o.pixels.astype(np.float32) for o in views]
        _, K, dist, _, _ = cv2.calibrateCamera(object_points, image_points, TRUE_RIG[name].image_size, None, None)
        intrinsics[name] = Camera(name, TRUE_RIG[name].image_size, K, dist.ravel()[:5])
    result = calibrate_extrinsics(board, observations, intrinsics, refine_intrinsics=True)
    centres, angles = _pose_errors(result.rig, TRUE_RIG)
    assert centres.max() < 1.0 and angles.max() < 0.05, (centres, angles)
    for name, camera in TRUE_RIG.items():
        K = result.rig[name].K
        assert abs(K[0, 0] / camera.K[0, 0] - 1) < 0.002 and abs(K[1, 1] / camera.K[1, 1] - 1) < 0.002
    n_corners = sum(r.size for r in result.residuals.values())
    n_parameters = 6 * 3 + 6 * len(result.board_poses) + 9 * 4
    expected = noise_rms_px * math.sqrt(1 - n_parameters / (2 * n_corners))
    assert abs(_rms(result) / expected - 1) < 0.10, (_rms(result), expected)
    # Views too small for a pose are reported, not silently used.
    assert all(isinstance(reason, str) for reason in result.rejected_views.values())


def test_chessboard_half_turn_ambiguity_is_resolved() -> None:
    rng = np.random.default_rng(3)
    poses = sample_board_poses(TRUE_RIG, CHESSBOARD, 24, rng, min_visible_fraction=1.0)
    observations = _views(TRUE_RIG, CHESSBOARD, poses, rng, full_only=True)
    n = CHESSBOARD.corner_count
    # As cv2.findChessboardCornersSB may report them: ids 0..N-1 but, in some views, in reverse order.
    turned = [
        BoardObservation(o.camera, o.frame, np.arange(n), o.pixels[::-1]) if rng.random() < 0.4 else o
        for o in observations
    ]
    assert any(t is not o for t, o in zip(turned, observations, strict=True))
    result = calibrate_extrinsics(CHESSBOARD, turned, TRUE_RIG)
    centres, angles = _pose_errors(result.rig, TRUE_RIG)
    assert centres.max() < 1.0 and angles.max() < 0.05, (centres, angles)
    assert abs(_rms(result) / _expected_rms(result) - 1) < 0.10
    assert sum(result.n_outliers.values()) == 0


# --------------------------------------------------------------------------------------------------
# World frame and determinism


def test_board_origin_makes_that_board_the_world(result: ExtrinsicResult, observations: list) -> None:
    frame = min(result.board_poses, key=lambda f: -sum(o.frame == f for o in observations))
    on_board = calibrate_extrinsics(SAMPLE_BOARD, observations, TRUE_RIG, origin=f"board:{frame}")
    # x along the board's x, z out of the printed face: the board's own y and z axes are reversed.
    np.testing.assert_allclose(on_board.board_poses[frame], np.diag([1.0, -1.0, -1.0, 1.0]), atol=1e-12)
    for camera in on_board.rig.cameras:
        if any(o.camera == camera.name and o.frame == frame for o in observations):
            assert camera.center[2] > 0.1  # in front of the printed face
    # The same rig, only in another frame.
    before, after = _relative_poses(result.rig, "cam0"), _relative_poses(on_board.rig, "cam0")
    for name in TRUE_RIG.names:
        np.testing.assert_allclose(after[name], before[name], atol=1e-9)


def test_same_input_gives_identical_bits(result: ExtrinsicResult, observations: list) -> None:
    shuffled = [observations[i] for i in np.random.default_rng(0).permutation(len(observations))]
    again = calibrate_extrinsics(SAMPLE_BOARD, shuffled, TRUE_RIG)
    assert again.rig == result.rig  # exact equality of K, dist, R, t
    assert again.iterations == result.iterations and again.cost_final == result.cost_final
    for frame, pose in result.board_poses.items():
        assert np.array_equal(again.board_poses[frame], pose)
    for name, errors in result.residuals.items():
        assert np.array_equal(again.residuals[name], errors)


# --------------------------------------------------------------------------------------------------
# Camera graph


def _shared_views(pairs: dict[tuple[str, str], int]) -> list[BoardObservation]:
    """Hand-made views (geometry irrelevant): each pair sees ``n`` frames of its own together."""
    observations = []
    frame = 0
    for (a, b), count in pairs.items():
        for _ in range(count):
            for camera in (a, b):
                observations.append(BoardObservation(camera, frame, np.arange(8), np.zeros((8, 2))))
            frame += 1
    return observations


def test_graph_tree_uses_the_strongest_edges() -> None:
    views = _shared_views({("a", "b"): 5, ("b", "c"): 3, ("a", "c"): 1, ("c", "d"): 2, ("b", "d"): 1})
    graph = camera_graph(views, ["a", "b", "c", "d"])
    assert graph.shared_frames == {("a", "b"): 5, ("b", "c"): 3, ("a", "c"): 1, ("c", "d"): 2, ("b", "d"): 1}
    # b has most shared views (9): it is the root; then the heaviest edge out of the tree each time.
    assert graph.tree == [("b", "a"), ("b", "c"), ("c", "d")]
    assert graph.components == [["a", "b", "c", "d"]]
    assert graph.views == {"a": 6, "b": 9, "c": 6, "d": 3}
    text = graph.describe()
    assert "a <- b (5 shared views)" in text and "d <- c (2 shared views)" in text
    graph.check()


def test_graph_ignores_views_with_too_few_corners() -> None:
    views = _shared_views({("a", "b"): 2})
    few = [BoardObservation(o.camera, o.frame, o.ids[:5], o.pixels[:5]) if o.camera == "b" else o for o in views]
    graph = camera_graph(few, ["a", "b"], min_corners=6)
    assert graph.shared_frames == {} and graph.components == [["a"], ["b"]]


def test_isolated_camera_is_named_with_the_fix(observations: list[BoardObservation]) -> None:
    moved = [
        BoardObservation(o.camera, o.frame + 1000, o.ids, o.pixels) if o.camera == "cam3" else o for o in observations
    ]
    with pytest.raises(CalibrationGraphError, match=r"camera cam3 shares no board view") as error:
        calibrate_extrinsics(SAMPLE_BOARD, moved, TRUE_RIG)
    message = str(error.value)
    assert "record frames where cam3 and a neighbour both see the board" in message and "\n" not in message


def test_camera_without_views_is_named() -> None:
    views = _shared_views({("cam0", "cam1"): 3})
    intrinsics = {name: TRUE_RIG[name] for name in ("cam0", "cam1", "cam2")}
    graph = camera_graph(views, list(intrinsics))
    with pytest.raises(CalibrationGraphError, match=r"camera cam2 .*sees the board in no frame"):
        graph.check()


def test_disconnected_groups_are_listed(observations: list[BoardObservation]) -> None:
    split = [
        BoardObservation(o.camera, o.frame + 1000, o.ids, o.pixels) if o.camera in ("cam2", "cam3") else o
        for o in observations
    ]
    with pytest.raises(CalibrationGraphError, match=r"2 groups .*\[cam0, cam1\] \| \[cam2, cam3\]"):
        calibrate_extrinsics(SAMPLE_BOARD, split, TRUE_RIG)


def test_degenerate_views_are_rejected_and_reported(observations: list[BoardObservation]) -> None:
    columns, _ = SAMPLE_BOARD.grid_squares
    column = np.arange(0, SAMPLE_BOARD.corner_count, columns - 1)  # first corner column: 6 collinear corners
    view = next(o for o in observations if np.isin(column, o.ids).all())
    extra = [
        BoardObservation(view.camera, 5000, view.ids[:4], view.pixels[:4]),
        BoardObservation(view.camera, 5001, column, view.pixels[np.isin(view.ids, column)]),
    ]
    result = calibrate_extrinsics(SAMPLE_BOARD, observations + extra, TRUE_RIG)
    assert result.rejected_views == {
        (view.camera, 5000): "4 corners (fewer than 6)",
        (view.camera, 5001): "corners (nearly) on one line",
    }
    assert 5000 not in result.board_poses and 5001 not in result.board_poses


# --------------------------------------------------------------------------------------------------
# Input checks


def test_bad_observations_and_options_raise_one_line_errors(observations: list[BoardObservation]) -> None:
    with pytest.raises(BundleError, match="pixels must have shape"):
        BoardObservation("cam0", 0, np.arange(3), np.zeros((4, 2)))
    with pytest.raises(BundleError, match="unique"):
        BoardObservation("cam0", 0, np.array([1, 1]), np.zeros((2, 2)))
    with pytest.raises(BundleError, match="NaN"):
        BoardObservation("cam0", 0, np.arange(2), np.full((2, 2), np.nan))
    extra = observations[0]
    with pytest.raises(BundleError, match="two board observations of camera"):
        calibrate_extrinsics(SAMPLE_BOARD, [*observations, extra], TRUE_RIG)
    with pytest.raises(BundleError, match="camera 'camX', which has no intrinsics"):
        calibrate_extrinsics(SAMPLE_BOARD, [BoardObservation("camX", 0, extra.ids, extra.pixels)], TRUE_RIG)
    too_far = BoardObservation(extra.camera, 999, np.array([0, 99]), np.zeros((2, 2)))
    with pytest.raises(BundleError, match="corner id 99 out of range"):
        calibrate_extrinsics(SAMPLE_BOARD, [*observations, too_far], TRUE_RIG)
    with pytest.raises(BundleError, match="origin must be"):
        calibrate_extrinsics(SAMPLE_BOARD, observations, TRUE_RIG, origin="board:x")
    with pytest.raises(BundleError, match="no accepted view of board frame 777"):
        calibrate_extrinsics(SAMPLE_BOARD, observations, TRUE_RIG, origin="board:777")
    with pytest.raises(BundleError, match="loss must be one of"):
        calibrate_extrinsics(SAMPLE_BOARD, observations, TRUE_RIG, loss="l2")
    with pytest.raises(BundleError, match="f_scale_px"):
        calibrate_extrinsics(SAMPLE_BOARD, observations, TRUE_RIG, f_scale_px=0.0)


def test_loss_weights_follow_the_scipy_losses() -> None:
    errors = np.array([0.0, 1.0, math.sqrt(3.0), 10.0])
    np.testing.assert_allclose(loss_weights(errors, "soft_l1", 1.0), 1 / np.sqrt(1 + errors**2))
    np.testing.assert_allclose(loss_weights(errors, "cauchy", 2.0), 1 / (1 + (errors / 2) ** 2))
    np.testing.assert_allclose(loss_weights(errors, "huber", 1.0), [1.0, 1.0, 1 / math.sqrt(3.0), 0.1])
    np.testing.assert_allclose(loss_weights(errors, "linear", 1.0), 1.0)
    # soft_l1 weights a residual of sqrt(3) f_scale by exactly one half: the outlier boundary.
    assert loss_weights(np.array([math.sqrt(3.0)]), "soft_l1", 1.0)[0] == pytest.approx(0.5)
