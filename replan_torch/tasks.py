"""The task registry: the tasks a trainer learns on, and the experiments made of them.

A :class:`Task` is what a trainer needs to know of a task, and nothing else (dm_control's
``suite`` and MuJoCo Playground's registry are the models): its name, its own options (a
dataclass of checked fields, :mod:`replan_torch.options`, with defaults, ranges and cross-field
checks), how its env is made for ``n_envs``, a seed and trial seeds, what its episodes report
(:meth:`Task.outcomes`), its context encoders, what it prepares once per run and the extras it
needs. An :class:`Experiment` is a named list of configurations, each run for several trials;
a configuration is a plain dict of option values (the trial's, such as ``n_plans``, and the
task's own), so a task module needs neither the trainer nor torch to declare one.

Tasks are found in three ways, each ending in :func:`register`:

* the package entry point group ``replan_torch.tasks``: each entry a :class:`Task` (the
  built-in tasks of :mod:`replan_torch.envs`, and those of any installed package that
  declares one in its ``pyproject.toml``);
* a module of one's own that calls :func:`register` when imported
  (``trainers/more.py --task-module my_robot.tasks``, or :func:`load_module`);
* :func:`register` called directly.

A task's experiments come with it (:meth:`Task.experiments`); one without any gets a default
experiment of one configuration, named after the task. :func:`register_experiment` adds an
experiment on any registered task. The task modules import neither torch nor a simulator (the
env is imported inside :meth:`Task.make_env`), so a command line reads the registry, its
options and its experiments before anything heavy is imported.
"""

from __future__ import annotations

import dataclasses
import difflib
import importlib
import importlib.metadata
from collections.abc import Mapping
from pathlib import Path

__all__ = [
    "Experiment",
    "NoOptions",
    "Task",
    "entry_points",
    "experiments",
    "get",
    "load_module",
    "owners",
    "register",
    "register_experiment",
    "tasks",
]

ENTRY_POINTS = "replan_torch.tasks"  # the package entry point group of the tasks
DEFAULT_TRIALS = 3  # trials of a task's default experiment


@dataclasses.dataclass(frozen=True)
class Experiment:
    """Named configurations, each run for ``n_trials`` trials (seeds ``seed, seed + 1, ...``).

    Args:
        configs: one dict per configuration: its ``"name"`` (unique in the experiment), its
            ``"task"`` and the option values that differ from the defaults (the trial's and the
            task's own options alike).
        n_trials: trials per configuration.
        description: one or two sentences for the trainer's ``--help``.
    """

    configs: tuple[Mapping, ...]
    n_trials: int
    description: str

    def __post_init__(self) -> None:
        object.__setattr__(self, "configs", tuple(dict(c) for c in self.configs))
        names = [c.get("name") for c in self.configs]
        if not self.configs or None in names or len(set(names)) < len(names):
            raise ValueError(f"an experiment's configs need one unique 'name' each, got {names}")
        if any("task" not in c for c in self.configs):
            raise ValueError("every configuration of an experiment names its 'task'")
        if not isinstance(self.n_trials, int) or self.n_trials < 1:
            raise ValueError(f"n_trials must be an integer >= 1, got {self.n_trials!r}")

    @property
    def tasks(self) -> tuple[str, ...]:
        """The tasks of its configurations, in their order."""
        return tuple(dict.fromkeys(c["task"] for c in self.configs))


@dataclasses.dataclass
class NoOptions:
    """The options of a task that has none of its own."""


class Task:
    """A task the trainer can learn on. Subclass it, set the class attributes, override what
    the task has, and :func:`register` an instance.

    Attributes:
        name: the registry's key, a configuration's ``"task"``.
        options: a dataclass of checked fields (:func:`replan_torch.options.option`): the
            task's own options, each a command-line option of the trainer; its
            ``__post_init__`` checks them (:func:`replan_torch.options.check_fields`).
        extras: the ``pyproject.toml`` extras its env needs, each with the modules that stand
            for it (the trainer checks them before a run starts).
        batchable: its env takes ``trial_seeds`` (several trials in one batch of envs, each
            block of envs drawing from its trial's generator).
        batch_by_default: a configuration's trials run as one batch unless told otherwise.
        threaded: its env takes ``threads`` (simulation threads per trial; the trainer shares
            the cores between its workers).
        stored_defaults: for an option whose default changed after runs were stored without it
            (they predate the option), the value those runs had: a stored configuration that
            lacks it is read with this value, not today's default.
    """

    name: str = ""
    options: type = NoOptions
    extras: Mapping[str, tuple[str, ...]] = {}
    batchable: bool = False
    batch_by_default: bool = False
    threaded: bool = False
    stored_defaults: Mapping[str, object] = {}

    def make_env(self, cfg, n_envs: int, seed: int, trial_seeds: list[int] | None = None, threads: int | None = None):
        """The task's TorchRL env of ``n_envs`` episodes for the trial configuration ``cfg``
        (its options: ``cfg.task_config``). Either one TorchRL step per planning segment
        (``"context"``, ``"plan_step"`` in, the DMP parameters as ``"action"``), or a step-based
        env with ``episode_steps``, ``actor(policy)`` and ``segments(batch)`` (the chunk actor's)."""
        raise NotImplementedError(f"task {self.name!r} does not say how its env is made (Task.make_env)")

    def check(self, cfg) -> None:
        """Refuse (``ValueError``) a combination of the trial's options and the task's that no
        single option's check rules out (e.g. a planning count the episode cannot split)."""

    def label(self, options) -> str:
        """A short title of the task with these options (the learning curves' panels)."""
        return self.name.replace("_", " ")

    def evaluation(self, cfg):
        """The configuration a trial of ``cfg`` is finally evaluated on (by default ``cfg``)."""
        return cfg

    def outcomes(self, last) -> dict[str, float]:
        """What the episodes of a batch report besides the return, from their last planning
        segment's ``"next"`` entries ``last`` (a TensorDict ``[n_episodes]``): each a number the
        trainer logs per iteration and the evaluation reports."""
        return {}

    def has_encoder(self, cfg) -> bool:
        """Whether a context encoder (:meth:`encoder`) writes the policy's context in place of the env's."""
        return False

    def encoder(self, cfg, env=None, root: Path | None = None):
        """The context encoder of ``cfg`` (a :class:`~replan_torch.encoders.ContextEncoder`) or
        ``None``; ``env`` (the trial's) gives the task's constants, ``root`` is the run folder,
        where what the encoder trains once per run is kept (:meth:`prepare`)."""
        return None

    def encoder_fit_every(self, cfg) -> int | None:
        """Iterations between fits of a learned encoder between MORE updates; ``None``: fixed."""
        return None

    def prepare(self, cfg, root: Path, log=print) -> None:
        """What a run of ``cfg`` needs once, before its trials start, kept in the run folder
        ``root`` (e.g. a trained predictor of the ball; a rerun reuses it)."""

    def experiments(self) -> Mapping[str, Experiment]:
        """The task's named experiments (the trainer's ``--experiment``)."""
        return {}

    def __repr__(self) -> str:
        return f"<task {self.name!r} of {type(self).__module__}>"


