"""A real two-camera hand recording end to end: video import, MediaPipe detection, the default video pipeline.

Run: ``python benchmarks/real_video.py [--data ../shared/data/handpose3d_stereo_hands] [--unit 0.0435]``; needs
the mediapipe extra and ``mvcap models fetch``. Prints a table, refreshes its section of benchmarks/results.md and
writes ``docs/real_video_strip.png`` (the fitted skeleton reprojected over frames of both videos).

The recording (handpose3d by T. Batpurev, MIT; see its SOURCE.md): two 720x720 webcams, 378 frames at 30 fps, one
right hand, and a calibration whose translation unit is not stated. Scale-free figures (frames solved, pixels,
coefficients of variation) do not depend on it. For the millimetre settings of the pipeline (the 20 mm truncation
radius) the unit is estimated from the hand itself: with the unit taken as 1 cm, mvcap's median hand model has a
palm 0.23 times the generic adult palm, so one unit is about 0.01 / 0.23 = 0.0435 m (plausibly the author's
calibration-board square). That is an estimate, and it is stated as such.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import cv2
import numpy as np

from mvcap.formats.mcap_io import McapReader
from mvcap.formats.session import Session
from mvcap.hand.model import BONES, KEYPOINT_NAMES
from mvcap.pipeline.replay import read_run_topic

from _report import machine, table, update_section

REPO = Path(__file__).resolve().parents[1]
DEFAULT_DATA = REPO.parent / "shared" / "data" / "handpose3d_stereo_hands"
STRIP = REPO / "docs" / "real_video_strip.png"
STRIP_FRAMES = (60, 150, 240, 330)


def run_cli(*args: str) -> float:
    """Run ``mvcap ARGS`` and return its wall time in seconds (Python start-up included)."""
    started = time.perf_counter()
    subprocess.run([sys.executable, "-m", "mvcap.cli", *args], check=True, stdout=subprocess.DEVNULL,
                   stderr=subprocess.DEVNULL)
    return time.perf_counter() - started


def bone_lengths(points: np.ndarray) -> np.ndarray:
    """Bone lengths per frame, shape (F, 20), from keypoints (F, 21, 3); NaN where an end is missing."""
    bones = np.array(BONES)
    return np.linalg.norm(points[:, bones[:, 0]] - points[:, bones[:, 1]], axis=-1)


def coefficient_of_variation(lengths: np.ndarray) -> np.ndarray:
    """Per bone, standard deviation over mean of the lengths seen (F, B) -> (B,)."""
    return np.nanstd(lengths, axis=0) / np.nanmean(lengths, axis=0)


def _around(image: np.ndarray, pixels: np.ndarray, margin: float = 0.35, smallest: int = 240) -> np.ndarray:
    """A square crop of the image around pixels (N, 2), with a margin; the whole image if they are off it."""
    height, width = image.shape[:2]
    low, high = np.nanmin(pixels, axis=0), np.nanmax(pixels, axis=0)
    side = int(min(max(smallest, (1 + 2 * margin) * np.max(high - low)), width, height))
    centre = (low + high) / 2
    x0 = int(np.clip(centre[0] - side / 2, 0, width - side))
    y0 = int(np.clip(centre[1] - side / 2, 0, height - side))
    return image[y0:y0 + side, x0:x0 + side]


def draw_strip(session_path: Path, detected: np.ndarray, states: dict, out: Path, tile: int = 240) -> None:
    """Detections (F, C, 21, 2) and the fitted hand (the /solve/state batch) over frames of every camera."""
    session = Session.open(session_path)
    rig = session.rig
    rows = []
    for c, camera in enumerate(rig.cameras):
        images = [cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
                  for _, data, _ in session.iter_images(camera.name)]
        tiles = []
        for frame in STRIP_FRAMES:
            image = images[frame].copy()
            points = detected[frame, c]
            for u, v in points[np.isfinite(points[:, 0])]:
                cv2.circle(image, (round(u), round(v)), 4, (0, 200, 255), -1, cv2.LINE_AA)
            if states["solved"][frame]:
                fitted = camera.project(states["keypoints"][frame])
                for a, b in BONES:
                    cv2.line(image, tuple(np.round(fitted[a]).astype(int)), tuple(np.round(fitted[b]).astype(int)),
                             (60, 255, 60), 2, cv2.LINE_AA)
                image = _around(image, fitted)
            cv2.putText(image, f"{camera.name} frame {frame}", (8, 22), cv2.FONT_HERSHEY_SIMPLEX, 0.6,
                        (255, 255, 255), 2, cv2.LINE_AA)
            tiles.append(cv2.resize(image, (tile, tile), interpolation=cv2.INTER_AREA))
        rows.append(np.hstack(tiles))
    ok, png = cv2.imencode(".png", np.vstack(rows), [cv2.IMWRITE_PNG_COMPRESSION, 9])
    assert ok
    out.write_bytes(png.tobytes())


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", type=Path, default=DEFAULT_DATA)
    parser.add_argument("--unit", default="0.0435", help="metres per calibration unit (estimate: module docstring)")
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory() as folder:
        session, run = Path(folder) / "session.mcap", Path(folder) / "run"
        import_s = run_cli("import", "videos", str(args.data / "media"), "--calib",
                           str(args.data / "camera_parameters"), "--unit", args.unit, "-o", str(session))
        process_s = run_cli("process", str(session), "-o", str(run))
        reader = McapReader(run / "run.mcap")
        n_cameras = len(Session.open(session).cameras)
        detected = read_run_topic(reader, "/keypoints2d/detections", n_cameras)["points"]
        points3d = read_run_topic(reader, "/triangulate/points3d", n_cameras)["points"]
        states = read_run_topic(reader, "/solve/state", n_cameras)
        metrics = [m for _, _, m in reader.iter_messages(["/metrics"])]
        log = (run / "run.log").read_text()
        draw_strip(session, detected, states, STRIP)

    seen_by_both = np.all(np.isfinite(detected[:, :, 0, 0]), axis=1)
    solved = states["solved"]
    reprojection = np.array([np.nan if m["reproj_err_px"] is None else m["reproj_err_px"] for m in metrics])
    fitted = states["keypoints"]  # NaN where not solved
    triangulated_cv = coefficient_of_variation(bone_lengths(points3d))
    fitted_cv = coefficient_of_variation(bone_lengths(fitted[solved]))

    def stage_seconds(slot: str) -> float:
        line = next(line for line in log.splitlines() if f"stage {slot} " in line)
        return float(line.split(f"stage {slot}")[1].split()[0])

    detection_s = stage_seconds("keypoints2d")
    n_frames, n_cameras = detected.shape[:2]
    rest_s = sum(stage_seconds(slot) for slot in ("undistort", "triangulate", "hand_model", "solve", "export"))
    summary = [
        ["frames", f"{n_frames} ({n_cameras} cameras)"],
        ["frames with the hand detected in both views", f"{int(seen_by_both.sum())}"],
        ["of those, solved", f"{int((solved & seen_by_both).sum())} ({100 * np.mean(solved[seen_by_both]):.1f} %)"],
        ["reprojection error of the fitted hand, px (median / p95 of frames)",
         f"{np.nanmedian(reprojection):.2f} / {np.nanpercentile(reprojection, 95):.2f}"],
        ["bone length CV, triangulated keypoints (median / max over the 20 bones)",
         f"{np.nanmedian(triangulated_cv):.3f} / {np.nanmax(triangulated_cv):.3f}"],
        ["bone length CV, fitted model (median / max)",
         f"{np.nanmedian(fitted_cv):.1e} / {np.nanmax(fitted_cv):.1e}"],
        ["detection (MediaPipe, 1 thread)", f"{n_frames * n_cameras / detection_s:.1f} images/s "
         f"({n_frames / detection_s:.1f} frames/s)"],
        ["the other stages (undistort, triangulate, model, solve, export)", f"{n_frames / rest_s:.0f} frames/s"],
        ["`mvcap import videos` / `mvcap process` wall time (start-up included)",
         f"{import_s:.1f} s / {process_s:.1f} s"],
    ]
    worst = np.argsort(triangulated_cv)[::-1][:3]
    bones = ", ".join(f"{KEYPOINT_NAMES[BONES[b][0]]}-{KEYPOINT_NAMES[BONES[b][1]]} {triangulated_cv[b]:.2f}"
                      for b in worst)
    text = (
        "## A real two-camera recording (`benchmarks/real_video.py`)\n\n"
        f"handpose3d stereo videos (2 x 720x720, 30 fps, one right hand), imported with `mvcap import videos "
        f"--unit {args.unit}` and processed with the default video pipeline (`pipelines/hand_video.yaml`: MediaPipe "
        f"hand landmarker in VIDEO mode, robust triangulation, LMS palm pose, GA IK). Machine: {machine()}.\n\n"
        + table(["figure", "value"], summary)
        + f"\n\nThe bones that vary most in the triangulated keypoints: {bones}. The fitted model's bones are rigid "
        "segments of the subject's measured hand, so their lengths are constant by construction (the CV above is "
        "rounding); the triangulated CV is what MediaPipe's keypoints and two-view triangulation leave. "
        "Frames the hand is not detected in both views are not solved (the first frames, before the hand enters). "
        "The unit of the calibration is an estimate from the hand's size (script docstring); the scale-free figures "
        "do not depend on it. `docs/real_video_strip.png` shows the fitted skeleton (green) and the detections "
        "(orange) on frames of both videos.\n"
    )
    print(text)
    update_section("real_video", text)


if __name__ == "__main__":
    main()
