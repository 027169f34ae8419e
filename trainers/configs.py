"""Named experiment configurations for ``trainers/more.py``.

A configuration is one policy setting (variant, number of planning steps, stationary or
not, oracle); an experiment is a list of configurations, each run for several trials.

The thesis's Table 1 counts *replanning* steps (1, 4, 9) besides the initial plan: its
stationary policy with one replanning step (-70.0) differs from no replanning (-111.4),
which a stationary policy with a single planning step could not. So "4 replanning
steps" is ``n_plans = 5`` here, and ``n_plans = 1`` is the non-replanning baseline.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

TT_SHORT_ITERATIONS = 200


@dataclass
class TrialConfig:
    """One MORE run; every field is a command-line option of trainers/more.py."""

    name: str = field(default="nonstationary-r4", metadata={"help": "label of the configuration"})
    task: str = field(default="hole_reaching", metadata={"help": "hole_reaching, table_tennis or ball_catching"})
    variant: str = field(default="perturbed", metadata={"help": "hole reaching variant: static, perturbed or partial"})
    n_plans: int = field(default=5, metadata={"help": "planning steps rho (1 = no replanning; 5 = 4 replans)"})
    stationary: bool = field(default=False, metadata={"help": "share one sub-policy over all planning steps"})
    oracle: bool = field(default=False, metadata={"help": "context = true final hole position from the start"})
    replan_mode: str = field(default="replace", metadata={"help": "'replace' or 'add' the replanned parameters"})
    n_iterations: int = field(default=1000, metadata={"help": "MORE iterations per trial"})
    n_samples: int = field(default=50, metadata={"help": "new episodes per iteration"})
    buffer_size: int = field(default=1000, metadata={"help": "episodes kept for the model fit (FIFO)"})
    epsilon: float = field(default=0.5, metadata={"help": "KL bound per update"})
    gamma: float = field(default=0.999, metadata={"help": "entropy schedule factor (SPEC: 0.999 beats 0.99)"})
    h0: float = field(default=-75.0, metadata={"help": "asymptotic entropy of the schedule"})
    init_std: float = field(default=0.3, metadata={"help": "initial exploration standard deviation"})
    ridge: float = field(default=1e-6, metadata={"help": "ridge penalty of the reward model fit"})
    n_eval: int = field(default=1000, metadata={"help": "episodes of the final evaluation of the mean policy"})
    seed: int = field(default=0, metadata={"help": "seed of the trial (env, policy noise)"})
    checkpoint_every: int = field(default=50, metadata={"help": "iterations between checkpoints"})
    sim_threads: int = field(default=0, metadata={"help": "MuJoCo threads per trial (0: cores / workers)"})
    domain: str = field(default="pretrain", metadata={"help": "ball catching domain: pretrain or deploy"})
    init_from: str = field(
        default="",
        metadata={"help": "configuration whose trained K, b (same seed) start this one; Sigma = init_std^2 I"},
    )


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
    """§5.3: no replanning vs a non-stationary policy whose context adds the filter's trace."""
    base = TrialConfig(task="table_tennis", variant="table_tennis", init_std=0.1, **common)
    return [
        replace(base, name="table_tennis/no-replanning", n_plans=1),
        replace(base, name=f"table_tennis/nonstationary-r{replans}", n_plans=replans + 1),
    ]


def _ball_catching(**common) -> list[TrialConfig]:
    """§5.4: pretrain on the recorded throws, transfer K, b to the deployment domain with a
    fresh Sigma, against learning there from scratch and against no replanning."""
    base = TrialConfig(task="ball_catching", variant="ball_catching", replan_mode="add", **common)
    pre = replace(base, domain="pretrain", n_iterations=106)
    deploy = replace(base, domain="deploy", n_iterations=41)
    return [
        replace(pre, name="ball_catching/pretrain-r2", n_plans=3),
        replace(pre, name="ball_catching/pretrain-no-replanning", n_plans=1),
        replace(deploy, name="ball_catching/transfer-r2", n_plans=3, init_from="ball_catching/pretrain-r2"),
        replace(
            deploy,
            name="ball_catching/transfer-no-replanning",
            n_plans=1,
            init_from="ball_catching/pretrain-no-replanning",
        ),
        replace(deploy, name="ball_catching/scratch-r2", n_plans=3),
    ]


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
            n_trials=5,
            description=f"thesis §5.3 shortened to fit a 2-core machine: 5 trials x {TT_SHORT_ITERATIONS} "
            "iterations x 100 samples (last 500 kept), no replanning vs non-stationary with 2 replans",
        ),
        "ball_catching": Experiment(
            _ball_catching(n_samples=40, buffer_size=400, init_std=0.05, n_eval=500),
            n_trials=5,
            description="thesis §5.4: pretrain 106 iterations on 100 recorded throws (2 replans by addition, "
            "and without replanning), transfer K, b to a shifted deployment domain for 41 iterations, "
            "against 41 iterations from scratch there; 40 samples per iteration, 5 trials",
        ),
        "table_tennis_thesis": Experiment(
            _table_tennis(2, n_iterations=1000, n_samples=100, buffer_size=500, n_eval=1000),
            n_trials=7,
            description="thesis §5.3: 7 trials x 1000 iterations x 100 samples (last 500 kept), "
            "no replanning vs non-stationary with 2 replans",
        ),
    }
