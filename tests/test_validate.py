"""The shared argument validators: accepted values, the error type they raise and their exact messages."""

from __future__ import annotations

import math

import numpy as np
import pytest

from mvcap.errors import MvcapError
from mvcap.geometry.errors import CalibrationError, GeometryError, PoseError, TriangulationError
from mvcap.hand.errors import HandError
from mvcap.validate import (
    as_float_array,
    check_count,
    check_greater_than,
    check_interval,
    check_positive,
    check_positive_integer,
)


class OwnError(MvcapError):
    pass


def test_check_positive():
    for value in (1, 2.5, np.float32(0.5), np.int64(3), 1e-300):
        result = check_positive("noise_px", value)
        assert type(result) is float and result == float(value)
    for value, message in [
        (True, "noise_px must be a number, got True"),
        ("1", "noise_px must be a number, got '1'"),
        (None, "noise_px must be a number, got None"),
        (0, "noise_px must be a positive finite number, got 0"),
        (-2.0, "noise_px must be a positive finite number, got -2.0"),
        (math.inf, "noise_px must be a positive finite number, got inf"),
        (math.nan, "noise_px must be a positive finite number, got nan"),
    ]:
        with pytest.raises(OwnError) as caught:
            check_positive("noise_px", value, OwnError)
        assert str(caught.value) == message


def test_check_count():
    assert check_count("seed", 0, 0) == 0
    assert type(check_count("max_pairs", np.int32(4), 1)) is int
    for value in (1, 1.0, True, np.float64(3.0), "3"):
        with pytest.raises(OwnError) as caught:
            check_count("min_views", value, 2, OwnError)
        assert str(caught.value) == f"min_views must be an integer >= 2, got {value!r}"


def test_check_positive_integer():
    assert check_positive_integer("n_subsets", np.int64(7)) == 7
    for value in (0, -1, True, 2.0, None):
        with pytest.raises(OwnError) as caught:
            check_positive_integer("n_subsets", value, OwnError)
        assert str(caught.value) == f"n_subsets must be a positive integer, got {value!r}"


def test_check_interval():
    assert check_interval("p", 0.0, 0.0, 1.0, low_closed=True, high_closed=False) == 0.0
    assert check_interval("p", 1.0, 0.0, 1.0, low_closed=False, high_closed=True) == 1.0
    for value, low_closed, high_closed, text in [
        (1.0, True, False, "[0, 1)"),
        (0.0, False, False, "(0, 1)"),
        (-0.5, True, True, "[0, 1]"),
        (math.nan, True, True, "[0, 1]"),
        (1.5, False, True, "(0, 1]"),
    ]:
        with pytest.raises(OwnError) as caught:
            check_interval("p", value, 0.0, 1.0, low_closed=low_closed, high_closed=high_closed, error=OwnError)
        assert str(caught.value) == f"p must be in {text}, got {value!r}"
    with pytest.raises(OwnError, match=r"^x must be in \(0.5, 2.25\), got 3$"):
        check_interval("x", 3, 0.5, 2.25, low_closed=False, high_closed=False, error=OwnError)


def test_check_greater_than():
    assert check_greater_than("cutoff", math.inf, 0.0) == math.inf
    for value in (0.0, -1.0, math.nan):
        with pytest.raises(OwnError) as caught:
            check_greater_than("cutoff", value, 0.0, OwnError)
        assert str(caught.value) == f"cutoff must be positive, got {value!r}"
    with pytest.raises(OwnError, match=r"^rate must be greater than 1.5, got 1.5$"):
        check_greater_than("rate", 1.5, 1.5, OwnError)


def test_as_float_array():
    array = np.arange(3.0)
    assert as_float_array(array, (3,), "t") is array  # no copy of a float64 array
    np.testing.assert_array_equal(as_float_array([[1, 2], [3, 4]], (2, 2), "K"), [[1.0, 2.0], [3.0, 4.0]])
    for value, message in [
        ("abc", "camera 'a': t must be numeric, got 'abc'"),
        ([1.0, 2.0], "camera 'a': t must have shape (3,), got (2,)"),
        ([1.0, np.nan, 2.0], "camera 'a': t contains non-finite values"),
        ([1.0, np.inf, 2.0], "camera 'a': t contains non-finite values"),
    ]:
        with pytest.raises(OwnError) as caught:
            as_float_array(value, (3,), "camera 'a': t", OwnError)
        assert str(caught.value) == message
    with pytest.raises(MvcapError):  # the default error
        as_float_array(None, (3,), "t")


def test_layer_errors_are_mvcap_errors_and_value_errors():
    for error in (GeometryError, CalibrationError, TriangulationError, PoseError, HandError):
        assert issubclass(error, MvcapError) and issubclass(error, ValueError)
    for error in (CalibrationError, TriangulationError, PoseError):
        assert issubclass(error, GeometryError)
    # The names the modules have always exported are the same classes.
    from mvcap.geometry.camera import CalibrationError as from_camera
    from mvcap.geometry.pose import PoseError as from_pose
    from mvcap.geometry.triangulation import TriangulationError as from_triangulation

    assert (from_camera, from_pose, from_triangulation) == (CalibrationError, PoseError, TriangulationError)
