"""The experiment catalogue of ``trainers/more.py``: named lists of configurations.

A configuration is one policy setting (variant, number of planning steps, stationary or
not, oracle); an experiment is a list of configurations, each run for several trials, and
a results page (:mod:`trainers.pages`) is registered for the experiments it reads.

The thesis's Table 1 counts *replanning* steps (1, 4, 9) besides the initial plan: its
stationary policy with one replanning step (-70.0) differs from no replanning (-111.4),
which a stationary policy with a single planning step could not. So "4 replanning
steps" is ``n_plans = 5`` here, and ``n_plans = 1`` is the non-replanning baseline.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

from envs.ball_catching.choices import BOUNDS as CATCH_BOUNDS
from envs.hole_reaching.choices import BOUNDS as HOLE_BOUNDS
from trainers.configs import TrialConfig

TT_SHORT_ITERATIONS = 200
# Pusher's budget on a 2-core machine (gym_pusher); 100 control steps an episode, twice
# Reacher's, with a 7-DoF arm.
PUSHER_TRIALS, PUSHER_ITERATIONS = 3, 180
# Safe replanning's hole reaching bounds: ball catching's that hole reaching has, in the page's order.
REACH_BOUNDS = tuple(b for b in CATCH_BOUNDS if b in HOLE_BOUNDS)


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


def _table_tennis_strict(replans: int, **common) -> list[TrialConfig]:
    """No replanning and the non-stationary policy on a robot with the stricter joint limits
    (``limits="strict"``): the demonstrated stroke played through its rate limiter, since no
    stroke within them reaches the hit in the time the ball allows. Named apart so that
    ``--only no-replanning`` on the main pair does not pick them up."""
    base = TrialConfig(task="table_tennis", variant="table_tennis", init_std=0.1, limits="strict", **common)
    return [
        replace(base, name="table_tennis_strict/no-replanning", n_plans=1),
        replace(base, name=f"table_tennis_strict/nonstationary-r{replans}", n_plans=replans + 1),
    ]


# The filter sweep (thesis §5.3: the filter was tuned "to maximize the performance of policy
# search without replanning"): the process noise on a factor-2 grid about the task's value.
# With its noise estimate the filter's assumed camera noise is a one-frame prior only, so the
# process noise is what is left to tune.
TT_FILTER_ACCEL_STDS = (0.125, 0.25, 0.5, 1.0, 2.0)
TT_FILTER_ITERATIONS = 100


def _table_tennis_filter(**common) -> list[TrialConfig]:
    """No replanning with the ball filter's process noise swept (:data:`TT_FILTER_ACCEL_STDS`)."""
    base = TrialConfig(task="table_tennis", variant="table_tennis", init_std=0.1, n_plans=1, **common)
    return [replace(base, name=f"table_tennis_filter/accel-{a:g}", filter_accel_std=a) for a in TT_FILTER_ACCEL_STDS]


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
    catch = [replace(base, name=f"safe_replanning/catch-{b}", bound=b) for b in CATCH_BOUNDS]
    # Perturbed hole reaching, non-stationary with 4 replans (the hole page's protocol): the
    # bounds of a band around the first plan, against today's unbounded DMP.
    reach = TrialConfig(variant="perturbed", n_plans=5, n_iterations=1000, n_eval=1000)
    return catch + [replace(reach, name=f"safe_replanning/reach-{b}", bound=b) for b in REACH_BOUNDS]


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


def _dm_control(replans: int, **common) -> list[TrialConfig]:
    """dm_control's reacher through TorchRL's ``DMControlEnv``, the policy as an action-chunk
    actor (``envs/dm_control_reacher.py``): no replanning against stationary replanning (by
    replacement) and non-stationary replanning (by addition)."""
    base = TrialConfig(task="dm_control", variant="dm_control", init_std=0.5, **common)
    r = replans
    return [
        replace(base, name="no-replanning", n_plans=1),
        replace(base, name=f"stationary-r{r}", n_plans=r + 1, stationary=True),
        replace(base, name=f"nonstationary-r{r}-add", n_plans=r + 1, replan_mode="add"),
    ]


def _neural_context_tt(**common) -> list[TrialConfig]:
    """Thesis §3.1 (context features): table tennis with the EKF's context, the learned ball predictor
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
    """Thesis §3.1 (context features), hole reaching: where the context of perturbed hole reaching (4 replans,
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
        "dm_control": Experiment(
            _dm_control(4, n_iterations=50, n_samples=30, buffer_size=300, gamma=0.99, n_eval=100),
            n_trials=6,  # the fewest for a paired comparison by seed (trainers.verdict.MIN_PAIRS)
            description="dm_control's reacher (the policy an action-chunk actor on TorchRL's DMControlEnv, one "
            "TorchRL step per control step): no replanning vs stationary (replacement) and non-stationary "
            "(addition) with 4 replans; 6 trials x 50 iterations x 30 episodes (last 300 kept)",
        ),
        "neural_context": Experiment(
            _neural_context(n_iterations=NEURAL_CONTEXT_ITERATIONS, n_eval=1000)
            + _neural_context_tt(n_iterations=TT_NEURAL_CONTEXT_ITERATIONS, n_samples=100, buffer_size=500, n_eval=500),
            n_trials=5,
            description="context features, 5 trials: perturbed hole reaching (4 replans, non-stationary) with the "
            "context from the hand-made radial-basis features, random Fourier features of a depth scan, a learned "
            f"keypoint encoder of the scan and the same encoder unfitted, against no replanning and the oracle "
            f"({NEURAL_CONTEXT_ITERATIONS} iterations x 50 samples, last 1000 kept); table tennis "
            f"({TT_NEURAL_CONTEXT_ITERATIONS} iterations x 100 samples, last 500 kept) with the EKF context, the "
            "learned ball predictor and the raw last measurement, stationary and non-stationary with 2 replans, "
            "and no replanning",
        ),
        "table_tennis_filter": Experiment(
            _table_tennis_filter(n_iterations=TT_FILTER_ITERATIONS, n_samples=100, buffer_size=500, n_eval=500),
            n_trials=6,  # the fewest for a paired comparison by seed (trainers.verdict.MIN_PAIRS)
            description="thesis §5.3's filter tuning: no replanning with the ball filter's process noise "
            f"{', '.join(f'{a:g}' for a in TT_FILTER_ACCEL_STDS)} m/s^2, 6 trials x {TT_FILTER_ITERATIONS} "
            "iterations x 100 samples (last 500 kept)",
        ),
        "table_tennis_thesis": Experiment(
            _table_tennis(2, n_iterations=1000, n_samples=100, buffer_size=500, n_eval=1000)
            + _table_tennis_strict(2, n_iterations=1000, n_samples=100, buffer_size=500, n_eval=1000),
            n_trials=7,
            description="thesis §5.3: 7 trials x 1000 iterations x 100 samples (last 500 kept), "
            "no replanning vs non-stationary with 2 replans, the ablations, and the pair on a robot with "
            "stricter joint limits",
        ),
    }
