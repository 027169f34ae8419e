"""Which optional extras a run needs, checked in the trainer's process before any trial starts.

A missing extra found inside a worker process would end that worker half-way (and, raised
as ``SystemExit`` there, leave a pool waiting for it); found here it is one line that names
the extra to install. The check looks the packages up without importing them.
"""

from __future__ import annotations

import importlib.util

from trainers.configs import TrialConfig

# The extras of pyproject.toml and the packages that stand for them.
EXTRA_PACKAGES = {
    "robots": ("mujoco", "pytorch_kinematics"),
    "gym": ("gymnasium",),
    "tensorboard": ("tensorboard",),
    "wandb": ("wandb",),
    "distributed": ("ray",),
    "dm_control": ("dm_control",),
}
TASK_EXTRAS = {"table_tennis": "robots", "ball_catching": "robots", "gym": "gym", "dm_control": "dm_control"}


class ExtraMissing(RuntimeError):
    """An optional extra that the run needs is not installed."""


def _installed(module: str) -> bool:
    try:
        return importlib.util.find_spec(module) is not None
    except (ImportError, ValueError):  # a parent package missing, or a module set to None (blocked)
        return False


def needed_extras(cfg: TrialConfig) -> dict[str, str]:
    """The extras a trial of ``cfg`` needs, each with the option that asks for it."""
    needs = {}
    if cfg.task in TASK_EXTRAS:
        needs[TASK_EXTRAS[cfg.task]] = f"task {cfg.task}"
    if cfg.logger in EXTRA_PACKAGES:
        needs[cfg.logger] = f"--logger {cfg.logger}"
    return needs


def check_extras(configs: list[TrialConfig], backend: str = "local") -> None:
    """Raise :class:`ExtraMissing` (one line: the option, the extra, the install command) for
    the first extra that ``configs`` or ``backend`` need and that is not installed."""
    needs: dict[str, str] = {}
    for cfg in configs:
        for extra, reason in needed_extras(cfg).items():
            needs.setdefault(extra, reason if reason.startswith("--") else f"{cfg.name} ({reason})")
    if backend == "ray":
        needs["distributed"] = "--backend ray"
    for extra, reason in needs.items():
        missing = [m for m in EXTRA_PACKAGES[extra] if not _installed(m)]
        if missing:
            raise ExtraMissing(
                f"{reason} needs the {extra} extra ({', '.join(missing)} not installed): pip install -e '.[{extra}]'"
            )
