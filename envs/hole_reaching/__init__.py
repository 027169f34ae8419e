"""Planar hole reaching (thesis §5.1, §5.2): a 3-link arm puts its end-effector into a hole.

``env``: the task, pure torch and batched; ``choices``: its variants and bounds (what a
trainer's options check against); ``plots``: pictures of episodes (the thesis's Fig. 2).
"""

from ..motion import MOTION_OUTCOMES
from .choices import BOUNDS, VARIANTS
from .env import HoleReachingConfig, HoleReachingEnv, plan_times

__all__ = ["BOUNDS", "MOTION_OUTCOMES", "VARIANTS", "HoleReachingConfig", "HoleReachingEnv", "plan_times"]
