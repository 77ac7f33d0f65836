"""Tests of mvcap.sim.board_views, board_images, board_poses and boards: exact synthetic board images and data sets."""

from __future__ import annotations

import re
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

from mvcap.calibration.board import SAMPLE_BOARD, Board, BoardError, detect_corners, load_board
from mvcap.geometry.camera import Camera, Rig
from mvcap.sim.board_images import (
    _render_coverage,
    board_texture,
    matched_pixels_per_square,
    pixel_corner_rays,
    render_view,
)
from mvcap.sim.board_poses import sample_board_poses
from mvcap.sim.board_views import MAX_VIEW_ANGLE_DEG, true_corner_pixels, view_angle_deg, visible_corners
from mvcap.sim.boards import render_boards

WIDTH, HEIGHT = 640, 480
CHESSBOARD = Board(type="chessboard", inner_corners=(6, 4), square_length=0.04)


def _look_at(center: np.ndarray, target: np.ndarray) -> np.ndarray:
    """World->camera rotation of a camera at ``center`` looking at ``target`` with z up, (3, 3)."""
    forward = (target - center) / np.linalg.norm(target - center)
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    return np.stack([right, np.cross(forward, right), forward])


def _camera(
    name: str, center: np.ndarray, dist: tuple[float, ...] = (-0.2, 0.05, 0.001, -0.0005, 0.0)
) -> Camera:
    R = _look_at(np.asarray(center, float), np.zeros(3))
    K = [[600.0, 0.0, WIDTH / 2 - 0.7], [0.0, 601.0, HEIGHT / 2 + 0.4], [0.0, 0.0, 1.0]]
    return Camera(name, (WIDTH, HEIGHT), K, dist, R, -R @ np.asarray(center, float))


def _rig() -> Rig:
    """Three cameras 0.7 m from the origin, 60 deg apart in azimuth, 25 deg above the horizon."""
    cameras = []
    for index, azimuth in enumerate(np.radians([-150.0, -90.0, -30.0])):
        elevation = np.radians(25.0)
        direction = np.array(
            [np.cos(elevation) * np.cos(azimuth), np.cos(elevation) * np.sin(azimuth), np.sin(elevation)]
        )
        cameras.append(_camera(f"cam{index}", 0.7 * direction))
    return Rig(cameras)


def _facing_pose(
    camera: Camera,
    board: Board,
    distance: float,
    tilt_deg: float = 0.0,
    axis: tuple[float, float, float] = (0.0, 1.0, 0.0),
    offset=(0.0, 0.0),
) -> np.ndarray:
    """Board->world placing the board centre ``distance`` in front of ``camera``, tilted about ``axis``.

    The axis is in the camera frame; with no tilt the board is fronto-parallel and upright.
    """
    tilt = cv2.Rodrigues(np.radians(tilt_deg) * np.asarray(axis, float))[0]
    board_to_camera = np.eye(4)
    board_to_camera[:3, :3] = tilt
    center = np.array([offset[0], offset[1], distance])
    board_to_camera[:3, 3] = center - tilt @ np.array([board.size[0] / 2, board.size[1] / 2, 0.0])
    camera_to_world = np.eye(4)
    camera_to_world[:3, :3] = camera.R.T
    camera_to_world[:3, 3] = camera.center
    return camera_to_world @ board_to_camera


POSES = [  # (distance m, tilt deg, tilt axis in the camera frame, centre offset m)
    (0.5, 0.0, (0, 1, 0), (0.0, 0.0)),
    (0.55, 35.0, (0, 1, 0), (0.05, -0.02)),
    (0.6, 45.0, (1, 0, 0), (-0.06, 0.03)),
    (0.6, 40.0, (1, 1, 0), (0.08, 0.06)),
]


# --------------------------------------------------------------------------------------------------
# Geometry of the renderer


def test_pixel_corner_rays_invert_the_camera_model() -> None:
    camera = _camera("c", np.array([0.0, -0.8, 0.3]))
    rays = pixel_corner_rays(camera)
    assert rays.shape == (HEIGHT + 1, WIDTH + 1, 2) and not rays.flags.writeable
    rows, cols = np.mgrid[0 : HEIGHT + 1, 0 : WIDTH + 1] - 0.5
    back = camera.normalized_to_pixels(rays)
    np.testing.assert_allclose(back[..., 0], cols, atol=1e-6)
    np.testing.assert_allclose(back[..., 1], rows, atol=1e-6)
    assert pixel_corner_rays(camera.replace(name="other", t=np.ones(3))) is rays  # cached on intrinsics


