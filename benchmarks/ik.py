"""The two-step iteration with GA, GA + LM and LM inverse kinematics: recovery, accuracy, iterations, speed.

Wu & Huang's claim for the genetic-algorithm IK L(R, T) (ICCV 1999, Sec. 3.3) is that it recovers large finger motion
between frames where a gradient method started from the previous frame's angles falls into a wrong basin, above all
when only the fingertips are observed (a finger's three angles from one tip point, the thumb's four: the IK then has
several solutions). Measured here, all methods in the same run on the same triangulated points, one BLAS thread:

1. Sessions: the bundled demo (``sample_logs/demo.mcap``, truth calibration) and a hard-case session simulated in a
   temporary folder (120 frames, seed 1, ``motion="hard"``: 3-5 fingers jump by 40-70 deg per frame). Each is run
   once through the default pipeline; the solve stage is then re-run frame by frame (in order, tracking from t-1,
   a fresh solver per method) on the recorded ``/triangulate/points3d`` with the recorded ``/hand_model/model``,
   for ik in (ga, ga+lm, lm) x (all keypoints, fingertips only), pose = lms, the default solve parameters.
2. Per frame: joint-angle RMSE over the 20 joints (deg), palm rotation error (deg), MPJPE of the fitted model keypoints
   (mm), iterations, converged by the threshold, the final e as an RMS fit ``sqrt(e / n)`` (mm; n = keypoints in e),
   and the time of the frame's solve. A frame is recovered when its joint RMSE is at most 5 deg.
3. The demo solve is timed ``--repeats`` times (all three methods per repeat); the median of the per-run medians is
   reported with the lm / ga ratio of each run.
4. End to end: ``process_session`` and the ``mvcap process`` command (a subprocess: Python start-up included) on the
   demo and on a longer simulated 4-camera session (``--long-frames``, default 1800, seed 2, no images), median of
   ``--e2e-repeats`` runs, with the per-stage times the runner records (``RunSummary.stage_time_s``).

Run: ``python benchmarks/ik.py [--repeats 3] [--e2e-repeats 3] [--long-frames 1800]``; prints the tables, writes
``benchmarks/ik_hard_case.png`` and ``benchmarks/ik_iterations.png`` and refreshes the ``ik`` section of
benchmarks/results.md.
"""

from __future__ import annotations

import os

for variable in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[variable] = "1"  # one core, as the pipeline runs (mvcap/cli.py)

import argparse  # noqa: E402
import shutil  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from dataclasses import dataclass  # noqa: E402
from pathlib import Path  # noqa: E402

import matplotlib  # noqa: E402

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import matplotlib.ticker  # noqa: E402
import numpy as np  # noqa: E402
from scipy.spatial.transform import Rotation  # noqa: E402

from mvcap.files import atomic_path  # noqa: E402
from mvcap.formats.mcap_io import McapReader  # noqa: E402
from mvcap.formats.rig_io import load_rig  # noqa: E402
from mvcap.formats.session import Session, TruthFrame  # noqa: E402
from mvcap.geometry.camera import Rig  # noqa: E402
from mvcap.hand.model import FINGERS, JOINT_NAMES, HandModel, forward_kinematics  # noqa: E402
from mvcap.pipeline.runner import RunSummary, load_pipeline, process_session  # noqa: E402
from mvcap.pipeline.stages import HAND_MODEL, POINTS3D, STAGE_CLASSES, StageContext, hand_model_from_batch  # noqa: E402
from mvcap.sim.config import SimulationConfig  # noqa: E402
from mvcap.sim.simulate import simulate_session  # noqa: E402

from _report import machine, table, update_section  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
HERE = Path(__file__).parent
DEMO = REPO / "sample_logs" / "demo.mcap"
RIG = REPO / "calib" / "sample_rig_truth.yaml"
METHODS = ("ga", "ga+lm", "lm")
VARIANTS = ((False, "all"), (True, "tips"))  # (fingertips_only, label)
VARIANT_NAMES = {"all": "all keypoints", "tips": "fingertips only"}
RECOVERED_DEG = 5.0
TARGET_MS = 5.0
TARGET_FPS = 100.0
FINGER_JOINTS = np.array([[j for j, name in enumerate(JOINT_NAMES) if name.startswith(finger + "_")]
                          for finger in FINGERS])  # (5, 4), thumb first
