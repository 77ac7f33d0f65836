"""Why the GA inverse kinematics is a compiled kernel: the same GA in vectorised numpy against mvcap.hand.ik_ga.

Both run the GA of one L step on one frame: five fingers, population 32, 40 generations, 8-bit Gray-coded angles,
binary tournament selection, uniform crossover, bit-flip mutation, 2 elites. The numpy version evaluates the whole
population of all five fingers in one call per generation (mvcap.hand.model.finger_forward_kinematics in float32, the
fastest form of the model) and does selection, crossover and mutation with array operations; it has no early stop,
so the kernel is run with the same fixed 40 generations (patience above the generation count).

Run: ``python benchmarks/ga_kernel.py``; prints a table and refreshes its section of benchmarks/results.md.
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np
from scipy.spatial.transform import Rotation

from mvcap.hand.ik_ga import ik_ga
from mvcap.hand.model import FINGER_KEYPOINTS, JOINT_LIMITS, HandModel, finger_forward_kinematics, forward_kinematics

from _report import machine, median_time, table, update_section

BITS, POPULATION, GENERATIONS, ELITE = 8, 32, 40, 2
MODEL = HandModel.default()


def numpy_ga(model: HandModel, targets: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """The GA over all five fingers at once, numpy only; returns the best angles per finger, (5, 4)."""
    levels = (1 << BITS) - 1
    limits = JOINT_LIMITS.reshape(5, 4, 2)
    powers = 1 << np.arange(BITS - 1, -1, -1)
    genes = rng.integers(0, 2, (5, POPULATION, 4, BITS), dtype=np.uint8)  # Gray-coded bit strings

    def decode(bits: np.ndarray) -> np.ndarray:
        binary = np.bitwise_xor.accumulate(bits, axis=-1)  # Gray -> binary, bit by bit from the top
        angles = limits[:, None, :, 0] + (limits[:, None, :, 1] - limits[:, None, :, 0]) * (binary @ powers) / levels
        angles[1:, :, 3] = 2.0 / 3.0 * angles[1:, :, 2]  # DIP = 2/3 PIP (not the thumb)
        return angles  # (5, P, 4)

    def fitness(bits: np.ndarray) -> np.ndarray:
        points = finger_forward_kinematics(model, np.moveaxis(decode(bits), 0, 1), dtype=np.float32)  # (P, 5, 3, 3)
        return np.sum((np.moveaxis(points, 0, 1) - targets[:, None]) ** 2, axis=(-1, -2))  # (5, P)

    scores = fitness(genes)
    fingers = np.arange(5)[:, None]
    for _ in range(GENERATIONS):
        order = np.argsort(scores, axis=1)
        elite = genes[fingers, order[:, :ELITE]]
        pairs = rng.integers(0, POPULATION, (5, POPULATION - ELITE, 2, 2))
        duel = scores[fingers[:, :, None], pairs[..., 0]] <= scores[fingers[:, :, None], pairs[..., 1]]
        parents = np.where(duel, pairs[..., 0], pairs[..., 1])  # (5, P - E, 2)
        mother, father = genes[fingers, parents[..., 0]], genes[fingers, parents[..., 1]]
        mask = rng.integers(0, 2, mother.shape, dtype=np.uint8).astype(bool)
        children = np.where(mask, mother, father)
        children ^= (rng.random(children.shape) < 1.0 / (3 * BITS)).astype(np.uint8)
        genes = np.concatenate([elite, children], axis=1)
        scores = fitness(genes)
    best = np.argmin(scores, axis=1)
    return decode(genes)[np.arange(5), best]


def main() -> None:
    rng = np.random.default_rng(0)
    free = rng.uniform(MODEL.free_limits[:, 0], MODEL.free_limits[:, 1])
    truth = MODEL.expand(free)
    rotation, translation = Rotation.random(random_state=1).as_matrix(), np.array([0.1, 0.0, 0.6])
    observed = forward_kinematics(MODEL, truth, rotation, translation)
    targets = ((observed[FINGER_KEYPOINTS[:, 1:]] - translation) @ rotation)  # palm frame, (5, 3, 3)

    def kernel() -> np.ndarray:
        return ik_ga(MODEL, rotation, translation, observed, np.ones(21), np.zeros((1, 20)), generations=GENERATIONS,
                     patience=GENERATIONS + 1, population=POPULATION, bits=BITS, elite=ELITE, seed=0).angles

    numpy_time, numpy_spread = median_time(lambda: numpy_ga(MODEL, targets, np.random.default_rng(0)), 7, 3)
    kernel_time, kernel_spread = median_time(kernel, 7, 10)
    numpy_error = np.rad2deg(np.sqrt(np.mean((numpy_ga(MODEL, targets, np.random.default_rng(0)).ravel() - truth)
                                             ** 2)))
    kernel_error = np.rad2deg(np.sqrt(np.mean((kernel() - truth) ** 2)))
    rows = [
        ["numpy, whole population per call", f"{numpy_time * 1e3:.2f}", f"{numpy_spread * 1e3:.2f}",
         f"{numpy_error:.2f}"],
        ["compiled kernel (mvcap.hand.ik_ga, numba)", f"{kernel_time * 1e3:.3f}", f"{kernel_spread * 1e3:.3f}",
         f"{kernel_error:.2f}"],
    ]
    text = (
        "## GA kernel: numpy against compiled (`benchmarks/ga_kernel.py`)\n\n"
        f"One L step (5 fingers, population {POPULATION}, {GENERATIONS} generations, {BITS}-bit Gray code, noiseless "
        f"keypoints of a random hand, all-zero start). Machine: {machine()}; one thread; median of 7 blocks.\n\n"
        + table(["GA", "ms per L step", "spread ms", "joint RMSE vs truth (deg)"], rows)
        + f"\n\nThe compiled kernel is {numpy_time / kernel_time:.0f}x faster. A frame's solve runs 3-4 L steps, so "
        "the numpy GA alone would take several times the 5 ms budget of a whole frame: the population of one frame "
        "is a few hundred candidates, too few for numpy's per-operation overhead to amortise.\n"
    )
    print(text)
    update_section("ga_kernel", text)


if __name__ == "__main__":
    main()
