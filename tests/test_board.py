"""Tests of mvcap.calibration.board: the board.yaml definition, validation, object points and detection."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

from mvcap.calibration.board import (
    SAMPLE_BOARD,
    Board,
    BoardError,
    board_from_dict,
    detect_corners,
    load_board,
    save_board,
)
from mvcap.errors import MvcapError

CHARUCO = {
    "type": "charuco",
    "squares": [4, 5],
    "square_length": 0.054,
    "marker_length": 0.0405,
    "dictionary": "DICT_4X4_1000",
    "legacy_pattern": False,
}
CHESSBOARD = {"type": "chessboard", "inner_corners": [9, 6], "square_length": 0.025}


@pytest.mark.parametrize("document", [CHARUCO, CHESSBOARD, {**CHARUCO, "legacy_pattern": True}])
def test_yaml_round_trip(tmp_path: Path, document: dict) -> None:
    board = board_from_dict(document, "test")
    path = tmp_path / "board.yaml"
    save_board(board, path)
    assert load_board(path) == board
    assert yaml.safe_load(path.read_text()) == document
    assert [p.name for p in tmp_path.iterdir()] == ["board.yaml"]  # no temporary left behind


def test_charuco_without_legacy_key_defaults_to_false() -> None:
    document = {key: value for key, value in CHARUCO.items() if key != "legacy_pattern"}
    assert board_from_dict(document).legacy_pattern is False


@pytest.mark.parametrize(
    ("changes", "expected"),
    [
        ({"type": "circles"}, "type must be one of charuco, chessboard"),
        ({"type": None}, "type must be one of"),
        ({"square_length": 0.0}, "square_length must be a positive number of metres"),
        ({"square_length": -0.05}, "square_length must be a positive number of metres"),
        ({"square_length": "5cm"}, "square_length must be a number of metres"),
        ({"square_length": True}, "square_length must be a number of metres"),
        ({"square_length": 54}, "square_length 54 is over 1 m: board lengths are in metres"),
        ({"marker_length": 0.0}, "marker_length must be a positive number of metres"),
        ({"marker_length": 0.054}, "marker_length (0.054 m) must be smaller than square_length"),
        ({"marker_length": 0.06}, "marker_length (0.06 m) must be smaller than square_length"),
        ({"squares": [1, 5]}, "squares must be at least 2 along x and y"),
        ({"squares": [4]}, "squares must be two integers"),
        ({"squares": [4.0, 5]}, "squares must be two integers"),
        ({"squares": [True, 5]}, "squares must be two integers"),
        ({"squares": "4x5"}, "squares must be two integers"),
        ({"dictionary": "DICT_4x4_50"}, "dictionary 'DICT_4x4_50' is not a cv2.aruco predefined dictionary"),
        ({"dictionary": "ARUCO"}, "not a cv2.aruco predefined dictionary"),
        ({"dictionary": 7}, "dictionary 7 is not a cv2.aruco predefined dictionary"),
        (
            {"squares": [11, 11], "dictionary": "DICT_4X4_50"},
            "dictionary DICT_4X4_50 has 50 markers but a 11x11 board needs 60",
        ),
        ({"legacy_pattern": "yes"}, "legacy_pattern must be true or false"),
        ({"colour": "red"}, "unknown key 'colour' for a charuco board"),
        ({"inner_corners": [9, 6]}, "unknown key 'inner_corners' for a charuco board"),
    ],
)
def test_charuco_validation(changes: dict, expected: str) -> None:
    with pytest.raises(BoardError) as info:
        board_from_dict({**CHARUCO, **changes}, "boards/board.yaml")
    message = str(info.value)
    assert message.startswith("boards/board.yaml: ")
    assert expected in message
    assert "\n" not in message


@pytest.mark.parametrize(
    ("changes", "expected"),
    [
        ({"inner_corners": [1, 6]}, "inner_corners must be at least 2 along x and y"),
        ({"inner_corners": [9, 6, 1]}, "inner_corners must be two integers"),
        ({"inner_corners": None}, "a chessboard board needs inner_corners"),
        ({"marker_length": 0.01}, "unknown key 'marker_length' for a chessboard board"),
        ({"square_length": 25}, "square_length 25 is over 1 m"),
    ],
)
def test_chessboard_validation(changes: dict, expected: str) -> None:
    with pytest.raises(BoardError) as info:
        board_from_dict({**CHESSBOARD, **changes}, "b.yaml")
    assert expected in str(info.value)
    assert "\n" not in str(info.value)


@pytest.mark.parametrize(
    ("document", "expected"),
    [
        ({key: v for key, v in CHARUCO.items() if key != "marker_length"}, "needs key 'marker_length'"),
        (
            {"type": "charuco", "square_length": 0.05},
            "needs keys 'squares', 'marker_length', 'dictionary'",
        ),
        ({"type": "chessboard", "square_length": 0.05}, "needs key 'inner_corners'"),
        ({"squares": [4, 5]}, "missing key 'type'"),
        ([1, 2], "expected a mapping"),
        (None, "expected a mapping"),
    ],
)
def test_missing_keys_and_wrong_document(document: object, expected: str) -> None:
    with pytest.raises(BoardError, match=expected):
        board_from_dict(document, "src")


def test_mm_hint_gives_the_metre_value() -> None:
    with pytest.raises(BoardError, match=r"if you meant 54 mm, write 0\.054"):
        board_from_dict({**CHARUCO, "square_length": 54, "marker_length": 40})


def test_constructor_validates_too() -> None:
    with pytest.raises(BoardError, match="needs marker_length"):
        Board(type="charuco", square_length=0.04, squares=(5, 7), dictionary="DICT_4X4_50")
    with pytest.raises(BoardError, match="squares is not used by a chessboard"):
        Board(type="chessboard", square_length=0.04, inner_corners=(5, 7), squares=(5, 7))


def test_load_board_file_errors(tmp_path: Path) -> None:
    missing = tmp_path / "nope.yaml"
    with pytest.raises(BoardError, match=r"nope\.yaml: cannot read board definition"):
        load_board(missing)
    bad = tmp_path / "bad.yaml"
    bad.write_text("type: [charuco\n")
    with pytest.raises(BoardError, match=r"bad\.yaml: not valid YAML"):
        load_board(bad)
    unsafe = tmp_path / "unsafe.yaml"
    unsafe.write_text("!!python/object/apply:os.system ['true']\n")
    with pytest.raises(BoardError, match="not valid YAML"):
        load_board(unsafe)
    binary = tmp_path / "binary.yaml"
    binary.write_bytes(b"\xff\xfe\x00")
    with pytest.raises(BoardError, match="not a UTF-8 text file"):
        load_board(binary)
    assert issubclass(BoardError, MvcapError)


@pytest.mark.parametrize("squares", [(5, 7), (4, 5), (6, 6), (3, 2)])
@pytest.mark.parametrize("legacy", [False, True])
def test_object_points_match_opencv(squares: tuple[int, int], legacy: bool) -> None:
    board = Board(
        type="charuco",
        squares=squares,
        square_length=0.04,
        marker_length=0.03,
        dictionary="DICT_5X5_100",
        legacy_pattern=legacy,
    )
    points = board.object_points()
    assert points.shape == (board.corner_count, 3) == ((squares[0] - 1) * (squares[1] - 1), 3)
    np.testing.assert_allclose(points, board.cv_board().getChessboardCorners(), atol=1e-9)
    assert board.cv_board().getLegacyPattern() is legacy


def test_chessboard_object_points_order() -> None:
    board = Board(type="chessboard", inner_corners=(4, 3), square_length=0.02)
    points = board.object_points()
    assert points.shape == (12, 3)
    np.testing.assert_allclose(
        points[:5], [[0.02, 0.02, 0], [0.04, 0.02, 0], [0.06, 0.02, 0], [0.08, 0.02, 0], [0.02, 0.04, 0]]
    )
    assert board.size == pytest.approx((0.1, 0.08))
    with pytest.raises(BoardError, match=r"has no cv2\.aruco\.CharucoBoard"):
        board.cv_board()


def _board_image_pixels(board: Board, pixels_per_square: int, margin: int) -> np.ndarray:
    """Where Board.image's docstring says the corners are, shape (N, 2)."""
    return board.object_points()[:, :2] / board.square_length * pixels_per_square + margin - 0.5


