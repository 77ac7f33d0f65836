"""Argument validators shared by the layers: each checks one value and raises a given error with a one-line message.

Every validator takes the name of the argument (or a description of the value) for its message and the
:class:`~mvcap.errors.MvcapError` subclass to raise, so each layer reports its own error type (for example
:class:`mvcap.geometry.errors.TriangulationError`) with the same wording everywhere.

May import: numpy, math and :mod:`mvcap.errors`.
"""

from __future__ import annotations

import math
from numbers import Integral

import numpy as np

from mvcap.errors import MvcapError

__all__ = [
    "as_float_array",
    "check_count",
    "check_greater_than",
    "check_interval",
    "check_positive",
    "check_positive_integer",
    "check_shape",
]


def check_positive(name: str, value: float, error: type[MvcapError] = MvcapError) -> float:
    """A positive finite number (Python or numpy int or float, not a bool), as a float.

    Parameters
    ----------
    name : str
        The argument's name, for the message.
    value : float
        The value to check.
    error : type
        The exception to raise (an :class:`~mvcap.errors.MvcapError` subclass).

    Returns
    -------
    float

    Raises
    ------
    error
        ``value`` is not a number, or not finite and positive.

    Examples
    --------
    >>> check_positive("noise_px", 2)
    2.0
    >>> check_positive("noise_px", -1.0)
    Traceback (most recent call last):
    ...
    mvcap.errors.MvcapError: noise_px must be a positive finite number, got -1.0
    """
    if isinstance(value, bool) or not isinstance(value, int | float | np.floating | np.integer):
        raise error(f"{name} must be a number, got {value!r}")
    if not (math.isfinite(value) and value > 0):
        raise error(f"{name} must be a positive finite number, got {value!r}")
    return float(value)


def check_count(name: str, value: int, minimum: int, error: type[MvcapError] = MvcapError) -> int:
    """An integer (Python or numpy, not a bool) of at least ``minimum``, as an int.

    Parameters
    ----------
    name : str
        The argument's name, for the message.
    value : int
        The value to check.
    minimum : int
        The smallest allowed value.
    error : type
        The exception to raise (an :class:`~mvcap.errors.MvcapError` subclass).

    Returns
    -------
    int

    Raises
    ------
    error
        ``value`` is not an integer or below ``minimum``.

    Examples
    --------
    >>> check_count("min_views", 3, 2)
    3
    >>> check_count("min_views", 1, 2)
    Traceback (most recent call last):
    ...
    mvcap.errors.MvcapError: min_views must be an integer >= 2, got 1
    """
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < minimum:
        raise error(f"{name} must be an integer >= {minimum}, got {value!r}")
    return int(value)


def check_positive_integer(name: str, value: int, error: type[MvcapError] = MvcapError) -> int:
    """A positive integer (any :class:`numbers.Integral` but a bool), as an int.

    Parameters
    ----------
    name : str
        The argument's name, for the message.
    value : int
        The value to check.
    error : type
        The exception to raise (an :class:`~mvcap.errors.MvcapError` subclass).

    Returns
    -------
    int

    Raises
    ------
    error
        ``value`` is not an integer, or below 1.

    Examples
    --------
    >>> check_positive_integer("n_subsets", 0)
    Traceback (most recent call last):
    ...
    mvcap.errors.MvcapError: n_subsets must be a positive integer, got 0
    """
    if isinstance(value, bool) or not isinstance(value, Integral) or value < 1:
        raise error(f"{name} must be a positive integer, got {value!r}")
    return int(value)


