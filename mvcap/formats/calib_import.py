"""Import camera calibrations made by other tools into an mvcap :class:`~mvcap.geometry.camera.Rig`.

Formats (``docs/import.md`` describes each with an example):

``anipose``
    anipose / FreeMoCap / Pose2Sim ``calibration.toml``: one table per camera with ``name``, ``size``,
    ``matrix``, ``distortions``, ``rotation`` (Rodrigues vector) and ``translation``; a ``[metadata]``
    table is skipped. Read with :func:`mvcap.geometry.camera.load_anipose`. Fisheye cameras are refused.
``opencv``
    OpenCV ``cv::FileStorage`` files (YAML, XML or JSON) with common key names: one camera per file
    (named by the file stem), per-camera nodes, per-camera key suffixes (``K_cam0``, EasyMocap's
    ``intri.yml`` + ``extri.yml``), or OpenCV's ``stereo_calib`` output (``M1 D1 M2 D2`` + ``R T``).
``handpose3d``
    The plain-text files of github.com/TemugeB/handpose3d: ``cN.dat`` (intrinsics, distortion) and
    ``rot_trans_cN.dat`` (world -> camera ``R``, ``T``), camera ``cN`` named ``camN``.
``mvcap``
    mvcap's own calibration YAML (:func:`mvcap.geometry.camera.load_rig`), so that every importer accepts it too.

Units: mvcap works in metres, and none of the foreign formats records the unit of its translations (it is
whatever the calibration board was measured in). The caller therefore gives ``unit``, the metres per file
unit (0.001 for millimetres); it is required whenever the files hold a translation, never guessed.

Image size: handpose3d and OpenCV stereo files do not record it. It comes from the files when they hold
it, else from ``image_size`` (CLI ``--image-size WxH``), else, when importing videos with the calibration,
from each camera's video (:meth:`ForeignCalibration.to_rig` with ``video_sizes``); otherwise it is an error.
"""

from __future__ import annotations

import math
import re
import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from mvcap.files import MAX_YAML_BYTES, check_file_size, parse_yaml, read_text
from mvcap.formats.rig_io import UNIT_SCALES, check_camera_names, load_anipose, load_rig
from mvcap.geometry.camera import CalibrationError, Camera, Rig

__all__ = [
    "FORMATS",
    "FORMAT_ALIASES",
    "CalibrationImportError",
    "ForeignCalibration",
    "detect_format",
    "import_calibration",
    "orthonormalize_rotation",
    "parse_image_size",
    "parse_unit",
]

#: Canonical format names accepted by ``fmt``.
FORMATS = ("anipose", "opencv", "handpose3d", "mvcap")
#: Other names accepted for a format (the tools that write it).
FORMAT_ALIASES = {
    "freemocap": "anipose",
    "pose2sim": "anipose",
    "toml": "anipose",
    "filestorage": "opencv",
    "easymocap": "opencv",
}
#: Formats whose translations are metres by definition (``unit`` must be absent or 1).
_METRIC_FORMATS = {"mvcap"}

#: Largest ``max |R R^T - I|`` accepted for a rotation matrix read from a file; below it the matrix is
#: re-orthonormalised (text files round rotations to ~1e-8), above it the file is refused.
ROTATION_TOLERANCE = 1e-6

_UNIT_HINT = "pass --unit (metres per file unit, e.g. --unit 0.001 for millimetres, --unit 1 for metres)"


class CalibrationImportError(CalibrationError):
    """A foreign calibration file is unusable; the message names the file and the problem."""


# --------------------------------------------------------------------------------------------------
# Command-line values


def parse_unit(text: str | float) -> float:
    """Metres per file unit from ``"0.001"``, ``"mm"``, ``"cm"`` or ``"m"``.

    Raises
    ------
    CalibrationImportError
        Not a positive finite number or a known unit name.
    """
    if isinstance(text, str) and text.strip() in UNIT_SCALES:
        return UNIT_SCALES[text.strip()]
    try:
        scale = float(text)
    except (TypeError, ValueError):
        scale = math.nan
    if not math.isfinite(scale) or scale <= 0:
        raise CalibrationImportError(
            f"--unit must be a positive number of metres per file unit or one of {', '.join(UNIT_SCALES)}, got {text!r}"
        )
    return scale


