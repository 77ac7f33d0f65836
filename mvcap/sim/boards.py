"""Synthetic calibration data sets (``mvcap simulate-boards``): a board in many poses, as every camera sees it.

:func:`render_boards` samples board poses (:func:`~mvcap.sim.board_poses.sample_board_poses`), renders each
camera's view of each pose (:func:`~mvcap.sim.board_images.render_view`), measures how well the corners can
be detected in the written images, and writes the input layout of ``mvcap calibrate``::

    OUT_DIR/board.yaml
    OUT_DIR/<camera>/000000.jpg      # the number is the pose index: one instant across cameras
    OUT_DIR/truth.yaml               # rig, seed, render parameters, board->world of every pose, and
                                     # the measured corner detection error (corner_noise_rms_px)

The sub-modules: :mod:`~mvcap.sim.board_views` (what a camera sees of a pose),
:mod:`~mvcap.sim.board_images` (the rendering), :mod:`~mvcap.sim.board_poses` (the pose sampler).

References
----------
Z. Zhang, "A flexible new technique for camera calibration", IEEE TPAMI 22(11), 2000: tilted
views of a planar target (fronto-parallel views alone leave the focal length undetermined).
M. Pharr, W. Jakob, G. Humphreys, "Physically Based Rendering", 3rd ed., ch. 7 (sampling and
reconstruction: supersampled box-filter pixel integration).
"""

from __future__ import annotations

import dataclasses
import itertools
import logging
import math
import re
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import yaml

from mvcap.calibration.board import Board, BoardError, detect_corners, save_board
from mvcap.files import atomic_write_bytes, atomic_write_text
from mvcap.geometry.camera import Camera, Rig
from mvcap.progress import progress
from mvcap.sim.board_images import _check_render_options, render_view
from mvcap.sim.board_poses import sample_board_poses
from mvcap.sim.board_views import MAX_VIEW_ANGLE_DEG, default_min_visible_fraction, true_corner_pixels

__all__ = ["RenderSummary", "render_boards"]

log = logging.getLogger("mvcap.sim.boards")

_FRAME_FILE = re.compile(r"^\d{6}\.(jpg|png)$")
_IMAGE_FORMATS = ("jpg", "png")


@dataclass(frozen=True)
class RenderSummary:
    """What :func:`render_boards` wrote and how well the corners can be detected in it.

    Attributes
    ----------
    out_dir : Path
        The output folder.
    n_poses : int
        Number of board poses.
    views : dict
        Camera name -> pose indices rendered for it (ascending).
    detected_views : dict
        Camera name -> number of its images in which the corners were found.
    corner_noise_rms_px : float
        RMS over all detected corners of the distance between the detected and the true corner
        position (``sqrt(mean(dx^2 + dy^2))``, OpenCV's reprojection-RMS convention), pixels;
        NaN when nothing was detected.
    corner_error_median_px : float
        Median of that distance.
    corner_count : int
        Number of detected corners behind the statistics.
    per_camera_rms_px : dict
        Camera name -> the RMS over its detected corners.
    bytes_written : int
        Total size of the files written.
    """

    out_dir: Path
    n_poses: int
    views: dict[str, list[int]]
    detected_views: dict[str, int]
    corner_noise_rms_px: float
    corner_error_median_px: float
    corner_count: int
    per_camera_rms_px: dict[str, float] = field(default_factory=dict)
    bytes_written: int = 0

    def __str__(self) -> str:
        per_camera = ", ".join(f"{name} {len(indices)}" for name, indices in self.views.items())
        return (
            f"{sum(len(v) for v in self.views.values())} views of {self.n_poses} poses in {self.out_dir} "
            f"({per_camera}); corners found in {sum(self.detected_views.values())} views, "
            f"{self.corner_count} corners, detection error RMS {self.corner_noise_rms_px:.4f} px "
            f"(median {self.corner_error_median_px:.4f}); {self.bytes_written / 1e6:.1f} MB"
        )


def _encode(image: np.ndarray, image_format: str, quality: int) -> bytes:
    if image_format == "jpg":
        params = [cv2.IMWRITE_JPEG_QUALITY, quality, cv2.IMWRITE_JPEG_OPTIMIZE, 1]
    else:
        params = [cv2.IMWRITE_PNG_COMPRESSION, 6]
    ok, encoded = cv2.imencode(f".{image_format}", image, params)
    if not ok:
        raise BoardError(f"OpenCV could not encode a {image_format} image")
    return encoded.tobytes()


