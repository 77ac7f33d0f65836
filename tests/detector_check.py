"""Skip a test, with the reason, unless the MediaPipe detector can run here (the extra and its model)."""

from __future__ import annotations

import pytest

from mvcap.detection.models import ModelNotFoundError, hand_model_path


def require_hand_detector() -> None:
    """``pytest.skip`` naming what is missing: the mediapipe package or the hand model (`mvcap models fetch`)."""
    try:
        import mediapipe  # noqa: F401
    except ImportError:
        pytest.skip("mediapipe is not installed (pip install 'mvcap[mediapipe]' && pip install --no-deps mediapipe)")
    try:
        hand_model_path()
    except ModelNotFoundError as exc:
        pytest.skip(str(exc))