def parse_image_size(text: str) -> tuple[int, int]:
    """``(width, height)`` from ``"720x720"``.

    Raises
    ------
    CalibrationImportError
        Not two positive integers separated by ``x``.
    """
    match = re.fullmatch(r"\s*(\d+)\s*[xX]\s*(\d+)\s*", str(text))
    if not match or min(int(match[1]), int(match[2])) <= 0:
        raise CalibrationImportError(f"--image-size must be WIDTHxHEIGHT in pixels (e.g. 720x720), got {text!r}")
    return int(match[1]), int(match[2])


# --------------------------------------------------------------------------------------------------
# Records read from files, before units and image sizes are resolved


@dataclass(frozen=True, eq=False)
class _CameraRecord:
    """One camera as a file describes it; ``t`` in file units; None where the file says nothing."""

    name: str
    source: Path
    K: np.ndarray
    dist: np.ndarray
    R: np.ndarray | None
    t: np.ndarray | None
    image_size: tuple[int, int] | None = None
    rms_px: float | None = None


def _error(source: Path | str, message: str) -> CalibrationImportError:
    return CalibrationImportError(f"{source}: {message}")


def _numbers(value: Any, source: Path, what: str, sizes: Sequence[int] | None = None) -> np.ndarray:
    """``value`` as a flat float64 array, checked finite and (optionally) of one of ``sizes``."""
    try:
        array = np.asarray(value, dtype=np.float64).ravel()
    except (TypeError, ValueError) as exc:
        raise _error(source, f"{what} must be numbers, got {value!r}") from exc
    if sizes is not None and array.size not in sizes:
        expected = " or ".join(str(size) for size in sizes)
        raise _error(source, f"{what} must have {expected} values, got {array.size}")
    if not np.isfinite(array).all():
        raise _error(source, f"{what} contains non-finite numbers")
    return array


def orthonormalize_rotation(rotation: np.ndarray, source: Path | str, what: str = "R") -> np.ndarray:
    """The nearest rotation matrix to one read from a file, refusing matrices far from a rotation.

    Parameters
    ----------
    rotation : array, shape (3, 3) or (3,)
        A rotation matrix, or a Rodrigues vector (exactly a rotation by construction).
    source : path or str
        Named in the error message.

    Returns
    -------
    R : array, shape (3, 3)
        ``U V^T`` of the SVD ``rotation = U S V^T`` (the closest orthonormal matrix in the Frobenius norm).

    Raises
    ------
    CalibrationImportError
        ``max |R R^T - I| > ROTATION_TOLERANCE`` or ``det R < 0`` (a reflection).

    References
    ----------
    N. J. Higham, "Computing the polar decomposition - with applications", SIAM J. Sci. Stat. Comput. 7(4),
    1986: the orthogonal polar factor ``U V^T`` is the nearest orthogonal matrix.
    """
    array = np.asarray(rotation, dtype=np.float64)
    if array.size == 3:
        return cv2.Rodrigues(array.reshape(3, 1))[0]
    matrix = array.reshape(3, 3)
    deviation = float(np.abs(matrix @ matrix.T - np.eye(3)).max())
    if deviation > ROTATION_TOLERANCE:
        raise _error(
            source, f"{what} is not a rotation matrix: max |R R^T - I| = {deviation:.2g} > {ROTATION_TOLERANCE:g}"
        )
    if np.linalg.det(matrix) < 0:
        raise _error(source, f"{what} is a reflection (det < 0), not a rotation")
    u, _, vt = np.linalg.svd(matrix)
    return u @ vt


def _rotation(value: Any, source: Path, what: str) -> np.ndarray:
    """A 3x3 matrix or 3-vector (Rodrigues) from a file, as a rotation matrix, shape (3, 3)."""
    return orthonormalize_rotation(_numbers(value, source, what, (3, 9)), source, what)


def _distortion(value: Any, source: Path, what: str) -> np.ndarray:
    """OpenCV distortion coefficients, shape (0,), (4,), (5,) or (8,).

    OpenCV's 12- and 14-coefficient models (thin prism, tilted sensor) are accepted only when the extra
    coefficients are zero, i.e. when they are the rational model.
    """
    coefficients = _numbers(value, source, what)
    if coefficients.size in (12, 14):
        if np.any(coefficients[8:] != 0):
            raise _error(source, f"{what}: the thin-prism / tilted-sensor coefficients 9-14 are not supported")
        coefficients = coefficients[:8]
    if coefficients.size not in (0, 4, 5, 8):
        raise _error(
            source, f"{what} must have 4, 5 or 8 coefficients (k1 k2 p1 p2 [k3 [k4 k5 k6]]), got {coefficients.size}"
        )
    return coefficients


