"""dm_control's reacher through TorchRL's ``DMControlEnv``, for the replanning chunk actor.

A second env family beside gymnasium's (needs ``dm-control``, the ``dm_control`` extra): the
suite's ``reacher`` is a planar 2-joint arm (links of 0.12 m, the shoulder unlimited, the
wrist within +-160 deg), motors of gear 0.05 with controls in ``[-1, 1]``, 0.02 s control
steps, the target drawn at a random angle and a radius in ``[0.05, 0.2]`` m and the arm's
joints at random angles. Its reward is 1 while the fingertip is within the target
(``easy``: 0.05 m plus the fingertip's 0.01 m) and 0 elsewhere.

:func:`make_reacher` builds the TorchRL env: an episode of ``time_limit`` seconds, the
observation entries concatenated into ``"observation"``
(``[position (2), to_target (2), velocity (2)]``), an ``InitTracker``, and with
``dense=True`` the reward replaced by minus the fingertip's distance to the target (the
dm_control reward, kept as ``"in_target"``, is sparse: few early episodes earn any).
:data:`REACHER` is the arm's description for :meth:`replan_torch.ReplanningActor.for_arm`:
the joints are the observation's ``position`` (continuous, no unwrapping) and
``velocity``; the context the target in polar coordinates around the base, as for
gymnasium's Reacher-v5, the target found from the fingertip (forward kinematics of the
joint angles) and ``to_target``.
"""

from __future__ import annotations

import math

import torch
from tensordict import TensorDictBase
from torch import Tensor
from torchrl.data import Unbounded
from torchrl.envs import CatTensors, Compose, InitTracker, SerialEnv, Transform, TransformedEnv

from envs.gym_tasks import ArmTask

LINKS = (0.12, 0.12)  # reacher.xml: the hand at 0.12 m along the arm, the finger 0.12 m along the hand
CONTROL_STEP = 0.02  # reacher.xml's timestep, one physics step per control step


def _joint_state(obs: Tensor) -> tuple[Tensor, Tensor]:
    return obs[..., 0:2], obs[..., 4:6]


def fingertip(q: Tensor) -> Tensor:
    """The fingertip's ``(x, y)`` of joint angles ``q [*, 2]``."""
    a, b = q[..., 0], q.sum(-1)
    return torch.stack([LINKS[0] * a.cos() + LINKS[1] * b.cos(), LINKS[0] * a.sin() + LINKS[1] * b.sin()], -1)


def _context(obs: Tensor, q: Tensor) -> Tensor:
    target = fingertip(q) + obs[..., 2:4]
    q1 = q[..., 0]
    angle = torch.atan2(target[..., 1], target[..., 0])
    angle = q1 + torch.remainder(angle - q1 + math.pi, 2 * math.pi) - math.pi  # near the shoulder's angle
    return torch.stack([angle, target.norm(dim=-1)], -1)


# The weak motors (0.05 Nm at full control) saturate on fast plans at any gain; kp 1 keeps them
# within their range about two thirds of the time. The initial plan bends the wrist by 1.5 rad,
# which puts the fingertip at 0.17 m from the base, inside the targets' annulus.
REACHER = ArmTask(
    "dm_control/reacher-easy",
    2,
    _joint_state,
    _context,
    2,
    kp=1.0,
    kd=0.05,
    initial_goal=(0.0, 1.5),
)


class DistanceReward(Transform):
    """The reward ``-|to_target|`` (the fingertip's distance to the target) at each step; the
    env's own reward is kept as ``"in_target"``."""

    def __init__(self) -> None:
        super().__init__(in_keys=["to_target"], out_keys=["reward"])

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        reward = next_tensordict.get("reward")
        next_tensordict.set("in_target", reward.clone())
        next_tensordict.set("reward", -next_tensordict.get("to_target").norm(dim=-1, keepdim=True).to(reward.dtype))
        return next_tensordict

    def transform_observation_spec(self, observation_spec):
        reward = self.parent.full_reward_spec["reward"] if self.parent is not None else None
        shape = observation_spec.shape + (1,)
        observation_spec["in_target"] = Unbounded(shape=shape, dtype=reward.dtype if reward is not None else None)
        return observation_spec


def make_reacher(n_envs: int = 1, time_limit: float = 1.0, dense: bool = True, task: str = "easy") -> TransformedEnv:
    """``n_envs`` dm_control reachers (a ``SerialEnv``) of ``time_limit`` seconds (50 control steps
    for 1 s), ready for the chunk actor (module docstring)."""
    from torchrl.envs import DMControlEnv

    def one() -> TransformedEnv:
        env = DMControlEnv("reacher", task, time_limit=time_limit)
        transforms = [CatTensors(["position", "to_target", "velocity"], "observation", del_keys=False)]
        return TransformedEnv(env, Compose(*transforms, *([DistanceReward()] if dense else [])))

    return TransformedEnv(SerialEnv(n_envs, one), InitTracker())
