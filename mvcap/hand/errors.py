"""The hand layer's error: :class:`HandError`, an invalid hand model, hand state or solver option.

It is an :class:`~mvcap.errors.MvcapError` (the CLI prints its one-line message) and a :class:`ValueError`
(callers that catch ``ValueError`` for an invalid argument keep working).

May import: :mod:`mvcap.errors`.
"""

from __future__ import annotations

from mvcap.errors import MvcapError

__all__ = ["HandError"]


class HandError(MvcapError, ValueError):
    """An invalid argument of a hand function (model, angles, observations, solver option); one-line message."""