def _size(width: Any, height: Any, source: Path, what: str) -> tuple[int, int]:
    size = _numbers([width, height], source, what, (2,))
    if np.any(size != np.round(size)) or np.any(size <= 0):
        raise _error(source, f"{what} must be two positive integers (width, height), got {size.tolist()}")
    return int(size[0]), int(size[1])


# --------------------------------------------------------------------------------------------------
# anipose / FreeMoCap / Pose2Sim TOML


def _read_anipose(path: Path) -> list[_CameraRecord]:
    try:
        document = tomllib.loads(read_text(path, "calibration", CalibrationImportError, MAX_YAML_BYTES))
    except (CalibrationImportError, tomllib.TOMLDecodeError):
        document = {}  # load_anipose below reports the problem with its own message
    for key, table in document.items():
        if isinstance(table, dict) and table.get("fisheye") is True:
            raise _error(path, f"[{key}] is a fisheye camera; mvcap supports OpenCV's pinhole model only")
    # Unit 1: translations stay in file units here; the unit is applied with every other format's.
    try:
        rig = load_anipose(path, 1.0)
    except CalibrationImportError:
        raise
    except CalibrationError as exc:
        raise CalibrationImportError(str(exc)) from exc
    return [
        _CameraRecord(camera.name, path, camera.K, camera.dist, camera.R, camera.t, camera.image_size)
        for camera in rig.cameras
    ]


# --------------------------------------------------------------------------------------------------
# OpenCV FileStorage

#: Key names per field, in order of preference ("Rot" before "R": EasyMocap writes both, "Rot" the matrix).
_KEYS: dict[str, tuple[str, ...]] = {
    "K": ("K", "camera_matrix", "cameraMatrix", "intrinsic", "intrinsics", "intrinsic_matrix", "mtx"),
    "D": ("D", "dist", "dist_coeffs", "distCoeffs", "distortion_coefficients", "distortion", "distortions"),
    "R": ("Rot", "R", "rotation_matrix", "rotation", "rvec"),
    "T": ("T", "tvec", "translation", "t"),
    "size": ("image_size", "imageSize", "size"),
    "width": ("image_width", "width", "W"),
    "height": ("image_height", "height", "H"),
    "rms": ("avg_reprojection_error", "rms_px", "rms", "reprojection_error"),
}
_ALL_KEYS = sorted({key for keys in _KEYS.values() for key in keys}, key=len, reverse=True)
_STEREO_KEYS = ("M1", "D1", "M2", "D2")


def _node_value(node: Any) -> Any:
    """A ``cv2.FileNode`` as Python: matrices as arrays, maps as dicts, sequences as lists."""
    if node.isMap():
        keys = node.keys()
        if "data" in keys and ({"rows", "cols"} <= set(keys) or "sizes" in keys):
            matrix = node.mat()  # an opencv-matrix or opencv-nd-matrix node (YAML tag, XML type_id)
            return _node_value(node.getNode("data")) if matrix is None else matrix
        return {key: _node_value(node.getNode(key)) for key in keys}
    if node.isSeq():
        return [_node_value(node.at(index)) for index in range(node.size())]
    if node.isInt() or node.isReal():
        return node.real()
    if node.isString():
        return node.string()
    return None


def _plain_value(value: Any) -> Any:
    """A safe-loaded YAML value with ``{rows, cols, data}`` maps (ROS camera_info matrices) as flat data."""
    if isinstance(value, dict):
        if "data" in value and ({"rows", "cols"} <= set(value) or "sizes" in value):
            return value["data"]
        return {str(key): _plain_value(item) for key, item in value.items()}
    if isinstance(value, list):
        return [_plain_value(item) for item in value]
    return value


def _read_plain_yaml(path: Path) -> dict[str, Any] | None:
    """The top level of a YAML file without OpenCV's ``%YAML`` directive; None for OpenCV's own YAML."""
    text = read_text(path, "calibration", CalibrationImportError, MAX_YAML_BYTES)
    if text.lstrip().startswith("%YAML"):
        return None
    document = parse_yaml(text, str(path), CalibrationImportError)
    if not isinstance(document, dict) or not document:
        raise _error(path, "expected a YAML mapping of calibration keys")
    return {str(key): _plain_value(value) for key, value in document.items()}