def test_pixel_aligned_board_renders_exact_area_coverage() -> None:
    """A pinhole camera, a fronto-parallel chessboard whose squares are exactly 20 px on the pixel grid,
    no blur or noise. The pixel footprint is the pixel's box widened by the texture's tent filter of
    one sample spacing (1/4 px), which spills at most 1/32 of the contrast over a pixel boundary; away
    from edges every pixel is exactly ink or paper. Shifted by half a pixel, the pixels straddling a
    vertical edge are exactly their average (the footprint is symmetric)."""
    camera = Camera("pinhole", (WIDTH, HEIGHT), [[500.0, 0, 319.5], [0, 500.0, 239.5], [0, 0, 1]], [])
    pose = np.eye(4)
    pose[:3, 3] = [(99.5 - 319.5) / 500, (99.5 - 239.5) / 500, 1.0]  # grid origin on a pixel corner
    image = render_view(camera, CHESSBOARD, pose, np.random.default_rng(3), noise_sigma=0, blur_sigma=0)
    assert image is not None
    grid = image[100:200, 100:240].astype(int).reshape(5, 20, 7, 20)  # 5 x 7 squares of 20 px
    interior = grid[:, 1:-1, :, 1:-1]
    ink, paper = interior[0, :, 0].min(), interior[0, :, 1].max()
    black = (np.add.outer(np.arange(5), np.arange(7)) % 2 == 0)[:, None, :, None]
    np.testing.assert_array_equal(interior, np.where(black, ink, paper) + 0 * interior)
    spill = (paper - ink) / 32 + 0.5
    assert np.all(np.abs(grid - np.where(black, ink, paper)) <= spill)
    assert np.all(image[91:99, 100:240] == paper)  # the white margin (0.5 squares = 10 px)

    pose[0, 3] += 0.5 / 500  # half a pixel to the right
    shifted = render_view(camera, CHESSBOARD, pose, np.random.default_rng(3), noise_sigma=0, blur_sigma=0)
    assert shifted is not None
    edge_column = shifted[102:118, 120].astype(float)  # between square 0 (ink) and square 1 (paper)
    np.testing.assert_allclose(edge_column, (ink + paper) / 2, atol=1.0)
    np.testing.assert_array_equal(shifted[102:118, 122:139], paper)


def _polygon_area_and_centroid(polygon: np.ndarray) -> tuple[float, np.ndarray]:
    """Shoelace area and centroid of a closed polygon given as (M, 2) vertices."""
    x, y = polygon[:, 0], polygon[:, 1]
    x1, y1 = np.roll(x, -1), np.roll(y, -1)
    cross = x * y1 - x1 * y
    area = cross.sum() / 2
    return area, np.array([((x + x1) * cross).sum(), ((y + y1) * cross).sum()]) / (6 * area)