def _corner_errors(
    board: Board, camera: Camera, pose: np.ndarray, encoded: bytes, invert: bool, mirror: bool
) -> np.ndarray:
    """Detected minus true corner positions in the image as written, shape (M, 2); (0, 2) if not found.

    Inverted or mirrored images are turned back first, so the numbers describe the rendered noise
    that a calibration which undoes the inversion/mirroring sees.
    """
    image = cv2.imdecode(np.frombuffer(encoded, np.uint8), cv2.IMREAD_GRAYSCALE)
    if invert:
        image = 255 - image
    if mirror:
        image = np.ascontiguousarray(image[:, ::-1])
    ids, pixels = detect_corners(board, image)
    if ids.size == 0:
        return np.zeros((0, 2))
    truth = true_corner_pixels(camera, board, pose)
    errors = pixels - truth[ids]
    if board.type == "chessboard":
        # The chessboard detector's order is defined only up to a half turn of the board.
        reversed_errors = pixels[::-1] - truth[ids]
        if np.sum(reversed_errors**2) < np.sum(errors**2):
            errors = reversed_errors
    return errors


def _prepare_out_dir(out_dir: Path, rig: Rig, overwrite: bool) -> None:
    if out_dir.exists() and not out_dir.is_dir():
        raise BoardError(f"{out_dir}: exists and is not a folder")
    # A run log (``*.log``, e.g. the CLI's mvcap.log) may already be there: it is not a previous rendering.
    if out_dir.is_dir() and any(not path.name.endswith(".log") for path in out_dir.iterdir()):
        if not overwrite:
            raise BoardError(
                f"{out_dir}: folder is not empty (use --overwrite to replace a previous rendering)"
            )
        # Only what a previous rendering wrote: frames of this rig's cameras and the two YAML files.
        for name in rig.names:
            folder = out_dir / name
            if folder.is_dir():
                for path in folder.iterdir():
                    if _FRAME_FILE.match(path.name):
                        path.unlink()
        for name in ("truth.yaml", "board.yaml"):
            (out_dir / name).unlink(missing_ok=True)


def render_boards(
    out_dir: str | Path,
    rig: Rig,
    board: Board,
    n_poses: int = 30,
    seed: int = 0,
    noise_sigma: float = 2.0,
    blur_sigma: float = 0.8,
    image_format: str = "jpg",
    quality: int = 90,
    *,
    invert: bool = False,
    mirror: bool = False,
    supersample: int = 4,
    min_visible_fraction: float | None = None,
    max_tilt_deg: float = 50.0,
    rig_source: str | None = None,
    overwrite: bool = False,
) -> RenderSummary:
    """Render a calibration data set: the board in ``n_poses`` poses, as every camera of ``rig`` sees it.

    Parameters
    ----------
    out_dir : path
        Output folder (created; must be empty unless ``overwrite``).
    rig : Rig
        The cameras (the ground truth the calibration should recover).
    board : Board
        The board.
    n_poses : int
        Number of poses (instants).
    seed : int
        Seeds everything: the same arguments give byte-identical files.
    noise_sigma, blur_sigma : float
        Sensor noise (grey levels) and optical blur (pixels), see :func:`render_view`.
    image_format : {"jpg", "png"}
        Grey JPEG (``quality`` 1-100) or lossless PNG.
    quality : int
        JPEG quality.
    invert, mirror : bool
        White-on-black board / left-right mirrored images, see :func:`render_view`.
    supersample : int
        Samples per pixel along each axis.
    min_visible_fraction : float, optional
        Share of the corners a camera must see for its image to be written; default
        :func:`default_min_visible_fraction`.
    max_tilt_deg : float
        See :func:`sample_board_poses`.
    rig_source : str, optional
        The rig's file name, recorded in ``truth.yaml``.
    overwrite : bool
        Replace the frames, ``board.yaml`` and ``truth.yaml`` of a previous rendering in ``out_dir``.

    Returns
    -------
    RenderSummary
        Views written and the measured corner detection error (also in ``truth.yaml``).

    Notes
    -----
    ``truth.yaml`` is written last, so its presence marks a complete data set.
    """
    # Long: the docstring documents sixteen options; the body is six named steps.
    out_dir = Path(out_dir)
    options = _RenderOptions.checked(
        board, seed, noise_sigma, blur_sigma, image_format, quality, invert, mirror, supersample,
        min_visible_fraction,
    )  # fmt: skip
    poses = sample_board_poses(
        rig,
        board,
        n_poses,
        np.random.default_rng([seed, 0]),
        max_tilt_deg=max_tilt_deg,
        min_visible_fraction=options.fraction,
    )
    _prepare_out_dir(out_dir, rig, overwrite)
    save_board(board, out_dir / "board.yaml")
    views = _render_views(out_dir, rig, board, poses, seed, options)
    return _write_truth(out_dir, rig, poses, views, options, seed, max_tilt_deg, rig_source)


