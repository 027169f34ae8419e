"""Argument checks shared by the library and its envs: one message format everywhere."""

from __future__ import annotations

import numbers


def positive_int(name: str, value) -> int:
    """``value`` as an ``int`` if it is a whole number >= 1 (not a bool), else ``ValueError`` naming ``name``."""
    if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < 1:
        raise ValueError(f"{name} must be a positive integer, got {value!r}")
    return int(value)