@pytest.mark.parametrize("pose", POSES)
@pytest.mark.parametrize("distorted", [False, True])
def test_rendered_ink_has_the_projected_area_and_centroid(pose: tuple, distorted: bool) -> None:
    """Renderer alone, independent of any corner detector: the ink (black squares) in the rendered
    pixels has the area and centroid of the black squares' outlines projected by Camera.project.

    Summing pixel integrals gives the exact area, so only the sampling error remains (2e-4). The
    centroid from pixel centres differs from the continuous one by at most 1/8 px^2 per pixel row or
    column an edge crosses (the integral of ``round(x) - x`` over a partly covered pixel), i.e. by at
    most perimeter / (8 area); a shift or scale error of 0.01 px would exceed it."""
    dist = (-0.2, 0.05, 0.001, -0.0005, 0.0) if distorted else ()
    camera = _camera("c", np.array([0.1, -0.8, 0.3]), dist=dist)
    distance, tilt, axis, offset = pose
    board_to_world = _facing_pose(camera, CHESSBOARD, distance, tilt, axis, offset)
    pixels_per_square = matched_pixels_per_square(camera, CHESSBOARD, board_to_world, 4)
    reflectance, coverage, (r0, _, c0, _) = _render_coverage(
        camera, board_texture(CHESSBOARD, pixels_per_square), board_to_world, 4
    )
    ink = (coverage - reflectance).astype(np.float64)
    rows, cols = np.mgrid[0 : ink.shape[0], 0 : ink.shape[1]]
    area = ink.sum()
    centroid = np.array([(ink * (cols + c0)).sum(), (ink * (rows + r0)).sum()]) / area

    edge = np.linspace(0.0, 1.0, 64, endpoint=False)
    square = np.concatenate(
        [
            np.column_stack([edge, 0 * edge]),
            np.column_stack([1 + 0 * edge, edge]),
            np.column_stack([1 - edge, 1 + 0 * edge]),
            np.column_stack([0 * edge, 1 - edge]),
        ]
    )
    areas, moments, perimeter = [], [], 0.0
    squares_x, squares_y = CHESSBOARD.grid_squares
    for row in range(squares_y):
        for col in range(squares_x):
            if (row + col) % 2 == 0:  # black squares (the top-left one is black)
                outline = np.column_stack(
                    [(square + [col, row]) * CHESSBOARD.square_length, np.zeros(len(square))]
                )
                world = outline @ board_to_world[:3, :3].T + board_to_world[:3, 3]
                polygon = camera.project(world)
                polygon_area, polygon_centroid = _polygon_area_and_centroid(polygon)
                perimeter += np.linalg.norm(np.diff(polygon, axis=0, append=polygon[:1]), axis=1).sum()
                areas.append(abs(polygon_area))
                moments.append(abs(polygon_area) * polygon_centroid)
    expected_area = sum(areas)
    expected_centroid = np.sum(moments, axis=0) / expected_area
    assert area == pytest.approx(expected_area, rel=2e-4)
    np.testing.assert_allclose(centroid, expected_centroid, atol=perimeter / (8 * expected_area))


def test_charuco_detection_matches_truth_at_noise_two() -> None:
    """Detector plus renderer at the default noise (2 grey levels, blur 0.8 px): the noise alone moves a
    corner by ~sigma / (gradient * sqrt(edge pixels)) ~ 2 / (70 * 6) < 0.01 px, so the errors are the
    detector's sub-pixel bias; the median must be far below the 0.2 px a broken geometry would give."""
    camera = _camera("c", np.array([-0.1, -0.8, 0.3]))
    errors = []
    for index, (distance, tilt, axis, offset) in enumerate(POSES):
        board_to_world = _facing_pose(camera, SAMPLE_BOARD, distance, tilt, axis, offset)
        image = render_view(camera, SAMPLE_BOARD, board_to_world, np.random.default_rng(index))
        assert image is not None
        ids, pixels = detect_corners(SAMPLE_BOARD, image)
        assert ids.size >= 0.9 * visible_corners(camera, SAMPLE_BOARD, board_to_world).sum()
        truth = true_corner_pixels(camera, SAMPLE_BOARD, board_to_world)
        errors.append(np.linalg.norm(pixels - truth[ids], axis=1))
    errors = np.concatenate(errors)
    assert np.median(errors) < 0.1
    assert np.quantile(errors, 0.95) < 0.3


def test_noise_and_blur_have_the_requested_size() -> None:
    camera = _camera("c", np.array([0.0, -0.8, 0.3]), dist=())
    far_away = _facing_pose(camera, SAMPLE_BOARD, 0.7)
    clean = render_view(camera, SAMPLE_BOARD, far_away, np.random.default_rng(5), noise_sigma=0)
    noisy = render_view(camera, SAMPLE_BOARD, far_away, np.random.default_rng(5), noise_sigma=3.0)
    assert clean is not None and noisy is not None
    difference = noisy.astype(float) - clean
    # Rounding both images adds uniform quantisation noise of variance 1/12 each.
    assert np.std(difference) == pytest.approx(np.sqrt(9 + 2 / 12), rel=0.03)
    assert abs(np.mean(difference)) < 0.05
    sharp = render_view(camera, SAMPLE_BOARD, far_away, np.random.default_rng(5), noise_sigma=0, blur_sigma=0)
    assert sharp is not None
    np.testing.assert_allclose(
        cv2.GaussianBlur(sharp.astype(np.float32), (0, 0), 0.8, borderType=cv2.BORDER_REFLECT),
        clean,
        atol=1.0,
    )
    assert sharp.min() > 0 and clean[:20, :20].min() > 20  # background is not black


