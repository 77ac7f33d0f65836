"""Accuracy of a pipeline against the simulator's ground truth, on the bundled demo session.

Run: ``python benchmarks/accuracy.py [--pipeline pipelines/hand_multicam_ls.yaml ...] [--session S.mcap]``;
prints a table and refreshes its section of benchmarks/results.md. Figures are per-frame errors over all
frames of the session (the pipeline's own /metrics topic), summarised by median, 95th percentile and mean.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import numpy as np

from mvcap.formats.mcap_io import McapReader
from mvcap.pipeline.runner import load_pipeline, process_session

from _report import machine, table, update_section

REPO = Path(__file__).resolve().parents[1]
FIGURES = [
    ("mpjpe_mm", "MPJPE (mm)"),
    ("palm_rotation_error_deg", "palm rotation error (deg)"),
    ("palm_translation_error_mm", "palm translation error (mm)"),
    ("joint_rmse_deg", "joint-angle RMSE (deg)"),
    ("reproj_err_px", "reprojection error (px)"),
]


def evaluate(session: Path, pipeline_path: Path) -> tuple[dict[str, np.ndarray], int, int]:
    with tempfile.TemporaryDirectory() as folder:
        summary = process_session(session, Path(folder) / "run", load_pipeline(pipeline_path), show_progress=False)
        rows = [m for _, _, m in McapReader(Path(folder) / "run" / "run.mcap").iter_messages(["/metrics"])]
    values = {key: np.array([r[key] if r[key] is not None else np.nan for r in rows], float) for key, _ in FIGURES}
    return values, summary.frames_solved, summary.frames_total


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--session", type=Path, default=REPO / "sample_logs" / "demo.mcap")
    parser.add_argument("--pipeline", type=Path, action="append",
                        help="pipeline YAML (repeatable; default: the LS baseline and the default pipeline)")
    args = parser.parse_args(argv)
    pipelines = args.pipeline or [REPO / "pipelines" / name for name in ("hand_multicam_ls.yaml", "hand_multicam.yaml")]
    rows = []
    for path in pipelines:
        values, solved, total = evaluate(args.session, path)
        for key, label in FIGURES:
            v = values[key][np.isfinite(values[key])]
            rows.append([path.stem, label, f"{np.median(v):.2f}", f"{np.percentile(v, 95):.2f}", f"{v.mean():.2f}",
                         f"{solved}/{total}"])
    text = (
        "## Accuracy vs ground truth (`benchmarks/accuracy.py`)\n\n"
        f"Session `{args.session.relative_to(REPO) if args.session.is_relative_to(REPO) else args.session}` "
        "(4 cameras, 1 px noise, 5 % gross outliers, 2 % dropout, palm occlusion, per-camera jitter; "
        f"see docs/simulator.md). Machine: {machine()}.\n\n"
        + table(["pipeline", "figure", "median", "p95", "mean", "frames solved"], rows)
        + "\n\nThe LS baseline takes every detection at face value: the gross outliers reach the triangulated points "
        "and, through the least-squares pose and IK, the whole hand (the paper's point about LS). The default pipeline "
        "triangulates robustly (the outliers are dropped per view), then alternates the LMS palm pose and the GA "
        "inverse kinematics on one robust error (docs/solve.md); the IK comparison (GA, GA + LM, LM; all keypoints "
        "and fingertips only; the hard case) is in the `ik` section below.\n"
    )
    print(text)
    update_section("accuracy", text)


if __name__ == "__main__":
    sys.exit(main())
