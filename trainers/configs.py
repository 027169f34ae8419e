"""One trial's configuration, :class:`TrialConfig`: every field a checked command-line option.

The experiments built from it are in :mod:`trainers.experiments`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields

# The tasks' own choices, from modules that import neither MuJoCo nor gymnasium.
from envs.ball_catching.choices import BOUNDS as CATCH_BOUNDS
from envs.ball_catching.choices import DOMAINS
from envs.gym_choices import ARM_TASK_IDS
from envs.gym_choices import VARIANTS as GYM_VARIANTS
from envs.hole_reaching.choices import BOUNDS as HOLE_BOUNDS
from envs.hole_reaching.choices import VARIANTS as HOLE_VARIANTS
from replan_torch.checks import REPLAN_MODES
from replan_torch.option_sets import MORE_OPTION_SETS, more_arguments

TASKS = ("hole_reaching", "table_tennis", "ball_catching", "gym", "dm_control")
HOLE_FEATURES = ("rbf", "fourier", "learned", "learned-mlp")
TABLE_TENNIS_FEATURES = ("last", "predictor")
FEATURES = ("default", *HOLE_FEATURES, *TABLE_TENNIS_FEATURES)  # trainers.features.make_encoder
LIMITS = ("default", "strict")  # table tennis: the robot's joint limits, trainers.build.table_tennis_config


# Each field's check returns None for a valid value, else what a valid value is; the same
# checks serve the dataclass (Python API) and the command line (argparse types).
def _integer(low: int):
    def check(v):
        ok = isinstance(v, int) and not isinstance(v, bool) and v >= low
        return None if ok else f"an integer >= {low}"

    return check


def _real(low: float | None = None, high: float | None = None, open_low: bool = True):
    def check(v):
        ok = isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
        if ok and low is not None:
            ok = v > low if open_low else v >= low
        if ok and high is not None:
            ok = v <= high
        if ok:
            return None
        if low is None:
            return "a finite number"
        lo = f"{'(' if open_low else '['}{low:g}"
        return (
            f"a finite number in {lo}, {high:g}]"
            if high is not None
            else f"a finite number {'>' if open_low else '>='} {low:g}"
        )

    return check


def _choice(*values: str):
    def check(v):
        return None if v in values else "one of " + ", ".join(repr(x) for x in values)

    return check


def _boolean(v):
    return None if isinstance(v, bool) else "true or false"


def _text(v):
    return None if isinstance(v, str) else "a string"


def _option(default, help: str, check, identity: bool = True):
    """A config field: its default, help, validity check, and whether it is part of a trial's
    identity (changing it changes the trial's results, so a checkpoint made with another
    value cannot be resumed)."""
    return field(default=default, metadata={"help": help, "check": check, "identity": identity})


@dataclass
class TrialConfig:
    """One MORE run; every field is a command-line option of trainers/more.py.

    Invalid values raise ``ValueError`` naming the field and the allowed range.
    """

    name: str = _option("nonstationary-r4", "label of the configuration", _text)
    task: str = _option(
        "hole_reaching",
        "hole_reaching, table_tennis, ball_catching, gym (a gymnasium arm, --env-id) or dm_control (dm_control's "
        "reacher, one TorchRL step per control step, the policy as an action-chunk actor)",
        _choice(*TASKS),
    )
    variant: str = _option(
        "perturbed",
        "hole reaching variant: static, perturbed or partial (gym: static or perturbed, the target moving once; "
        "the MuJoCo tasks: their task name)",
        _choice(*HOLE_VARIANTS, "table_tennis", "ball_catching", "dm_control"),
    )
    n_plans: int = _option(
        5, "planning steps per episode (1 = no replanning; 5 = the first plan and 4 replans)", _integer(1)
    )
    stationary: bool = _option(False, "share one sub-policy over all planning steps", _boolean)
    oracle: bool = _option(False, "context = true final hole position from the start", _boolean)
    replan_mode: str = _option("replace", "'replace' or 'add' the replanned parameters", _choice(*REPLAN_MODES))
    n_iterations: int = _option(
        1000,
        "MORE iterations per trial; on ball_catching it sets both phases, pretraining and deployment, to this "
        "number; raising it on a finished run continues the run",
        _integer(1),
        identity=False,
    )
    n_samples: int = _option(50, "new episodes per iteration", _integer(2))
    buffer_size: int = _option(1000, "episodes kept for the model fit (FIFO)", _integer(2))
    epsilon: float = _option(0.5, "KL bound per update", _real(0.0))
    gamma: float = _option(
        0.999,
        "entropy schedule: each update keeps at least this share of the entropy above h0 (the bound is "
        "gamma (H - h0) + h0)",
        _real(0.0, 1.0),
    )
    h0: float = _option(-75.0, "asymptotic entropy of the schedule", _real())
    init_std: float = _option(0.3, "initial exploration standard deviation", _real(0.0))
    more_options: str = _option(
        "thesis",
        "MORE option set (Hüttenrauch & Neumann 2024, see MORE_OPTION_SETS): thesis, path (entropy bound from an "
        "evolution path), split-path (also KL bounds epsilon for the mean, epsilon / 5 for the covariance), all "
        "(also the robust fit); cas, split-cas, all-cas: the same with CAS-MORE's step-size control",
        _choice(*MORE_OPTION_SETS),
    )
    ridge: float = _option(1e-6, "ridge penalty of the reward model fit", _real(0.0, open_low=False))
    n_eval: int = _option(1000, "episodes of the final evaluation of the mean policy", _integer(1), identity=False)
    seed: int = _option(0, "seed of the trial (env, policy noise)", _integer(0))
    checkpoint_every: int = _option(50, "iterations between checkpoints", _integer(1), identity=False)
    sim_threads: int = _option(0, "MuJoCo threads per trial (0: cores / workers)", _integer(0), identity=False)
    logger: str = _option(
        "csv",
        "where the metrics go besides the trial's CSV files: csv (nowhere else), tensorboard (the tensorboard "
        "extra) or wandb (the wandb extra; WANDB_MODE=offline logs without an account)",
        _choice("csv", "tensorboard", "wandb"),
        identity=False,
    )
    domain: str = _option(
        "pretrain",
        "ball catching domain: pretrain (the recorded throws; evaluated on fresh ones, lab), lab, deploy, or one "
        "part of the shift (deploy-thrower, -camera, -lag, -filter, -servos)",
        _choice(*DOMAINS),
    )
    trace: str = _option(
        "auto",
        "table tennis: the filter covariance's trace in the context: on, off, or auto (on with replanning)",
        _choice("auto", "on", "off"),
    )
    late_start: bool = _option(
        False, "table tennis: plan once at the last replanning time (the late single plan; n_plans 1)", _boolean
    )
    filter_accel_std: float = _option(
        0.0,
        "table tennis: the ball filter's white process noise for the spin its model lacks (m/s^2); 0: the "
        "task's own (TableTennisConfig.filter_accel_std, the value the filter sweep chose)",
        _real(0.0, open_low=False),
    )
    limits: str = _option(
        "default",
        "table tennis: the robot's joint limits, which its rate limiter holds the commanded trajectory to: "
        "default (the WAM's, WAMParams) or strict (joints 1-3 about half the acceleration, STRICT_ACCEL_LIMIT); "
        "the demonstration is planned for the default either way (no stroke within the strict ones is in time)",
        _choice(*LIMITS),
    )
    bound: str = _option(
        "auto",
        "how the replanned movement is kept near its start (thesis §6): auto (ball catching: box; hole reaching: "
        "the plain DMP), box (ball catching: the thesis's cut at +-10 degrees, zero desired velocity there; hole "
        "reaching: the trajectory cut at a band around the first plan), brake (ball catching: the rate limit "
        "brakes for the box), goal (the DMP goal clamped), safe (the safe DMP), none",
        _choice("auto", *dict.fromkeys((*CATCH_BOUNDS, *HOLE_BOUNDS))),
    )
    env_id: str = _option(
        "Reacher-v5",
        "task gym: the gymnasium arm (a built-in ArmTask of envs.gym_tasks)",
        _choice(*ARM_TASK_IDS),
    )
    init_from: str = _option(
        "",
        "configuration whose trained K, b (same seed) start this one; Sigma = init_std^2 I",
        _text,
    )
    features: str = _option(
        "default",
        "where the context comes from (trainers/features.py): default (the env's own), rbf (radial-basis "
        "features of the measured hole), fourier (random Fourier features of the depth scan), learned (a keypoint "
        "encoder of the depth scan, fitted between MORE updates), learned-mlp (an MLP on the scan, fitted the "
        "same way); table tennis: last (the raw last camera measurement), predictor (the learned ball predictor, "
        "trained before the trials)",
        _choice(*FEATURES),
    )
    scan_points: int = _option(48, "points of the hole reaching depth scan (features fourier, learned)", _integer(2))
    feature_dim: int = _option(3, "context size of the fourier and learned features", _integer(1))
    encoder_every: int = _option(20, "iterations between the learned encoder's fits", _integer(1))
    predictor_flights: int = _option(6000, "table tennis predictor: simulated training flights", _integer(10))
    predictor_steps: int = _option(3000, "table tennis predictor: training steps", _integer(1))

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if isinstance(value, int) and not isinstance(value, bool) and f.type in (float, "float"):
                value = float(value)
                setattr(self, f.name, value)
            expected = f.metadata["check"](value)
            if expected is not None:
                raise ValueError(f"{f.name} must be {expected}, got {value!r}")
        if self.task == "hole_reaching" and self.variant not in HOLE_VARIANTS:
            raise ValueError(f"variant must be one of {HOLE_VARIANTS} for hole_reaching, got {self.variant!r}")
        if self.task == "gym" and self.variant not in GYM_VARIANTS:
            raise ValueError(f"variant must be one of {GYM_VARIANTS} for gym, got {self.variant!r}")
        if self.task not in ("hole_reaching", "gym") and self.variant != self.task:
            raise ValueError(f"variant must be {self.task!r} for task {self.task!r}, got {self.variant!r}")
        if self.task == "dm_control" and 50 % self.n_plans:
            raise ValueError(f"n_plans must divide dm_control's 50 control steps an episode, got {self.n_plans}")
        if self.oracle and self.task != "hole_reaching":
            hint = " (for a gymnasium arm: --experiment gym)" if self.task == "gym" else ""
            raise ValueError(f"oracle exists for hole_reaching only, got task {self.task!r}{hint}")
        if self.late_start and (self.task != "table_tennis" or self.n_plans != 1):
            raise ValueError("late_start is a table_tennis option with n_plans 1")
        if self.filter_accel_std and self.task != "table_tennis":
            raise ValueError(f"filter_accel_std is a table_tennis option, got task {self.task!r}")
        if self.limits != "default" and self.task != "table_tennis":
            raise ValueError(f"limits is a table_tennis option, got task {self.task!r}")
        if self.bound != "auto" and self.task not in ("ball_catching", "hole_reaching"):
            raise ValueError(f"bound is a ball_catching and hole_reaching option, got task {self.task!r}")
        if self.bound == "brake" and self.task != "ball_catching":
            raise ValueError(f"bound 'brake' is a ball_catching option, got task {self.task!r}")
        if self.replan_mode == "add" and self.stationary and self.n_plans > 1:
            raise ValueError("replan_mode 'add' needs stationary false (its later blocks hold increments)")
        if self.features in HOLE_FEATURES and self.task != "hole_reaching":
            raise ValueError(f"features {self.features!r} exist for hole_reaching only, got task {self.task!r}")
        if self.features in TABLE_TENNIS_FEATURES and self.task != "table_tennis":
            raise ValueError(f"features {self.features!r} is a table_tennis option, got task {self.task!r}")
        if self.features != "default" and self.oracle:
            raise ValueError("oracle gives the context itself: use features 'default' with it")

    def identity(self) -> dict:
        """The fields that decide a trial's results (what a checkpoint must agree on)."""
        return {f.name: getattr(self, f.name) for f in fields(self) if f.metadata["identity"]}


def more_options(cfg: TrialConfig) -> dict:
    """The extra ``MORE`` arguments of ``cfg.more_options`` (split bounds scaled from ``cfg.epsilon``)."""
    options = more_arguments(cfg.more_options, cfg.epsilon)
    options.pop("epsilon", None)  # the trainer passes cfg.epsilon to MORE itself
    return options


def identity_of(config: dict) -> dict:
    """:meth:`TrialConfig.identity` of a stored config dict (fields it lacks count as defaults)."""
    defaults = TrialConfig()
    return {
        f.name: config.get(f.name, getattr(defaults, f.name)) for f in fields(TrialConfig) if f.metadata["identity"]
    }
