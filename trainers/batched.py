"""A configuration's trials as one batch: one env, one collector, one rollout (what may be batched).

    python trainers/more.py --experiment thesis --workers 2 --batch-trials true

The env simulates ``n_trials x n_samples`` episodes at once (trial-major blocks, each with
its own generator: ``trial_seeds`` of :class:`envs.hole_reaching.HoleReachingEnv` and of the
MuJoCo ball tasks, :class:`envs.ball_task.BallTaskEnv`, whose blocks then share
``mujoco.rollout``'s threads), the
policy samples every trial's block from that trial's ``ReplanningPolicy`` and generator,
and :meth:`replan_torch.MORE.step_many` updates every trial from its block: each trial's
model fit, then all the duals in one vectorised Newton solve. The per-trial work left in
a loop over trials is the model fit (a dense solve per trial, which stacking would not
make cheaper: the same flops) and the bookkeeping: checkpoints, CSV metrics and results
per trial as a trial run alone writes them, and the same numbers (tests/test_batched_trials.py:
bit for bit). The loop itself is the trainer's, ``trainers.more.train``, for a trial alone
and for a batch.
"""

from __future__ import annotations

import torch
from tensordict.nn import TensorDictModule
from torch import Tensor, nn

from trainers.configs import TrialConfig
from trainers.trial import Trial


class TrialBlocks(nn.Module):
    """Sample each trial's block of envs from that trial's policy (in the order of the blocks)."""

    def __init__(self, trials: list[Trial], n_per_trial: int) -> None:
        super().__init__()
        self.policies = nn.ModuleList([t.policy.module for t in trials])
        self.n = n_per_trial

    def forward(self, context: Tensor, plan_step: Tensor) -> tuple[Tensor, Tensor]:
        # One call per trial: each draws from its own generator, as the trial run alone does.
        out = [p(context[i * self.n : (i + 1) * self.n], plan_step[i * self.n : (i + 1) * self.n])
               for i, p in enumerate(self.policies)]  # fmt: skip
        return torch.cat([a for a, _ in out]), torch.cat([lp for _, lp in out])


def blocks_actor(trials: list[Trial], n_per_trial: int) -> TensorDictModule:
    """The collector's policy for a batch of trials: block ``i`` of the envs from trial ``i``."""
    return TensorDictModule(
        TrialBlocks(trials, n_per_trial), in_keys=["context", "plan_step"], out_keys=["action", "action_log_prob"]
    )


BATCHED_TASKS = ("hole_reaching", "table_tennis", "ball_catching")


def batchable(cfg: TrialConfig) -> bool:
    """Whether a configuration's trials can run as one batch (hole reaching or a MuJoCo ball
    task, not transferred, on the env's own context: an encoder per trial, and the raw
    observations' noise streams, are not batched; gymnasium's vector envs are seeded per env)."""
    return cfg.task in BATCHED_TASKS and not cfg.init_from and cfg.features == "default"


def check_batch(cfgs: list[TrialConfig]) -> None:
    """Refuse a batch of trials that are not the trials of one batchable configuration."""
    if len({dataclass_identity(c) for c in cfgs}) != 1:
        raise ValueError("a batch of trials runs the trials of one configuration: cfgs may differ in seed only")
    if not batchable(cfgs[0]):
        raise ValueError(
            f"batched trials need a task in {BATCHED_TASKS} without init_from and features 'default', "
            f"got {cfgs[0].task!r}"
        )


def dataclass_identity(cfg: TrialConfig) -> tuple:
    return tuple(sorted((k, v) for k, v in cfg.identity().items() if k != "seed"))
