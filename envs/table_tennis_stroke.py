"""The demonstration of the forehand stroke, planned for the nominal ball (thesis §4.2, §5.3).

The thesis initialises its DMP from a physical demonstration; here the project plans one,
so that anyone can regenerate it:

1. the nominal ball (the cannon without noise) is simulated in MuJoCo; the hitting point
   is where it crosses the hitting plane ``x = hit_x`` after its bounce;
2. the outgoing velocity that lands the ball on the target point is found by shooting
   with the drag model (:func:`replan_torch.ball_filter.aim_velocity`);
3. a mirror law gives the racket's normal ``n ~ v_out - v_in`` and its speed along it,
   ``(v_out.n + e v_in.n) / (1 + e)`` with ``e`` the ball-racket restitution;
4. inverse kinematics puts the paddle's centre on the hitting point with that normal, and
   the joint velocity that moves the paddle at that speed without turning it comes from
   the Jacobian's pseudo-inverse;
5. two quintic pieces, from rest at the backswing to the hitting state and on to rest at
   the follow-through, form the demonstrated joint trajectory that the DMP imitates.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from replan_torch.ball_filter import BallModel, aim_velocity
from replan_torch.robots.wam import WAMParams, WAMToolKinematics

from .table_tennis_scene import SceneConfig


def paddle_kinematics(scene: SceneConfig, wam: WAMParams | None = None) -> WAMToolKinematics:
    """Paddle centre and face normal (the end-effector's x axis) of the ceiling WAM."""
    return WAMToolKinematics(scene.robot_base, "ceiling", scene.paddle_offset, axis=0, p=wam)


def quintic(p0, v0, p1, v1, duration: float, t: Tensor) -> Tensor:
    """Quintic ``[len(t), D]`` from ``(p0, v0, 0)`` to ``(p1, v1, 0)`` (zero accelerations)."""
    T = duration
    s = (t / T).unsqueeze(-1)
    a0, a1 = p0, v0 * T
    # Solve the remaining coefficients of p(s) = sum a_i s^i for the end conditions.
    m = torch.tensor([[1.0, 1.0, 1.0], [3.0, 4.0, 5.0], [6.0, 12.0, 20.0]], dtype=torch.float64)
    rhs = torch.stack([p1 - a0 - a1, v1 * T - a1, torch.zeros_like(p0)], 0)
    a3, a4, a5 = torch.linalg.solve(m, rhs)
    return a0 + a1 * s + a3 * s**3 + a4 * s**4 + a5 * s**5


@dataclass
class Stroke:
    """A planned forehand: the demonstration and what it was planned for."""

    q: Tensor  # [T, 7] demonstrated joint angles, every control step from the stroke's start
    hit_time: float  # from the stroke's start
    q_hit: Tensor
    qd_hit: Tensor
    hit_point: Tensor
    paddle_normal: Tensor
    paddle_speed: float


def plan_stroke(
    ball_times: Tensor,
    ball_states: Tensor,
    scene: SceneConfig,
    target: Tensor,
    hit_x: float,
    flight_time: float,
    pre_hit: float,
    post_hit: float,
    dt: float,
    q_ref: Tensor,
    ball_model: BallModel,
    wam: WAMParams | None = None,
) -> tuple[Stroke, float]:
    """Plan the demonstration for a nominal ball flight ``ball_states [T, 6]`` at
    ``ball_times [T]``; returns the stroke and the hitting time measured from the launch."""
    wam = wam or WAMParams()
    bounced = torch.cumsum((ball_states[1:, 5] > 0) & (ball_states[:-1, 5] < 0), 0) > 0
    crossing = ((ball_states[1:, 0] >= hit_x) & (ball_states[:-1, 0] < hit_x) & bounced).nonzero()
    if crossing.numel() == 0:
        raise ValueError(f"the nominal ball never reaches the hitting plane x = {hit_x} after its bounce")
    i = int(crossing[0]) + 1
    t_hit, p_in, v_in = float(ball_times[i]), ball_states[i, :3], ball_states[i, 3:]
    v_out = aim_velocity(p_in, target, flight_time, ball_model)
    normal = (v_out - v_in) / (v_out - v_in).norm()
    z = _damping_ratio(scene.racket_solref)
    e = math.exp(-math.pi * z / math.sqrt(1 - z * z))
    speed = float((v_out @ normal + e * v_in @ normal) / (1 + e))
    paddle = paddle_kinematics(scene, wam)
    q_hit = paddle.inverse(p_in, normal, q_ref)
    jac = paddle.jacobian(q_hit)
    qd_hit = torch.linalg.pinv(jac) @ torch.cat([speed * normal, torch.zeros(3, dtype=torch.float64)])
    q_start = q_hit - 0.5 * pre_hit * qd_hit
    q_end = q_hit + 0.5 * post_hit * qd_hit
    n1, n2 = round(pre_hit / dt), round(post_hit / dt)
    t1 = torch.arange(n1 + 1, dtype=torch.float64) * dt
    t2 = torch.arange(1, n2 + 1, dtype=torch.float64) * dt
    zero = torch.zeros(7, dtype=torch.float64)
    q = torch.cat(
        [quintic(q_start, zero, q_hit, qd_hit, pre_hit, t1), quintic(q_hit, qd_hit, q_end, zero, post_hit, t2)]
    )
    stroke = Stroke(q, n1 * dt, q_hit, qd_hit, p_in, normal, speed)
    return stroke, t_hit


def _damping_ratio(solref: str) -> float:
    return float(solref.split()[1])
