"""The input checks every config uses (agpnet_taichi.checks): bools are not numbers, numpy scalars are, and an
error names the parameter, what it accepts and what it got."""

import math

import numpy as np
import pytest

from agpnet_taichi.checks import is_int, is_number, positive, require


@pytest.mark.parametrize("value, expected", [(3, True), (np.int64(-2), True), (True, False), (3.0, False),
                                             ("3", False), (None, False)])
def test_is_int(value, expected):
    assert is_int(value) is expected


@pytest.mark.parametrize("value, expected", [(1.5, True), (np.float32(2.0), True), (7, True), (np.int8(1), True),
                                             (False, False), (math.nan, False), (math.inf, False), ("1", False)])
def test_is_number(value, expected):
    assert is_number(value) is expected


def test_an_error_names_the_parameter_and_what_it_accepts():
    require(True, "x", "anything", 1)
    with pytest.raises(ValueError, match=r"^blade.width must be a finite number > 0, got 0$"):
        positive("blade.width", 0)
    with pytest.raises(ValueError, match=r"got True"):
        positive("gains.yaw_p", True)
    positive("dt", np.float64(0.1))
