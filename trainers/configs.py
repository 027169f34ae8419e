"""One trial's configuration, :class:`TrialConfig`: MORE's and the trial's options, the task, and the task's own.

Every field is a checked option (:mod:`replan_torch.options`) and a command-line option of
``trainers/more.py``; the task's own options are a dataclass its registry entry owns
(:mod:`replan_torch.tasks`), held in ``task_config``. A configuration is stored flat
(:meth:`TrialConfig.to_dict`: the trial's fields, then the task's), and read back by
:meth:`TrialConfig.from_dict`, which also reads what runs and checkpoints of an earlier
version stored: every task's options side by side, those of other tasks at their defaults.
The experiments made of configurations are the tasks' (:func:`replan_torch.tasks.experiments`).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field, fields

from replan_torch import tasks
from replan_torch.checks import REPLAN_MODES
from replan_torch.option_sets import MORE_OPTION_SETS, more_arguments
from replan_torch.options import boolean, check_fields, checked_fields, choice, identity, integer, option, real, text


@dataclass(kw_only=True)
class TrialConfig:
    """One MORE run; every field is a command-line option of trainers/more.py, and so is every
    field of the task's own options (``task_config``, by default the task's defaults).

    Invalid values raise ``ValueError`` naming the field and the allowed range.
    """

    task: str = option("", "the task (a registered one, replan_torch.tasks)", text)
    name: str = option("nonstationary-r4", "label of the configuration", text)
    n_plans: int = option(
        5, "planning steps per episode (1 = no replanning; 5 = the first plan and 4 replans)", integer(1)
    )
    stationary: bool = option(False, "share one sub-policy over all planning steps", boolean)
    replan_mode: str = option("replace", "'replace' or 'add' the replanned parameters", choice(*REPLAN_MODES))
    init_from: str = option(
        "", "configuration whose trained K, b (same seed) start this one; Sigma = init_std^2 I", text
    )
    n_iterations: int = option(
        1000,
        "MORE iterations per trial; on an experiment whose configurations set their own (e.g. a pretraining "
        "and a deployment phase) it sets each to this number; raising it on a finished run continues the run",
        integer(1),
        identity=False,
    )
    n_samples: int = option(50, "new episodes per iteration", integer(2))
    buffer_size: int = option(1000, "episodes kept for the model fit (FIFO)", integer(2))
    epsilon: float = option(0.5, "KL bound per update", real(0.0))
    gamma: float = option(
        0.999,
        "entropy schedule: each update keeps at least this share of the entropy above h0 (the bound is "
        "gamma (H - h0) + h0)",
        real(0.0, 1.0),
    )
    h0: float = option(-75.0, "asymptotic entropy of the schedule", real())
    init_std: float = option(0.3, "initial exploration standard deviation", real(0.0))
    more_options: str = option(
        "thesis",
        "MORE option set (Hüttenrauch & Neumann 2024, see MORE_OPTION_SETS): thesis, path (entropy bound from an "
        "evolution path), split-path (also KL bounds epsilon for the mean, epsilon / 5 for the covariance), all "
        "(also the robust fit); cas (CAS-MORE as its authors define it: their covariance bound, model growth, "
        "clipped returns and gated step-size control); library-cas, library-split-cas, library-all-cas: path, "
        "split-path and all with CAS-MORE's step-size control",
        choice(*MORE_OPTION_SETS),
    )
    ridge: float = option(1e-6, "ridge penalty of the reward model fit", real(0.0, open_low=False))
    n_eval: int = option(1000, "episodes of the final evaluation of the mean policy", integer(1), identity=False)
    seed: int = option(0, "seed of the trial (env, policy noise)", integer(0))
    checkpoint_every: int = option(50, "iterations between checkpoints", integer(1), identity=False)
    sim_threads: int = option(0, "simulation threads per trial (0: cores / workers)", integer(0), identity=False)
    logger: str = option(
        "csv",
        "where the metrics go besides the trial's CSV files: csv (nowhere else), tensorboard (the tensorboard "
        "extra) or wandb (the wandb extra; WANDB_MODE=offline logs without an account)",
        choice("csv", "tensorboard", "wandb"),
        identity=False,
    )
    task_config: object = field(default=None)  # the task's own options (its registered dataclass); None: defaults

    def __post_init__(self) -> None:
        check_fields(self)
        task = task_of(self.task)
        if self.task_config is None:
            self.task_config = task.options()
        elif not isinstance(self.task_config, task.options):
            raise TypeError(
                f"task_config must be a {task.options.__name__} (the options of task {self.task!r}), "
                f"got {type(self.task_config).__name__}"
            )
        if self.replan_mode == "add" and self.stationary and self.n_plans > 1:
            raise ValueError("replan_mode 'add' needs stationary false (its later blocks hold increments)")
        task.check(self)

    @classmethod
    def make(cls, task: str, **values) -> TrialConfig:
        """A configuration of ``task`` from option values, the trial's and the task's own alike."""
        return cls.from_dict({"task": task, **values})

    @classmethod
    def from_dict(cls, values: dict, strict: bool = True) -> TrialConfig:
        """A configuration from flat option values (:meth:`to_dict`'s form). ``strict=False`` reads
        a stored one: options that no longer belong to its task are left out (a run or checkpoint
        of an earlier version stored every task's options, those of other tasks at their defaults),
        and an option it predates takes the value it had then (``Task.stored_defaults``), not
        today's default."""
        if "task" not in values:
            raise ValueError("a configuration names its task ('task')")
        task = task_of(values["task"])
        own = {f.name for f in fields(task.options)}
        trial = {f.name for f in fields(cls)} - {"task_config"}
        for key in values:
            if strict and key not in own and key not in trial:
                raise ValueError(_not_an_option(key, task.name))
        if not strict:
            values = {k: v for k, v in task.stored_defaults.items() if k in own} | values
        config = task.options(**{k: v for k, v in values.items() if k in own})
        return cls(**{k: v for k, v in values.items() if k in trial}, task_config=config)

    def replace(self, **values) -> TrialConfig:
        """A copy with ``values`` changed (the trial's options and the task's alike)."""
        return type(self).from_dict(self.to_dict() | values)

    def to_dict(self) -> dict:
        """The flat option values: the trial's fields, then the task's own."""
        out = {f.name: getattr(self, f.name) for f in fields(self) if f.name != "task_config"}
        return out | dataclasses.asdict(self.task_config)

    def identity(self) -> dict:
        """The options that decide a trial's results (what a checkpoint must agree on)."""
        return identity(self) | identity(self.task_config)

    def __getattr__(self, name: str):
        # A task's option reads as an attribute of the configuration (cfg.variant): only called
        # for a name that is not a field of the trial.
        options = self.__dict__.get("task_config")
        if options is not None and not name.startswith("_") and name in {f.name for f in fields(options)}:
            return getattr(options, name)
        raise AttributeError(f"{type(self).__name__} of task {self.__dict__.get('task')!r} has no option {name!r}")


def task_of(name: str) -> tasks.Task:
    """The registered task ``name`` (``ValueError`` listing the tasks where none is), whose options
    must not reuse a trial option's name (both are options of one command line)."""
    try:
        task = tasks.get(name)
    except LookupError as err:
        raise ValueError(str(err)) from None
    clash = {f.name for f in fields(task.options)} & {f.name for f in fields(TrialConfig)}
    if clash:
        raise ValueError(f"task {name!r} has options named like the trial's: {', '.join(sorted(clash))}")
    return task


def _not_an_option(key: str, task: str) -> str:
    owners = tasks.owners(key)
    if owners:
        return f"{key} is an option of the {' and '.join(owners)} task{'s' * (len(owners) > 1)}, not of {task}"
    return f"{key} is no option of the trial or of the {task} task"


def configurations(experiment: str) -> list[TrialConfig]:
    """The configurations of the registered experiment ``experiment`` (:func:`replan_torch.tasks.experiments`)."""
    return [TrialConfig.from_dict(c) for c in tasks.experiments()[experiment].configs]


def trial_options() -> list[dataclasses.Field]:
    """The trial's own options (every field but ``task`` and ``task_config``)."""
    return [f for f in checked_fields(TrialConfig) if f.name != "task"]


def more_options(cfg: TrialConfig) -> dict:
    """The extra ``MORE`` arguments of ``cfg.more_options`` (split bounds scaled from ``cfg.epsilon``)."""
    options = more_arguments(cfg.more_options, cfg.epsilon)
    options.pop("epsilon", None)  # the trainer passes cfg.epsilon to MORE itself
    return options


def identity_of(config: dict) -> dict:
    """:meth:`TrialConfig.identity` of a stored configuration (fields it lacks count as defaults)."""
    return TrialConfig.from_dict(config, strict=False).identity()
