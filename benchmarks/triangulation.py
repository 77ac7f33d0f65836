"""Robust triangulation: speed and accuracy of mvcap against plain DLT and aniposelib (issue 5).

Data (seeded): random hands (21 keypoints each) near the workspace centre of ``mvcap.sim.rig.make_rig``
(4 cameras unless stated), projected with lens distortion, 1 px Gaussian noise, and gross outliers in two
variants: "far" moves 20 % of the detections 30-200 px in a random direction; "simulator" is
:func:`mvcap.sim.detections.simulate_detections` with 20 % outliers of its three kinds (random point in the
hand's box, neighbouring finger, mirrored across the hand's axis), no dropout, occlusion or jitter.

Methods on the same pixels: ``triangulate_robust`` (mvcap, default options), ``triangulate_rig`` (mvcap's
plain DLT over all views) and, when aniposelib is importable (run with the peers' venv, see
``benchmarks/peers.md``), ``CameraGroup.triangulate_ransac`` (pixel input, ``undistort=True``; with
``undistort=False`` it returns all NaN) and ``CameraGroup.triangulate`` (its DLT over all views).
aniposelib's RANSAC is a Python loop over points and camera subsets (2^C of them), so it gets only
``--peer-points`` points (the first ones of the same data; a fifth of them with 8 cameras); error
figures of every method are computed on that same subset too, speeds on each method's own run. Every
time is the median of ``--repeats`` runs (``--peer-repeats`` for the RANSAC) after one untimed warm-up
call per method (numba and jax compile on aniposelib's first call; the RANSAC's warm-up is on 20
points). One thread (BLAS, numba) for every method.

Run::

    /work/peers-venv/bin/python benchmarks/triangulation.py            # refreshes results.md
    .venv/bin/python benchmarks/triangulation.py --no-write            # without aniposelib, print only
"""

from __future__ import annotations

import os

for variable in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS"):
    os.environ[variable] = "1"  # one core for every method

import argparse  # noqa: E402
import time  # noqa: E402
from collections.abc import Callable  # noqa: E402
from dataclasses import dataclass  # noqa: E402

import cv2  # noqa: E402
import numpy as np  # noqa: E402
from scipy.spatial.transform import Rotation  # noqa: E402

from mvcap.geometry.camera import Rig  # noqa: E402
from mvcap.geometry.triangulation import triangulate_rig, triangulate_robust  # noqa: E402
from mvcap.hand.model import HandModel, forward_kinematics  # noqa: E402
from mvcap.sim.config import SimulationConfig  # noqa: E402
from mvcap.sim.detections import simulate_detections  # noqa: E402
from mvcap.sim.rig import WORKSPACE_CENTER, make_rig  # noqa: E402

from _report import machine, table, update_section  # noqa: E402

TARGET_SPEEDUP = 100.0


@dataclass(frozen=True)
class Dataset:
    label: str
    rig: Rig
    truth: np.ndarray  # (N, 3) world points, m
    pixels: np.ndarray  # (N, C, 2) detections, NaN missing
    outlier: np.ndarray  # (N, C) bool


def hand_points(n_hands: int, seed: int) -> np.ndarray:
    """Keypoints of ``n_hands`` random hands within 5 cm of the workspace centre, shape (n_hands, 21, 3)."""
    rng = np.random.default_rng(seed)
    rotation = Rotation.random(n_hands, random_state=seed).as_matrix()
    translation = WORKSPACE_CENTER + rng.uniform(-0.05, 0.05, (n_hands, 3))
    return forward_kinematics(HandModel.default(), rng.uniform(0.0, 0.8, (n_hands, 20)), rotation, translation)


def far_outliers(rig: Rig, n_hands: int, seed: int, fraction: float = 0.2) -> Dataset:
    rng = np.random.default_rng(seed)
    truth = hand_points(n_hands, seed).reshape(-1, 3)
    pixels = np.moveaxis(rig.project(truth), 0, -2) + rng.normal(0.0, 1.0, (len(truth), len(rig), 2))
    outlier = rng.random(pixels.shape[:-1]) < fraction
    angle = rng.uniform(0.0, 2 * np.pi, outlier.shape)
    radius = rng.uniform(30.0, 200.0, outlier.shape)
    offset = radius[..., None] * np.stack([np.cos(angle), np.sin(angle)], axis=-1)
    pixels = np.where(outlier[..., None], pixels + offset, pixels)
    return Dataset(f"far, {len(rig)} cams", rig, truth, pixels, outlier)


def simulator_outliers(rig: Rig, n_hands: int, seed: int, fraction: float = 0.2) -> Dataset:
    truth = hand_points(n_hands, seed)
    config = SimulationConfig(noise_px=1.0, outlier_fraction=fraction, dropout=0.0, occlusion=False, jitter_ms=0.0)
    detections = simulate_detections(rig, truth, config, np.random.default_rng(seed))
    pixels = np.moveaxis(detections.points, 0, -2).reshape(-1, len(rig), 2)
    outlier = np.moveaxis(detections.outlier, 0, -1).reshape(-1, len(rig))
    return Dataset(f"simulator, {len(rig)} cams", rig, truth.reshape(-1, 3), pixels, outlier)