def _read_filestorage(path: Path) -> dict[str, Any]:
    if not path.is_file():
        raise _error(path, "no such file")
    if path.suffix.lower() in (".yml", ".yaml"):
        plain = _read_plain_yaml(path)
        if plain is not None:
            return plain
    check_file_size(path, MAX_YAML_BYTES, "calibration", CalibrationImportError)  # before OpenCV parses it
    # OpenCV's parser raises cv2.error, which the Python binding re-raises as SystemError.
    try:
        storage = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
        if not storage.isOpened():
            raise _error(path, "cannot read it as an OpenCV FileStorage file (YAML, XML or JSON)")
        root = storage.root()
        entries = {key: _node_value(root.getNode(key)) for key in root.keys()}
        storage.release()
    except (cv2.error, SystemError) as exc:
        cause = exc.__cause__ if isinstance(exc, SystemError) and exc.__cause__ is not None else exc
        detail = str(cause).strip().splitlines()[-1] if str(cause).strip() else type(cause).__name__
        raise _error(path, f"not a valid OpenCV FileStorage file ({detail})") from exc
    if not entries:
        raise _error(path, "empty OpenCV FileStorage file")
    return entries


def _pick(fields: Mapping[str, Any], field_name: str) -> Any:
    key = _picked_key(fields, field_name)
    return None if key is None else fields[key]


def _picked_key(fields: Mapping[str, Any], field_name: str) -> str | None:
    return next((key for key in _KEYS[field_name] if key in fields), None)


def _scalar(value: Any, source: Path, what: str) -> float:
    array = _numbers(value, source, what, (1,))
    return float(array[0])


def _filestorage_record(
    name: str,
    fields: Mapping[str, Any],
    source: Path,
    where: str,
    field_sources: Mapping[str, Path] | None = None,
) -> _CameraRecord:
    """A camera from its fields (keys of :data:`_KEYS`).

    ``where`` locates the camera in error messages; ``field_sources`` maps a key to the file it came from
    when the fields were merged from several files (else ``source``).
    """

    def origin(field_name: str) -> Path:
        return (field_sources or {}).get(_picked_key(fields, field_name) or "", source)

    K = _pick(fields, "K")
    if K is None:
        raise _error(source, f"{where}: no camera matrix (one of {', '.join(_KEYS['K'])})")
    D = _pick(fields, "D")
    if D is None:
        raise _error(origin("K"), f"{where}: no distortion coefficients (one of {', '.join(_KEYS['D'])})")
    R, T = _pick(fields, "R"), _pick(fields, "T")
    if (R is None) != (T is None):
        given, missing = ("rotation", "translation") if T is None else ("translation", "rotation")
        raise _error(origin("R" if T is None else "T"), f"{where}: has a {given} but no {missing}")
    size = None
    if _pick(fields, "size") is not None:
        values = _numbers(_pick(fields, "size"), origin("size"), f"{where}: image size", (2,))
        size = _size(values[0], values[1], origin("size"), f"{where}: image size")
    elif _pick(fields, "width") is not None or _pick(fields, "height") is not None:
        if _pick(fields, "width") is None or _pick(fields, "height") is None:
            raise _error(origin("width"), f"{where}: has only one of the image width and height")
        size = _size(
            _scalar(_pick(fields, "width"), origin("width"), f"{where}: image width"),
            _scalar(_pick(fields, "height"), origin("height"), f"{where}: image height"),
            origin("width"),
            f"{where}: image size",
        )
    rms = _pick(fields, "rms")
    return _CameraRecord(
        name=name,
        source=origin("K"),
        K=_numbers(K, origin("K"), f"{where}: camera matrix", (9,)).reshape(3, 3),
        dist=_distortion(D, origin("D"), f"{where}: distortion"),
        R=None if R is None else _rotation(R, origin("R"), f"{where}: rotation"),
        t=None if T is None else _numbers(T, origin("T"), f"{where}: translation", (3,)),
        image_size=size,
        rms_px=None
        if rms is None or isinstance(rms, str)
        else _scalar(rms, origin("rms"), f"{where}: reprojection error"),
    )


def _split_suffix(key: str) -> tuple[str, str] | None:
    """``"K_cam0"`` -> ``("K", "cam0")``; None when the key is not ``<known key>_<name>``."""
    if key in _KEYS_SET:
        return None
    for base in _ALL_KEYS:
        if key.startswith(base + "_") and len(key) > len(base) + 1:
            return base, key[len(base) + 1 :]
    return None


