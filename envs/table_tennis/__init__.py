"""Robot table tennis (thesis §5.3): a ceiling-mounted WAM returns balls from a cannon.

``env``: the task; ``scene``: the MJCF; ``stroke``: the planned forehand the DMP imitates;
``plots``: rendered and 3-D pictures of episodes.
"""

from .env import TableTennisConfig, TableTennisEnv, prepare
from .scene import SceneConfig, table_tennis_mjcf

__all__ = ["SceneConfig", "TableTennisConfig", "TableTennisEnv", "prepare", "table_tennis_mjcf"]