def aniposelib_group(rig: Rig):  # -> aniposelib.cameras.CameraGroup | None
    try:
        from aniposelib.cameras import Camera as AniposeCamera
        from aniposelib.cameras import CameraGroup
    except ImportError:
        return None
    cameras = [
        AniposeCamera(name=c.name, size=c.image_size, matrix=c.K.copy(), dist=np.resize(c.dist8[:5], 5),
                      rvec=cv2.Rodrigues(c.R)[0].ravel(), tvec=c.t.copy())
        for c in rig.cameras
    ]
    return CameraGroup(cameras)


def timed(function: Callable[[], object], repeats: int, warm_up: Callable[[], object] | None = None):
    """Result of the last call and the median wall time (s) of ``repeats`` calls after a warm-up call."""
    (warm_up or function)()
    samples = []
    for _ in range(repeats):
        start = time.perf_counter()
        result = function()
        samples.append(time.perf_counter() - start)
    return result, float(np.median(samples))


def error_figures(points: np.ndarray, truth: np.ndarray) -> tuple[float, float, float]:
    """Median and p95 3D error (mm) over the points a method returned, and the share it returned."""
    found = np.all(np.isfinite(points), axis=-1)
    errors = 1e3 * np.linalg.norm(points[found] - truth[found], axis=-1)
    if not found.any():
        return float("nan"), float("nan"), 0.0
    return float(np.median(errors)), float(np.percentile(errors, 95)), float(found.mean())


def compare(dataset: Dataset, peer_points: int, repeats: int, peer_repeats: int) -> tuple[list[list[str]], dict]:
    # figures[name] = (points/s, median mm, p95 mm, share returned, points of the first peer_points)
    """Rows of the comparison table for one data set, and the robust/RANSAC figures for the verdict."""
    rig, pixels, truth = dataset.rig, dataset.pixels, dataset.truth
    n_sub = min(peer_points, len(truth))
    group = aniposelib_group(rig)
    methods: list[tuple[str, Callable[[np.ndarray], np.ndarray], bool]] = [
        ("mvcap triangulate_robust", lambda p: triangulate_robust(rig, p).points, False),
        ("mvcap plain DLT (triangulate_rig)", lambda p: triangulate_rig(rig, p), False),
    ]
    if group is not None:
        methods += [
            ("aniposelib triangulate_ransac", lambda p: group.triangulate_ransac(
                np.ascontiguousarray(np.moveaxis(p, 1, 0)), undistort=True, min_cams=2)[0], True),
            ("aniposelib triangulate (DLT)", lambda p: group.triangulate(
                np.ascontiguousarray(np.moveaxis(p, 1, 0)), undistort=True), False),
        ]
    rows, figures = [], {}
    for name, method, slow in methods:
        data = pixels[:n_sub] if slow else pixels
        # The RANSAC warms up on a few points (it compiles per subset size); jax compiles per array shape,
        # so the others warm up on the timed data itself.
        result, seconds = timed(lambda m=method, d=data: m(d), peer_repeats if slow else repeats,
                                warm_up=(lambda m=method: m(pixels[:20])) if slow else None)
        subset_points = result[:n_sub]
        median, p95, share = error_figures(subset_points, truth[:n_sub])
        full_median, full_p95, _ = error_figures(result, truth[: len(result)])
        rate = len(data) / seconds
        figures[name] = (rate, median, p95, share, subset_points)
        rows.append([dataset.label, name, f"{len(data):,}", f"{rate:,.0f}", f"{median:.2f}", f"{p95:.2f}",
                     f"{100 * share:.1f}", f"{full_median:.2f} / {full_p95:.2f}" if not slow else "-"])
        print(" | ".join(rows[-1]), flush=True)
    return rows, figures