_KEYS_SET = frozenset(_ALL_KEYS)


def _has_camera_fields(entries: Mapping[str, Any]) -> bool:
    return any(key in entries for key in _KEYS["K"])


def _read_opencv(paths: Sequence[Path]) -> list[_CameraRecord]:
    """Cameras of FileStorage files; see the module docstring and ``docs/import.md`` for the layouts."""
    files = [(path, _read_filestorage(path)) for path in paths]
    merged = {key: value for _, entries in files for key, value in entries.items()}
    if all(key in merged for key in _STEREO_KEYS) and not any(_split_suffix(key) for key in merged):
        return _stereo_records(files, merged)

    records: list[_CameraRecord] = []
    suffixed: dict[str, dict[str, Any]] = {}  # camera -> fields, over all files with K_<cam> style keys
    suffix_sources: dict[str, dict[str, Path]] = {}  # camera -> field key -> file
    listed_names: list[str] = []
    for path, entries in files:
        nodes = {key: value for key, value in entries.items() if isinstance(value, dict) and _has_camera_fields(value)}
        pairs = {key: _split_suffix(key) for key in entries}
        if nodes:
            records += [_filestorage_record(name, fields, path, f"camera {name!r}") for name, fields in nodes.items()]
        elif _has_camera_fields(entries):
            records.append(_filestorage_record(path.stem, entries, path, f"camera {path.stem!r}"))
        elif any(pairs.values()) or "names" in entries:
            names = entries.get("names")
            if names is not None:
                if not isinstance(names, list) or not all(isinstance(n, str | float) for n in names):
                    raise _error(path, "'names' must be a list of camera names")
                listed_names += [_name_text(n) for n in names if _name_text(n) not in listed_names]
            for key, pair in pairs.items():
                if pair is None:
                    continue
                base, name = pair
                if base not in suffixed.setdefault(name, {}):
                    suffixed[name][base] = entries[key]
                    suffix_sources.setdefault(name, {})[base] = path
        else:
            raise _error(
                path,
                "no camera found: expected a camera matrix key (" + ", ".join(_KEYS["K"]) + "), per-camera nodes "
                "or per-camera keys such as K_cam0",
            )
    if suffixed or listed_names:
        names = listed_names or [name for name, fields in suffixed.items() if _has_camera_fields(fields)]
        if not names:
            raise _error(paths[0], "per-camera keys found (e.g. R_cam0) but no camera matrix K_<camera>")
        for name in names:
            sources = suffix_sources.get(name, {})
            records.append(_filestorage_record(name, suffixed.get(name, {}), paths[0], f"camera {name!r}", sources))
    return records


def _name_text(name: str | float) -> str:
    """A camera name from a ``names`` list (FileStorage reads an unquoted ``1`` as the number 1.0)."""
    return str(int(name)) if isinstance(name, float) and name.is_integer() else str(name)


def _stereo_records(files: Sequence[tuple[Path, dict[str, Any]]], merged: Mapping[str, Any]) -> list[_CameraRecord]:
    """OpenCV ``stereo_calib`` output: cam1 is the world frame, cam2 is at ``x2 = R x1 + T``."""
    source = next(path for path, entries in files if "M1" in entries)
    extrinsics = next((path for path, entries in files if "R" in entries or "T" in entries), source)
    first = _filestorage_record("cam1", {"K": merged["M1"], "D": merged["D1"]}, source, "M1/D1")
    fields = {"K": merged["M2"], "D": merged["D2"]}
    fields.update({key: merged[key] for key in ("R", "T") if key in merged})
    second = _filestorage_record("cam2", fields, extrinsics, "M2/D2 with R/T")
    return [first, second]


# --------------------------------------------------------------------------------------------------
# handpose3d plain text

_HANDPOSE3D_INTRINSICS = re.compile(r"^c(\d+)\.dat$")
_HANDPOSE3D_EXTRINSICS = re.compile(r"^rot_trans_c(\d+)\.dat$")