COLORS = {"ga": "tab:blue", "ga+lm": "tab:green", "lm": "tab:red"}


@dataclass
class Recorded:
    """A session's triangulated keypoints and hand model from one pipeline run, with the simulator's truth."""

    name: str
    model: HandModel
    frames: np.ndarray  # (F,)
    points: np.ndarray  # (F, 21, 3) world metres, NaN untriangulated
    truth: list[TruthFrame]  # per frame of ``frames``


@dataclass
class Trace:
    """Per-frame results of one method on one session; NaN where the frame was not solved."""

    ms: np.ndarray  # (F,) time of the frame's solve
    joint_rmse_deg: np.ndarray  # (F,)
    finger_rmse_deg: np.ndarray  # (F, 5) per finger, thumb first
    rotation_error_deg: np.ndarray  # (F,)
    mpjpe_mm: np.ndarray  # (F,)
    iterations: np.ndarray  # (F,)
    converged: np.ndarray  # (F,) bool
    rms_fit_mm: np.ndarray  # (F,) sqrt(final e / n) in mm
    truth_rms_fit_mm: np.ndarray  # (F,) the same e evaluated at the true hand state
    steps_rms_mm: list[np.ndarray]  # per frame: sqrt(e / n) after each step, mm

    @property
    def recovered(self) -> np.ndarray:
        return self.joint_rmse_deg <= RECOVERED_DEG  # NaN (unsolved) compares False

    @property
    def fingers_recovered(self) -> np.ndarray:
        """Recovered by the RMSE over the 16 joints of index..pinky (the thumb left out)."""
        return np.sqrt(np.mean(self.finger_rmse_deg[:, 1:] ** 2, axis=-1)) <= RECOVERED_DEG


def triangulated(session: Path, folder: Path, rig: Rig, name: str) -> Recorded:
    """Run the default pipeline once and read back its triangulated points and hand model."""
    run = folder / f"run-{name}"
    process_session(session, run, load_pipeline(), calib=rig, show_progress=False)
    reader = McapReader(run / "run.mcap")
    points = POINTS3D.batch([m for _, _, m in reader.iter_messages([POINTS3D.topic])], len(rig))
    model = hand_model_from_batch(HAND_MODEL.batch([m for _, _, m in reader.iter_messages([HAND_MODEL.topic])],
                                                   len(rig)))  # fmt: skip
    truth = {t.frame: t for t in Session.open(session).iter_truth()}
    frames = points["frame"]
    missing = [int(f) for f in frames if int(f) not in truth]
    if missing:
        raise SystemExit(f"{session}: no ground truth for frames {missing[:5]}")
    shutil.rmtree(run)
    return Recorded(name, model, frames, points["points"], [truth[int(f)] for f in frames])


