"""Ball catching (thesis §5.4): a floor-mounted WAM with a cup catches thrown balls.

``env``: the task, its throw model, domains and recorded throws; ``scene``: the MJCF.
"""

from .env import (
    THROWS_FILE,
    BallCatchingEnv,
    CatchDomain,
    CatchingConfig,
    Thrower,
    air_drag,
    make_domain,
    prepare,
    read_throws,
    write_throws,
)
from .scene import CatchSceneConfig, ball_catching_mjcf

__all__ = [
    "THROWS_FILE",
    "BallCatchingEnv",
    "CatchDomain",
    "CatchSceneConfig",
    "CatchingConfig",
    "Thrower",
    "air_drag",
    "ball_catching_mjcf",
    "make_domain",
    "prepare",
    "read_throws",
    "write_throws",
]