def _read_labelled_numbers(path: Path) -> dict[str, np.ndarray]:
    """Sections ``label:`` followed by lines of numbers; a comment line (``#``) ends a section.

    The first section of each label wins: ``rot_trans_c1.dat`` repeats ``R:``/``T:`` after a comment for
    the cam0 -> cam1 transform, which is not a world -> camera pose.
    """
    text = read_text(path, "calibration", CalibrationImportError)
    sections: dict[str, list[float]] = {}
    current: list[float] | None = None
    skipping = False
    for number, line in enumerate(text.splitlines(), start=1):
        stripped = line.strip()
        if not stripped:
            continue
        if stripped.startswith("#"):
            current, skipping = None, True
            continue
        if stripped.endswith(":"):
            label = stripped[:-1].strip()
            skipping = label in sections
            current = None if skipping else sections.setdefault(label, [])
            continue
        if skipping:
            continue
        if current is None:
            raise _error(path, f"line {number}: numbers before any 'label:' line")
        try:
            current.extend(float(token) for token in stripped.split())
        except ValueError as exc:
            raise _error(path, f"line {number}: expected numbers, got {stripped[:40]!r}") from exc
    return {label: np.array(values) for label, values in sections.items()}


def _section(sections: Mapping[str, np.ndarray], label: str, path: Path, sizes: Sequence[int]) -> np.ndarray:
    if label not in sections:
        raise _error(path, f"no '{label}:' section")
    return _numbers(sections[label], path, f"'{label}:'", sizes)


def _handpose3d_files(paths: Sequence[Path]) -> dict[int, dict[str, Path]]:
    files: list[Path] = []
    for path in paths:
        if path.is_dir():
            files += sorted(path.iterdir())
        elif path.is_file():
            files.append(path)
        else:
            raise _error(path, "no such file or directory")
    cameras: dict[int, dict[str, Path]] = {}
    for path in files:
        for kind, pattern in (("intrinsics", _HANDPOSE3D_INTRINSICS), ("extrinsics", _HANDPOSE3D_EXTRINSICS)):
            match = pattern.match(path.name)
            if match:
                cameras.setdefault(int(match[1]), {})[kind] = path
        if path.suffix == ".dat" and not (
            _HANDPOSE3D_INTRINSICS.match(path.name) or _HANDPOSE3D_EXTRINSICS.match(path.name)
        ):
            raise _error(path, "not a handpose3d calibration file name (cN.dat or rot_trans_cN.dat)")
    if not cameras:
        raise _error(paths[0], "no handpose3d calibration files (cN.dat with rot_trans_cN.dat) found")
    return dict(sorted(cameras.items()))


def _read_handpose3d(paths: Sequence[Path]) -> list[_CameraRecord]:
    records = []
    for index, files in _handpose3d_files(paths).items():
        if "intrinsics" not in files:
            raise _error(files["extrinsics"], f"no matching c{index}.dat (intrinsics) beside it")
        if "extrinsics" not in files:
            raise _error(files["intrinsics"], f"no matching rot_trans_c{index}.dat (extrinsics) beside it")
        intrinsics = _read_labelled_numbers(files["intrinsics"])
        extrinsics = _read_labelled_numbers(files["extrinsics"])
        records.append(
            _CameraRecord(
                name=f"cam{index}",
                source=files["intrinsics"],
                K=_section(intrinsics, "intrinsic", files["intrinsics"], (9,)).reshape(3, 3),
                dist=_distortion(
                    _section(intrinsics, "distortion", files["intrinsics"], (4, 5, 8)),
                    files["intrinsics"],
                    "'distortion:'",
                ),
                R=orthonormalize_rotation(
                    _section(extrinsics, "R", files["extrinsics"], (9,)), files["extrinsics"], "'R:'"
                ),
                t=_section(extrinsics, "T", files["extrinsics"], (3,)),
            )
        )
    return records


# --------------------------------------------------------------------------------------------------
# mvcap YAML


def _read_mvcap(paths: Sequence[Path]) -> list[_CameraRecord]:
    records = []
    for path in paths:
        rig = load_rig(path)
        records += [_CameraRecord(c.name, path, c.K, c.dist, c.R, c.t, c.image_size, c.rms_px) for c in rig.cameras]
    return records


_READERS = {"anipose": None, "opencv": _read_opencv, "handpose3d": _read_handpose3d, "mvcap": _read_mvcap}


def _looks_like_mvcap(path: Path) -> bool:
    try:
        text = read_text(path, "calibration", CalibrationImportError, MAX_YAML_BYTES)
    except CalibrationImportError:
        return False
    if text.lstrip().startswith("%YAML"):
        return False  # the directive OpenCV writes and needs
    try:
        document = parse_yaml(text, str(path), CalibrationImportError)
    except CalibrationImportError:
        return False
    return isinstance(document, dict) and isinstance(document.get("cameras"), dict)


