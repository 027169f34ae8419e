"""The demonstration of the forehand stroke, planned for the nominal ball (thesis §4.2, §5.3).

The thesis initialises its DMP from a physical demonstration; here the project plans one,
so that anyone can regenerate it:

1. the nominal ball (the cannon without noise) is simulated in MuJoCo; the hitting point
   is where it crosses the hitting plane ``x = hit_x`` after its bounce;
2. the outgoing velocity that lands the ball on the target point is found by shooting
   with the drag model (:func:`returning_velocity`);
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

from replan_torch.ball_filter import BallModel, ballistic_step
from replan_torch.robots.wam import WAMKinematics, WAMParams

from .table_tennis_scene import SceneConfig

BASE_ROTATION = torch.diag(torch.tensor([1.0, -1.0, -1.0], dtype=torch.float64))  # ceiling: Rx(pi)


class PaddleKinematics:
    """Paddle centre and face normal in the world for joint angles ``q [*, 7]``."""

    def __init__(self, scene: SceneConfig, wam: WAMParams | None = None) -> None:
        self.fk = WAMKinematics(wam)
        self.base = torch.tensor(scene.robot_base, dtype=torch.float64)
        self.offset = scene.paddle_offset

    def __call__(self, q: Tensor) -> tuple[Tensor, Tensor]:
        m = self.fk.ee_transform(q)
        rot = BASE_ROTATION @ m[..., :3, :3]
        pos = self.base + (BASE_ROTATION @ m[..., :3, 3:4]).squeeze(-1) + self.offset * rot[..., :, 2]
        return pos, rot[..., :, 0]

    def jacobian(self, q: Tensor) -> Tensor:
        """``d(pos, normal) / dq``: ``[6, 7]`` for one configuration ``q [7]``."""

        def f(x):
            pos, normal = self(x.unsqueeze(0))
            return torch.cat([pos[0], normal[0]])

        return torch.autograd.functional.jacobian(f, q)  # pytorch-kinematics' FK has no functorch rule


def returning_velocity(
    start: Tensor, target: Tensor, flight_time: float, model: BallModel, dt: float = 0.002
) -> Tensor:
    """The velocity at ``start [3]`` that reaches ``target [3]`` after ``flight_time`` s of
    flight with drag (no bounce), by Gauss-Newton shooting."""
    g = torch.tensor([0.0, 0.0, -model.gravity], dtype=torch.float64)
    v = (target - start - 0.5 * g * flight_time**2) / flight_time  # the drag-free answer
    n = round(flight_time / dt)
    free = BallModel(model.gravity, model.drag, bounce_height=-1e9)

    def end(v0):
        s = torch.cat([start, v0])
        for _ in range(n):
            s = ballistic_step(s, dt, free)
        return s[:3]

    for _ in range(6):
        jac = torch.func.jacfwd(end)(v)
        v = v - torch.linalg.solve(jac, end(v) - target)
    return v


def quintic(p0, v0, p1, v1, duration: float, t: Tensor) -> Tensor:
    """Quintic ``[len(t), D]`` from ``(p0, v0, 0)`` to ``(p1, v1, 0)`` (zero accelerations)."""
    T = duration
    s = (t / T).unsqueeze(-1)
    a0, a1 = p0, v0 * T
    # Solve the remaining coefficients of p(s) = sum a_i s^i for the end conditions.
    m = torch.tensor([[1.0, 1.0, 1.0], [3.0, 4.0, 5.0], [6.0, 12.0, 20.0]], dtype=torch.float64)
    rhs = torch.stack([p1 - a0 - a1, v1 * T - a1, -torch.zeros_like(p0)], 0)
    a3, a4, a5 = torch.linalg.solve(m, rhs)
    return a0 + a1 * s + a3 * s**3 + a4 * s**4 + a5 * s**5


@dataclass
class Stroke:
    """A planned forehand: the demonstration and what it was planned for."""

    times: Tensor  # [T] from the stroke's start
    q: Tensor  # [T, 7] demonstrated joint angles
    hit_time: float  # from the stroke's start
    q_hit: Tensor
    qd_hit: Tensor
    hit_point: Tensor
    paddle_normal: Tensor
    paddle_speed: float


def solve_ik(paddle: PaddleKinematics, point: Tensor, normal: Tensor, q_ref: Tensor, wam: WAMParams) -> Tensor:
    """Joint angles with the paddle centre on ``point`` and its normal along ``normal``,
    near ``q_ref``, inside the joint limits (the best of a batch of restarts)."""
    lo, hi = wam.limits
    gen = torch.Generator().manual_seed(0)
    starts = torch.cat([q_ref[None], q_ref + 0.5 * torch.randn(63, 7, dtype=torch.float64, generator=gen)])
    z = torch.atanh((2 * (starts - lo) / (hi - lo) - 1).clamp(-0.95, 0.95)).requires_grad_(True)

    def cost(z):
        q = lo + (hi - lo) * (torch.tanh(z) + 1) / 2  # inside the limits by construction
        pos, n = paddle(q)
        per = ((pos - point) / 0.001).pow(2).sum(-1) + ((n - normal) / 0.01).pow(2).sum(-1)
        return per + 1e-2 * (q - q_ref).pow(2).sum(-1), q

    opt = torch.optim.LBFGS([z], max_iter=300, line_search_fn="strong_wolfe", tolerance_grad=1e-12)

    def closure():
        opt.zero_grad()
        c = cost(z)[0].sum()
        c.backward()
        return c

    opt.step(closure)
    with torch.no_grad():
        per, q = cost(z)
    return q[per.argmin()].detach()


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
    v_out = returning_velocity(p_in, target, flight_time, ball_model)
    normal = (v_out - v_in) / (v_out - v_in).norm()
    z = _damping_ratio(scene.racket_solref)
    e = math.exp(-math.pi * z / math.sqrt(1 - z * z))
    speed = float((v_out @ normal + e * v_in @ normal) / (1 + e))
    paddle = PaddleKinematics(scene, wam)
    q_hit = solve_ik(paddle, p_in, normal, q_ref, wam)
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
    times = torch.arange(q.shape[0], dtype=torch.float64) * dt
    stroke = Stroke(times, q, n1 * dt, q_hit, qd_hit, p_in, normal, speed)
    return stroke, t_hit


def _damping_ratio(solref: str) -> float:
    return float(solref.split()[1])
