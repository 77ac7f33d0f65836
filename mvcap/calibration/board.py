"""Calibration boards (ChArUco and plain chessboards): the ``board.yaml`` definition file.

A board is a planar target whose inner chessboard corners have known metric positions. Its frame
(OpenCV's convention) has the origin at the outer corner of the first square of the grid (the
top-left corner of the printed sheet as ``Board.image`` draws it), x along the first row, y down the
columns, z = x × y pointing into the board, away from a camera that sees the printed face. A camera
looking straight at the printed face therefore has the board rotation ``R = I``.

``board.yaml``::

    type: charuco              # or: chessboard
    squares: [5, 7]            # charuco: number of squares along x and y
    square_length: 0.04        # metres: side of one chessboard square, as measured on the print
    marker_length: 0.03        # metres: side of one ArUco marker (charuco only)
    dictionary: DICT_4X4_50    # a cv2.aruco predefined dictionary name (charuco only)
    legacy_pattern: false      # charuco only: OpenCV < 4.6 layout for boards with an even number of rows
    inner_corners: [9, 6]      # chessboard only: inner corners along x and y (squares are one more)

All lengths are metres. See ``docs/boards.md`` for printing and measuring a board.
"""

from __future__ import annotations

import difflib
import logging
import math
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import yaml

from mvcap.errors import MvcapError, opencv_reason
from mvcap.files import atomic_write_text, read_yaml

log = logging.getLogger("mvcap.calibration.calibrate")

__all__ = [
    "BOARD_TYPES",
    "SAMPLE_BOARD",
    "Board",
    "BoardError",
    "aruco_dictionary_names",
    "board_from_dict",
    "describe_board",
    "detect_corners",
    "load_board",
    "save_board",
]

#: The keys each board type takes: (required, optional).
BOARD_TYPES: dict[str, tuple[tuple[str, ...], tuple[str, ...]]] = {
    "charuco": (("type", "squares", "square_length", "marker_length", "dictionary"), ("legacy_pattern",)),
    "chessboard": (("type", "inner_corners", "square_length"), ()),
}

# A square longer than this is almost certainly a length written in millimetres.
_MAX_SQUARE_LENGTH_M = 1.0


class BoardError(MvcapError, ValueError):
    """A board definition is invalid; the message names the file or key and the problem."""


def aruco_dictionary_names() -> list[str]:
    """Names of the predefined ``cv2.aruco`` dictionaries (``DICT_4X4_50`` ...), sorted."""
    return sorted(
        name
        for name in dir(cv2.aruco)
        if name.startswith("DICT_") and isinstance(getattr(cv2.aruco, name), int)
    )


def _dictionary_size(name: str) -> int:
    """Number of markers in a predefined ArUco dictionary."""
    dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, name))
    return int(dictionary.bytesList.shape[0])


def _integer_pair(value: object, key: str, minimum: int) -> tuple[int, int]:
    is_pair = isinstance(value, list | tuple) and len(value) == 2
    if not is_pair or not all(isinstance(v, int | np.integer) and not isinstance(v, bool) for v in value):
        raise BoardError(f"{key} must be two integers [x, y], got {value!r}")
    pair = (int(value[0]), int(value[1]))
    if min(pair) < minimum:
        raise BoardError(f"{key} must be at least {minimum} along x and y, got {list(pair)}")
    return pair


def _length(value: object, key: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float | np.floating | np.integer):
        raise BoardError(f"{key} must be a number of metres, got {value!r}")
    length = float(value)
    if not math.isfinite(length) or length <= 0:
        raise BoardError(f"{key} must be a positive number of metres, got {value!r}")
    return length


