"""Ball catching as a task of the registry (:mod:`replan_torch.tasks`): its options, env and experiments."""

from __future__ import annotations

from dataclasses import dataclass, replace

from replan_torch.options import check_fields, choice, option
from replan_torch.tasks import Experiment, Task

from ..hole_reaching.choices import BOUNDS as HOLE_BOUNDS
from .choices import BOUNDS, CUPS, DOMAINS, HELD_OUT, SAFE_BANDS


@dataclass
class BallCatchingOptions:
    """Ball catching's own options (:class:`~replan_torch.envs.ball_catching.BallCatchingEnv`)."""

    domain: str = option(
        "pretrain",
        "pretrain (the recorded throws; evaluated on fresh ones, lab), lab, deploy, or one part of the shift "
        "(deploy-thrower, -camera, -lag, -filter, -servos)",
        choice(*DOMAINS),
    )
    bound: str = option(
        "auto",
        "how the replanned movement is kept near its start (thesis §6): auto and box (the thesis's cut at +-10 "
        "degrees, zero desired velocity there), brake (the rate limit brakes for the box), goal (the DMP goal "
        "clamped), safe (the safe DMP), none",
        choice("auto", *BOUNDS),
    )
    cup: str = option(
        "compliant",
        "the cup's contact (envs/ball_catching/scene.py): compliant (e ~ 0.78, the ball's cited restitution on a "
        "compliant surface; no measurement of a cup exists) or hard (e ~ 0.89, the ball on a steel block; the cup "
        "of the runs stored before the compliant one)",
        choice(*CUPS),
    )
    safe_band: str = option(
        "worst",
        "bound=safe's band inside the +-10 degree box (envs/ball_catching/env.py, safe_half_width): worst (by the "
        "servos' worst case over every command the safe DMP can produce), edge (by the tracking error of fast "
        "approaches to its edge; the band of the runs stored before worst), demo, box",
        choice(*SAFE_BANDS),
    )

    def __post_init__(self) -> None:
        check_fields(self)


class BallCatchingTask(Task):
    """A floor-mounted WAM catches thrown balls in a cup (thesis §5.4), in MuJoCo."""

    name = "ball_catching"
    options = BallCatchingOptions
    extras = {"robots": ("mujoco", "pytorch_kinematics")}
    batchable = True
    threaded = True
    # Runs stored before these options were made with the hard cup and the edge band.
    stored_defaults = {"cup": "hard", "safe_band": "edge"}

    def make_env(self, cfg, n_envs, seed, trial_seeds=None, threads=None):
        from .env import BallCatchingEnv

        o = cfg.task_config
        return BallCatchingEnv(
            n_envs,
            cfg.n_plans,
            domain=o.domain,
            replan_mode=cfg.replan_mode,
            config=catching_config(o.cup, o.safe_band),
            seed=seed,
            nthread=threads,
            bound="box" if o.bound == "auto" else o.bound,
            trial_seeds=trial_seeds,
        )

    def evaluation(self, cfg):
        """Pretraining is judged on fresh throws of the lab's thrower (held out), not on the
        recorded throws it learned from."""
        domain = HELD_OUT.get(cfg.task_config.domain, cfg.task_config.domain)
        return replace(cfg, task_config=replace(cfg.task_config, domain=domain))

    def outcomes(self, last) -> dict[str, float]:
        from ..outcomes import catch_outcomes

        return catch_outcomes(last)

    def experiments(self) -> dict[str, Experiment]:
        return {
            "ball_catching": Experiment(
                _ball_catching(n_samples=40, buffer_size=400, init_std=0.05, n_eval=500),
                # 12: the trials for which the 5-trial run's difference between replanning and none in
                # deployment would be detected with 80 % power (its page's power calculation)
                n_trials=12,
                description="thesis §5.4: pretrain 106 iterations on 100 recorded throws (2 replans by addition, "
                "and without replanning), transfer K, b to a shifted deployment domain for 41 iterations, "
                "against 41 iterations from scratch there; 40 samples per iteration, 12 trials",
            ),
            "safe_replanning": Experiment(
                _safe_replanning(n_iterations=106, n_samples=40, buffer_size=400, init_std=0.05, n_eval=500),
                # 10: the trials for which the 5-trial run's torque-jump and acceleration-jump differences
                # would be detected with 80 % power (its page's power calculation; 4 to 9 trials)
                n_trials=10,
                description="thesis §6, 10 trials: ball catching with the joint box (cut, zero desired velocity), "
                "the box with a braking rate limit, the clamped goal, the safe DMP and no bound, each pretrained as "
                "ball_catching/pretrain-r2 (106 iterations x 40 samples, 2 replans by addition); perturbed hole "
                "reaching (1000 iterations x 50 samples, 4 replans) with a band around the first plan cut, the goal "
                "clamped to it, the safe DMP in it, and no bound",
            ),
        }