@pytest.mark.parametrize("board", [SAMPLE_BOARD, board_from_dict(CHARUCO), board_from_dict(CHESSBOARD)])
def test_image_geometry_and_detection(board: Board) -> None:
    pixels_per_square = 40
    image = board.image(pixels_per_square, margin_squares=0.75)
    margin = board.margin_pixels(pixels_per_square, 0.75)
    assert margin == 30
    squares_x, squares_y = board.grid_squares
    assert image.dtype == np.uint8
    assert image.shape == (squares_y * pixels_per_square + 60, squares_x * pixels_per_square + 60)
    assert image[margin + 1, margin + 1] == 0  # top-left square black
    assert np.all(image[:margin] == 255) and np.all(image[:, -margin:] == 255)
    # A slight blur, as any camera has; the true corners are where the pixel grid says.
    ids, pixels = detect_corners(board, cv2.GaussianBlur(image, (0, 0), 1.0))
    expected = _board_image_pixels(board, pixels_per_square, margin)
    assert ids.size == board.corner_count
    errors = np.linalg.norm(pixels - expected[ids], axis=1)
    if board.type == "chessboard":
        errors = np.minimum(errors, np.linalg.norm(pixels[::-1] - expected[ids], axis=1))
    assert errors.max() < 0.05


def test_detect_corners_on_blank_image_and_bad_input() -> None:
    blank = np.full((240, 320), 128, np.uint8)
    for board in (SAMPLE_BOARD, board_from_dict(CHESSBOARD)):
        ids, pixels = detect_corners(board, blank)
        assert ids.shape == (0,) and pixels.shape == (0, 2)
    with pytest.raises(BoardError, match="grey"):
        detect_corners(SAMPLE_BOARD, np.zeros((4, 4, 3), np.uint8))


def test_image_rejects_bad_resolution() -> None:
    with pytest.raises(BoardError, match="pixels_per_square must be at least 8"):
        SAMPLE_BOARD.image(4)
    with pytest.raises(BoardError, match="pixels_per_square must be an integer"):
        SAMPLE_BOARD.image(20.5)  # type: ignore[arg-type]
    with pytest.raises(BoardError, match="margin_squares must not be negative"):
        SAMPLE_BOARD.image(20, margin_squares=-1)
