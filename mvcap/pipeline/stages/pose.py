"""Slot ``pose``: the palm-pose operator G(theta), least squares or LMS (``/pose/palm``)."""

from __future__ import annotations

from typing import Any, ClassVar

import numpy as np

from mvcap.geometry.pose import lms_rigid
from mvcap.geometry.rigid import fit_rigid
from mvcap.hand.objective import FitProblem
from mvcap.pipeline.stages.base import PoseOperator
from mvcap.pipeline.stages.hand_model import HAND_MODEL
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
    defaults: ClassVar[dict[str, Any]] = {"refits": 3}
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
    defaults: ClassVar[dict[str, Any]] = {"n_subsets": None, "outlier_fraction": 0.5, "confidence": 0.99,
                                          "cutoff": 2.5, "refits": 3}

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