def catching_config(cup: str = "compliant", safe_band: str = "worst"):
    """The task's constants with the named cup (:data:`~replan_torch.envs.ball_catching.CUPS`) and
    safe band (:data:`~replan_torch.envs.ball_catching.SAFE_BANDS`)."""
    from .env import CatchingConfig

    if cup not in CUPS:
        raise ValueError(f"cup must be one of {tuple(CUPS)}, got {cup!r}")
    if safe_band not in SAFE_BANDS:
        raise ValueError(f"safe_band must be one of {SAFE_BANDS}, got {safe_band!r}")
    base = CatchingConfig()
    return replace(base, scene=replace(base.scene, cup_solref=CUPS[cup]), safe_band=safe_band)


def _ball_catching(**common) -> list[dict]:
    """§5.4: pretrain on the recorded throws, transfer K, b to the deployment domain with a
    fresh Sigma, against learning there from scratch and against no replanning."""
    base = {"task": "ball_catching", "replan_mode": "add", **common}
    pre = dict(base, domain="pretrain", n_iterations=106)
    deploy = dict(base, domain="deploy", n_iterations=41)
    # Transfer resets Sigma to a scaled identity that explores more than the converged policy
    # (std ~0.044 rad after pretraining) as the thesis did; from scratch starts as pretraining.
    transfer = dict(deploy, init_std=0.1)
    return [
        dict(pre, name="ball_catching/pretrain-r2", n_plans=3),
        dict(pre, name="ball_catching/pretrain-no-replanning", n_plans=1),
        dict(transfer, name="ball_catching/transfer-r2", n_plans=3, init_from="ball_catching/pretrain-r2"),
        dict(
            transfer,
            name="ball_catching/transfer-no-replanning",
            n_plans=1,
            init_from="ball_catching/pretrain-no-replanning",
        ),
        dict(deploy, name="ball_catching/scratch-r2", n_plans=3),
    ]


# Safe replanning's hole reaching bounds: ball catching's that hole reaching has, in the page's order.
REACH_BOUNDS = tuple(b for b in BOUNDS if b in HOLE_BOUNDS)


def _safe_replanning(**common) -> list[dict]:
    """Thesis §6: the ways to keep a replanned ball catching movement near its start, each
    learned as pretrain-r2 is: the thesis's joint box, the box with a braking rate limit, the
    clamped goal, the safe DMP, none."""
    base = {"task": "ball_catching", "replan_mode": "add", "domain": "pretrain", "n_plans": 3, **common}
    catch = [dict(base, name=f"safe_replanning/catch-{b}", bound=b) for b in BOUNDS]
    # Perturbed hole reaching, non-stationary with 4 replans (the hole page's protocol): the
    # bounds of a band around the first plan, against the unbounded DMP.
    reach = {"task": "hole_reaching", "variant": "perturbed", "n_plans": 5, "n_iterations": 1000, "n_eval": 1000}
    return catch + [dict(reach, name=f"safe_replanning/reach-{b}", bound=b) for b in REACH_BOUNDS]


TASK = BallCatchingTask()
