"""Checks of user input, shared by every layer's configs and functions: each error names the parameter and what it
accepts, and is raised before anything changes."""

from __future__ import annotations

import math

import numpy as np


def is_int(value) -> bool:
    """An integer, Python's or numpy's, and not a bool."""
    return isinstance(value, (int, np.integer)) and not isinstance(value, bool)


def is_number(value) -> bool:
    """A finite real number, Python's or numpy's, and not a bool."""
    return isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, bool) \
        and math.isfinite(value)


def require(ok: bool, name: str, accepted: str, value) -> None:
    """ValueError("<name> must be <accepted>, got <value>") unless ``ok``."""
    if not ok:
        raise ValueError(f"{name} must be {accepted}, got {value!r}")


def positive(name: str, value) -> None:
    """``value`` must be a finite number > 0."""
    require(is_number(value) and value > 0, name, "a finite number > 0", value)