def detect_format(paths: Sequence[Path]) -> str:
    """The format of calibration files, from their names (and, for ``.yaml``, whether it is mvcap's).

    ``.toml`` -> anipose; ``.dat`` or a directory -> handpose3d; ``.yml``/``.yaml`` -> mvcap when it is a
    YAML mapping with ``cameras`` and without OpenCV's ``%YAML`` directive, else opencv; ``.xml``/``.json``
    -> opencv.

    Raises
    ------
    CalibrationImportError
        No paths, an unknown suffix, or files of different formats.
    """
    if not paths:
        raise CalibrationImportError("no calibration files given")
    formats = []
    for path in paths:
        suffix = path.suffix.lower()
        if path.is_dir() or suffix == ".dat":
            formats.append("handpose3d")
        elif suffix == ".toml":
            formats.append("anipose")
        elif suffix in (".yml", ".yaml"):
            formats.append("mvcap" if _looks_like_mvcap(path) else "opencv")
        elif suffix in (".xml", ".json"):
            formats.append("opencv")
        else:
            raise _error(
                path, f"cannot tell the calibration format from the name: pass --format ({', '.join(FORMATS)})"
            )
    if len(set(formats)) > 1:
        listing = ", ".join(f"{path.name} ({fmt})" for path, fmt in zip(paths, formats, strict=True))
        raise CalibrationImportError(f"calibration files of different formats: {listing}")
    return formats[0]


def _canonical_format(fmt: str | None, paths: Sequence[Path]) -> str:
    if fmt is None:
        return detect_format(paths)
    name = FORMAT_ALIASES.get(fmt.lower(), fmt.lower())
    if name not in FORMATS:
        choices = ", ".join([*FORMATS, *FORMAT_ALIASES])
        raise CalibrationImportError(f"--format must be one of {choices}, got {fmt!r}")
    return name


# --------------------------------------------------------------------------------------------------
# Public API