def check_interval(
    name: str,
    value: float,
    low: float,
    high: float,
    *,
    low_closed: bool,
    high_closed: bool,
    error: type[MvcapError] = MvcapError,
) -> float:
    """A value within an interval, returned unchanged.

    Parameters
    ----------
    name : str
        The argument's name, for the message.
    value : float
        The value to check; NaN is outside every interval.
    low, high : float
        The interval's ends (written with ``:g`` in the message: ``[0, 1)``).
    low_closed, high_closed : bool
        Whether each end belongs to the interval.
    error : type
        The exception to raise (an :class:`~mvcap.errors.MvcapError` subclass).

    Returns
    -------
    float
        ``value``.

    Raises
    ------
    error
        ``value`` lies outside the interval.

    Examples
    --------
    >>> check_interval("confidence", 0.99, 0.0, 1.0, low_closed=False, high_closed=False)
    0.99
    >>> check_interval("outlier_fraction", 1.0, 0.0, 1.0, low_closed=True, high_closed=False)
    Traceback (most recent call last):
    ...
    mvcap.errors.MvcapError: outlier_fraction must be in [0, 1), got 1.0
    """
    above_low = low <= value if low_closed else low < value
    if not (above_low and (value <= high if high_closed else value < high)):
        interval = f"{'[' if low_closed else '('}{low:g}, {high:g}{']' if high_closed else ')'}"
        raise error(f"{name} must be in {interval}, got {value!r}")
    return value


def check_greater_than(name: str, value: float, bound: float, error: type[MvcapError] = MvcapError) -> float:
    """A value above ``bound`` (infinity included, NaN not), returned unchanged.

    Parameters
    ----------
    name : str
        The argument's name, for the message.
    value : float
        The value to check.
    bound : float
        The value must be greater than this; 0 is written "positive" in the message.
    error : type
        The exception to raise (an :class:`~mvcap.errors.MvcapError` subclass).

    Returns
    -------
    float
        ``value``.

    Raises
    ------
    error
        ``value`` is not above ``bound``.

    Examples
    --------
    >>> check_greater_than("cutoff", 2.5, 0.0)
    2.5
    >>> check_greater_than("cutoff", 0.0, 0.0)
    Traceback (most recent call last):
    ...
    mvcap.errors.MvcapError: cutoff must be positive, got 0.0
    """
    if not value > bound:
        what = "positive" if bound == 0 else f"greater than {bound:g}"
        raise error(f"{name} must be {what}, got {value!r}")
    return value


def as_float_array(
    value: object, shape: tuple[int, ...], what: str, error: type[MvcapError] = MvcapError, *,
    allow_nan: bool = False,
) -> np.ndarray:
    """A finite float64 array of exactly ``shape`` (with ``allow_nan``: NaN marks a missing value, inf is refused).

    Parameters
    ----------
    value : array_like
        The value to convert.
    shape : tuple of int
        The required shape.
    what : str
        What the value is, for the message (e.g. ``"camera 'cam0': K"``).
    error : type
        The exception to raise (an :class:`~mvcap.errors.MvcapError` subclass).
    allow_nan : bool
        Accept NaN (a missing value); infinities are refused either way.

    Returns
    -------
    array, shape ``shape``
        ``np.asarray(value, dtype=np.float64)`` (no copy if ``value`` already is one).

    Raises
    ------
    error
        ``value`` is not numeric, has another shape, or holds a NaN or infinity.

    Examples
    --------
    >>> as_float_array([1, 2, 3], (3,), "t")
    array([1., 2., 3.])
    >>> as_float_array([1, 2], (3,), "t")
    Traceback (most recent call last):
    ...
    mvcap.errors.MvcapError: t must have shape (3,), got (2,)
    """
    try:
        array = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise error(f"{what} must be numeric, got {value!r}") from exc
    check_shape(array, shape, what, error)
    if allow_nan:
        if np.isinf(array).any():
            raise error(f"{what} contains infinite values")
    elif not np.all(np.isfinite(array)):
        raise error(f"{what} contains non-finite values")
    return array


def check_shape(array: np.ndarray, shape: tuple[int, ...], what: str, error: type[MvcapError] = MvcapError
                ) -> np.ndarray:
    """``array`` itself if it has exactly ``shape``.

    Examples
    --------
    >>> check_shape(np.zeros((2, 3)), (2, 3), "points").shape
    (2, 3)
    """
    if array.shape != shape:
        raise error(f"{what} must have shape {shape}, got {array.shape}")
    return array