@dataclass(frozen=True)
class Board:
    """A planar calibration board; construct it from keyword arguments or :func:`load_board`.

    Parameters
    ----------
    type : {"charuco", "chessboard"}
        Board kind.
    square_length : float
        Side of one chessboard square, metres.
    squares : tuple of int, optional
        ChArUco: number of squares along x and y.
    marker_length : float, optional
        ChArUco: side of one ArUco marker, metres; smaller than ``square_length``.
    dictionary : str, optional
        ChArUco: name of a ``cv2.aruco`` predefined dictionary, e.g. ``"DICT_4X4_50"``.
    legacy_pattern : bool
        ChArUco: use the layout of OpenCV < 4.6 (differs only for an even number of rows).
    inner_corners : tuple of int, optional
        Chessboard: inner corners along x and y (OpenCV's ``patternSize``).

    Raises
    ------
    BoardError
        A value is impossible; the message names the key.
    """

    type: str
    square_length: float
    squares: tuple[int, int] | None = None
    marker_length: float | None = None
    dictionary: str | None = None
    legacy_pattern: bool = False
    inner_corners: tuple[int, int] | None = None

    def __post_init__(self) -> None:
        if self.type not in BOARD_TYPES:
            raise BoardError(f"type must be one of {', '.join(BOARD_TYPES)}, got {self.type!r}")
        square_length = _length(self.square_length, "square_length")
        if square_length > _MAX_SQUARE_LENGTH_M:
            raise BoardError(
                f"square_length {self.square_length!r} is over {_MAX_SQUARE_LENGTH_M:g} m: board lengths "
                f"are in metres (if you meant {self.square_length!r} mm, write {square_length / 1000:g})"
            )
        object.__setattr__(self, "square_length", square_length)
        if self.type == "charuco":
            self._check_charuco()
        else:
            self._check_chessboard()

    def _check_charuco(self) -> None:
        for key in ("inner_corners",):
            if getattr(self, key) is not None:
                raise BoardError(f"{key} is not used by a charuco board")
        for key in ("squares", "marker_length", "dictionary"):
            if getattr(self, key) is None:
                raise BoardError(f"a charuco board needs {key}")
        squares = _integer_pair(self.squares, "squares", 2)
        marker_length = _length(self.marker_length, "marker_length")
        if marker_length >= self.square_length:
            raise BoardError(
                f"marker_length ({marker_length:g} m) must be smaller than square_length "
                f"({self.square_length:g} m)"
            )
        if not isinstance(self.dictionary, str) or self.dictionary not in aruco_dictionary_names():
            close = difflib.get_close_matches(str(self.dictionary).upper(), aruco_dictionary_names(), n=3)
            hint = (
                f"did you mean {' or '.join(close)}?" if close else "use a cv2.aruco name such as DICT_4X4_50"
            )
            raise BoardError(
                f"dictionary {self.dictionary!r} is not a cv2.aruco predefined dictionary ({hint})"
            )
        markers = squares[0] * squares[1] // 2
        available = _dictionary_size(self.dictionary)
        if markers > available:
            raise BoardError(
                f"dictionary {self.dictionary} has {available} markers but a {squares[0]}x{squares[1]} board "
                f"needs {markers}: choose a larger dictionary (e.g. DICT_4X4_250)"
            )
        if not isinstance(self.legacy_pattern, bool | np.bool_):
            raise BoardError(f"legacy_pattern must be true or false, got {self.legacy_pattern!r}")
        object.__setattr__(self, "squares", squares)
        object.__setattr__(self, "marker_length", marker_length)
        object.__setattr__(self, "legacy_pattern", bool(self.legacy_pattern))

    def _check_chessboard(self) -> None:
        for key in ("squares", "marker_length", "dictionary"):
            if getattr(self, key) is not None:
                raise BoardError(f"{key} is not used by a chessboard board")
        if self.legacy_pattern:
            raise BoardError("legacy_pattern is not used by a chessboard board")
        if self.inner_corners is None:
            raise BoardError("a chessboard board needs inner_corners")
        object.__setattr__(self, "inner_corners", _integer_pair(self.inner_corners, "inner_corners", 2))

    # ----------------------------------------------------------------------------------------------

    @property
    def grid_squares(self) -> tuple[int, int]:
        """Number of chessboard squares along x and y (for a chessboard, inner corners + 1)."""
        if self.type == "charuco":
            assert self.squares is not None
            return self.squares
        assert self.inner_corners is not None
        return (self.inner_corners[0] + 1, self.inner_corners[1] + 1)

    @property
    def size(self) -> tuple[float, float]:
        """Metric extent ``(width, height)`` of the square grid (without margin), metres."""
        squares_x, squares_y = self.grid_squares
        return (squares_x * self.square_length, squares_y * self.square_length)

    @property
    def corner_count(self) -> int:
        """Number of inner chessboard corners (ChArUco corner ids run from 0 to this minus one)."""
        squares_x, squares_y = self.grid_squares
        return (squares_x - 1) * (squares_y - 1)

    def object_points(self) -> np.ndarray:
        """Inner-corner coordinates in the board frame.

        Returns
        -------
        points : array, shape (N, 3)
            ``N = corner_count`` corners in metres, ``z = 0``, in OpenCV's order: row by row along
            x, which is the ChArUco corner id order and ``cv2.findChessboardCorners``' order for
            ``patternSize = inner_corners``. The first corner is at ``(square_length, square_length)``.
        """
        squares_x, squares_y = self.grid_squares
        column, row = np.meshgrid(np.arange(1, squares_x), np.arange(1, squares_y))
        points = np.stack([column.ravel(), row.ravel(), np.zeros(column.size)], axis=-1)
        return points * self.square_length

    def cv_board(self) -> cv2.aruco.CharucoBoard:
        """The OpenCV ChArUco board (ChArUco boards only), lengths in metres."""
        if self.type != "charuco":
            raise BoardError(f"a {self.type} board has no cv2.aruco.CharucoBoard")
        dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, str(self.dictionary)))
        board = cv2.aruco.CharucoBoard(self.squares, self.square_length, self.marker_length, dictionary)
        board.setLegacyPattern(self.legacy_pattern)
        return board

    def margin_pixels(self, pixels_per_square: int, margin_squares: float) -> int:
        """Width of the white margin of :meth:`image`, pixels."""
        if margin_squares < 0:
            raise BoardError(f"margin_squares must not be negative, got {margin_squares!r}")
        return round(margin_squares * pixels_per_square)

    def image(self, pixels_per_square: int, margin_squares: float = 0.5) -> np.ndarray:
        """Render the board for printing or as a texture.

        Parameters
        ----------
        pixels_per_square : int
            Side of one square in pixels (at least 8 so the marker bits stay legible).
        margin_squares : float
            White margin around the square grid, in squares (rounded to whole pixels, see
            :meth:`margin_pixels`).

        Returns
        -------
        image : array of uint8, shape (H, W)
            Black (0) on white (255), ``W = squares_x * pixels_per_square + 2 * m`` and
            ``H = squares_y * pixels_per_square + 2 * m`` with ``m = margin_pixels(...)``. The centre
            of pixel ``(row, col)`` is the board-frame point
            ``x = (col + 0.5 - m) / pixels_per_square * square_length``,
            ``y = (row + 0.5 - m) / pixels_per_square * square_length`` (metres), so the image covers
            ``[-m / p * square_length, size + m / p * square_length]`` along each axis. The top-left
            square is black.
        """
        if isinstance(pixels_per_square, bool) or not isinstance(pixels_per_square, int | np.integer):
            raise BoardError(f"pixels_per_square must be an integer, got {pixels_per_square!r}")
        if pixels_per_square < 8:
            raise BoardError(f"pixels_per_square must be at least 8, got {pixels_per_square}")
        margin = self.margin_pixels(int(pixels_per_square), margin_squares)
        squares_x, squares_y = self.grid_squares
        width = squares_x * pixels_per_square + 2 * margin
        height = squares_y * pixels_per_square + 2 * margin
        if self.type == "charuco":
            return self.cv_board().generateImage((width, height), marginSize=margin, borderBits=1)
        column, row = np.meshgrid(np.arange(squares_x), np.arange(squares_y))
        squares = np.where((column + row) % 2 == 0, 0, 255).astype(np.uint8)
        grid = np.kron(squares, np.ones((pixels_per_square, pixels_per_square), dtype=np.uint8))
        return np.pad(grid, margin, constant_values=255)

    def to_dict(self) -> dict:
        """The ``board.yaml`` document, as plain Python types."""
        if self.type == "charuco":
            assert self.squares is not None
            return {
                "type": "charuco",
                "squares": list(self.squares),
                "square_length": float(self.square_length),
                "marker_length": float(self.marker_length),  # type: ignore[arg-type]
                "dictionary": self.dictionary,
                "legacy_pattern": self.legacy_pattern,
            }
        assert self.inner_corners is not None
        return {
            "type": "chessboard",
            "inner_corners": list(self.inner_corners),
            "square_length": float(self.square_length),
        }