@dataclass(frozen=True, eq=False)
class ForeignCalibration:
    """Calibration files of another tool and how to read them (what ``mvcap import`` gets as options).

    Parameters
    ----------
    paths : sequence of path
        Files (or, for handpose3d, the directory holding ``cN.dat`` / ``rot_trans_cN.dat``).
    fmt : str, optional
        One of :data:`FORMATS` or :data:`FORMAT_ALIASES`; detected from the file names when None.
    unit : float, optional
        Metres per file unit of the translations; required when the files hold translations (all formats
        but mvcap's own, whose unit is metres).
    image_size : (int, int), optional
        ``(width, height)`` of the cameras whose files do not record it; must agree with files that do.

    Notes
    -----
    The files are read once, on first use (:attr:`camera_names`, :meth:`to_rig`).
    """

    paths: tuple[Path, ...]
    fmt: str | None = None
    unit: float | None = None
    image_size: tuple[int, int] | None = None
    _format: str = field(init=False, repr=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "paths", tuple(Path(path) for path in self.paths))
        object.__setattr__(self, "_format", _canonical_format(self.fmt, self.paths))
        if self.unit is not None:
            object.__setattr__(self, "unit", parse_unit(self.unit))
        if self.image_size is not None:
            size = tuple(self.image_size)
            if len(size) != 2 or not all(isinstance(v, int | np.integer) and v > 0 for v in size):
                raise CalibrationImportError(f"image_size must be (width, height) in pixels, got {self.image_size!r}")
            object.__setattr__(self, "image_size", (int(size[0]), int(size[1])))

    @property
    def format(self) -> str:
        """The canonical format name."""
        return self._format

    @cached_property
    def _records(self) -> list[_CameraRecord]:
        if self._format == "anipose":
            records = [record for path in self.paths for record in _read_anipose(path)]
        else:
            records = _READERS[self._format](self.paths)  # type: ignore[misc]
        if not records:
            raise _error(self.paths[0], "no cameras found")
        return records

    @property
    def camera_names(self) -> list[str]:
        """Camera names in file order (see ``docs/import.md`` for each format's naming rule)."""
        return [record.name for record in self._records]

    @property
    def unsized_cameras(self) -> list[str]:
        """Cameras whose image size neither the files nor :attr:`image_size` give."""
        return [record.name for record in self._records if record.image_size is None and self.image_size is None]

    def to_rig(self, video_sizes: Mapping[str, tuple[int, int]] | None = None) -> Rig:
        """The rig in metres, OpenCV world -> camera convention.

        Parameters
        ----------
        video_sizes : mapping of str to (int, int), optional
            Frame sizes of the cameras' videos: the image size of cameras for which the files and
            :attr:`image_size` give none.

        Raises
        ------
        CalibrationImportError
            Missing ``unit`` or image size, conflicting image sizes, cameras without extrinsics (more than one),
            or invalid camera parameters; the message names the file.
        """
        records = self._records
        self._check_unit(records)
        scale = 1.0 if self.unit is None else self.unit
        without_pose = [record for record in records if record.R is None]
        if len(without_pose) > 1:
            names = ", ".join(record.name for record in without_pose)
            raise _error(
                without_pose[0].source,
                f"cameras {names} have no extrinsics (rotation, translation); only one camera may lack them "
                "(it is then the world frame)",
            )
        # Refused here, not by a later command: a rig nothing can use must not be written.
        check_camera_names([record.name for record in records], str(self.paths[0]), CalibrationImportError)
        cameras = []
        for record in records:
            size = self._image_size(record, video_sizes)
            try:
                cameras.append(
                    Camera(
                        name=record.name,
                        image_size=size,
                        K=record.K,
                        dist=record.dist,
                        R=np.eye(3) if record.R is None else record.R,
                        t=np.zeros(3) if record.t is None else record.t * scale,
                        rms_px=record.rms_px,
                    )
                )
            except CalibrationError as exc:
                raise _error(record.source, str(exc)) from exc
        try:
            return Rig(cameras)
        except CalibrationError as exc:
            raise _error(self.paths[0], str(exc)) from exc

    def _check_unit(self, records: Sequence[_CameraRecord]) -> None:
        if self._format in _METRIC_FORMATS:
            if self.unit is not None and self.unit != 1.0:
                raise _error(self.paths[0], f"{self._format} calibrations are in metres by definition: drop --unit")
            return
        if self.unit is None and any(record.t is not None for record in records):
            raise _error(
                self.paths[0], f"{self._format} calibrations do not record the unit of their translations: {_UNIT_HINT}"
            )

    def _image_size(self, record: _CameraRecord, video_sizes: Mapping[str, tuple[int, int]] | None) -> tuple[int, int]:
        if record.image_size is not None:
            if self.image_size is not None and self.image_size != record.image_size:
                raise _error(
                    record.source,
                    f"camera {record.name!r} has image size {_size_text(record.image_size)} but --image-size says "
                    f"{_size_text(self.image_size)}",
                )
            return record.image_size
        if self.image_size is not None:
            return self.image_size
        if video_sizes is not None and record.name in video_sizes:
            return tuple(int(v) for v in video_sizes[record.name])  # type: ignore[return-value]
        raise _error(
            record.source,
            f"the {self._format} files do not record the image size of camera {record.name!r}: pass --image-size "
            "WxH (the size of the images the calibration was made on), or import it together with the videos",
        )


def _size_text(size: tuple[int, int]) -> str:
    return f"{size[0]}x{size[1]}"


def import_calibration(
    paths: Sequence[Path],
    fmt: str | None = None,
    unit: float | None = None,
    image_size: tuple[int, int] | None = None,
    *,
    video_sizes: Mapping[str, tuple[int, int]] | None = None,
) -> Rig:
    """Read a foreign calibration into a rig (metres, ``x_cam = R x_world + t``).

    Parameters
    ----------
    paths : sequence of path
        Calibration files (handpose3d: the directory or its ``.dat`` files).
    fmt : str, optional
        ``anipose`` (also ``freemocap``, ``pose2sim``), ``opencv`` (also ``easymocap``), ``handpose3d`` or
        ``mvcap``; detected from the file names when None (:func:`detect_format`).
    unit : float, optional
        Metres per file unit of the translations (0.001 for mm); required for all formats but ``mvcap``.
    image_size : (int, int), optional
        ``(width, height)`` for formats that do not record it (handpose3d, OpenCV stereo).
    video_sizes : mapping of str to (int, int), optional
        Last resort for the image size: each camera's video frame size.

    Returns
    -------
    Rig
        Cameras in file order; rotations re-orthonormalised (:func:`orthonormalize_rotation`).

    Raises
    ------
    CalibrationImportError
        One line naming the file and the problem.
    """
    return ForeignCalibration(tuple(paths), fmt, unit, image_size).to_rig(video_sizes)
