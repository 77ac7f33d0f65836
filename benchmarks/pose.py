"""Palm pose robustness: LS vs LMS (Wu & Huang 1999, Sec. 3.2) under gross outliers and an out-of-date model.

* Breakdown: median palm rotation/translation error vs the fraction of keypoints replaced by gross outliers
  (3-10 cm away), 0..60 %, observed = true keypoints + ~1 mm 3D noise (1 px at ~0.8 m).
* Out-of-date model (the paper's experiment): the model's joint angles are all 0 while index, middle and
  ring finger flex and abduct by a growing amplitude.
* Timing of :func:`mvcap.geometry.pose.lms_rigid` for one frame (N = 21) with the default 35 and with 200 subsets.

Run: ``python benchmarks/pose.py``; prints a table, writes ``benchmarks/pose_breakdown.png`` and
``benchmarks/pose_model_out_of_date.png`` and refreshes the ``pose`` section of benchmarks/results.md.
"""

from __future__ import annotations

import os

for variable in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[variable] = "1"  # one core, as the pipeline runs

from pathlib import Path  # noqa: E402

import matplotlib  # noqa: E402

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from scipy.spatial.transform import Rotation  # noqa: E402

from mvcap.files import atomic_path  # noqa: E402
from mvcap.geometry.pose import lms_rigid  # noqa: E402
from mvcap.hand.model import JOINT_LIMITS, HandModel, forward_kinematics  # noqa: E402
from mvcap.hand.palm_pose import lms_palm_pose, ls_palm_pose  # noqa: E402
from mvcap.sim.rig import WORKSPACE_CENTER  # noqa: E402

from _report import machine, median_time, table, update_section  # noqa: E402

HAND = HandModel.default()
NOISE_M = 1e-3 / np.sqrt(3.0)
TRIALS = 200
HERE = Path(__file__).parent


def rotation_error_deg(estimated: np.ndarray, truth: np.ndarray) -> float:
    return float(np.degrees(Rotation.from_matrix(estimated @ truth.T).magnitude()))


def errors(truth_rotation, truth_translation, rotation, translation) -> list[float]:
    return [rotation_error_deg(rotation, truth_rotation), 1e3 * float(np.linalg.norm(translation - truth_translation))]


def breakdown(fraction: float, rng: np.random.Generator) -> np.ndarray:
    """Median [LS, LMS] x [rotation deg, translation mm] over TRIALS random hands."""
    rows = []
    for trial in range(TRIALS):
        angles = HAND.expand(HAND.free(rng.uniform(JOINT_LIMITS[:, 0], JOINT_LIMITS[:, 1]) * 0.5))
        rotation = Rotation.random(random_state=rng).as_matrix()
        translation = WORKSPACE_CENTER + rng.uniform(-0.1, 0.1, 3)
        observed = forward_kinematics(HAND, angles, rotation, translation) + rng.normal(0.0, NOISE_M, (21, 3))
        chosen = rng.choice(21, round(fraction * 21), replace=False)
        directions = rng.normal(size=(chosen.size, 3))
        directions /= np.linalg.norm(directions, axis=1, keepdims=True)
        observed[chosen] += directions * rng.uniform(0.03, 0.10, (chosen.size, 1))
        lms = lms_palm_pose(HAND, angles, observed, seed=trial)
        rows.append(
            [errors(rotation, translation, *ls_palm_pose(HAND, angles, observed)),
             errors(rotation, translation, lms.rotation, lms.translation)]
        )  # fmt: skip
    return np.median(np.array(rows), axis=0)


def out_of_date(amplitude_deg: float, rng: np.random.Generator) -> np.ndarray:
    """Median [LS, LMS] x [rotation deg, translation mm] with an all-zero model and three moving fingers."""
    rows = []
    for trial in range(TRIALS):
        truth = np.zeros((5, 4))
        truth[1:4, 0] = np.deg2rad(amplitude_deg * rng.uniform(0.8, 1.0, 3))  # MCP flexion
        truth[1:4, 1] = np.deg2rad(np.clip(amplitude_deg / 6.0, 0.0, 15.0) * rng.choice([-1.0, 1.0], 3))  # abduction
        truth[1:4, 2] = np.deg2rad(min(amplitude_deg * 1.2, 110.0) * rng.uniform(0.8, 1.0, 3))  # PIP
        truth = HAND.expand(HAND.free(np.clip(truth.ravel(), JOINT_LIMITS[:, 0], JOINT_LIMITS[:, 1])))
        rotation = Rotation.random(random_state=rng).as_matrix()
        translation = WORKSPACE_CENTER + rng.uniform(-0.1, 0.1, 3)
        observed = forward_kinematics(HAND, truth, rotation, translation) + rng.normal(0.0, NOISE_M, (21, 3))
        stale = np.zeros(20)
        lms = lms_palm_pose(HAND, stale, observed, seed=trial)
        rows.append(
            [errors(rotation, translation, *ls_palm_pose(HAND, stale, observed)),
             errors(rotation, translation, lms.rotation, lms.translation)]
        )  # fmt: skip
    return np.median(np.array(rows), axis=0)


