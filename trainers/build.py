"""A configuration turned into its env and its learner: the one reader of the config's task fields.

:func:`make_env` builds the task's TorchRL env (the MuJoCo, gymnasium and dm_control tasks
imported only when asked for, so that hole reaching needs none of their extras). Most tasks'
envs take one TorchRL step per planning segment; a step-based one (dm_control's reacher)
says how many control steps its episode has (``episode_steps``), puts the policy on itself as
an action-chunk actor (``env.actor(policy)``) and turns the collected steps into MORE's batch
(``env.segments(batch)``): :func:`step_based` tells them apart; :func:`make_learner` builds the
policy, the reward model, MORE and the context encoder of a trial on that env.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

import torch
from torchrl.envs import ExcludeTransform, TransformedEnv

from envs.hole_reaching import HoleReachingEnv
from replan_torch import MORE, QuadraticRewardModel, ReplanningPolicy
from trainers.configs import TASKS, TrialConfig, more_options
from trainers.features import env_options, make_encoder, make_encoder_fit


def make_env(cfg: TrialConfig, n_envs: int, seed: int, trial_seeds: list[int] | None = None):
    """The configuration's env; the MuJoCo tasks are imported only when asked for, so that
    hole reaching needs no ``robots`` extra. ``trial_seeds`` (hole reaching and the MuJoCo
    ball tasks): several trials in one batch (:mod:`trainers.batched`). With a context encoder (``cfg.features``)
    the env's own ``context`` is left out: the encoder writes that key instead."""
    env = _make_env(cfg, n_envs, seed, trial_seeds)
    if cfg.features == "default":
        return env
    return TransformedEnv(env, ExcludeTransform("context"))


def evaluation_config(cfg: TrialConfig) -> TrialConfig:
    """The configuration of a trial's final evaluation: ball catching's pretraining is judged on
    fresh throws of the lab's thrower (held out), not on the recorded throws it learned from."""
    if cfg.task != "ball_catching":
        return cfg
    from envs.ball_catching.choices import HELD_OUT

    return replace(cfg, domain=HELD_OUT.get(cfg.domain, cfg.domain))


def table_tennis_config(cfg: TrialConfig):
    """The table tennis task's constants for ``cfg``: the task's own, with the filter's process
    noise replaced where ``cfg`` sets one and the robot's joint limits the stricter set with
    ``limits="strict"`` (the rate limiter's; the demonstration stays the default's,
    :class:`~envs.table_tennis.TableTennisConfig`'s ``wam``)."""
    from envs.table_tennis import TableTennisConfig
    from replan_torch.robots.wam import STRICT_ACCEL_LIMIT, WAMParams

    changes = {}
    if cfg.filter_accel_std:
        changes["filter_accel_std"] = cfg.filter_accel_std
    if cfg.limits == "strict":
        changes["wam"] = WAMParams(accel_limit=STRICT_ACCEL_LIMIT)
    return TableTennisConfig(**changes)


def _make_env(cfg: TrialConfig, n_envs: int, seed: int, trial_seeds: list[int] | None):
    threads = cfg.sim_threads or None
    if cfg.task == "table_tennis":
        from envs.table_tennis import TableTennisEnv

        trace = {"auto": None, "on": True, "off": False}[cfg.trace]
        return TableTennisEnv(
            n_envs,
            cfg.n_plans,
            trace_context=trace,
            replan_mode=cfg.replan_mode,
            seed=seed,
            nthread=threads,
            late_start=cfg.late_start,
            trial_seeds=trial_seeds,
            config=table_tennis_config(cfg),
            **env_options(cfg),
        )
    if cfg.task == "ball_catching":
        from envs.ball_catching import BallCatchingEnv

        return BallCatchingEnv(
            n_envs,
            cfg.n_plans,
            domain=cfg.domain,
            replan_mode=cfg.replan_mode,
            seed=seed,
            nthread=threads,
            bound="box" if cfg.bound == "auto" else cfg.bound,
            trial_seeds=trial_seeds,
        )
    if cfg.task == "gym":
        from envs.gym_replanning import GymReplanningEnv

        return GymReplanningEnv(
            cfg.env_id, n_envs, cfg.n_plans, variant=cfg.variant, replan_mode=cfg.replan_mode, seed=seed
        )
    if cfg.task == "dm_control":  # step-based: the trainer runs the policy through the chunk actor
        from envs.dm_control_reacher import ReacherSteps

        return ReacherSteps(n_envs, cfg.n_plans, seed=seed)
    if cfg.task != "hole_reaching":
        raise ValueError(f"task must be one of {TASKS}, got {cfg.task!r}")
    return HoleReachingEnv(
        n_envs=n_envs,
        n_plans=cfg.n_plans,
        variant=cfg.variant,
        replan_mode=cfg.replan_mode,
        oracle=cfg.oracle,
        seed=seed,
        bound=None if cfg.bound == "auto" else cfg.bound,
        trial_seeds=trial_seeds,
        **env_options(cfg),
    )


@dataclass
class Learner:
    """What a trial learns with: the policy, its reward model and MORE, and the context
    encoder in front of the policy with its fit (``None``: the env's own context, fixed features)."""

    policy: ReplanningPolicy
    model: QuadraticRewardModel
    more: MORE
    encoder: object = None
    encoder_fit: object = None


def make_learner(cfg: TrialConfig, env, root: Path) -> Learner:
    """The policy (its initial mean the env's initial DMP parameters), model, MORE and encoder
    of a trial of ``cfg`` on ``env`` (which gives the dimensions); ``root`` is the run folder,
    where an encoder keeps what it trains once per run."""
    encoder = make_encoder(cfg, env, root)  # None: the env's context is the policy's
    context_dim = env.context_dim if encoder is None else encoder.context_dim
    policy = ReplanningPolicy(
        context_dim, env.param_dim, cfg.n_plans, cfg.stationary, env.config.initial_params(), cfg.init_std,
        cfg.replan_mode,
    )  # fmt: skip
    policy.generator = torch.Generator()  # seeded every iteration (trainers.trial.seed_iteration)
    model = QuadraticRewardModel(context_dim, env.param_dim, cfg.n_plans, cfg.stationary, ridge=cfg.ridge)
    more = MORE(policy, model, cfg.epsilon, cfg.gamma, cfg.h0, cfg.buffer_size, **more_options(cfg), encoder=encoder)
    return Learner(policy, model, more, encoder, make_encoder_fit(cfg, more))


def step_based(env) -> bool:
    """Whether ``env`` takes one TorchRL step per control step (the policy then runs through
    ``env.actor``, and ``env.segments`` makes MORE's batch of the steps)."""
    return getattr(env, "episode_steps", None) is not None
