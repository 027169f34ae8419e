"""Named experiment configurations for ``trainers/more.py``.

A configuration is one policy setting (variant, number of planning steps, stationary or
not, oracle); an experiment is a list of configurations, each run for several trials.

The thesis's Table 1 counts *replanning* steps (1, 4, 9) besides the initial plan: its
stationary policy with one replanning step (-70.0) differs from no replanning (-111.4),
which a stationary policy with a single planning step could not. So "4 replanning
steps" is ``n_plans = 5`` here, and ``n_plans = 1`` is the non-replanning baseline.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields, replace

from replan_torch.option_sets import MORE_OPTION_SETS, more_arguments

TT_SHORT_ITERATIONS = 200
# Pusher's budget on a 2-core machine (gym_pusher); 100 control steps an episode, twice
# Reacher's, with a 7-DoF arm.
PUSHER_TRIALS, PUSHER_ITERATIONS = 3, 180
TASKS = ("hole_reaching", "table_tennis", "ball_catching", "gym")
GYM_VARIANTS = ("static", "perturbed")  # envs.gym_replanning.VARIANTS, spelled out: no gymnasium needed here
HOLE_VARIANTS = ("static", "perturbed", "partial")
HOLE_FEATURES = ("rbf", "fourier", "learned", "learned-mlp")
TABLE_TENNIS_FEATURES = ("last", "predictor")
FEATURES = ("default", *HOLE_FEATURES, *TABLE_TENNIS_FEATURES)  # trainers.features.make_encoder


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
        "hole_reaching, table_tennis, ball_catching or gym (a gymnasium arm, --env-id)",
        _choice(*TASKS),
    )
    variant: str = _option(
        "perturbed",
        "hole reaching variant: static, perturbed or partial (gym: static or perturbed, the target moving once; "
        "the MuJoCo tasks: their task name)",
        _choice(*HOLE_VARIANTS, "table_tennis", "ball_catching"),
    )
    n_plans: int = _option(5, "planning steps rho (1 = no replanning; 5 = 4 replans)", _integer(1))
    stationary: bool = _option(False, "share one sub-policy over all planning steps", _boolean)
    oracle: bool = _option(False, "context = true final hole position from the start", _boolean)
    replan_mode: str = _option("replace", "'replace' or 'add' the replanned parameters", _choice("replace", "add"))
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
    gamma: float = _option(0.999, "entropy schedule factor (SPEC: 0.999 beats 0.99)", _real(0.0, 1.0))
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
        "ball catching domain: pretrain, deploy, or one part of the shift (deploy-thrower, -camera, -lag, "
        "-filter, -servos)",
        # envs.ball_catching.DOMAINS, spelled out so that hole reaching needs no MuJoCo
        _choice(
            "pretrain", "deploy", "deploy-thrower", "deploy-camera", "deploy-lag", "deploy-filter", "deploy-servos"
        ),
    )
    trace: str = _option(
        "auto",
        "table tennis: the filter covariance's trace in the context: on, off, or auto (on with replanning)",
        _choice("auto", "on", "off"),
    )
    late_start: bool = _option(
        False, "table tennis: plan once at the last replanning time (the late single plan; n_plans 1)", _boolean
    )
    bound: str = _option(
        "auto",
        "how the replanned movement is kept near its start (thesis §6): auto (ball catching: box; hole reaching: "
        "today's DMP), box (ball catching: the thesis's cut at +-10 degrees, zero desired velocity there; hole "
        "reaching: the trajectory cut at a band around the first plan), brake (ball catching: the rate limit "
        "brakes for the box), goal (the DMP goal clamped), safe (the safe DMP), none",
        _choice("auto", "box", "brake", "goal", "safe", "none"),  # envs.*.BOUNDS, spelled out (no MuJoCo needed)
    )
    env_id: str = _option(
        "Reacher-v5",
        "task gym: the gymnasium arm (a built-in ArmTask of envs.gym_tasks)",
        _choice("Reacher-v5", "Pusher-v5"),  # envs.gym_tasks.ARM_TASKS, spelled out: no gymnasium needed here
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
        if self.oracle and self.task != "hole_reaching":
            hint = " (for a gymnasium arm: --experiment gym)" if self.task == "gym" else ""
            raise ValueError(f"oracle exists for hole_reaching only, got task {self.task!r}{hint}")
        if self.late_start and (self.task != "table_tennis" or self.n_plans != 1):
            raise ValueError("late_start is a table_tennis option with n_plans 1")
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


def _hole_reaching(variant: str, replans: tuple[int, ...], **common) -> list[TrialConfig]:
    base = TrialConfig(variant=variant, **common)
    configs = [replace(base, name=f"{variant}/no-replanning", n_plans=1)]
    for r in replans:
        configs.append(replace(base, name=f"{variant}/stationary-r{r}", n_plans=r + 1, stationary=True))
    for r in replans:
        configs.append(replace(base, name=f"{variant}/nonstationary-r{r}", n_plans=r + 1))
    configs.append(replace(base, name=f"{variant}/oracle", n_plans=1, oracle=True))
    return configs


def _table_tennis(replans: int, **common) -> list[TrialConfig]:
    """§5.3: no replanning vs a non-stationary policy whose context adds the filter's trace,
    with the ablations that separate what the trace and what the timing buy: no replanning
    with the trace, replanning without it, and one plan at the last replanning time."""
    base = TrialConfig(task="table_tennis", variant="table_tennis", init_std=0.1, **common)
    ns = f"table_tennis/nonstationary-r{replans}"
    return [
        replace(base, name="table_tennis/no-replanning", n_plans=1),
        replace(base, name=ns, n_plans=replans + 1),
        replace(base, name=f"{ns}-no-trace", n_plans=replans + 1, trace="off"),
        replace(base, name="table_tennis/no-replanning-trace", n_plans=1, trace="on"),
        replace(base, name="table_tennis/late-single-plan", n_plans=1, late_start=True),
    ]


def _ball_catching(**common) -> list[TrialConfig]:
    """§5.4: pretrain on the recorded throws, transfer K, b to the deployment domain with a
    fresh Sigma, against learning there from scratch and against no replanning."""
    base = TrialConfig(task="ball_catching", variant="ball_catching", replan_mode="add", **common)
    pre = replace(base, domain="pretrain", n_iterations=106)
    deploy = replace(base, domain="deploy", n_iterations=41)
    # Transfer resets Sigma to a scaled identity that explores more than the converged policy
    # (std ~0.044 rad after pretraining) as the thesis did; from scratch starts as pretraining.
    transfer = replace(deploy, init_std=0.1)
    return [
        replace(pre, name="ball_catching/pretrain-r2", n_plans=3),
        replace(pre, name="ball_catching/pretrain-no-replanning", n_plans=1),
        replace(transfer, name="ball_catching/transfer-r2", n_plans=3, init_from="ball_catching/pretrain-r2"),
        replace(
            transfer,
            name="ball_catching/transfer-no-replanning",
            n_plans=1,
            init_from="ball_catching/pretrain-no-replanning",
        ),
        replace(deploy, name="ball_catching/scratch-r2", n_plans=3),
    ]


def _safe_replanning(**common) -> list[TrialConfig]:
    """Thesis §6: the ways to keep a replanned ball catching movement near its start, each
    learned as pretrain-r2 is: the thesis's joint box, the box with a braking rate limit, the
    clamped goal, the safe DMP, none."""
    base = TrialConfig(
        task="ball_catching", variant="ball_catching", replan_mode="add", domain="pretrain", n_plans=3, **common
    )
    catch = [
        replace(base, name=f"safe_replanning/catch-{b}", bound=b) for b in ("box", "brake", "goal", "safe", "none")
    ]
    # Perturbed hole reaching, non-stationary with 4 replans (the hole page's protocol): the
    # bounds of a band around the first plan, against today's unbounded DMP.
    reach = TrialConfig(variant="perturbed", n_plans=5, n_iterations=1000, n_eval=1000)
    return catch + [replace(reach, name=f"safe_replanning/reach-{b}", bound=b) for b in ("box", "goal", "safe", "none")]


def _gym(env_id: str, replans: int, **common) -> list[TrialConfig]:
    """A gymnasium arm (``envs/gym_replanning.py``): on the moving target, no replanning against
    stationary replanning (by replacement) and non-stationary replanning (by addition, which
    starts from the non-replanning behaviour); the static target without replanning as the
    reference of a target that stays put."""
    base = TrialConfig(task="gym", env_id=env_id, variant="perturbed", init_std=0.5, **common)
    r = replans
    return [
        replace(base, name="perturbed/no-replanning", n_plans=1),
        replace(base, name=f"perturbed/stationary-r{r}", n_plans=r + 1, stationary=True),
        replace(base, name=f"perturbed/nonstationary-r{r}-add", n_plans=r + 1, replan_mode="add"),
        replace(base, name="static/no-replanning", variant="static", n_plans=1),
    ]


def _neural_context_tt(**common) -> list[TrialConfig]:
    """Issue 11, thesis §3.1: table tennis with the EKF's context, the learned ball predictor
    and the raw last measurement, each with a stationary and a non-stationary policy (2
    replans), and no replanning. Without the trace (it hurts, docs/results/table_tennis.md)."""
    base = TrialConfig(task="table_tennis", variant="table_tennis", init_std=0.1, trace="off", **common)
    configs = [replace(base, name="neural_context/tt-no-replanning", n_plans=1)]
    for features, label in (("default", "ekf"), ("predictor", "predictor"), ("last", "last")):
        for stationary in (True, False):
            kind = "stationary" if stationary else "nonstationary"
            configs.append(
                replace(
                    base,
                    name=f"neural_context/tt-{label}-{kind}-r2",
                    n_plans=3,
                    stationary=stationary,
                    features=features,
                )
            )
    return configs


def _neural_context(**common) -> list[TrialConfig]:
    """Issue 11, hole reaching: where the context of perturbed hole reaching (4 replans,
    non-stationary) comes from. No replanning and the oracle bound it; between them the
    hand-made radial-basis features of the measured hole, random Fourier features of a
    48-point depth scan, and a keypoint encoder of the scan learned between MORE updates,
    with the same encoder left at its random initialisation as the control."""
    base = TrialConfig(variant="perturbed", **common)
    r4 = replace(base, n_plans=5)
    return [
        replace(base, name="neural_context/hole-no-replanning", n_plans=1),
        replace(r4, name="neural_context/hole-rbf", features="rbf"),
        replace(r4, name="neural_context/hole-fourier", features="fourier"),
        replace(r4, name="neural_context/hole-learned", features="learned"),
        # encoder_every past the budget: the learned encoder's architecture, never fitted
        replace(r4, name="neural_context/hole-learned-unfitted", features="learned", encoder_every=10**9),
        replace(base, name="neural_context/hole-oracle", n_plans=1, oracle=True),
    ]


TT_NEURAL_CONTEXT_ITERATIONS = 40  # table tennis: ~3 s an iteration here, 7 configurations x 5 trials
NEURAL_CONTEXT_ITERATIONS = 500  # half the thesis's 1000: the six configurations fit the 2-core machine's budget


@dataclass
class Experiment:
    configs: list[TrialConfig]
    n_trials: int
    description: str


def experiments() -> dict[str, Experiment]:
    return {
        "quick": Experiment(
            _hole_reaching("perturbed", (4,), n_iterations=150),
            n_trials=3,
            description="README main job: perturbed hole reaching, no / stationary / non-stationary "
            "replanning (4 replans) and the oracle, 3 trials x 150 iterations",
        ),
        "thesis": Experiment(
            _hole_reaching("perturbed", (1, 4, 9)) + _hole_reaching("partial", (1, 4, 9)),
            n_trials=10,
            description="thesis §5.1 and §5.2: 10 trials x 1000 iterations x 50 samples (last 1000 kept), "
            "1 / 4 / 9 replanning steps, stationary and non-stationary, perturbed and partial, with oracle",
        ),
        "table_tennis": Experiment(
            _table_tennis(2, n_iterations=TT_SHORT_ITERATIONS, n_samples=100, buffer_size=500, n_eval=500),
            n_trials=7,
            description=f"thesis §5.3 shortened to fit a 2-core machine: 7 trials x {TT_SHORT_ITERATIONS} "
            "iterations x 100 samples (last 500 kept), no replanning vs non-stationary with 2 replans, and the "
            "ablations (trace on/off, the late single plan)",
        ),
        "ball_catching": Experiment(
            _ball_catching(n_samples=40, buffer_size=400, init_std=0.05, n_eval=500),
            n_trials=5,
            description="thesis §5.4: pretrain 106 iterations on 100 recorded throws (2 replans by addition, "
            "and without replanning), transfer K, b to a shifted deployment domain for 41 iterations, "
            "against 41 iterations from scratch there; 40 samples per iteration, 5 trials",
        ),
        "safe_replanning": Experiment(
            _safe_replanning(n_iterations=106, n_samples=40, buffer_size=400, init_std=0.05, n_eval=500),
            n_trials=5,
            description="thesis §6, 5 trials: ball catching with the joint box (cut, zero desired velocity), the "
            "box with a braking rate limit, the clamped goal, the safe DMP and no bound, each pretrained as "
            "ball_catching/pretrain-r2 (106 iterations x 40 samples, 2 replans by addition); perturbed hole "
            "reaching (1000 iterations x 50 samples, 4 replans) with a band around the first plan cut, the goal "
            "clamped to it, the safe DMP in it, and no bound",
        ),
        "gym": Experiment(
            _gym("Reacher-v5", 4, n_iterations=100, n_samples=50, buffer_size=500, n_eval=200),
            n_trials=3,
            description="gymnasium's Reacher-v5 through the replanning wrapper, the target moving once: no "
            "replanning vs stationary (replacement) and non-stationary (addition) with 4 replans, and the static "
            "target; 3 trials x 100 iterations x 50 episodes (last 500 kept)",
        ),
        "gym_pusher": Experiment(
            _gym("Pusher-v5", 4, n_iterations=PUSHER_ITERATIONS, n_samples=50, buffer_size=1000, n_eval=200),
            n_trials=PUSHER_TRIALS,
            description="gymnasium's Pusher-v5 through the replanning wrapper, the goal sliding sideways once: no "
            "replanning vs stationary (replacement) and non-stationary (addition) with 4 replans, and the static "
            f"goal; {PUSHER_TRIALS} trials x {PUSHER_ITERATIONS} iterations x 50 episodes (last 1000 kept: the "
            "non-stationary model has 946 features)",
        ),
        "neural_context": Experiment(
            _neural_context(n_iterations=NEURAL_CONTEXT_ITERATIONS, n_eval=1000)
            + _neural_context_tt(n_iterations=TT_NEURAL_CONTEXT_ITERATIONS, n_samples=100, buffer_size=500, n_eval=500),
            n_trials=5,
            description="issue 11, 5 trials: perturbed hole reaching (4 replans, non-stationary) with the context "
            "from the hand-made radial-basis features, random Fourier features of a depth scan, a learned keypoint "
            f"encoder of the scan and the same encoder unfitted, against no replanning and the oracle "
            f"({NEURAL_CONTEXT_ITERATIONS} iterations x 50 samples, last 1000 kept); table tennis "
            f"({TT_NEURAL_CONTEXT_ITERATIONS} iterations x 100 samples, last 500 kept) with the EKF context, the "
            "learned ball predictor and the raw last measurement, stationary and non-stationary with 2 replans, "
            "and no replanning",
        ),
        "table_tennis_thesis": Experiment(
            _table_tennis(2, n_iterations=1000, n_samples=100, buffer_size=500, n_eval=1000),
            n_trials=7,
            description="thesis §5.3: 7 trials x 1000 iterations x 100 samples (last 500 kept), "
            "no replanning vs non-stationary with 2 replans, and the ablations",
        ),
    }