def test_inverted_board_needs_inverting_before_detection() -> None:
    camera = _camera("c", np.array([0.0, -0.8, 0.3]))
    board_to_world = _facing_pose(camera, SAMPLE_BOARD, 0.6, 30.0)
    image = render_view(camera, SAMPLE_BOARD, board_to_world, np.random.default_rng(1), invert=True)
    assert image is not None
    ids, _ = detect_corners(SAMPLE_BOARD, image)
    assert ids.size == 0
    ids, pixels = detect_corners(SAMPLE_BOARD, 255 - image)
    assert ids.size == SAMPLE_BOARD.corner_count
    truth = true_corner_pixels(camera, SAMPLE_BOARD, board_to_world)
    assert np.median(np.linalg.norm(pixels - truth[ids], axis=1)) < 0.1


def test_mirrored_view_is_the_flipped_image() -> None:
    camera = _camera("c", np.array([0.0, -0.8, 0.3]))
    board_to_world = _facing_pose(camera, SAMPLE_BOARD, 0.6, 30.0, offset=(0.08, 0.0))
    plain = render_view(camera, SAMPLE_BOARD, board_to_world, np.random.default_rng(2), noise_sigma=0)
    mirrored = render_view(
        camera, SAMPLE_BOARD, board_to_world, np.random.default_rng(2), noise_sigma=0, mirror=True
    )
    assert plain is not None and mirrored is not None
    np.testing.assert_array_equal(mirrored, plain[:, ::-1])
    # Mirrored markers do not decode, so the calibration must flip such images back.
    assert detect_corners(SAMPLE_BOARD, mirrored)[0].size == 0
    ids, pixels = detect_corners(SAMPLE_BOARD, np.ascontiguousarray(mirrored[:, ::-1]))
    mirrored_truth = true_corner_pixels(camera, SAMPLE_BOARD, board_to_world, mirror=True)
    unflipped = np.column_stack([WIDTH - 1 - mirrored_truth[ids, 0], mirrored_truth[ids, 1]])
    assert ids.size > 0 and np.median(np.linalg.norm(pixels - unflipped, axis=1)) < 0.1


def test_invisible_views_give_none() -> None:
    camera = _camera("c", np.array([0.0, -0.8, 0.3]))
    rng = np.random.default_rng(0)
    facing = _facing_pose(camera, SAMPLE_BOARD, 0.6)
    # An angle from arccos of a cosine near 1 is only known to sqrt(2 eps) = 2.1e-8 rad (1.2e-6 deg): 1e-5 deg.
    assert view_angle_deg(camera, SAMPLE_BOARD, facing) == pytest.approx(0.0, abs=1e-5)
    back = _facing_pose(camera, SAMPLE_BOARD, 0.6, 180.0)
    assert view_angle_deg(camera, SAMPLE_BOARD, back) == pytest.approx(180.0, abs=1e-5)
    assert render_view(camera, SAMPLE_BOARD, back, rng) is None
    grazing = _facing_pose(camera, SAMPLE_BOARD, 0.6, MAX_VIEW_ANGLE_DEG + 5)
    assert render_view(camera, SAMPLE_BOARD, grazing, rng) is None
    behind = facing.copy()
    behind[:3, 3] = camera.center - (facing[:3, 3] - camera.center)
    assert render_view(camera, SAMPLE_BOARD, behind, rng) is None
    half_out = _facing_pose(camera, CHESSBOARD, 0.6, offset=(0.25, 0.0))
    assert 0 < visible_corners(camera, CHESSBOARD, half_out).mean() < 1
    assert render_view(camera, CHESSBOARD, half_out, rng) is None  # a chessboard needs every corner
    assert render_view(camera, CHESSBOARD, half_out, rng, min_visible_fraction=0.2) is not None