def camera_scaling(repeats: int) -> list[list[str]]:
    """triangulate_robust's time per point with 2-16 cameras, 28 pairs (all of <= 8 cameras)."""
    rows = []
    for n_cameras in (2, 4, 8, 16):
        dataset = far_outliers(make_rig(n_cameras, seed=3), 500, seed=20 + n_cameras,
                               fraction=0.2 if n_cameras > 2 else 0.0)
        for max_pairs in (6, 28):
            result, seconds = timed(lambda d=dataset, m=max_pairs: triangulate_robust(d.rig, d.pixels, max_pairs=m),
                                    repeats)
            median, p95, share = error_figures(result.points, dataset.truth)
            pairs = min(max_pairs, n_cameras * (n_cameras - 1) // 2)
            rows.append([str(n_cameras), str(max_pairs), str(pairs), f"{len(dataset.truth):,}",
                         f"{seconds / len(dataset.truth) * 1e6:.2f}",
                         f"{seconds / len(dataset.truth) * 1e6 / n_cameras:.2f}",
                         f"{median:.2f}", f"{p95:.2f}", f"{100 * share:.1f}"])
            print(" | ".join(rows[-1]), flush=True)
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--hands", type=int, default=500, help="hands per data set (21 points each)")
    parser.add_argument("--peer-points", type=int, default=1050,
                        help="points given to aniposelib's RANSAC with 4 cameras (a fifth with 8)")
    parser.add_argument("--repeats", type=int, default=5, help="timed runs per method (median)")
    parser.add_argument("--peer-repeats", type=int, default=3, help="timed runs of aniposelib's RANSAC")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--no-write", action="store_true", help="print only; do not update results.md")
    args = parser.parse_args()

    rig4 = make_rig(4)
    datasets = [
        far_outliers(rig4, args.hands, args.seed),
        simulator_outliers(rig4, args.hands, args.seed + 1),
        far_outliers(make_rig(8, seed=1), args.hands, args.seed + 2),
    ]
    have_peer = aniposelib_group(rig4) is not None
    rows, verdicts = [], []
    for dataset in datasets:
        peer_points = args.peer_points if len(dataset.rig) <= 4 else args.peer_points // 5
        dataset_rows, figures = compare(dataset, peer_points, args.repeats, args.peer_repeats)
        rows += dataset_rows
        if have_peer:
            ours, theirs = figures["mvcap triangulate_robust"], figures["aniposelib triangulate_ransac"]
            speedup = ours[0] / theirs[0]
            accurate = ours[1] <= theirs[1] and ours[2] <= theirs[2]
            met = speedup >= TARGET_SPEEDUP and accurate
            both = np.all(np.isfinite(ours[4]), axis=-1) & np.all(np.isfinite(theirs[4]), axis=-1)
            subset_truth = dataset.truth[: len(both)]
            ours_both = error_figures(np.where(both[:, None], ours[4], np.nan), subset_truth)
            theirs_both = error_figures(np.where(both[:, None], theirs[4], np.nan), subset_truth)
            verdicts.append(
                f"- {dataset.label}: {speedup:,.0f}x the points/s of `triangulate_ransac`; median/p95 "
                f"{ours[1]:.2f}/{ours[2]:.2f} mm vs {theirs[1]:.2f}/{theirs[2]:.2f} mm over the points each "
                f"returned ({100 * ours[3]:.1f} % vs {100 * theirs[3]:.1f} %), "
                f"{ours_both[0]:.2f}/{ours_both[1]:.2f} vs {theirs_both[0]:.2f}/{theirs_both[1]:.2f} mm over the "
                f"{100 * ours_both[2]:.1f} % both returned: **{'met' if met else 'NOT met'}**"
            )
    scaling = camera_scaling(args.repeats)

    header = ["data", "method", "points", "points/s", "median mm", "p95 mm", "% returned",
              "all points: median / p95 mm"]
    scaling_header = ["cameras", "max_pairs", "pairs used", "points", "us/point", "us/(point x camera)",
                      "median mm", "p95 mm", "% returned"]
    peer_note = (
        "aniposelib 0.8.0 from the peers' venv (`benchmarks/peers.md`)." if have_peer
        else "aniposelib was not importable in this run, so only mvcap's methods are listed."
    )
    text = (
        "## Robust triangulation (`benchmarks/triangulation.py`)\n\n"
        f"Machine: {machine()}; one thread for every method; median of {args.repeats} runs "
        f"({args.peer_repeats} for aniposelib's RANSAC) after a warm-up call. {peer_note} 1 px noise, 20 % gross "
        "outliers (\"far\": 30-200 px off in a random direction; \"simulator\": `simulate_detections`' box, "
        f"neighbouring-finger and mirrored outliers). Errors over the first {args.peer_points:,} points of each data "
        "set (the ones aniposelib's RANSAC gets), among the points each method returned; the last column is over "
        "all points.\n\n"
        + table(header, rows)
        + "\n\n"
        + (f"Target: at least {TARGET_SPEEDUP:.0f}x the points/s of `triangulate_ransac` with equal or lower "
           "error:\n\n" + "\n".join(verdicts) + "\n\n" if have_peer else "")
        + "Cost against the number of cameras (`triangulate_robust`, \"far\" outliers, none for 2 cameras). "
        "With a fixed budget (`max_pairs=6`) the time per point and camera stays about constant from 4 to 16 "
        "cameras, i.e. the cost is linear in the cameras; the default budget of 28 pairs covers every pair of up "
        "to 8 cameras.\n\n"
        + table(scaling_header, scaling)
        + "\n"
    )
    print(text)
    if not args.no_write:
        update_section("triangulation", text)


if __name__ == "__main__":
    main()
