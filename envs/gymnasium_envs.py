"""The project's tasks as gymnasium envs: one gymnasium step per planning segment.

Importing this module registers

    replan_torch/HoleReaching-v0    envs.hole_reaching.HoleReachingEnv     (variant=..., oracle=...)
    replan_torch/TableTennis-v0     envs.table_tennis.TableTennisEnv       (needs the robots extra)
    replan_torch/BallCatching-v0    envs.ball_catching.BallCatchingEnv     (domain=..., robots extra)

with ``gymnasium.make`` (one episode) and ``gymnasium.make_vec`` (a batch, natively: the
TorchRL env's own torch or ``mujoco.rollout`` batch, no loop over episodes). The keyword
arguments of ``make`` / ``make_vec`` go to the TorchRL env (``n_plans``, ``variant``,
``replan_mode``, ...).

Spaces: the action is the DMP parameter vector of the segment (``Box`` of ``param_dim``,
unbounded); the observation a ``Dict`` of ``"context"`` (``Box`` of ``context_dim``) and
``"plan_step"`` (``Discrete(n_plans)``), what a replanning policy reads, and the task's raw
observations for context encoders where it has them (:data:`RAW`: hole reaching's
``"hole_measured"``, with ``scan=n`` its depth scan ``"scan"``; with
``measurement_window=W`` the ball tasks' camera window ``"measurements"``,
``"measurement_times"`` and ``"measurement_mask"``, the mask a ``MultiBinary``). ``terminated`` is
true after the last planning step; the task's outcomes (hit, caught, landing error, ...) are
in ``info``. The vector env resets on the step after the episodes end (gymnasium's
``NEXT_STEP`` autoreset; all episodes of the batch end together). ``reset(seed=s)`` seeds
the TorchRL env's generator, so the same seed gives the same episode.

Examples:
    >>> import gymnasium as gym
    >>> import envs.gymnasium_envs  # registers the ids
    >>> env = gym.make("replan_torch/HoleReaching-v0", n_plans=3, variant="perturbed")
    >>> obs, info = env.reset(seed=0)
    >>> obs["context"].shape, int(obs["plan_step"])
    ((3,), 0)
    >>> for k in range(3):
    ...     obs, reward, terminated, truncated, info = env.step(env.unwrapped.initial_params)
    >>> terminated, int(obs["plan_step"])
    (True, 2)
"""

from __future__ import annotations

from collections.abc import Callable

import gymnasium as gym
import numpy as np
import torch
from gymnasium.vector import AutoresetMode
from tensordict import TensorDict
from torchrl.envs import EnvBase

_CORE = ("context", "plan_step", "reward", "done", "terminated", "truncated")
# Raw observations for context encoders (replan_torch.encoders), where the TorchRL env has them:
# hole reaching's measured hole (and its depth scan with scan=n), the ball tasks' camera window
# (with measurement_window=W). The mask is a MultiBinary (gymnasium has no boolean Box).
RAW = ("hole_measured", "scan", "measurements", "measurement_times", "measurement_mask")


def _hole_reaching(n_envs: int, **kwargs) -> EnvBase:
    from envs.hole_reaching import HoleReachingEnv

    return HoleReachingEnv(n_envs=n_envs, **kwargs)


def _table_tennis(n_envs: int, **kwargs) -> EnvBase:
    from envs.table_tennis import TableTennisEnv

    return TableTennisEnv(n_envs, **kwargs)


def _ball_catching(n_envs: int, **kwargs) -> EnvBase:
    from envs.ball_catching import BallCatchingEnv

    return BallCatchingEnv(n_envs, **kwargs)


TASKS: dict[str, Callable[..., EnvBase]] = {
    "HoleReaching": _hole_reaching,
    "TableTennis": _table_tennis,
    "BallCatching": _ball_catching,
}


