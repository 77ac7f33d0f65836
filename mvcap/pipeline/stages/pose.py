"""Slot ``pose``: the palm-pose operator G(theta), least squares or LMS (``/pose/palm``)."""

from __future__ import annotations

from typing import ClassVar

import numpy as np

from mvcap.geometry.pose import lms_rigid
from mvcap.geometry.rigid import fit_rigid
from mvcap.hand.objective import FitProblem
from mvcap.pipeline.stages.base import PoseOperator
from mvcap.pipeline.stages.hand_model import HAND_MODEL
from mvcap.pipeline.stages.params import Param, integer, number
from mvcap.pipeline.stages.triangulate import POINTS3D
from mvcap.pipeline.topics import Field, TopicSpec

__all__ = [
    "PALM_POSE",
    "LmsPoseStage",
    "LsPoseStage",
]

PALM_POSE = TopicSpec(
    "/pose/palm", "mvcap.PalmPose",
    "Palm pose from the last G(theta) step of the frame: x_world = R x_palm + T; keypoints used.",
    (
        Field("rotation", (4,), "float", "quaternion x, y, z, w of R", nullable=True),
        Field("translation", (3,), "float", "T, metres", nullable=True),
        Field("inliers", (21,), "bool", "keypoints the pose was fitted to"),
        Field("residual_mm", (21,), "float", "3D residual of each keypoint, mm", nullable=True),
    ),
)


class LsPoseStage(PoseOperator):
    """G(theta), least squares: closed-form rigid fit of the model keypoints FK(theta) to the observed.

    With the robust (truncated) e, G refits on the keypoints within the truncation radius of the current pose,
    which never increases e, until that inlier set stops changing (at most ``refits`` times). A second
    candidate starts from the fit to every observed keypoint, which reaches the right pose when the hand moved
    farther than the radius since the last frame; G returns the candidate with the lower e.
    """

    slot, method = "pose", "ls"
    # Closed-form refits per G step (at least the one fit; each costs one SVD of 21 points).
    defaults: ClassVar[dict[str, Param]] = {"refits": integer(3, 1, 1000)}
    reads = (POINTS3D.topic, HAND_MODEL.topic)
    writes = (PALM_POSE,)

    def fit(self, problem: FitProblem, angles: np.ndarray, rotation: np.ndarray, translation: np.ndarray,
            seed: int) -> tuple[np.ndarray, np.ndarray]:
        keypoints = problem.keypoints(angles)
        best = self._refit(problem, keypoints, rotation, translation)
        if problem.radius is not None and not np.array_equal(problem.inliers(rotation, translation, keypoints),
                                                             problem.weights):
            # Some keypoint is beyond the radius at the start (else the refit above began with this very fit).
            best = self._better(problem, keypoints, best, fit_rigid(keypoints, problem.observed, problem.weights))
        return best

    def _better(self, problem: FitProblem, keypoints: np.ndarray, best: tuple[np.ndarray, np.ndarray],
                start: tuple[np.ndarray, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
        """The better by e of ``best`` and the refit from ``start``, poses (R (3, 3), T (3,))."""
        if not np.all(np.isfinite(start[0])):
            return best
        candidate = self._refit(problem, keypoints, *start)
        better = problem.pose_error(*candidate, keypoints) < problem.pose_error(*best, keypoints)
        return candidate if better else best

    def _refit(self, problem: FitProblem, keypoints: np.ndarray, rotation: np.ndarray, translation: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray]:
        error = problem.pose_error(rotation, translation, keypoints)
        weights = problem.inliers(rotation, translation, keypoints)
        for _ in range(self.params["refits"] if problem.radius is not None else 1):
            new_rotation, new_translation = fit_rigid(keypoints, problem.observed, weights)
            new_error = problem.pose_error(new_rotation, new_translation, keypoints)
            if not new_error <= error:  # also NaN: fewer than 3 inliers
                break
            rotation, translation, error = new_rotation, new_translation, new_error
            new_weights = problem.inliers(rotation, translation, keypoints)
            if np.array_equal(new_weights, weights):
                break
            weights = new_weights
        return rotation, translation


class LmsPoseStage(LsPoseStage):
    """G(theta), the paper's Least Median of Squares: the pose of the best minimal subset, outliers out, LS refit.

    The model points are FK(theta): the palm keypoints and the finger keypoints the current joint angles
    predict, so finger points that no longer fit an out-of-date model become outliers rather than tilting the
    palm (Wu & Huang 1999, Sec. 3.2; :func:`mvcap.geometry.pose.lms_rigid`). The LMS pose, refitted on the keypoints
    within the truncation radius, competes with the least-squares candidates: G returns the one with the lower
    e, so a least-median consensus on the wrong points (most fingers out of date) cannot replace a better pose.
    LMS is drawn only when the least-squares candidate leaves some observed keypoint outside the radius.
    """

    method = "lms"
    defaults: ClassVar[dict[str, Param]] = {
        # Random triples per G step (null: from outlier_fraction and confidence); 21 points have only 1330
        # distinct triples, and the draw holds every subset's residuals (S x 21 floats) in memory.
        "n_subsets": integer(None, 1, 100_000),
        "outlier_fraction": number(0.5, 0.0, 1.0, high_open=True),  # eps in [0, 1) (Rousseeuw & Leroy)
        "confidence": number(0.99, 0.0, 1.0, low_open=True, high_open=True),  # P in (0, 1)
        "cutoff": number(2.5, 0.0, 1e6, low_open=True),  # inlier gate in robust-scale units: positive
        "refits": integer(3, 1, 1000),
    }

    def fit(self, problem: FitProblem, angles: np.ndarray, rotation: np.ndarray, translation: np.ndarray,
            seed: int) -> tuple[np.ndarray, np.ndarray]:
        best = super().fit(problem, angles, rotation, translation, seed)
        keypoints = problem.keypoints(angles)
        if np.array_equal(problem.inliers(*best, keypoints), problem.weights):
            # Every observed keypoint is within the radius: no outliers for LMS to find, and the least-squares
            # pose is already the minimum of e for these angles (e is the plain LS error around it).
            return best
        options = {key: value for key, value in self.params.items() if key != "refits"}
        lms = lms_rigid(keypoints, problem.observed, problem.weights, seed=seed, **options)
        return self._better(problem, keypoints, best, (lms.rotation, lms.translation))


