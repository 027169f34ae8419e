"""The shortest swing to any hitting state that returns the nominal ball.

The time-optimal bound of the stroke (:func:`replan_torch.robots.wam.time_optimal_swing`) holds
for the one hitting state the demonstration was planned for. Whether *any* swing could start
after the bounce asks the same of every hitting state that returns the nominal ball. This
module searches them:

- hit points on the nominal ball's path after its bounce, every ``hit_step`` seconds;
- outgoing velocities that land the ball on a grid of points of the opponent's half after
  several flight times (:func:`~replan_torch.robots.ball_filter.aim_velocity`, the filter's drag
  model), keeping those that clear the net;
- the racket's face normal ``n ~ v_out - v_in`` and its speed along it
  ``s = (v_out.n + e v_in.n) / (1 + e)`` (the mirror law of the stroke planner, ``e`` the
  racket's restitution measured for the stroke), either face of the paddle;
- the arm's configurations putting the paddle there (inverse kinematics from restarts about
  the waiting pose, each restart a point of the arm's self-motion, each polished alone by
  Gauss-Newton steps); the states nearest to being reached after the bounce are searched
  again with more restarts.

For a hitting configuration ``q`` the bound is the shortest time in which the arm, from rest
at the waiting pose ``q0`` and within each joint's velocity and acceleration limits, reaches
``q`` with a joint velocity that moves the paddle as the stroke planner's does: along its
normal at the speed ``s``, without turning its face (``J(q) qd = (s n, 0)``, ``J`` the paddle's
centre and normal Jacobian):

    T*(q) = min over qd with J(q) qd = (s n, 0) of  max_j T_j(q_j - q0_j, qd_j)

with ``T_j`` the bang-bang time of :func:`time_optimal_swing`. With limits on each joint alone
this is exact, not only a bound: a joint that arrives early can wait at rest first. Each joint's
reachable set in (displacement, velocity) is convex and grows with the time allowed, so at a
given time its admissible velocities form an interval (its ends by bisection on either side of
the velocity the joint reaches fastest). The velocities that move the paddle so form a plane
in the seven joint velocities; whether it meets the box of intervals is whether a polygon in
that plane is empty, checked exactly at its corners; ``T*`` by bisection, between the bound
that asks only the normal speed (a sum of intervals) and the time of one admissible ``qd``
(the planner's).

The arm's dynamics, its torque limits, its joints' position limits along the way and collisions
are left out: ``T*`` is the kinematic limit for that configuration. The paddle's own motion is
the demonstration's because its contact has friction (MuJoCo's pair default, 1): a sideways
velocity would change the return; beside it the time that asks only the normal speed (a
frictionless paddle's) is reported. A state's bound is the least ``T*`` over the
configurations found for it, the self-motion searched by restarts only, so it estimates the
least over the self-motion from above: a negative margin shows a swing that starts after the
bounce exists; a positive one does not prove that none does.

    python -m benchmarks.table_tennis_limits      # prints the search's result beside the stroke's bound
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from replan_torch.robots.ball_filter import BallModel, aim_velocity, ballistic_step
from replan_torch.robots.wam import WAMParams, time_optimal_swing

from .env import TableTennisConfig, nominal_flight, prepare
from .stroke import paddle_kinematics


@dataclass(frozen=True)
class HitSearch:
    """The hitting states searched (see the module's docstring)."""

    hit_step: float = 0.04  # s between hit points on the path after the bounce
    hit_window: float = 0.4  # s after the bounce: the last hit point searched
    landing_x: tuple[float, ...] = (-0.3, -0.7, -1.1)  # m, on the opponent's half (x < 0)
    landing_y: tuple[float, ...] = (-0.5, 0.0, 0.5)
    flight_times: tuple[float, ...] = (0.4, 0.55, 0.7)  # s from the hit to the landing
    restarts: int = 8  # inverse kinematics restarts per state and face
    refine: int = 20  # the states of least margin searched again ...
    refine_restarts: int = 96  # ... with this many restarts
    position_tol: float = 1e-3  # m: a configuration counts when the paddle is this close ...
    normal_tol: float = 1e-2  # ... and its face normal within this (|n_paddle - n|, about rad)


def joint_velocity_interval(d: Tensor, time: Tensor, p: WAMParams, iters: int = 50) -> tuple[Tensor, Tensor, Tensor]:
    """For displacements ``d [..., 7]`` from rest and an allowed time ``time [...]``: the lowest
    and highest joint velocity each joint can arrive with (``[..., 7]`` each) and whether any
    (``T_j(d, v) <= time`` for some ``v``)."""
    a = torch.tensor(p.accel_limit, dtype=torch.float64)
    vm = torch.tensor(p.velocity_limit, dtype=torch.float64)
    t = time[..., None].expand_as(d)
    # the velocity reached fastest: full acceleration all the way (capped), in d's direction
    fast = d.sign() * torch.minimum(torch.sqrt(2 * a * d.abs()), vm)
    # (the time at ``fast`` sits on a square-root cusp: its rounding is some 1e-8 s)
    feasible = time_optimal_swing(d, fast, p) <= t + 1e-7

    def edge(inside: Tensor, outside: Tensor) -> Tensor:  # T_j rises from inside towards outside
        for _ in range(iters):
            mid = (inside + outside) / 2
            ok = time_optimal_swing(d, mid, p) <= t
            inside, outside = torch.where(ok, mid, inside), torch.where(ok, outside, mid)
        return inside

    return edge(fast, -vm.expand_as(d)), edge(fast, vm.expand_as(d)), feasible.all(-1)


def _paddle_velocities(jac: Tensor, twist: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """The joint velocities that move the paddle by ``twist [M, 6]`` (``jac [M, 6, 7]``): ``base +
    null @ z`` for ``z`` in the plane, ``base [M, 7]``, ``null [M, 7, 2]`` (the paddle's centre and
    face normal take five of the arm's seven freedoms), and whether that holds (``[M]``: the
    Jacobian of rank 5 and the twist in its range; else no such velocity, or a singular pose)."""
    _, sv, vh = torch.linalg.svd(jac)
    rank = (sv > 1e-8 * sv[:, :1]).sum(-1)
    base = (torch.linalg.pinv(jac, rtol=1e-8) @ twist[..., None])[..., 0]
    consistent = (torch.einsum("mij,mj->mi", jac, base) - twist).norm(dim=-1) <= 1e-9 * (1 + twist.norm(dim=-1))
    return base, vh[:, 5:].mT, (rank == 5) & consistent


def _box_meets_plane(base: Tensor, null: Tensor, lo: Tensor, hi: Tensor) -> Tensor:
    """Whether some ``z`` has ``lo <= base + null @ z <= hi`` (``[M]``): a bounded polygon in the
    plane of ``z``, not empty exactly when a corner where the lines of two of its 14 edges meet
    keeps to all 14."""
    a = torch.cat([null, -null], 1)  # [M, 14, 2]: a @ z <= c
    c = torch.cat([hi - base, base - lo], 1)
    i, k = torch.triu_indices(14, 14, 1)
    pair = torch.stack([a[:, i], a[:, k]], -2)  # [M, 91, 2, 2]
    det = torch.linalg.det(pair)
    size = pair.norm(dim=-1).prod(-1)  # |a_i| |a_k|: two lines meet where they are not parallel
    meet = (size > 1e-24) & (det.abs() > 1e-9 * size)
    eye = torch.eye(2, dtype=pair.dtype).expand_as(pair)
    z = torch.linalg.solve(torch.where(meet[..., None, None], pair, eye), torch.stack([c[:, i], c[:, k]], -1))
    keeps = (torch.einsum("mej,mpj->mpe", a, z) <= c[:, None] + 1e-9 * (1 + c.abs()[:, None])).all(-1)
    return (keeps & meet).any(-1)


def _feasible(d: Tensor, time: Tensor, jac: Tensor, twist: Tensor, p: WAMParams, exact: bool) -> Tensor:
    """Whether some joint velocity reachable within ``time [M]`` from rest over displacements
    ``d [M, 7]`` moves the paddle by ``twist [M, 6]`` (``jac [M, 6, 7]``); with ``exact`` false
    only its speed along the normal is asked (a necessary condition, a sum of intervals)."""
    v_lo, v_hi, ok = joint_velocity_interval(d, time, p)
    normal = twist[:, :3] / twist[:, :3].norm(dim=-1, keepdim=True)
    c = torch.einsum("mi,mij->mj", normal, jac[:, :3])
    reach = torch.stack([c * v_lo, c * v_hi])  # each joint's share of the paddle's normal speed
    s = (twist[:, :3] * normal).sum(-1)
    ok &= (reach.amin(0).sum(-1) <= s + 1e-12) & (s <= reach.amax(0).sum(-1) + 1e-12)
    if not exact:
        return ok
    base, null, regular = _paddle_velocities(jac, twist)
    return ok & regular & _box_meets_plane(base, null, v_lo, v_hi)


HORIZON = 5.0  # s: the longest swing the bisection considers


def _bisect(d, jac, twist, p, lo: Tensor, hi: Tensor, exact: bool, iters: int) -> tuple[Tensor, Tensor]:
    """Bisection on the time between ``lo`` (infeasible) and ``hi`` (feasible)."""
    for _ in range(iters):
        mid = (lo + hi) / 2
        ok = _feasible(d, mid, jac, twist, p, exact)
        lo, hi = torch.where(ok, lo, mid), torch.where(ok, mid, hi)
    return lo, hi


def swing_bounds(q: Tensor, q0: Tensor, jac: Tensor, twist: Tensor, p: WAMParams, iters: int = 30):
    """Two cheap bounds ``[M]`` on ``T*`` for hitting configurations ``q [M, 7]`` from rest at
    ``q0 [7]``, the paddle moved by ``twist [M, 6]`` through its Jacobian ``jac [M, 6, 7]``:
    from below, the time that asks only the paddle's speed along its normal; from above, the
    time of the planner's joint velocity (least squares weighted by the acceleration limits;
    infinite where it exceeds the velocity limits)."""
    d = q - q0
    weight = torch.diag(torch.tensor(p.accel_limit, dtype=torch.float64))
    qd = (weight @ jac.mT @ torch.linalg.pinv(jac @ weight @ jac.mT) @ twist[..., None])[..., 0]
    vm = torch.tensor(p.velocity_limit, dtype=torch.float64)
    within = (qd.abs() <= vm).all(-1)
    upper = torch.where(within, time_optimal_swing(d, qd.clamp(-vm, vm), p).amax(-1), torch.inf)
    horizon = torch.full_like(upper, HORIZON)
    lower, _ = _bisect(d, jac, twist, p, torch.zeros_like(upper), horizon, False, iters)
    return lower, upper


def swing_bound(q, q0, jac, twist, p: WAMParams, lower: Tensor, upper: Tensor, iters: int = 30) -> Tensor:
    """``T*`` of the module's docstring ``[M]`` (the arguments as :func:`swing_bounds`'s and its
    two bounds); infinite where no joint velocity within the limits moves the paddle so within
    :data:`HORIZON`, or the pose is singular (the Jacobian of rank below 5)."""
    d = q - q0
    hi = upper.clamp_max(HORIZON)
    reachable = _feasible(d, hi, jac, twist, p, exact=True)
    _, hi = _bisect(d, jac, twist, p, lower, hi, True, iters)
    return torch.where(reachable, hi, torch.inf)


def _clears_net(start: Tensor, velocity: Tensor, model: BallModel, net_top: float, dt: float = 0.002) -> Tensor:
    """Whether each ball from ``start [N, 3]`` at ``velocity [N, 3]`` is above ``net_top`` where it
    crosses the net's plane ``x = 0`` (the filter's drag model, no bounce)."""
    free = BallModel(model.gravity, model.drag, bounce_height=-1e9)
    state = torch.cat([start, velocity], -1)
    clear = torch.zeros(start.shape[0], dtype=torch.bool)
    crossed = torch.zeros_like(clear)
    for _ in range(round(1.5 / dt)):
        nxt = ballistic_step(state, dt, free)
        cross = (state[:, 0] > 0) & (nxt[:, 0] <= 0) & ~crossed
        clear |= cross & (nxt[:, 2] > net_top)
        crossed |= cross
        state = nxt
    return clear


def fastest_return(cfg: TableTennisConfig, search: HitSearch | None = None) -> dict:
    """Search the hitting states that return the nominal ball of ``cfg`` and their swing
    bounds (the module's docstring). Returns the number of states (hit point, landing point,
    flight time, face) and of those the arm can reach, the shortest bound over them with its
    hitting state, and the smallest margin of a bound over the time from the bounce to that
    state's hit (positive: every state searched needs its swing to start before the bounce)."""
    search = search or HitSearch()
    task = prepare(cfg)
    times, ball = nominal_flight(cfg)
    bounce = task.bounce_time
    model, scene, wam = task.ball_model, cfg.scene, cfg.wam
    q0, e = task.stroke.q[0], task.stroke.restitution
    # hit points on the path after the bounce
    dt_sim = float(times[1] - times[0])
    every = max(1, round(search.hit_step / dt_sim))
    after = ((times > bounce + search.hit_step / 2) & (times <= bounce + search.hit_window)).nonzero()[:, 0][::every]
    t_hit, p_in, v_in = times[after], ball[after, :3], ball[after, 3:]
    # every hit point x landing point x flight time
    landing = torch.tensor(
        [[x, y, model.bounce_height] for x in search.landing_x for y in search.landing_y], dtype=torch.float64
    )
    flights = torch.tensor(search.flight_times, dtype=torch.float64)
    h, k, f = t_hit.numel(), landing.shape[0], flights.numel()
    idx = torch.arange(h)[:, None, None].expand(h, k, f).reshape(-1)
    start, target = p_in[idx], landing[:, None].expand(k, f, 3).repeat(h, 1, 1).reshape(-1, 3)
    flight = flights.repeat(h * k)
    v_out = aim_velocity(start, target, flight, model)
    keep = _clears_net(start, v_out, model, scene.table_top + scene.net_height + scene.ball_radius)
    idx, start, target, flight, v_out = idx[keep], start[keep], target[keep], flight[keep], v_out[keep]
    rel = v_out - v_in[idx]
    normal = rel / rel.norm(dim=-1, keepdim=True)
    speed = ((v_out * normal).sum(-1) + e * (v_in[idx] * normal).sum(-1)) / (1 + e)
    paddle = paddle_kinematics(scene, wam)
    # every state twice, once for each face of the paddle: its axis along the normal or against it
    points, faces = torch.cat([start, start]), torch.cat([normal, -normal])
    twists = torch.cat([speed[:, None] * normal, torch.zeros_like(normal)], -1).repeat(2, 1)
    avails = (t_hit[idx] - bounce).repeat(2)  # from the bounce to the state's hit

    def configurations(states: Tensor, restarts: int) -> tuple[Tensor, Tensor]:
        """The arm's configurations found for ``states`` (polished, within the tolerances) and their states."""
        q, _, _, _ = paddle.inverse_all(points[states], faces[states], q0, restarts=restarts)
        q, pos_err, axis_err = _polish(paddle, q.reshape(-1, 7), points[states].repeat_interleave(restarts, 0),
                                       faces[states].repeat_interleave(restarts, 0))  # fmt: skip
        ok = (pos_err < search.position_tol) & (axis_err < search.normal_tol)
        return q[ok], states.repeat_interleave(restarts)[ok]

    qs, state = configurations(torch.arange(points.shape[0]), search.restarts)
    if not state.numel():
        raise ValueError("no hitting state of the search is within the arm's reach")

    # The arm's self-motion is searched by restarts only, so the states nearest the bounce are
    # searched again with more of them (the bound of a state is the least over its configurations).
    def bounds(qs: Tensor, state: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Each configuration's Jacobian, its time asking only the normal speed, and ``T*``."""
        jac = _jacobians(paddle, qs)
        lower, upper = swing_bounds(qs, q0, jac, twists[state], wam)
        return jac, lower, swing_bound(qs, q0, jac, twists[state], wam, lower, upper)

    jac, lower, exact = bounds(qs, state)
    first = torch.full((points.shape[0],), torch.inf, dtype=torch.float64)
    first = first.scatter_reduce(0, state, exact - avails[state], "amin")
    again = torch.argsort(first)[: search.refine]
    more_q, more_state = configurations(again[first[again].isfinite()], search.refine_restarts)
    parts = zip((qs, state, jac, lower, exact), (more_q, more_state, *bounds(more_q, more_state)), strict=True)
    qs, state, jac, lower, exact = (torch.cat(pair) for pair in parts)
    twist, avail = twists[state], avails[state]
    i, j, r = int(exact.argmin()), int((exact - avail).argmin()), int((lower - avail).argmin())

    def where(m: int) -> dict:
        k, face = int(state[m]) % normal.shape[0], "front" if int(state[m]) < normal.shape[0] else "back"
        at = {"hit_after_bounce": float(avail[m]), "landing": target[k, :2].tolist(), "flight_time": float(flight[k])}
        return at | {"face": face}

    return {
        "states": 2 * normal.shape[0],
        "reached": int(state.unique().numel()),
        "configurations": int(state.numel()),
        "singular": int((~_paddle_velocities(jac, twist)[2]).sum()),
        "bound": float(exact[i]),
        "bound_at": where(i),
        "least_margin": float(exact[j] - avail[j]),
        "least_margin_at": where(j),
        "after_bounce": int(state[exact < avail].unique().numel()),  # states a swing after the bounce reaches
        "normal_speed_only_least_margin": float(lower[r] - avail[r]),
        "normal_speed_only_at": where(r),
    }


def _polish(paddle, q: Tensor, point: Tensor, direction: Tensor, steps: int = 8):
    """Gauss-Newton steps on each configuration alone (the batched L-BFGS of the inverse
    kinematics shares one line search over the batch and stops short on some): ``q [M, 7]``
    inside the joint limits with its paddle at ``point`` facing ``direction`` (``[M, 3]``); returns
    the configurations, their position errors (m) and normal errors."""
    lo, hi = paddle.params.limits
    for _ in range(steps):
        with torch.no_grad():
            pos, axis = paddle(q)
        residual = torch.cat([pos - point, axis - direction], -1)
        step = (torch.linalg.pinv(_jacobians(paddle, q), rtol=1e-6) @ residual[..., None])[..., 0]
        q = torch.minimum(torch.maximum(q - step, lo), hi)
    with torch.no_grad():
        pos, axis = paddle(q)
    return q, (pos - point).norm(dim=-1), (axis - direction).norm(dim=-1)


def _jacobians(paddle, q: Tensor) -> Tensor:
    """``d(paddle centre, face normal) / dq`` ``[M, 6, 7]`` at configurations ``q [M, 7]``: six
    backward passes over the batch (the rows are independent; pytorch-kinematics has no
    functorch rule for vmap)."""
    x = q.detach().requires_grad_(True)
    pos, axis = paddle(x)
    out = torch.cat([pos, axis], -1)
    rows = [torch.autograd.grad(out[:, i].sum(), x, retain_graph=i < 5)[0] for i in range(6)]
    return torch.stack(rows, 1)
