"""Ball catching (thesis §5.4): a floor-mounted WAM with a cup catches thrown balls.

``env``: the task, its throw model, domains and recorded throws; ``scene``: the MJCF.
"""

from .env import (
    DOMAINS,
    SHIFT_PARTS,
    THROWS_FILE,
    BallCatchingEnv,
    CatchDomain,
    CatchingConfig,
    Thrower,
    air_drag,
    cup_restitution,
    make_domain,
    prepare,
    read_throws,
    write_throws,
)
from .scene import CatchSceneConfig, ball_catching_mjcf

__all__ = [
    "DOMAINS",
    "SHIFT_PARTS",
    "THROWS_FILE",
    "BallCatchingEnv",
    "CatchDomain",
    "CatchSceneConfig",
    "CatchingConfig",
    "Thrower",
    "air_drag",
    "cup_restitution",
    "ball_catching_mjcf",
    "make_domain",
    "prepare",
    "read_throws",
    "write_throws",
]
