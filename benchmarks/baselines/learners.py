"""The baselines' learners, made of TorchRL's and pycma's parts.

* :func:`ppo_segments` -- BBRL-PPO and MP3-PPO on a planning-segment env. A Gaussian policy
  (TorchRL's ``ProbabilisticActor`` with an ``IndependentNormal`` over a ``tensordict``
  ``AddStateIndependentNormalScale`` behind a tanh ``MLP``) maps the observation to the DMP's
  parameters, in units of MORE's initial standard deviation about MORE's initial mean (the last
  layer starts at zero, the scale at one: the initial policy is MORE's, ``K = 0``, ``b`` the
  initial DMP, ``Sigma = init_std^2 I``). A value ``MLP`` (``ValueOperator``), ``GAE`` and
  ``ClipPPOLoss``; the episodes come from TorchRL's ``Collector``, the minibatches from a
  ``ReplayBuffer`` sampling without replacement.

  - ``mp3-ppo`` (MP3, Otto et al. 2023): one PPO step per planning segment, the policy sees the
    newest context and the planning step; advantages over segments (GAE, ``gamma = 1``: the return
    MORE maximises is the undiscounted sum of the segments' rewards).
  - ``bbrl-ppo`` (BBRL, Otto et al., CoRL 2022): one decision per episode. :class:`WholeEpisode`
    turns the segment env into one TorchRL step per episode whose action is every segment's
    parameters at once, chosen from the first context (sampled once and held: the same planning
    times as MORE's, no replanning on new observations).

  Both papers bound each update by differentiable trust-region projection layers (Otto et al.,
  ICLR 2021); TorchRL has none, so PPO's clipped objective takes their place.

* :func:`ppo_steps` -- step-based PPO on gymnasium's env itself (TorchRL's ``GymWrapper`` of a
  ``SyncVectorEnv``, one PPO step per control step, a ``TanhNormal`` policy on the torques),
  with the task's moving target and reward.

* :func:`cmaes` -- pycma's ``CMAEvolutionStrategy`` on the DMP's parameters: one plan for the
  whole episode, no context; a generation is an iteration's episodes (popsize = MORE's
  episodes per iteration), started at MORE's initial DMP with MORE's initial standard deviation.

Each returns the per-iteration curves (mean return and success rate of the iteration's
sampled episodes), the mean policy's return, success and outcomes (the task's own,
``Task.outcomes``) on MORE's evaluation episodes, and the loop's wall time. Randomness: the
episodes of iteration ``i`` of seed ``s`` are MORE's (``seeded``); the policy's noise and its
initial weights come from ``torch.manual_seed(s)`` (pycma: its own seed ``s + 1``), inside
``torch.random.fork_rng`` so that the caller's stream is kept.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.nn import AddStateIndependentNormalScale, TensorDictModule, TensorDictSequential
from torch import nn
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, ReplayBuffer, Unbounded
from torchrl.data.replay_buffers import SamplerWithoutReplacement
from torchrl.envs import (
    CatTensors,
    Compose,
    DoubleToFloat,
    DTypeCastTransform,
    EnvBase,
    ObservationNorm,
    TransformedEnv,
)
from torchrl.envs.utils import ExplorationType, set_exploration_type, step_mdp
from torchrl.modules import MLP, IndependentNormal, ProbabilisticActor, TanhNormal, ValueOperator
from torchrl.objectives import ClipPPOLoss
from torchrl.objectives.value import GAE

from benchmarks._pycma import distribution_mean
from replan_torch.trainers.build import evaluation_config, make_env
from replan_torch.trainers.configs import task_of
from replan_torch.trainers.seeding import seeded
from replan_torch.trainers.trial import EVAL_SEED

from .tasks import REACHER_TOLERANCE, BaselineTask, centres

STATS_SEED = 4243  # the reset episodes that set the observation's standardisation, the same for every run
STATS_EPISODES = 256
# PPO's settings besides the swept ones (learning rate, clip, width), the same for every task.
EPOCHS = 10  # passes over each batch
MINIBATCHES = {"bbrl-ppo": 1, "mp3-ppo": 4, "step-ppo": 10}  # per batch and pass
LAMBDA = 0.95  # GAE's
GAMMA = {"bbrl-ppo": 1.0, "mp3-ppo": 1.0, "step-ppo": 0.99}
MAX_GRAD_NORM = 0.5
DEPTH = 2  # hidden layers of the policy's and the value's MLP


class WholeEpisode(EnvBase):
    """One TorchRL step per episode of a planning-segment env: the action is every segment's
    parameters ``[n_plans * param_dim]``, chosen at the reset (from the first context) and
    played segment by segment; the reward is the episode's return, the step's other entries
    those of the episode's last segment (its outcomes)."""

    def __init__(self, base: EnvBase, n_plans: int, param_dim: int) -> None:
        super().__init__(batch_size=base.batch_size)
        self.base, self.n_plans, self.param_dim = base, n_plans, param_dim
        self.observation_spec = base.observation_spec.clone()
        self.action_spec = Unbounded(shape=(*base.batch_size, n_plans * param_dim), dtype=base.action_spec.dtype)
        self.reward_spec = base.reward_spec.clone()
        self._last: TensorDictBase | None = None

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        self._last = self.base.reset()
        return self._last.clone()

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        actions = tensordict.get("action").reshape(*self.batch_size, self.n_plans, self.param_dim)
        td, total = self._last, 0.0
        for k in range(self.n_plans):
            td = self.base.step(td.set("action", actions[:, k]))
            total = total + td.get(("next", "reward"))
            if k + 1 < self.n_plans:
                td = step_mdp(td, keep_other=True, exclude_action=True)
        out = td.get("next").clone()
        out.set("reward", total)
        return out

    def _set_seed(self, seed: int | None) -> None:
        self.base.set_seed(seed)