class PlanningSegmentVectorEnv(gym.vector.VectorEnv):
    """A batch of the project's episodes as a gymnasium vector env, over one batched TorchRL env.

    Args:
        task: ``"HoleReaching"``, ``"TableTennis"`` or ``"BallCatching"``.
        num_envs: episodes simulated at once (the TorchRL env's batch size).
        **kwargs: the TorchRL env's arguments (``n_plans``, ``variant``, ``domain``, ...).

    Examples:
        >>> env = PlanningSegmentVectorEnv("HoleReaching", num_envs=4, n_plans=2)
        >>> obs, info = env.reset(seed=1)
        >>> obs["context"].shape
        (4, 3)
        >>> action = np.tile(env.initial_params, (4, 1))
        >>> _, reward, terminated, _, _ = env.step(action)
        >>> _, reward, terminated, _, _ = env.step(action)
        >>> reward.shape, bool(terminated.all())
        ((4,), True)
    """

    metadata = {"autoreset_mode": AutoresetMode.NEXT_STEP}

    def __init__(self, task: str, num_envs: int, **kwargs) -> None:
        if task not in TASKS:
            raise ValueError(f"task must be one of {sorted(TASKS)}, got {task!r}")
        self.task_name = task
        self.env = TASKS[task](num_envs, **kwargs)
        self.num_envs = num_envs
        self.n_plans = self.env.n_plans
        dim = self.env.context_dim
        self.raw_keys = [k for k in RAW if k in self.env.observation_spec.keys()]
        raw = {}
        for key in self.raw_keys:
            shape = tuple(self.env.observation_spec[key].shape[1:])
            mask = key == "measurement_mask"
            raw[key] = gym.spaces.MultiBinary(shape) if mask else gym.spaces.Box(-np.inf, np.inf, shape, np.float32)
        self.single_observation_space = gym.spaces.Dict(
            context=gym.spaces.Box(-np.inf, np.inf, (dim,), np.float32),
            plan_step=gym.spaces.Discrete(self.n_plans),
            **raw,
        )
        self.single_action_space = gym.spaces.Box(-np.inf, np.inf, (self.env.param_dim,), np.float32)
        self.observation_space = gym.vector.utils.batch_space(self.single_observation_space, num_envs)
        self.action_space = gym.vector.utils.batch_space(self.single_action_space, num_envs)
        self.initial_params = self.env.config.initial_params().numpy().astype(np.float32)
        self._td: TensorDict | None = None
        self._ended = False

    def _obs(self, td: TensorDict) -> dict[str, np.ndarray]:
        obs = {
            "context": td["context"].numpy().astype(np.float32),
            "plan_step": td["plan_step"].reshape(self.num_envs).numpy().astype(np.int64),
        }
        for key in self.raw_keys:
            obs[key] = td[key].numpy().astype(np.int8 if key == "measurement_mask" else np.float32)
        return obs

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if seed is not None:
            self.env.set_seed(int(seed))
        self._td = self.env.reset()
        self._ended = False
        return self._obs(self._td), {}

    def step(self, actions):
        if self._td is None:
            raise RuntimeError("reset the env before stepping it")
        if self._ended:  # NEXT_STEP autoreset: the step after the last plan starts new episodes
            obs, info = self.reset()
            zeros = np.zeros(self.num_envs, dtype=bool)
            return obs, np.zeros(self.num_envs), zeros, zeros.copy(), info
        actions = np.asarray(actions, dtype=np.float32)
        if actions.shape != self.action_space.shape:
            raise ValueError(f"actions must have shape {self.action_space.shape}, got {actions.shape}")
        self._td["action"] = torch.from_numpy(actions.copy())
        out = self.env.step(self._td)["next"]
        self._td = out.clone()
        terminated = out["terminated"].reshape(self.num_envs).numpy().copy()
        self._ended = bool(terminated.all())
        info = {
            k: out[k].reshape(self.num_envs, *out[k].shape[2:]).numpy()
            for k in out.keys()
            if k not in _CORE and k not in self.raw_keys and not isinstance(out[k], TensorDict)
        }
        reward = out["reward"].reshape(self.num_envs).numpy().astype(np.float64)
        return self._obs(out), reward, terminated, np.zeros(self.num_envs, dtype=bool), info

    def close_extras(self, **kwargs) -> None:
        self.env.close()


class PlanningSegmentEnv(gym.Env):
    """One episode of a project task as a gymnasium env (a :class:`PlanningSegmentVectorEnv` of one).

    ``info`` holds the task's outcomes after each step, as scalars.
    """

    metadata = {"render_modes": []}

    def __init__(self, task: str, **kwargs) -> None:
        self.vec = PlanningSegmentVectorEnv(task, 1, **kwargs)
        self.observation_space = self.vec.single_observation_space
        self.action_space = self.vec.single_action_space
        self.initial_params = self.vec.initial_params
        self._over = True

    def _single(self, obs):
        return {k: np.int64(v[0]) if k == "plan_step" else v[0] for k, v in obs.items()}

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        obs, info = self.vec.reset(seed=seed)
        self._over = False
        return self._single(obs), info

    def step(self, action):
        if self._over:
            raise RuntimeError("the episode is over: call reset()")
        obs, reward, terminated, truncated, info = self.vec.step(np.asarray(action, dtype=np.float32)[None])
        self._over = bool(terminated[0])
        info = {k: v[0].item() if v[0].size == 1 else v[0] for k, v in info.items()}
        return self._single(obs), float(reward[0]), bool(terminated[0]), bool(truncated[0]), info

    def close(self) -> None:
        self.vec.close()


def _make_single(task: str):
    def make(**kwargs) -> PlanningSegmentEnv:
        return PlanningSegmentEnv(task, **kwargs)

    return make


def _make_vector(task: str):
    def make(num_envs: int = 1, **kwargs) -> PlanningSegmentVectorEnv:
        return PlanningSegmentVectorEnv(task, num_envs, **kwargs)

    return make


for _name in TASKS:
    _id = f"replan_torch/{_name}-v0"
    if _id not in gym.registry:
        gym.register(id=_id, entry_point=_make_single(_name), vector_entry_point=_make_vector(_name))
