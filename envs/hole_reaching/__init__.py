"""Planar hole reaching (thesis §5.1, §5.2): a 3-link arm puts its end-effector into a hole.

``env``: the task, pure torch and batched; ``choices``: its variants and bounds (what a
trainer's options check against); ``plots``: pictures of episodes (the thesis's Fig. 2).
The choices import without TorchRL (whose envs import MuJoCo where it is installed); the env
is imported on first use (``from envs.hole_reaching import HoleReachingEnv``).
"""

import importlib

from ..motion import MOTION_OUTCOMES
from .choices import BOUNDS, VARIANTS

_FROM_ENV = ("HoleReachingConfig", "HoleReachingEnv", "plan_times")

__all__ = ["BOUNDS", "MOTION_OUTCOMES", "VARIANTS", *_FROM_ENV]


def __getattr__(name: str):
    if name not in _FROM_ENV:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(".env", __name__), name)
    globals()[name] = value
    return value
