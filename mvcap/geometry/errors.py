"""The geometry layer's errors: :class:`GeometryError` and one subclass per kind of input.

All are :class:`~mvcap.errors.MvcapError` (the CLI prints their one-line message) and :class:`ValueError`
(callers that catch ``ValueError`` for an invalid argument keep working).

May import: :mod:`mvcap.errors`.
"""

from __future__ import annotations

from mvcap.errors import MvcapError

__all__ = ["CalibrationError", "GeometryError", "PoseError", "TriangulationError"]


class GeometryError(MvcapError, ValueError):
    """An invalid argument of a geometry function (shapes, weights, options); the message names it."""


class CalibrationError(GeometryError):
    """A calibration file or value is invalid; the message names the file and the problem."""


class TriangulationError(GeometryError):
    """An invalid argument of a triangulation function; the message names it and says what is wrong."""


class PoseError(GeometryError):
    """Invalid input or option of a pose estimator (one-line message)."""