def test_render_view_rejects_bad_options() -> None:
    camera = _camera("c", np.array([0.0, -0.8, 0.3]))
    pose = _facing_pose(camera, SAMPLE_BOARD, 0.6)
    rng = np.random.default_rng(0)
    with pytest.raises(BoardError, match="noise_sigma must be a number >= 0"):
        render_view(camera, SAMPLE_BOARD, pose, rng, noise_sigma=-1.0)
    with pytest.raises(BoardError, match="supersample must be an integer"):
        render_view(camera, SAMPLE_BOARD, pose, rng, supersample=0)
    with pytest.raises(BoardError, match="4x4"):
        render_view(camera, SAMPLE_BOARD, np.eye(3), rng)
    with pytest.raises(BoardError, match="not a rotation"):
        render_view(camera, SAMPLE_BOARD, np.diag([1.0, 1.0, -1.0, 1.0]), rng)


def test_render_view_is_deterministic() -> None:
    camera = _camera("c", np.array([0.0, -0.8, 0.3]))
    pose = _facing_pose(camera, SAMPLE_BOARD, 0.6, 20.0)
    texture = board_texture(SAMPLE_BOARD)
    first = render_view(camera, SAMPLE_BOARD, pose, np.random.default_rng(9), texture=texture)
    second = render_view(camera, SAMPLE_BOARD, pose, np.random.default_rng(9))
    other = render_view(camera, SAMPLE_BOARD, pose, np.random.default_rng(10))
    assert first is not None and second is not None and other is not None
    assert first.tobytes() == second.tobytes()
    assert first.tobytes() != other.tobytes()


# --------------------------------------------------------------------------------------------------
# Poses and data sets


def test_sample_board_poses_cover_every_camera_and_pair() -> None:
    rig = _rig()
    poses = sample_board_poses(rig, SAMPLE_BOARD, 12, np.random.default_rng(4))
    assert poses.shape == (12, 4, 4)
    rotations = poses[:, :3, :3]
    np.testing.assert_allclose(
        rotations @ rotations.transpose(0, 2, 1), np.broadcast_to(np.eye(3), (12, 3, 3)), atol=1e-9
    )
    np.testing.assert_allclose(np.linalg.det(rotations), 1.0)
    np.testing.assert_array_equal(poses[:, 3], np.broadcast_to([0.0, 0.0, 0.0, 1.0], (12, 4)))
    seen = np.array(
        [
            [visible_corners(camera, SAMPLE_BOARD, pose).mean() >= 0.5 for pose in poses]
            for camera in rig.cameras
        ]
    )
    assert np.all(seen.sum(axis=1) >= 5)
    shared = seen.astype(int) @ seen.T.astype(int)
    assert np.all(shared >= 1)  # every pair of these cameras (at most 120 deg apart) shares views
    angles = [
        view_angle_deg(camera, SAMPLE_BOARD, pose)
        for camera, row in zip(rig.cameras, seen, strict=True)
        for pose, sees in zip(poses, row, strict=True)
        if sees
    ]
    assert max(angles) <= MAX_VIEW_ANGLE_DEG and np.ptp(angles) > 25  # varied tilts
    again = sample_board_poses(rig, SAMPLE_BOARD, 12, np.random.default_rng(4))
    np.testing.assert_array_equal(poses, again)


def test_sample_board_poses_rejects_bad_counts() -> None:
    with pytest.raises(BoardError, match="n_poses must be a positive integer"):
        sample_board_poses(_rig(), SAMPLE_BOARD, 0, np.random.default_rng(0))