_TASKS: dict[str, Task] = {}
_INSTALLED: dict[str, Task] = {}  # those of the entry points
_EXPERIMENTS: dict[str, Experiment] = {}  # added by register_experiment
_loaded = False


def register(task: Task) -> Task:
    """Add ``task`` to the registry (again: nothing happens); returns it. Another task of the
    same name is refused: a task module imported under two names would register twice."""
    if not isinstance(task, Task) or not task.name or not isinstance(task.name, str):
        raise TypeError(f"register takes a Task instance with a name, got {task!r}")
    if not dataclasses.is_dataclass(task.options):
        raise TypeError(f"task {task.name!r}: options must be a dataclass, got {task.options!r}")
    old = _TASKS.get(task.name)
    if old is not None and old is not task:
        raise ValueError(f"task {task.name!r} is registered twice: {old!r} and {task!r}")
    _TASKS[task.name] = task
    return task


def register_experiment(name: str, experiment: Experiment) -> None:
    """Add an experiment (on any registered task) under ``name``."""
    if not isinstance(experiment, Experiment):
        raise TypeError(f"register_experiment takes an Experiment, got {experiment!r}")
    if _EXPERIMENTS.get(name, experiment) is not experiment:
        raise ValueError(f"experiment {name!r} is registered twice")
    _EXPERIMENTS[name] = experiment


def _load_entry_points() -> None:
    global _loaded
    if _loaded:
        return
    _loaded = True
    for entry in importlib.metadata.entry_points(group=ENTRY_POINTS):
        try:
            task = entry.load()
        except Exception as err:  # an installed package's task that cannot be imported: say which
            raise ImportError(f"the task entry point {entry.name} = {entry.value} fails to load: {err}") from err
        _INSTALLED[entry.name] = register(task)


def entry_points() -> dict[str, Task]:
    """The tasks of the installed packages' entry points (the built-in ones among them)."""
    _load_entry_points()
    return dict(_INSTALLED)


def load_module(name: str) -> None:
    """Import the module ``name`` (e.g. ``my_robot.tasks``), which registers its tasks."""
    try:
        importlib.import_module(name)
    except ModuleNotFoundError as err:
        if err.name is not None and name.startswith(err.name):
            raise ModuleNotFoundError(
                f"no module {name!r} to load tasks from (is its folder on PYTHONPATH, or its package installed?)"
            ) from None
        raise


def tasks() -> dict[str, Task]:
    """Every registered task by name: the installed entry points' and those registered since."""
    _load_entry_points()
    return dict(_TASKS)


def get(name: str) -> Task:
    """The registered task ``name``; ``LookupError`` listing the tasks (and the nearest name)."""
    known = tasks()
    if name in known:
        return known[name]
    near = difflib.get_close_matches(str(name), known, n=1)
    hint = f" (did you mean {near[0]!r}?)" if near else ""
    raise LookupError(
        f"task must be one of {', '.join(repr(k) for k in known)}, got {name!r}{hint}; "
        "a task of your own is registered by importing its module (trainers/more.py --task-module MODULE)"
    )


def experiments() -> dict[str, Experiment]:
    """Every experiment by name: each task's own (a default one for a task without any), then
    those added with :func:`register_experiment`."""
    out: dict[str, Experiment] = {}
    for task in tasks().values():
        own = dict(task.experiments())
        if not own:
            own = {
                task.name: Experiment(
                    ({"name": task.name, "task": task.name},),
                    DEFAULT_TRIALS,
                    f"the {task.name} task with its default options, {DEFAULT_TRIALS} trials",
                )
            }
        for name, experiment in own.items():
            if name in out:
                raise ValueError(f"experiment {name!r} is declared by two tasks")
            out[name] = experiment
    for name, experiment in _EXPERIMENTS.items():
        if name in out and out[name] is not experiment:
            raise ValueError(f"experiment {name!r} is declared by a task and registered again")
        out[name] = experiment
    return out


def owners(option: str) -> list[str]:
    """The registered tasks that have the option ``option`` (a field of their options)."""
    return [t.name for t in tasks().values() if option in {f.name for f in dataclasses.fields(t.options)}]
