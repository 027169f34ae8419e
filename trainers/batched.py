"""A configuration's trials as one batch: one env, one collector, one rollout.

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
per trial as :func:`trainers.more.run_trial` writes them, and the same numbers
(tests/test_batched_trials.py: bit for bit).
"""

from __future__ import annotations

import time
from pathlib import Path

import torch
from tensordict.nn import TensorDictModule
from torch import Tensor, nn
from torchrl.collectors import Collector
from tqdm.auto import tqdm

from replan_torch import MORE
from trainers.configs import TrialConfig
from trainers.more import Trial, finish_trial, iteration_seed, make_env, record_iteration, seed_iteration, setup_trial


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


BATCHED_TASKS = ("hole_reaching", "table_tennis", "ball_catching")


def batchable(cfg: TrialConfig) -> bool:
    """Whether a configuration's trials can run as one batch (hole reaching or a MuJoCo ball
    task, not transferred, on the env's own context: an encoder per trial, and the raw
    observations' noise streams, are not batched; gymnasium's vector envs are seeded per env)."""
    return cfg.task in BATCHED_TASKS and not cfg.init_from and cfg.features == "default"


def run_trials_batched(cfgs: list[TrialConfig], out_dirs: list[Path], progress: bool = True) -> list[dict]:
    """Run (or resume) the trials ``cfgs`` of one configuration (seeds differ) as one batch.

    Trials resumed from different iterations run as separate batches, one per iteration.
    Returns the per-trial results of :func:`trainers.more.run_trial`.
    """
    if len({dataclass_identity(c) for c in cfgs}) != 1:
        raise ValueError("run_trials_batched runs the trials of one configuration: cfgs may differ in seed only")
    if not batchable(cfgs[0]):
        raise ValueError(
            f"batched trials need a task in {BATCHED_TASKS} without init_from and features 'default', "
            f"got {cfgs[0].task!r}"
        )
    torch.set_num_threads(1)
    cfg0, n = cfgs[0], cfgs[0].n_samples
    probe = make_env(cfg0, 1, 0)
    trials = [setup_trial(c, d, probe) for c, d in zip(cfgs, out_dirs, strict=True)]
    results: dict[int, dict] = {}
    for start in sorted({t.start for t in trials}):
        group = [i for i, t in enumerate(trials) if t.start == start]
        for i, result in zip(group, _run_group([trials[i] for i in group], n, progress), strict=True):
            results[i] = result
    return [results[i] for i in range(len(trials))]


def dataclass_identity(cfg: TrialConfig) -> tuple:
    return tuple(sorted((k, v) for k, v in cfg.identity().items() if k != "seed"))


def _run_group(trials: list[Trial], n: int, progress: bool) -> list[dict]:
    cfg0 = trials[0].cfg
    seeds = [t.cfg.seed for t in trials]
    env = make_env(cfg0, n * len(trials), seeds[0], trial_seeds=seeds)
    policy = TensorDictModule(
        TrialBlocks(trials, n),
        in_keys=["context", "plan_step"],
        out_keys=["action", "action_log_prob"],
    )
    collector = Collector(
        env,
        policy,
        frames_per_batch=n * len(trials) * cfg0.n_plans,
        total_frames=-1,
        reset_at_each_iter=True,
        auto_register_policy_transforms=False,
    )
    batches = iter(collector)
    start, end = trials[0].start, cfg0.n_iterations
    desc = f"{cfg0.name} x {len(trials)} trials"
    bar = tqdm(range(start, end), desc=desc, disable=not progress, leave=False, initial=start, total=end)
    spent = [0.0] * len(trials)  # each trial's share of the wall time: the shared rollout split evenly
    for it in bar:
        env.set_trial_seeds([iteration_seed(s, it) for s in seeds])
        for trial in trials:
            seed_iteration(trial, it)
        t_batch = time.perf_counter()
        batch = next(batches)  # [n_trials * n_samples, n_plans], trial-major
        blocks = [batch[i * n : (i + 1) * n] for i in range(len(trials))]
        # Each trial's model fit, then all their duals in one vectorised solve.
        infos = MORE.step_many([t.more for t in trials], blocks)
        shared = (time.perf_counter() - t_batch) / len(trials)
        for i, trial in enumerate(trials):
            t_trial = time.perf_counter()
            record_iteration(trial, it, blocks[i], end, spent[i] + shared, info=infos[i])
            spent[i] += shared + time.perf_counter() - t_trial
        bar.set_postfix(ret=f"{sum(t.history['mean_return'][-1] for t in trials) / len(trials):.2f}")
    collector.shutdown()
    return [finish_trial(trial, spent[i]) for i, trial in enumerate(trials)]