def solve_session(recorded: Recorded, rig: Rig, ik: str, fingertips_only: bool) -> Trace:
    """The solve stage with a fresh solver, frame by frame in order; each ``solve_frame`` call timed."""
    pipeline = load_pipeline()
    context = StageContext(rig=rig, seed=pipeline.seed, hand=recorded.model)
    pose = STAGE_CLASSES[("pose", "lms")](pipeline.stage("pose").params, context)
    ik_stage = STAGE_CLASSES[("ik", ik)]({"fingertips_only": fingertips_only}, context)
    solver = STAGE_CLASSES[("solve", "alternate")](pipeline.stage("solve").params, context,
                                                         {"pose": pose, "ik": ik_stage})
    n = len(recorded.frames)
    out = Trace(np.zeros(n), np.full(n, np.nan), np.full((n, 5), np.nan), *(np.full(n, np.nan) for _ in range(3)),
                np.zeros(n, bool), np.full(n, np.nan), np.full(n, np.nan), [np.zeros(0)] * n)  # fmt: skip
    for i, (frame, observed, truth) in enumerate(zip(recorded.frames, recorded.points, recorded.truth, strict=True)):
        # The same e the frame will minimise (same history, hence the same prior), built outside the timing.
        problem, _ = solver._problem(recorded.model, observed)
        start = time.perf_counter()
        result = solver.solve_frame(recorded.model, observed, int(frame))
        out.ms[i] = (time.perf_counter() - start) * 1e3
        if not result:
            continue
        fitted = forward_kinematics(recorded.model, result.angles, result.rotation, result.translation)
        squared = (result.angles - truth.joints) ** 2
        out.joint_rmse_deg[i] = np.rad2deg(np.sqrt(np.mean(squared)))
        out.finger_rmse_deg[i] = np.rad2deg(np.sqrt(np.mean(squared[FINGER_JOINTS], axis=-1)))
        out.rotation_error_deg[i] = np.rad2deg(Rotation.from_matrix(result.rotation @ truth.palm_rotation.T)
                                               .magnitude())  # fmt: skip
        out.mpjpe_mm[i] = 1e3 * np.mean(np.linalg.norm(fitted - truth.keypoints3d, axis=-1))
        out.iterations[i], out.converged[i] = result.iterations, result.converged
        steps = np.sqrt(np.array(result.errors) / problem.n_used) * 1e3
        out.steps_rms_mm[i] = steps
        out.rms_fit_mm[i] = steps[-1]
        truth_error = problem.error(truth.palm_rotation, truth.palm_translation, truth.joints)
        out.truth_rms_fit_mm[i] = np.sqrt(truth_error / problem.n_used) * 1e3
    return out


def measure_end_to_end(session: Path, folder: Path, rig_path: Path, repeats: int
                       ) -> tuple[list[float], list[RunSummary], list[float]]:
    """Wall times (s) of ``process_session`` (with its summaries) and of the ``mvcap process`` command line."""
    api_times, summaries, cli_times = [], [], []
    rig = load_rig(rig_path)
    command = [str(Path(sys.executable).with_name("mvcap"))]
    if not Path(command[0]).exists():
        command = [sys.executable, "-m", "mvcap.cli"]
    for repeat in range(repeats):
        run = folder / f"e2e-{session.stem}-{repeat}"
        start = time.perf_counter()
        summaries.append(process_session(session, run, load_pipeline(), calib=rig, show_progress=False))
        api_times.append(time.perf_counter() - start)
        shutil.rmtree(run)
        start = time.perf_counter()
        subprocess.run([*command, "-q", "process", str(session), "-o", str(run), "--calib", str(rig_path)],
                       check=True, stdout=subprocess.DEVNULL, cwd=REPO)  # fmt: skip
        cli_times.append(time.perf_counter() - start)
        shutil.rmtree(run)
    return api_times, summaries, cli_times


# -------------------------------------------------------------------------------------------- figures


def plot_hard_case(path: Path, traces: dict[tuple[str, str, str], Trace], session: str) -> None:
    figure, axes = plt.subplots(1, 2, figsize=(12, 4.2), sharey=True, constrained_layout=True)
    for axis, (_, variant) in zip(axes, VARIANTS, strict=True):
        for ik in METHODS:
            trace = traces[(session, ik, variant)]
            axis.plot(trace.joint_rmse_deg, ".-", lw=0.8, ms=3, color=COLORS[ik],
                      label=f"{ik} ({100 * np.mean(trace.recovered):.0f} % recovered)")  # fmt: skip
        axis.axhline(RECOVERED_DEG, color="k", ls="--", lw=1, label=f"{RECOVERED_DEG:g} deg")
        axis.set_yscale("log")
        axis.set_xlabel("frame")
        axis.set_title(f"hard case, {VARIANT_NAMES[variant]}")
        axis.grid(True, which="both", alpha=0.3)
        axis.legend(fontsize=8)
    axes[0].set_ylabel("joint-angle RMSE vs truth (deg, 20 joints)")
    with atomic_path(path) as temporary:
        figure.savefig(temporary, dpi=110, format="png")
    plt.close(figure)