def detect_corners(board: Board, image: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Find the board's inner corners in a grey image (plain black-on-white boards, unmirrored).

    Parameters
    ----------
    board : Board
        The board to look for.
    image : array of uint8, shape (H, W)
        Grey image.

    Returns
    -------
    ids : array of int, shape (M,)
        Corner ids (rows of :meth:`Board.object_points`), ascending.
    pixels : array, shape (M, 2)
        Sub-pixel corner positions (OpenCV convention: the centre of the top-left pixel is (0, 0)).
        Both are empty when the board is not found.

    Notes
    -----
    ChArUco: ``cv2.aruco.CharucoDetector.detectBoard``, which may return any subset of the corners.
    Chessboard: ``cv2.findChessboardCornersSB``, all corners or none; its order is only defined up
    to the board's symmetry (a 180 deg turn), which a caller matching cameras must resolve.
    """
    gray = np.ascontiguousarray(image, dtype=np.uint8)
    if gray.ndim != 2:
        raise BoardError(f"detect_corners needs a grey (H, W) image, got shape {gray.shape}")
    if gray.size == 0:
        raise BoardError(f"detect_corners needs a non-empty image, got shape {gray.shape}")
    try:
        return _detect_corners(board, gray)
    except cv2.error as exc:  # an image OpenCV's detector cannot handle: the board is not found in it
        log.warning("board detection failed in a %dx%d image (%s): board not found", gray.shape[1], gray.shape[0],
                    opencv_reason(exc))
        return np.zeros(0, dtype=np.int64), np.zeros((0, 2))


def _detect_corners(board: Board, gray: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    if board.type == "charuco":
        corners, ids, _, _ = cv2.aruco.CharucoDetector(board.cv_board()).detectBoard(gray)
        if ids is None or len(ids) == 0:
            return np.zeros(0, dtype=np.int64), np.zeros((0, 2))
        ids = ids.ravel().astype(np.int64)
        order = np.argsort(ids, kind="stable")
        return ids[order], corners.reshape(-1, 2).astype(np.float64)[order]
    assert board.inner_corners is not None
    # The exhaustive search misses some real boards that the plain or normalised search finds (OpenCV's
    # stereo sample left05.jpg), so try those before giving up.
    for flags in (cv2.CALIB_CB_EXHAUSTIVE | cv2.CALIB_CB_ACCURACY, cv2.CALIB_CB_ACCURACY,
                  cv2.CALIB_CB_ACCURACY | cv2.CALIB_CB_NORMALIZE_IMAGE):
        found, corners = cv2.findChessboardCornersSB(gray, board.inner_corners, flags=flags)
        if found:
            break
    else:
        return np.zeros(0, dtype=np.int64), np.zeros((0, 2))
    return np.arange(board.corner_count), corners.reshape(-1, 2).astype(np.float64)


#: The ChArUco board of the sample data (``calib/boards``) and the default of ``mvcap simulate-boards``:
#: 5 x 7 squares of 4 cm (20 x 28 cm, one A4 sheet), 2.8 cm DICT_4X4_50 markers. Four-by-four markers
#: have the largest bits for their size (4.7 mm: still 4 px at 1.2 m with a 1000 px focal length), the
#: 50-marker dictionary easily holds the 17 markers with the widest code distances, and the 6 mm gap
#: between marker and square corner (marker/square 0.7) keeps marker edges out of the corner
#: refinement window in oblique views (on the sample poses, 0.75 gave a corner RMS of 0.069 px and a
#: worst corner of 0.68 px, against 0.053 and 0.32 px with 0.7; see docs/boards.md).
SAMPLE_BOARD = Board(
    type="charuco", squares=(5, 7), square_length=0.04, marker_length=0.028, dictionary="DICT_4X4_50"
)


def board_from_dict(document: object, source: str = "board") -> Board:
    """Build a board from a ``board.yaml`` document.

    Parameters
    ----------
    document : object
        The parsed YAML (a mapping).
    source : str
        Names the document in error messages (usually the file path).

    Raises
    ------
    BoardError
        One line naming ``source`` and the bad or missing key.
    """
    if not isinstance(document, dict):
        raise BoardError(f"{source}: expected a mapping of board keys (type, square_length, ...)")
    board_type = document.get("type")
    if not isinstance(board_type, str) or board_type not in BOARD_TYPES:  # a list or mapping is not hashable
        if "type" not in document:
            raise BoardError(f"{source}: missing key 'type' (one of {', '.join(BOARD_TYPES)})")
        raise BoardError(f"{source}: type must be one of {', '.join(BOARD_TYPES)}, got {repr(board_type)[:80]}")
    required, optional = BOARD_TYPES[board_type]
    unknown = [str(key) for key in document if key not in required + optional]
    if unknown:
        raise BoardError(
            f"{source}: unknown key{'s' if len(unknown) > 1 else ''} {', '.join(map(repr, unknown))} for a "
            f"{board_type} board (valid keys: {', '.join(required + optional)})"
        )
    missing = [key for key in required if key not in document]
    if missing:
        plural = "s" if len(missing) > 1 else ""
        raise BoardError(f"{source}: a {board_type} board needs key{plural} {', '.join(map(repr, missing))}")
    values = {key: document[key] for key in required + optional if key in document and key != "type"}
    for key in ("squares", "inner_corners"):
        if isinstance(values.get(key), list):
            values[key] = tuple(values[key])
    try:
        return Board(type=board_type, **values)
    except BoardError as exc:
        raise BoardError(f"{source}: {exc}") from exc


def load_board(path: str | Path) -> Board:
    """Read a ``board.yaml`` file.

    Raises
    ------
    BoardError
        The file is missing, not YAML, or describes an impossible board (the message names the file).
    """
    document = read_yaml(path, "board definition", BoardError)
    return board_from_dict(document, source=str(path))


def save_board(board: Board, path: str | Path) -> None:
    """Write ``board`` as ``board.yaml``, atomically."""
    text = yaml.safe_dump(board.to_dict(), sort_keys=False, default_flow_style=None)
    atomic_write_text(Path(path), "# calibration board; lengths in metres (see docs/boards.md)\n" + text)


def describe_board(board: Board) -> str:
    """A one-line description of a board, e.g. ``charuco 5x7 squares of 40 mm, DICT_4X4_50 markers of 28 mm``."""
    square_mm = f"{board.square_length * 1000:g} mm"
    if board.type == "charuco":
        assert board.squares is not None and board.marker_length is not None
        legacy = ", legacy pattern" if board.legacy_pattern else ""
        return (
            f"charuco {board.squares[0]}x{board.squares[1]} squares of {square_mm}, {board.dictionary} markers "
            f"of {board.marker_length * 1000:g} mm{legacy}"
        )
    assert board.inner_corners is not None
    return f"chessboard {board.inner_corners[0]}x{board.inner_corners[1]} inner corners, squares of {square_mm}"