@dataclass(frozen=True)
class _RenderOptions:
    """How :func:`render_boards` renders and stores every view (its options, checked)."""

    noise_sigma: float
    blur_sigma: float
    image_format: str
    quality: int
    invert: bool
    mirror: bool
    supersample: int
    fraction: float  # share of the corners a camera must see for its image to be written

    @classmethod
    def checked(
        cls,
        board: Board,
        seed: int,
        noise_sigma: float,
        blur_sigma: float,
        image_format: str,
        quality: int,
        invert: bool,
        mirror: bool,
        supersample: int,
        min_visible_fraction: float | None,
    ) -> _RenderOptions:
        """The options after checking them (and ``seed``); BoardError names a bad one."""
        if image_format not in _IMAGE_FORMATS:
            raise BoardError(f"image_format must be one of {', '.join(_IMAGE_FORMATS)}, got {image_format!r}")
        if isinstance(quality, bool) or not isinstance(quality, int) or not 1 <= quality <= 100:
            raise BoardError(f"quality must be an integer from 1 to 100, got {quality!r}")
        if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
            raise BoardError(f"seed must be a non-negative integer, got {seed!r}")
        _check_render_options(noise_sigma, blur_sigma, supersample)
        fraction = (
            default_min_visible_fraction(board) if min_visible_fraction is None else float(min_visible_fraction)
        )
        return cls(noise_sigma, blur_sigma, image_format, quality, invert, mirror, supersample, fraction)

    def truth(self, max_tilt_deg: float) -> dict:
        """The ``render`` entry of ``truth.yaml``."""
        return {
            "noise_sigma": float(self.noise_sigma),
            "blur_sigma": float(self.blur_sigma),
            "image_format": self.image_format,
            "quality": self.quality if self.image_format == "jpg" else None,
            "supersample": self.supersample,
            "invert": self.invert,
            "mirror": self.mirror,
            "min_visible_fraction": self.fraction,
            "max_tilt_deg": float(max_tilt_deg),
            "max_view_angle_deg": MAX_VIEW_ANGLE_DEG,
        }


@dataclass
class _Views:
    """What :func:`_render_views` wrote: pose indices and detected-corner errors per camera, and bytes."""

    views: dict[str, list[int]]
    errors: dict[str, list[np.ndarray]]
    detected_views: dict[str, int]
    bytes_written: int


def _render_views(
    out_dir: Path, rig: Rig, board: Board, poses: np.ndarray, seed: int, options: _RenderOptions
) -> _Views:
    """Render, write and measure every camera's view of every pose (a view not seen enough is skipped)."""
    views: dict[str, list[int]] = {name: [] for name in rig.names}
    errors: dict[str, list[np.ndarray]] = {name: [] for name in rig.names}
    detected_views = dict.fromkeys(rig.names, 0)
    bytes_written = (out_dir / "board.yaml").stat().st_size
    jobs = list(itertools.product(range(len(rig)), range(len(poses))))
    for camera_index, pose_index in progress(jobs, total=len(jobs), description="rendering board views"):
        camera = rig.cameras[camera_index]
        image = render_view(
            camera,
            board,
            poses[pose_index],
            np.random.default_rng([seed, 1, camera_index, pose_index]),
            noise_sigma=options.noise_sigma,
            blur_sigma=options.blur_sigma,
            invert=options.invert,
            mirror=options.mirror,
            supersample=options.supersample,
            min_visible_fraction=options.fraction,
        )
        if image is None:
            continue
        encoded = _encode(image, options.image_format, options.quality)
        atomic_write_bytes(out_dir / camera.name / f"{pose_index:06d}.{options.image_format}", encoded)
        bytes_written += len(encoded)
        views[camera.name].append(pose_index)
        view_errors = _corner_errors(board, camera, poses[pose_index], encoded, options.invert, options.mirror)
        if view_errors.size:
            detected_views[camera.name] += 1
            errors[camera.name].append(view_errors)
    return _Views(views, errors, detected_views, bytes_written)