def plot_iterations(path: Path, traces: dict[tuple[str, str, str], Trace], session: str, frames: list[int]) -> None:
    figure, (left, right) = plt.subplots(1, 2, figsize=(12, 4.2), constrained_layout=True)
    cycle = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for colour, frame in zip(cycle, frames, strict=False):
        for ik, style in (("ga", "o-"), ("lm", "s--")):
            steps = traces[(session, ik, "all")].steps_rms_mm[frame]
            left.plot(np.arange(len(steps)), steps, style, color=colour, ms=4, lw=1, label=f"frame {frame}, {ik}")
    left.set_yscale("log")
    left.yaxis.set_major_formatter(matplotlib.ticker.ScalarFormatter())
    left.yaxis.set_minor_formatter(matplotlib.ticker.ScalarFormatter())
    left.set_xlabel("step (e before any step, then after each G or L step)")
    left.set_ylabel("RMS fit sqrt(e / n) (mm)")
    left.set_title(f"{session}, all keypoints: e per step")
    left.grid(True, which="both", alpha=0.3)
    left.legend(fontsize=7, ncol=2)
    counts = {ik: traces[(session, ik, "all")].iterations for ik in METHODS}
    top = int(np.nanmax(np.concatenate(list(counts.values()))))
    levels = np.arange(1, top + 1)
    width = 0.8 / len(METHODS)
    for k, ik in enumerate(METHODS):
        finite = counts[ik][np.isfinite(counts[ik])]
        right.bar(levels + (k - 1) * width, [np.mean(finite == level) * 100 for level in levels], width,
                  color=COLORS[ik], label=ik)  # fmt: skip
    right.set_xticks(levels)
    right.set_xlabel("G+L rounds in the frame")
    right.set_ylabel("frames (%)")
    right.set_title(f"{session}, all keypoints: iterations per frame")
    right.legend()
    with atomic_path(path) as temporary:
        figure.savefig(temporary, dpi=110, format="png")
    plt.close(figure)


# -------------------------------------------------------------------------------------------- report


def quality_row(session: str, ik: str, variant: str, trace: Trace) -> list[str]:
    solved = np.isfinite(trace.joint_rmse_deg)
    rmse = trace.joint_rmse_deg[solved]
    fit = trace.rms_fit_mm[solved]
    return [
        session, ik, VARIANT_NAMES[variant],
        f"{100 * np.mean(trace.recovered):.1f} ({int(trace.recovered.sum())}/{len(trace.ms)})",
        f"{100 * np.mean(trace.fingers_recovered):.1f}",
        f"{np.median(rmse):.2f}", f"{np.percentile(rmse, 95):.2f}", f"{np.sqrt(np.mean(rmse**2)):.2f}",
        f"{np.median(trace.finger_rmse_deg[solved, 0]):.2f}",
        f"{np.median(trace.mpjpe_mm[solved]):.2f}", f"{np.median(trace.rotation_error_deg[solved]):.2f}",
        f"{np.mean(trace.iterations[solved]):.2f}", f"{100 * np.mean(trace.converged):.1f}",
        f"{np.median(fit):.2f}", f"{np.percentile(fit, 95):.2f}",
        f"{np.median(trace.ms):.2f}", f"{np.mean(trace.ms):.2f}",
    ]