def test_render_boards_layout_truth_and_determinism(tmp_path: Path) -> None:
    rig = _rig()
    first = render_boards(tmp_path / "a", rig, SAMPLE_BOARD, n_poses=4, seed=7, rig_source="rig.yaml")
    second = render_boards(tmp_path / "b", rig, SAMPLE_BOARD, n_poses=4, seed=7, rig_source="rig.yaml")

    files_a = sorted(p.relative_to(tmp_path / "a") for p in (tmp_path / "a").rglob("*") if p.is_file())
    files_b = sorted(p.relative_to(tmp_path / "b") for p in (tmp_path / "b").rglob("*") if p.is_file())
    assert files_a == files_b
    for relative in files_a:
        assert (tmp_path / "a" / relative).read_bytes() == (tmp_path / "b" / relative).read_bytes()

    out = tmp_path / "a"
    assert load_board(out / "board.yaml") == SAMPLE_BOARD
    truth = yaml.safe_load((out / "truth.yaml").read_text())
    assert truth["rig"] == "rig.yaml" and truth["seed"] == 7 and truth["board"] == "board.yaml"
    assert truth["render"]["noise_sigma"] == 2.0 and truth["render"]["image_format"] == "jpg"
    assert [pose["index"] for pose in truth["poses"]] == [0, 1, 2, 3]
    stems: dict[str, set[int]] = {}
    for name in rig.names:
        names = sorted(p.name for p in (out / name).iterdir())
        assert all(re.fullmatch(r"\d{6}\.jpg", n) for n in names)
        stems[name] = {int(n[:6]) for n in names}
        assert stems[name] == set(first.views[name])
        assert all(0 <= index < 4 for index in stems[name])
    for pose in truth["poses"]:
        assert np.asarray(pose["board_to_world"]).shape == (4, 4)
        assert set(pose["cameras"]) == {name for name in rig.names if pose["index"] in stems[name]}
    assert any(len(pose["cameras"]) >= 2 for pose in truth["poses"])  # shared instants
    # Measured, not assumed: detection noise at 2 grey levels is a few hundredths of a pixel.
    assert 0.005 < truth["corner_noise_rms_px"] < 0.3
    assert truth["corner_noise_rms_px"] == pytest.approx(first.corner_noise_rms_px, abs=1e-4)
    assert first.corner_count == sum(c["corners"] for c in truth["corner_detection"]["per_camera"].values())
    assert sum(first.detected_views.values()) >= 0.8 * sum(len(v) for v in first.views.values())
    assert first.bytes_written == sum((out / r).stat().st_size for r in files_a)
    assert second.corner_noise_rms_px == first.corner_noise_rms_px
    assert f"{sum(len(v) for v in first.views.values())} views of 4 poses" in str(first)


def test_render_boards_truth_poses_reproduce_the_images(tmp_path: Path) -> None:
    """The truth pose of a view, re-rendered noise-free, lines up with the written image's corners."""
    rig = _rig()
    summary = render_boards(tmp_path, rig, SAMPLE_BOARD, n_poses=2, seed=1, image_format="png")
    truth = yaml.safe_load((tmp_path / "truth.yaml").read_text())
    name, index = next((n, v[0]) for n, v in summary.views.items() if v)
    image = cv2.imread(str(tmp_path / name / f"{index:06d}.png"), cv2.IMREAD_GRAYSCALE)
    ids, pixels = detect_corners(SAMPLE_BOARD, image)
    board_to_world = np.asarray(truth["poses"][index]["board_to_world"])
    expected = true_corner_pixels(rig[name], SAMPLE_BOARD, board_to_world)
    assert ids.size > 0 and np.median(np.linalg.norm(pixels - expected[ids], axis=1)) < 0.1


def test_render_boards_refuses_a_used_folder_and_overwrites_on_request(tmp_path: Path) -> None:
    rig = _rig().subset(["cam0", "cam1"])
    (tmp_path / "mvcap.log").write_text("a run log is not a previous rendering")
    render_boards(tmp_path, rig, SAMPLE_BOARD, n_poses=2, seed=0)
    stray = tmp_path / "cam0" / "000099.jpg"
    stray.write_bytes(b"old frame")
    notes = tmp_path / "notes.txt"
    notes.write_text("keep me")
    with pytest.raises(BoardError, match="folder is not empty"):
        render_boards(tmp_path, rig, SAMPLE_BOARD, n_poses=2, seed=0)
    render_boards(tmp_path, rig, SAMPLE_BOARD, n_poses=2, seed=1, overwrite=True)
    assert not stray.exists() and notes.read_text() == "keep me"
    assert yaml.safe_load((tmp_path / "truth.yaml").read_text())["seed"] == 1


@pytest.mark.parametrize(
    ("options", "expected"),
    [
        ({"image_format": "bmp"}, "image_format must be one of jpg, png"),
        ({"quality": 0}, "quality must be an integer from 1 to 100"),
        ({"seed": -1}, "seed must be a non-negative integer"),
        ({"blur_sigma": float("nan")}, "blur_sigma must be a number >= 0"),
    ],
)
def test_render_boards_rejects_bad_options(tmp_path: Path, options: dict, expected: str) -> None:
    with pytest.raises(BoardError, match=expected):
        render_boards(tmp_path / "out", _rig(), SAMPLE_BOARD, n_poses=1, **options)
    assert not (tmp_path / "out").exists()