class ToParams(nn.Module):
    """``u -> centre + std * u``: the policy's sample, in units of MORE's initial standard
    deviation about MORE's initial mean, as the DMP's parameters; ``centre [n_plans, d]`` is
    picked by the planning step (``per_step``) or flattened (one decision for all segments)."""

    def __init__(self, centre: torch.Tensor, std: float, per_step: bool) -> None:
        super().__init__()
        self.register_buffer("centre", (centre if per_step else centre.reshape(-1)).to(torch.float32))
        self.std, self.per_step = float(std), per_step

    def forward(self, u: torch.Tensor, plan_step: torch.Tensor | None = None) -> torch.Tensor:
        centre = self.centre[plan_step.squeeze(-1)] if self.per_step else self.centre
        return centre + self.std * u


def _mlp(n_in: int, n_out: int, width: int, zero_last: bool) -> MLP:
    net = MLP(in_features=n_in, out_features=n_out, depth=DEPTH, num_cells=width, activation_class=nn.Tanh)
    if zero_last:
        last = [m for m in net.modules() if isinstance(m, nn.Linear)][-1]
        nn.init.zeros_(last.weight)
        nn.init.zeros_(last.bias)
    return net


def _standardisation(x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``loc, scale`` of samples ``x [N, d]`` (a constant entry gets scale 1)."""
    x = x.to(torch.float32).reshape(-1, x.shape[-1])
    std = x.std(0)
    return x.mean(0), torch.where(std > 1e-6, std, torch.ones_like(std))


def _ppo(
    env: EnvBase,
    n_obs: int,
    actor: ProbabilisticActor,
    policy,
    obs_key: str,
    method: str,
    setting: dict,
    frames: int,
    iterations: int,
    episode_stats: Callable[[TensorDictBase], tuple[torch.Tensor, torch.Tensor]],
    action_key: str,
    log: Callable[[int, float], None] | None,
) -> dict:
    """PPO's loop: collect ``frames`` (whole episodes), GAE, ``EPOCHS`` passes of ``ClipPPOLoss``."""
    critic = ValueOperator(_mlp(n_obs, 1, setting["width"], False), in_keys=[obs_key])
    advantage = GAE(gamma=GAMMA[method], lmbda=LAMBDA, value_network=critic, average_gae=False)
    loss = ClipPPOLoss(
        actor, critic, clip_epsilon=setting["clip"], entropy_bonus=False, loss_critic_type="l2",
        normalize_advantage=True,
    )  # fmt: skip
    loss.set_keys(action=action_key, sample_log_prob=f"{action_key}_log_prob")
    optim = torch.optim.Adam(loss.parameters(), lr=setting["lr"])
    collector = Collector(env, policy, frames_per_batch=frames, total_frames=-1, auto_register_policy_transforms=False)
    returns, successes, scale, updating = [], [], None, 0.0
    start = time.perf_counter()
    for it, batch in zip(range(iterations), collector, strict=False):
        t_update = time.perf_counter()
        ret, ok = episode_stats(batch)
        returns.append(float(ret.mean()))
        successes.append(float(ok.float().mean()))
        if log is not None:
            log(it, returns[-1])
        if scale is None:  # the critic's unit: the first batch's mean |episode return|, fixed
            scale = max(float(ret.abs().mean()), 1e-6)
        batch = batch.clone()
        batch.set(("next", "reward"), batch.get(("next", "reward")) / scale)
        with torch.no_grad():
            advantage(batch)
        # each pass over the batch in MINIBATCHES[method] minibatches, the last one the rest
        buffer = ReplayBuffer(
            storage=LazyTensorStorage(frames),
            sampler=SamplerWithoutReplacement(drop_last=False),
            batch_size=math.ceil(frames / MINIBATCHES[method]),
        )
        buffer.extend(batch.reshape(-1))
        for _ in range(EPOCHS):
            for _ in range(MINIBATCHES[method]):
                values = loss(buffer.sample())
                total = values["loss_objective"] + values["loss_critic"]
                optim.zero_grad()
                total.backward()
                nn.utils.clip_grad_norm_(loss.parameters(), MAX_GRAD_NORM)
                optim.step()
        collector.update_policy_weights_()
        updating += time.perf_counter() - t_update
    wall = time.perf_counter() - start
    collector.shutdown()
    return {"return": returns, "success": successes, "wall": wall, "update_wall": updating}


def _segment_transforms(method: str, loc: torch.Tensor, scale: torch.Tensor) -> list:
    """The observation of the policy and the value: the standardised context (BBRL: the first
    one), with the planning step beside it for MP3."""
    if method == "bbrl-ppo":
        return [ObservationNorm(loc, scale, in_keys=["context"], out_keys=["observation"], standard_normal=True)]
    return [
        DTypeCastTransform(torch.int64, torch.float32, in_keys=["plan_step"], out_keys=["plan_index"]),
        CatTensors(in_keys=["context", "plan_index"], out_key="observation", del_keys=False, sort=False),
        ObservationNorm(loc, scale, in_keys=["observation"], standard_normal=True),
    ]


def _segment_env(base: EnvBase, method: str, cfg, loc, scale, param_dim: int) -> EnvBase:
    """``base`` (a segment env, seeded or not) as the policy sees it: one step per episode for
    BBRL, the observation made of the context (and the planning step)."""
    if method == "bbrl-ppo":
        base = WholeEpisode(base, cfg.n_plans, param_dim)
    transforms = _segment_transforms(method, loc, scale)
    if isinstance(base, TransformedEnv):  # the seeded env: its transforms continue
        for t in transforms:
            base.append_transform(t)
        return base
    return TransformedEnv(base, Compose(*transforms))


def ppo_segments(
    task: BaselineTask,
    method: str,
    setting: dict,
    seed: int,
    iterations: int,
    n_samples: int | None = None,
    n_eval: int | None = None,
    log=None,
) -> dict:
    """BBRL-PPO (``method="bbrl-ppo"``) or MP3-PPO (``"mp3-ppo"``) on the task's segment env:
    ``iterations`` batches of ``n_samples`` episodes (default MORE's), then the mean policy on
    ``n_eval`` of MORE's evaluation episodes (default MORE's number)."""
    cfg = task.env_config()
    n = n_samples or cfg.n_samples
    n_eval = n_eval or cfg.n_eval
    with torch.random.fork_rng():
        torch.manual_seed(seed)
        stats = make_env(cfg, STATS_EPISODES, STATS_SEED)
        context, init = stats.reset()["context"], stats.config.initial_params()
        stats.close()
        if method == "bbrl-ppo":
            loc, scale = _standardisation(context)
        else:  # the planning step beside the context: its mean and spread over an episode's steps
            steps = torch.arange(cfg.n_plans, dtype=torch.float32)
            loc, scale = _standardisation(context)
            loc = torch.cat([loc, steps.mean().reshape(1)])
            scale = torch.cat([scale, (steps.std() if cfg.n_plans > 1 else torch.ones(())).reshape(1)])
        base = make_env(cfg, n, seed)
        param_dim = base.param_dim
        env = _segment_env(seeded(base, [seed], 0), method, cfg, loc, scale, param_dim)
        centre = centres(cfg, init)
        per_step = method == "mp3-ppo"
        n_act = param_dim if per_step else cfg.n_plans * param_dim
        n_obs = loc.numel()
        net = _mlp(n_obs, n_act, setting["width"], zero_last=True)
        module = TensorDictModule(
            nn.Sequential(net, AddStateIndependentNormalScale(n_act, scale_mapping="exp", init_value=0.0)),
            in_keys=["observation"],
            out_keys=["loc", "scale"],
        )
        actor = ProbabilisticActor(
            module, in_keys=["loc", "scale"], out_keys=["u"], distribution_class=IndependentNormal,
            return_log_prob=True, log_prob_key="u_log_prob",
        )  # fmt: skip
        to_params = TensorDictModule(
            ToParams(centre, cfg.init_std, per_step),
            in_keys=["u", "plan_step"] if per_step else ["u"],
            out_keys=["action"],
        )
        policy = TensorDictSequential(actor, to_params)
        steps_per_episode = cfg.n_plans if per_step else 1

        def episode_stats(batch):
            ret = batch.get(("next", "reward")).sum((1, 2))
            return ret, task.succeeded(batch.get("next")[:, -1])

        out = _ppo(env, n_obs, actor, policy, "observation", method, setting, n * steps_per_episode, iterations,
                   episode_stats, "u", log)  # fmt: skip
        env.close()
        t0 = time.perf_counter()
        eval_env = _segment_env(make_env(evaluation_config(cfg), n_eval, EVAL_SEED), method, cfg, loc, scale, param_dim)
        with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
            td = eval_env.rollout(steps_per_episode, policy, break_when_any_done=False)
        eval_env.close()
        ret, ok = episode_stats(td)
    return out | {
        "eval_return": float(ret.mean()),
        "eval_success": float(ok.float().mean()),
        "eval_outcomes": task_of(cfg.task).outcomes(td.get("next")[:, -1]),
        "eval_episodes": n_eval,
        "eval_wall": time.perf_counter() - t0,
        "episodes_per_iteration": n,
    }


# --- step-based PPO on the gymnasium env ------------------------------------------------------
def _gym_env(task: BaselineTask, seeds: list[int]):
    """TorchRL's ``GymWrapper`` of a ``SyncVectorEnv`` of the task's env with its moving target;
    sub-env ``i``'s first reset is seeded ``seeds[i]`` (as the segment env seeds its sub-envs, so
    that the evaluation's episodes are MORE's), later resets continue its streams."""
    import gymnasium as gym
    from torchrl.envs import GymWrapper

    from replan_torch.envs.gym_tasks import arm_task

    arm = arm_task(task.gym_id)

    class FirstResetSeed(gym.Wrapper):
        pending: int | None = None

        def reset(self, *, seed=None, options=None):
            if self.pending is not None:
                seed, self.pending = self.pending, None
            return self.env.reset(seed=seed, options=options)

    vec = gym.vector.SyncVectorEnv(
        [lambda: FirstResetSeed(arm.moving(gym.make(arm.env_id, **arm.make_kwargs)))] * len(seeds),
        autoreset_mode=gym.vector.AutoresetMode.DISABLED,
    )
    env = GymWrapper(vec)
    for sub, s in zip(vec.envs, seeds, strict=True):  # after the wrapper's own resets, if any
        sub.pending = int(s)
    return env, arm, vec.envs[0].spec.max_episode_steps


def ppo_steps(
    task: BaselineTask,
    setting: dict,
    seed: int,
    iterations: int,
    n_samples: int | None = None,
    n_eval: int | None = None,
    log=None,
) -> dict:
    """Step-based PPO on the task's gymnasium env: ``iterations`` batches of ``n_samples`` whole
    episodes (default MORE's), then the mean policy on ``n_eval`` of MORE's evaluation episodes."""
    from replan_torch.envs.gym_replanning import sub_env_seeds

    cfg = task.env_config()
    n = n_samples or cfg.n_samples
    n_eval = n_eval or cfg.n_eval
    with torch.random.fork_rng():
        torch.manual_seed(seed)
        # The observation's standardisation: control steps of uniformly random torques on reset episodes of a seed
        # of their own (no reward is used).
        probe, arm, horizon = _gym_env(task, sub_env_seeds(STATS_SEED, 16))
        td = probe.rollout(horizon, break_when_any_done=False)
        loc, scale = _standardisation(td["next", "observation"])
        probe.close()

        def transforms():
            return Compose(
                DoubleToFloat(in_keys=["observation"]),
                ObservationNorm(
                    loc, scale, in_keys=["observation"], out_keys=["observation_std"], standard_normal=True
                ),
            )

        raw, _, _ = _gym_env(task, sub_env_seeds(seed, n))
        env = TransformedEnv(raw, transforms())
        spec = env.action_spec
        n_obs, n_act = loc.numel(), spec.shape[-1]
        module = TensorDictModule(
            nn.Sequential(
                _mlp(n_obs, n_act, setting["width"], zero_last=False),
                AddStateIndependentNormalScale(n_act, scale_mapping="exp", init_value=0.0),
            ),
            in_keys=["observation_std"],
            out_keys=["loc", "scale"],
        )
        low, high = spec.space.low.reshape(-1, n_act)[0], spec.space.high.reshape(-1, n_act)[0]
        actor = ProbabilisticActor(
            module, in_keys=["loc", "scale"], out_keys=["action"], distribution_class=TanhNormal,
            distribution_kwargs={"low": low, "high": high}, return_log_prob=True, log_prob_key="action_log_prob",
        )  # fmt: skip

        def episode_stats(batch):
            ret = batch.get(("next", "reward")).sum((1, 2))
            last = batch.get(("next", "observation"))[:, -1].to(torch.float64)
            return ret, arm.distance(last) <= REACHER_TOLERANCE

        out = _ppo(env, n_obs, actor, actor, "observation_std", "step-ppo", setting, n * horizon, iterations,
                   episode_stats, "action", log)  # fmt: skip
        env.close()
        t0 = time.perf_counter()
        raw, _, _ = _gym_env(task, sub_env_seeds(EVAL_SEED, n_eval))
        eval_env = TransformedEnv(raw, transforms())
        with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
            td = eval_env.rollout(horizon, actor, break_when_any_done=False)
        eval_env.close()
        ret, ok = episode_stats(td)
        distance = arm.distance(td.get(("next", "observation"))[:, -1].to(torch.float64))
    return out | {
        "eval_return": float(ret.mean()),
        "eval_success": float(ok.float().mean()),
        "eval_outcomes": {"final_distance": float(distance.mean())},
        "eval_episodes": n_eval,
        "eval_wall": time.perf_counter() - t0,
        "episodes_per_iteration": n,
        "control_steps_per_episode": horizon,
    }


# --- CMA-ES on one plan ----------------------------------------------------------------------
def cmaes(
    task: BaselineTask,
    setting: dict,
    seed: int,
    iterations: int,
    n_samples: int | None = None,
    n_eval: int | None = None,
    log=None,
) -> dict:
    """pycma's CMA-ES on one plan's DMP parameters (no context): ``iterations`` generations of
    ``n_samples`` episodes (popsize; default MORE's episodes per iteration), each candidate one
    episode; then the distribution's mean on ``n_eval`` of MORE's evaluation episodes."""
    import cma

    cfg = task.env_config(one_plan=True)
    n = n_samples or cfg.n_samples
    n_eval = n_eval or cfg.n_eval
    base = make_env(cfg, n, seed)
    env = seeded(base, [seed], 0)
    x0 = base.config.initial_params().to(torch.float64).numpy()
    options = {"popsize": n, "seed": seed + 1, "verbose": -9}  # pycma's seed 0 means "random"
    es = cma.CMAEvolutionStrategy(x0, cfg.init_std * setting.get("sigma0", 1.0), options)
    dtype = base.action_spec.dtype

    def play(env, x: np.ndarray):
        td = env.reset()
        td.set("action", torch.as_tensor(x, dtype=dtype).expand(*env.batch_size, -1))
        last = env.step(td).get("next")
        return last.get("reward").squeeze(-1).to(torch.float64), task.succeeded(last), last

    returns, successes = [], []
    start = time.perf_counter()
    for it in range(iterations):
        x = np.asarray(es.ask())
        ret, ok, _ = play(env, x)
        es.tell(list(x), (-ret).tolist())  # pycma minimises
        returns.append(float(ret.mean()))
        successes.append(float(ok.float().mean()))
        if log is not None:
            log(it, returns[-1])
    wall = time.perf_counter() - start
    env.close()
    t0 = time.perf_counter()
    eval_env = make_env(evaluation_config(cfg), n_eval, EVAL_SEED)
    ret, ok, last = play(eval_env, distribution_mean(es))
    eval_env.close()
    return {
        "return": returns,
        "success": successes,
        "wall": wall,
        "eval_return": float(ret.mean()),
        "eval_success": float(ok.float().mean()),
        "eval_outcomes": task_of(cfg.task).outcomes(last),
        "eval_episodes": n_eval,
        "eval_wall": time.perf_counter() - t0,
        "episodes_per_iteration": n,
        "final_sigma": float(es.sigma),
    }


def iterations_for(episodes: int, per_iteration: int) -> int:
    """Iterations of ``per_iteration`` episodes that spend ``episodes``."""
    return math.ceil(episodes / per_iteration)