@dataclass
class Failures:
    """The frames a method did not recover, and what they have in common."""

    frames: int
    thumb_worst: int  # the thumb is the finger with the largest joint RMSE
    fit_as_well_as_truth: int  # final e no larger than e at the true hand state

    @classmethod
    def of(cls, trace: Trace) -> Failures:
        failed = ~trace.recovered & np.isfinite(trace.rms_fit_mm)
        worst = np.argmax(np.nan_to_num(trace.finger_rmse_deg[failed], nan=-1.0), axis=-1)
        return cls(int(failed.sum()), int(np.count_nonzero(worst == 0)),
                   int(np.count_nonzero(trace.rms_fit_mm[failed] <= trace.truth_rms_fit_mm[failed])))

    def __str__(self) -> str:
        return (f"{self.frames} frames (the thumb the worst finger in {self.thumb_worst}; a final e no larger than "
                f"e at the true state in {self.fit_as_well_as_truth})")


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--repeats", type=int, default=3, help="runs of the demo solve timing (default 3)")
    parser.add_argument("--e2e-repeats", type=int, default=3, help="runs of each end-to-end timing (default 3)")
    parser.add_argument("--long-frames", type=int, default=1800, help="frames of the long session (default 1800)")
    args = parser.parse_args(argv)
    started = time.perf_counter()
    rig = load_rig(RIG)
    hard_config = SimulationConfig(n_frames=120, seed=1, motion="hard")
    long_config = SimulationConfig(n_frames=args.long_frames, seed=2)
    with tempfile.TemporaryDirectory() as name:
        folder = Path(name)
        hard_path, long_path = folder / "hard.mcap", folder / "long.mcap"
        simulate_session(hard_path, hard_config, rig=rig)
        simulate_session(long_path, long_config, rig=rig)
        sessions = [triangulated(DEMO, folder, rig, "demo"), triangulated(hard_path, folder, rig, "hard")]

        traces: dict[tuple[str, str, str], Trace] = {}
        for recorded in sessions:
            for ik in METHODS:
                for fingertips_only, variant in VARIANTS:
                    traces[(recorded.name, ik, variant)] = solve_session(recorded, rig, ik, fingertips_only)
                    print(f"solved {recorded.name} {ik} {variant}", flush=True)
        per_run_ms = {ik: [float(np.median(traces[("demo", ik, "all")].ms))] for ik in METHODS}
        for _ in range(args.repeats - 1):
            for ik in METHODS:
                per_run_ms[ik].append(float(np.median(solve_session(sessions[0], rig, ik, False).ms)))

        end_to_end = {"demo": measure_end_to_end(DEMO, folder, RIG, args.e2e_repeats),
                      "long": measure_end_to_end(long_path, folder, RIG, args.e2e_repeats)}  # fmt: skip

    # ---------------------------------------------------------------------------------------- figures
    plot_hard_case(HERE / "ik_hard_case.png", traces, "hard")
    demo_ga = traces[("demo", "ga", "all")]
    busiest = [int(i) for i in np.argsort(-np.nan_to_num(demo_ga.iterations), kind="stable")[:3]]
    plot_iterations(HERE / "ik_iterations.png", traces, "demo", [0, *[f for f in busiest if f != 0][:3]])

    # ---------------------------------------------------------------------------------------- tables
    quality_header = ["session", "IK", "keypoints in e", "recovered % (frames)", "recovered, index..pinky only %",
                      "joint RMSE median", "p95", "pooled", "thumb RMSE median", "MPJPE median mm",
                      "palm rot. median deg", "mean iterations", "converged %", "RMS fit median mm", "p95",
                      "solve ms median", "mean"]  # fmt: skip
    quality_rows = [quality_row(s.name, ik, variant, traces[(s.name, ik, variant)])
                    for s in sessions for ik in METHODS for _, variant in VARIANTS]  # fmt: skip

    ratios = {ik: [m / g for m, g in zip(per_run_ms[ik], per_run_ms["ga"], strict=True)] for ik in METHODS}
    median_ms = {ik: float(np.median(per_run_ms[ik])) for ik in METHODS}
    timing_rows = [[ik, ", ".join(f"{v:.2f}" for v in per_run_ms[ik]), f"{median_ms[ik]:.2f}",
                    ", ".join(f"{v:.2f}" for v in ratios[ik]), f"{np.median(ratios[ik]):.2f}"]
                   for ik in METHODS]  # fmt: skip

    n_frames = {"demo": len(sessions[0].frames), "long": args.long_frames}
    labels = {"demo": f"demo ({n_frames['demo']} frames)", "long": f"simulated ({n_frames['long']} frames)"}
    e2e_rows, fps = [], {}
    for key, (api_times, _, cli_times) in end_to_end.items():
        for label, times in (("process_session (API)", api_times), ("mvcap process (CLI)", cli_times)):
            wall = float(np.median(times))
            fps[(key, label)] = n_frames[key] / wall
            e2e_rows.append([labels[key], label, f"{wall:.2f}", f"{min(times):.2f}-{max(times):.2f}",
                             f"{n_frames[key] / wall:.1f}"])
    long_summaries = end_to_end["long"][1]
    stage_seconds = {slot: float(np.median([s.stage_time_s[slot] for s in long_summaries]))
                     for slot in long_summaries[0].stage_time_s}  # fmt: skip
    runner_wall = float(np.median([s.wall_time_s for s in long_summaries]))
    outside = float(np.median([s.wall_time_s - sum(s.stage_time_s.values()) for s in long_summaries]))
    stage_rows = [[slot, f"{seconds:.3f}", f"{n_frames['long'] / seconds:.0f}" if seconds >= 0.01 else "-"]
                  for slot, seconds in stage_seconds.items()]  # fmt: skip
    stage_rows += [["outside the stages (session reading, run.mcap writing, metrics, visualisation)",
                    f"{outside:.3f}", f"{n_frames['long'] / outside:.0f}"],
                   ["runner total (RunSummary.wall_time_s)", f"{runner_wall:.3f}",
                    f"{n_frames['long'] / runner_wall:.0f}"]]  # fmt: skip

    # ---------------------------------------------------------------------------------------- text
    def recovered(session: str, ik: str, variant: str, fingers: bool = False) -> float:
        trace = traces[(session, ik, variant)]
        return 100 * float(np.mean(trace.fingers_recovered if fingers else trace.recovered))

    def listing(session: str, variant: str, fingers: bool = False) -> str:
        return ", ".join(f"{ik} {recovered(session, ik, variant, fingers):.1f} %" for ik in METHODS)

    def thumb(session: str, variant: str) -> str:
        return ", ".join(f"{ik} {np.nanmedian(traces[(session, ik, variant)].finger_rmse_deg[:, 0]):.1f}"
                         for ik in METHODS)  # fmt: skip

    def compare(session: str, variant: str, fingers: bool = False) -> str:
        """How lm from t-1 does against ga, in words, from the recovered fractions (one frame's tolerance)."""
        difference = recovered(session, "lm", variant, fingers) - recovered(session, "ga", variant, fingers)
        tolerance = 100 / len(traces[(session, "ga", variant)].ms)
        return ("lm recovers as many frames as ga" if abs(difference) <= tolerance else
                f"lm recovers {abs(difference):.1f} points {'more' if difference > 0 else 'fewer'} than ga")

    lm_matches_ga = compare("hard", "all") == "lm recovers as many frames as ga"
    hard_ga_ms = float(np.median(traces[("hard", "ga", "all")].ms))
    solve_fps = n_frames["long"] / stage_seconds["solve"]
    api_long_fps = fps[("long", "process_session (API)")]
    cli_long_fps = fps[("long", "mvcap process (CLI)")]
    ga_meets = "meets" if median_ms["ga"] <= TARGET_MS else "does not meet"
    fps_meets = "reaches" if api_long_fps >= TARGET_FPS else "does not reach"
    solve_meets = "above" if solve_fps >= TARGET_FPS else "below"
    text = (
        "## GA inverse kinematics and the two-step iteration (`benchmarks/ik.py`)\n\n"
        f"Machine: {machine()}; one BLAS thread, one process. Sessions: the demo (`sample_logs/demo.mcap`, "
        f"{n_frames['demo']} frames, truth calibration) and a hard-case session simulated for the run "
        f"({len(sessions[1].frames)} frames, seed {hard_config.seed}, `motion=\"hard\"`: every frame 3-5 fingers "
        "jump by 40-70 deg). Each session went once through the default pipeline; the solve stage was then re-run "
        "on the recorded `/triangulate/points3d` and `/hand_model/model`, frame by frame in order (tracking from "
        "t-1, a fresh solver per method), pose = lms, default solve parameters, every method on the same points. "
        f"Recovered: joint-angle RMSE (20 joints) <= {RECOVERED_DEG:g} deg. RMS fit: sqrt(e / n) with e the "
        "frame's final truncated error and n the keypoints in e (21 when all are triangulated; 6 palm + 5 tips "
        "for fingertips only). Joint RMSE and palm rotation in deg. Solve ms: one `solve_frame` call, this run.\n\n"
        + table(quality_header, quality_rows)
        + f"\n\nSolve time on the demo (all keypoints), {args.repeats} runs, median ms per frame of each run:\n\n"
        + table(["IK", "per-run medians ms", "median of medians ms", "ratio to ga per run", "median ratio"],
                timing_rows)
        + f"\n\nEnd to end, default pipeline, median of {args.e2e_repeats} runs (the CLI time includes Python "
        "start-up and imports; the API time is `process_session` alone, in a warm process):\n\n"
        + table(["session", "how", "wall s", "min-max s", "frames/s"], e2e_rows)
        + f"\n\nPer stage on the {n_frames['long']}-frame session (`RunSummary.stage_time_s`, median of "
        f"{args.e2e_repeats}; sync..triangulate ran twice, once in the hand model's first pass; pose and ik run "
        "inside solve):\n\n"
        + table(["stage", "seconds", "frames/s"], stage_rows)
        + "\n\nReading the numbers:\n\n"
        f"- All keypoints, hard case: recovered {listing('hard', 'all')}; demo: {listing('demo', 'all')}. "
        f"On the hard case {compare('hard', 'all')}"
        + (": with three or four observed keypoints per finger the IK is nearly unique, and lm started from t-1 "
           "also takes the robust step's second candidate (the fit to every observed keypoint, not only those within "
           "the truncation radius of t-1), which follows a jump.\n" if lm_matches_ga else ".\n")
        + f"- Fingertips only (the paper's multi-camera variant), hard case: recovered {listing('hard', 'tips')}; "
        f"over the 16 joints of index..pinky alone {listing('hard', 'tips', fingers=True)}; demo: "
        f"{listing('demo', 'tips')} (index..pinky: {listing('demo', 'tips', fingers=True)}). Median thumb RMSE "
        f"(deg) hard: {thumb('hard', 'tips')}; demo: {thumb('demo', 'tips')}. One tip point fixes a finger's "
        "three free angles (MCP flexion and abduction, PIP; DIP coupled) only up to a few discrete solutions and "
        "badly when the finger is nearly straight, and leaves the thumb's four a one-parameter family of exact "
        "fits, along which e does not prefer the truth; the GA's prior holds only joints that no keypoint "
        "constrains, so nothing keeps it near t-1 on that family, while lm moves from t-1 only as far as the "
        f"fit needs. Index..pinky on the hard case: {compare('hard', 'tips', fingers=True)}; demo: "
        f"{compare('demo', 'tips', fingers=True)}. Frames not recovered on the hard case: "
        + "; ".join(f"{ik} {Failures.of(traces[('hard', ik, 'tips')])}" for ik in METHODS)
        + ". A final e no larger than the truth's means that e itself cannot tell that state from the truth "
        "(another IK solution, not a failed search).\n"
        f"- Speed: the ga solve takes {median_ms['ga']:.2f} ms per demo frame (median of {args.repeats} run "
        f"medians), so it {ga_meets} the {TARGET_MS:g} ms/frame target (hard case, one run: {hard_ga_ms:.2f} ms); "
        f"lm takes {np.median(ratios['lm']):.2f} x and ga+lm {np.median(ratios['ga+lm']):.2f} x the ga time in "
        "the same runs. "
        f"End to end the default pipeline runs the {n_frames['long']}-frame session at {api_long_fps:.0f} frames/s "
        f"through `process_session` ({cli_long_fps:.0f} frames/s for the whole command), so it {fps_meets} "
        f"{TARGET_FPS:g} frames/s; the solve stage alone runs at {solve_fps:.0f} frames/s ({solve_meets} "
        f"{TARGET_FPS:g}); {outside:.1f} s of the runner's {runner_wall:.1f} s are spent outside the stages "
        "(reading the session, writing run.mcap, metrics, visualisation).\n\n"
        "Figures: `benchmarks/ik_hard_case.png` (per-frame joint RMSE on the hard case), "
        "`benchmarks/ik_iterations.png` (e per step for a few demo frames, the first and those with the most ga "
        "rounds; iterations per frame).\n"
    )
    print(text)
    update_section("ik", text)
    print(f"benchmark run time {time.perf_counter() - started:.0f} s")


if __name__ == "__main__":
    main()