def _write_truth(
    out_dir: Path,
    rig: Rig,
    poses: np.ndarray,
    rendered: _Views,
    options: _RenderOptions,
    seed: int,
    max_tilt_deg: float,
    rig_source: str | None,
) -> RenderSummary:
    """Summarise the corner errors, write ``truth.yaml`` (last: it marks a complete data set) and log."""
    distances = {
        name: np.linalg.norm(np.concatenate(e or [np.zeros((0, 2))]), axis=1) for name, e in rendered.errors.items()
    }
    everything = np.concatenate(list(distances.values()))
    summary = RenderSummary(
        out_dir=out_dir,
        n_poses=len(poses),
        views=rendered.views,
        detected_views=rendered.detected_views,
        corner_noise_rms_px=_rms(everything),
        corner_error_median_px=float(np.median(everything)) if everything.size else math.nan,
        corner_count=int(everything.size),
        per_camera_rms_px={name: _rms(values) for name, values in distances.items()},
    )
    truth = _truth_document(
        summary, rig, poses, everything, distances, rig_source, seed, render=options.truth(max_tilt_deg)
    )
    text = yaml.safe_dump(truth, sort_keys=False, default_flow_style=None, width=120)
    atomic_write_text(out_dir / "truth.yaml", text)
    bytes_written = rendered.bytes_written + len(text.encode("utf-8"))
    total_views = sum(len(indices) for indices in rendered.views.values())
    log.info(
        "rendered %d views of %d poses into %s; corners found in %d views, detection error RMS %.3f px",
        total_views,
        len(poses),
        out_dir,
        sum(rendered.detected_views.values()),
        summary.corner_noise_rms_px,
    )
    return dataclasses.replace(summary, bytes_written=bytes_written)


def _rms(distances: np.ndarray) -> float:
    return float(np.sqrt(np.mean(distances**2))) if distances.size else math.nan


def _truth_document(
    summary: RenderSummary,
    rig: Rig,
    poses: np.ndarray,
    everything: np.ndarray,
    distances: dict[str, np.ndarray],
    rig_source: str | None,
    seed: int,
    render: dict,
) -> dict:
    def rounded(value: float) -> float | None:
        return None if math.isnan(value) else round(value, 4)

    seen_by = {
        index: [name for name in rig.names if index in summary.views[name]] for index in range(len(poses))
    }
    return {
        "rig": rig_source,
        "board": "board.yaml",
        "seed": seed,
        "units": "m",
        "render": render,
        "corner_noise_rms_px": rounded(summary.corner_noise_rms_px),
        "corner_detection": {
            "definition": "detected (mvcap.calibration.board.detect_corners on the written image) minus true corner "
            "(Camera.project of the board->world corners): RMS and quantiles of the 2D distance, px",
            "corners": summary.corner_count,
            "rms_px": rounded(summary.corner_noise_rms_px),
            "median_px": rounded(summary.corner_error_median_px),
            "p95_px": rounded(float(np.quantile(everything, 0.95))) if everything.size else None,
            "max_px": rounded(float(everything.max())) if everything.size else None,
            "per_camera": {
                name: {
                    "views": len(summary.views[name]),
                    "views_detected": summary.detected_views[name],
                    "corners": int(distances[name].size),
                    "rms_px": rounded(summary.per_camera_rms_px[name]),
                }
                for name in rig.names
            },
        },
        "poses": [
            {"index": index, "cameras": seen_by[index], "board_to_world": poses[index].tolist()}
            for index in range(len(poses))
        ],
    }
