"""A trial's trained policy as a saved policy file (:mod:`replan_torch.saved_policy`).

:func:`saved_policy_of` reads from the trial's env what a controller needs besides the
policy (the DMP, the planning times, how an action becomes the DMP's parameters and the
bounds on its goal); :func:`write_policy` writes the file into the trial's folder.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import torch

from replan_torch.saved_policy import SavedPolicy, save_policy
from trainers.build import make_env
from trainers.configs import TrialConfig
from trainers.layout import POLICY


def saved_policy_of(cfg: TrialConfig, policy, encoder=None, env=None) -> SavedPolicy:
    """The :class:`SavedPolicy` of ``policy`` trained with ``cfg`` (``env``: the trial's env, or
    one is built); ``encoder``: the context encoder in front of it, if any."""
    own = env is None
    env = make_env(cfg, 1, 0) if own else env
    try:
        base = getattr(env, "base_env", env)
        if hasattr(base, "times"):  # hole reaching: the action is [weights, goal], float32
            times, extra = base.times, {"dtype": base.sim_dtype, "start_q": base.config.start_q}
            if base.bound == "goal":
                extra["goal_band"] = base.config.band
        elif hasattr(base, "plan_times"):  # the ball tasks: the action is the goal, the weights imitated
            start = base.plan_times[0]
            times = [t - start for t in base.plan_times]  # from the movement's start
            extra = {"action": "goal", "weights": base.weights[0], "dtype": torch.float64, "start_q": base.start_q}
            extra["goal_bounds"] = base.goal_bounds
            rate = base.enforce_rate_limits  # the rate limiter, then the box cut (BallTaskEnv._step)
            extra["command_limits"] = {
                "velocity": torch.tensor(base.wam.velocity_limit, dtype=torch.float64) if rate else None,
                "accel": torch.tensor(base.wam.accel_limit, dtype=torch.float64) if rate else None,
                "catch_up": 10,
                "dt": base.control_dt,
                "brake": base.brake_at_limits,
                "box": [b.clone() for b in base.limits],
            }
            extra["ball_filter"] = base.tracker_settings()
        else:
            raise ValueError(f"the task {cfg.task!r} has no DMP that a saved policy can describe")
        context_dtype = base.observation_spec["context"].dtype if "context" in base.observation_spec.keys() else None
        return SavedPolicy.from_policy(
            policy,
            base.dmp,
            times,
            context_dtype=context_dtype,
            encoder=encoder,
            encoder_name=cfg.features,
            task=cfg.task,
            options=dataclasses.asdict(cfg),
            **extra,
        )
    finally:
        if own:
            env.close()


def write_policy(cfg: TrialConfig, policy, encoder, folder: Path) -> Path | None:
    """Write the trial's policy to ``folder``'s :data:`~trainers.layout.POLICY`; ``None`` (and
    nothing written) for the arms whose servo law the saved policy does not describe (the
    gymnasium and dm_control arms: a PD law on torques)."""
    if cfg.task in ("gym", "dm_control"):
        return None
    return save_policy(Path(folder) / POLICY, saved_policy_of(cfg, policy, encoder))
