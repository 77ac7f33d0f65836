"""Forward-kinematics speed: a GA population of candidate poses of one finger, and of the whole hand.

Target (issue #2): 10,000 candidate poses of one finger in at most 2 ms on one core.
Run: ``python benchmarks/fk.py``; prints a table and refreshes its section of benchmarks/results.md.
"""

from __future__ import annotations

import os

for variable in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[variable] = "1"  # one core, as the target says

import numpy as np  # noqa: E402

from mvcap.hand.model import JOINT_LIMITS, HandModel, finger_forward_kinematics, forward_kinematics  # noqa: E402

from _report import machine, median_time, table, update_section  # noqa: E402

TARGET_MS = 2.0


def main() -> None:
    model = HandModel.default()
    rng = np.random.default_rng(0)
    rows = []
    fingers = np.array([1])
    one_finger_10k = {}
    for dtype in (np.float64, np.float32):
        for population in (1_000, 10_000, 50_000):
            index_finger = rng.uniform(JOINT_LIMITS[4:8, 0], JOINT_LIMITS[4:8, 1], size=(population, 1, 4))
            index_finger = index_finger.astype(dtype)
            median, spread = median_time(
                lambda a=index_finger, d=dtype: finger_forward_kinematics(model, a, fingers, dtype=d)
            )
            rows.append([f"one finger, {np.dtype(dtype).name}", f"{population:,}", f"{median * 1e3:.3f}",
                         f"{spread * 1e3:.3f}", f"{population / median / 1e6:.1f}"])
            if population == 10_000:
                one_finger_10k[np.dtype(dtype).name] = median * 1e3
    for population in (1_000, 10_000):
        hand = rng.uniform(JOINT_LIMITS[:, 0], JOINT_LIMITS[:, 1], size=(population, 20))
        median, spread = median_time(lambda a=hand: forward_kinematics(model, a))
        rows.append(["whole hand (5 fingers), float64", f"{population:,}", f"{median * 1e3:.3f}", f"{spread * 1e3:.3f}",
                     f"{population / median / 1e6:.1f}"])
    header = ["evaluation", "candidates", "median ms", "spread ms", "M candidates/s"]
    fast = min(one_finger_10k.values())
    verdict = "met" if fast <= TARGET_MS else "NOT met"
    text = (
        "## Forward kinematics (`benchmarks/fk.py`)\n\n"
        f"Machine: {machine()}; one thread; median of 7 blocks of 10 calls.\n\n"
        + table(header, rows)
        + f"\n\nTarget: 10,000 one-finger candidates <= {TARGET_MS} ms on one core: **{verdict}** with float32 "
        f"({one_finger_10k['float32']:.3f} ms; float64 {one_finger_10k['float64']:.3f} ms). The GA evaluates its "
        "populations in float32: its angles are quantised far coarser than float32's few-nanometre position error.\n"
    )
    print(text)
    update_section("fk", text)


if __name__ == "__main__":
    main()
