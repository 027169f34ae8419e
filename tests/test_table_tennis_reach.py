"""The shortest swing to hitting states that return the nominal ball (envs/table_tennis/reach.py)."""

import pytest
import torch

from replan_torch.envs.table_tennis.reach import (
    HitSearch,
    _box_meets_plane,
    _feasible,
    _jacobians,
    fastest_return,
    joint_velocity_interval,
    swing_bound,
    swing_bounds,
)
from replan_torch.envs.table_tennis.stroke import paddle_kinematics
from replan_torch.robots.wam import WAMParams, time_optimal_swing


def test_the_velocity_interval_is_where_the_bang_bang_time_fits():
    p = WAMParams()
    gen = torch.Generator().manual_seed(0)
    d = (torch.rand(200, 7, generator=gen, dtype=torch.float64) - 0.5) * 2.0
    time = 0.2 + 0.4 * torch.rand(200, generator=gen, dtype=torch.float64)
    lo, hi, ok = joint_velocity_interval(d, time, p)
    vm = torch.tensor(p.velocity_limit, dtype=torch.float64)
    t = time[:, None].expand_as(d)
    rows = ok[:, None].expand_as(d)
    for v in (lo, hi, (lo + hi) / 2):  # inside: the joint arrives in time
        assert (time_optimal_swing(d, v, p)[rows] <= t[rows] + 1e-9).all()
    for v, out in ((lo, -1), (hi, 1)):  # just past either end: too late (unless the end is the velocity limit)
        past = (v + out * 1e-4 * vm).clamp(-vm, vm)
        at_limit = v.abs() >= vm * (1 - 1e-6)
        late = time_optimal_swing(d, past, p) > t
        assert (late | at_limit)[rows].all()


def test_the_polygon_test_agrees_with_a_linear_programme():
    from scipy.optimize import linprog

    gen = torch.Generator().manual_seed(1)
    m = 300
    null = torch.linalg.qr(torch.randn(m, 7, 2, generator=gen, dtype=torch.float64))[0]
    null[:20, 3] = 0.0  # a joint the self-motion does not move
    base = torch.randn(m, 7, generator=gen, dtype=torch.float64)
    lo = -torch.rand(m, 7, generator=gen, dtype=torch.float64) * 1.5
    hi = lo + torch.rand(m, 7, generator=gen, dtype=torch.float64) * 2.0
    got = _box_meets_plane(base, null, lo, hi)
    for k in range(m):
        a_ub, b_ub = torch.cat([null[k], -null[k]]), torch.cat([hi[k] - base[k], base[k] - lo[k]])
        res = linprog([0.0, 0.0], A_ub=a_ub.numpy(), b_ub=b_ub.numpy(), bounds=[(None, None)] * 2)
        assert bool(got[k]) == (res.status == 0), k
    assert 0 < int(got.sum()) < m  # both answers occur


@pytest.fixture(scope="module")
def stroke():
    from replan_torch.envs.table_tennis.env import prepare
    from replan_torch.envs.table_tennis.task import TableTennisOptions, table_tennis_config

    cfg = table_tennis_config(TableTennisOptions())
    return cfg, prepare(cfg).stroke


def test_the_swing_bound_of_the_strokes_own_hitting_state_is_exact(stroke):
    cfg, st = stroke
    paddle = paddle_kinematics(cfg.scene, cfg.wam)
    q = st.q_hit[None]
    jac = _jacobians(paddle, q)
    twist = torch.cat([st.paddle_speed * st.paddle_normal, torch.zeros(3, dtype=torch.float64)])[None]
    # the Jacobian is the paddle's: a small joint step moves the paddle by J dq
    dq = 1e-6 * torch.arange(1.0, 8.0, dtype=torch.float64)
    pos0, ax0 = paddle(q)
    pos1, ax1 = paddle(q + dq)
    assert torch.allclose(torch.cat([pos1 - pos0, ax1 - ax0], -1)[0], jac[0] @ dq, atol=1e-10)
    lower, upper = swing_bounds(q, st.q[0], jac, twist, cfg.wam)
    bound = swing_bound(q, st.q[0], jac, twist, cfg.wam, lower, upper)
    planned = time_optimal_swing(st.q_hit - st.q[0], st.qd_hit, cfg.wam).max()
    assert lower <= bound <= upper + 1e-12 and bound <= planned + 1e-9  # the planner's swing is one of those searched
    d = st.q_hit[None] - st.q[0]
    assert _feasible(d, bound, jac, twist, cfg.wam, exact=True).all()
    assert not _feasible(d, bound * (1 - 1e-4), jac, twist, cfg.wam, exact=True).any()
    # by brute force: the least over the plane of paddle-moving velocities of the slowest joint's time
    from replan_torch.envs.table_tennis.reach import _paddle_velocities

    base, null, regular = _paddle_velocities(jac, twist)
    assert regular.all()
    z = torch.stack(torch.meshgrid(*(torch.linspace(-6, 6, 801, dtype=torch.float64),) * 2, indexing="ij"), -1)
    v = base[0] + z.reshape(-1, 2) @ null[0].T
    vm = torch.tensor(cfg.wam.velocity_limit, dtype=torch.float64)
    v = v[(v.abs() <= vm).all(-1)]
    brute = time_optimal_swing(d.expand_as(v), v, cfg.wam).amax(-1).min()
    assert bound <= brute + 1e-9 and brute - bound < 2e-3  # the grid's step, 15 mrad/s, costs at most this


def test_the_search_finds_hitting_states_and_says_when_each_swing_must_start(stroke):
    cfg, st = stroke
    search = HitSearch(
        hit_step=0.1, landing_x=(-0.7,), landing_y=(0.0,), flight_times=(0.55,), restarts=4, refine=2, refine_restarts=8
    )
    r = fastest_return(cfg, search)
    assert r["reached"] >= 1 and r["configurations"] >= r["reached"] and r["states"] >= r["reached"]
    # the shortest swing bounds every margin from below; asking only the normal speed can only shorten it
    assert r["least_margin"] >= r["bound"] - search.hit_window - 1e-9
    assert r["normal_speed_only_least_margin"] <= r["least_margin"] + 1e-9
    assert 0 < r["bound_at"]["hit_after_bounce"] <= search.hit_window