def plot(path: Path, x: np.ndarray, values: np.ndarray, xlabel: str, title: str) -> None:
    figure, axes = plt.subplots(1, 2, figsize=(10, 4), constrained_layout=True)
    for column, (axis, label) in enumerate(zip(axes, ["palm rotation error (deg)", "palm translation error (mm)"],
                                               strict=True)):  # fmt: skip
        axis.plot(x, values[:, 0, column], "o-", label="LS (ls_palm_pose)")
        axis.plot(x, values[:, 1, column], "s-", label="LMS (lms_palm_pose)")
        axis.set_xlabel(xlabel)
        axis.set_ylabel(label)
        axis.set_yscale("log")
        axis.grid(True, which="both", alpha=0.3)
        axis.legend()
    figure.suptitle(title)
    with atomic_path(path) as temporary:
        figure.savefig(temporary, dpi=110, format="png")
    plt.close(figure)


def main() -> None:
    rng = np.random.default_rng(0)
    fractions = np.array([0.0, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6])
    sweep = np.array([breakdown(fraction, rng) for fraction in fractions])
    amplitudes = np.array([0.0, 15.0, 30.0, 45.0, 60.0, 75.0, 90.0])
    stale = np.array([out_of_date(amplitude, rng) for amplitude in amplitudes])
    plot(HERE / "pose_breakdown.png", 100 * fractions, sweep, "gross outliers (% of the 21 keypoints)",
         f"Palm pose vs outliers (median of {TRIALS} hands, 1 mm noise)")  # fmt: skip
    plot(HERE / "pose_model_out_of_date.png", amplitudes, stale, "finger motion amplitude (deg MCP flexion)",
         f"Palm pose with an all-zero model, 3 fingers moving (median of {TRIALS})")  # fmt: skip

    model = forward_kinematics(HAND, np.full(20, 0.3))
    observed = model + rng.normal(0.0, NOISE_M, model.shape)
    timings = {n: median_time(lambda n=n: lms_rigid(model, observed, n_subsets=n), repeats=7, number=200)
               for n in (None, 200)}  # fmt: skip

    rows = [[f"{100 * f:.0f} % ({round(f * 21)})", f"{s[0, 0]:.2f}", f"{s[0, 1]:.2f}", f"{s[1, 0]:.2f}",
             f"{s[1, 1]:.2f}"] for f, s in zip(fractions, sweep, strict=True)]  # fmt: skip
    stale_rows = [[f"{a:.0f}", f"{s[0, 0]:.2f}", f"{s[0, 1]:.2f}", f"{s[1, 0]:.2f}", f"{s[1, 1]:.2f}"]
                  for a, s in zip(amplitudes, stale, strict=True)]  # fmt: skip
    header = ["LS rot deg", "LS trans mm", "LMS rot deg", "LMS trans mm"]
    text = (
        "## Palm pose: LS vs LMS (`benchmarks/pose.py`)\n\n"
        f"Machine: {machine()}; one thread. Median over {TRIALS} random hands (joint angles at half their ranges, "
        "random orientation) per row; observed keypoints = truth + 1 mm RMS 3D noise.\n\n"
        "Gross outliers (keypoints moved 3-10 cm), LMS with the default 35 subsets "
        "(`outlier_fraction=0.5, confidence=0.99`):\n\n"
        + table(["outliers"] + header, rows)
        + "\n\nOut-of-date model (all joint angles 0) while index, middle and ring flex (MCP ~amplitude, PIP "
        "~1.2 x amplitude) and abduct (amplitude / 6, at most 15 deg):\n\n"
        + table(["amplitude deg"] + header, stale_rows)
        + "\n\n`lms_rigid`, one frame (N = 21): "
        f"{timings[None][0] * 1e6:.0f} us with the default 35 subsets, {timings[200][0] * 1e6:.0f} us with 200 "
        "(median of 7 blocks of 200 calls).\n\n"
        "Figures: `benchmarks/pose_breakdown.png`, `benchmarks/pose_model_out_of_date.png`.\n"
    )
    print(text)
    update_section("pose", text)


if __name__ == "__main__":
    main()
