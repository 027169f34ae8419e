"""The shortest swing to hitting states that return the nominal ball (envs/table_tennis/reach.py)."""

import pytest
import torch

from replan_torch.envs.table_tennis.reach import (
    HitSearch,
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


def test_the_search_finds_hitting_states_and_says_when_each_swing_must_start(stroke):
    cfg, st = stroke
    search = HitSearch(hit_step=0.1, landing_x=(-0.7,), landing_y=(0.0,), flight_times=(0.55,), restarts=4)
    r = fastest_return(cfg, search)
    assert r["reached"] >= 1 and r["configurations"] >= r["reached"] and r["states"] >= r["reached"]
    # the shortest swing bounds every margin from below; asking only the normal speed can only shorten it
    assert r["least_margin"] >= r["bound"] - search.hit_window - 1e-9
    assert r["normal_speed_only_least_margin"] <= r["least_margin"] + 1e-9
    assert 0 < r["bound_at"]["hit_after_bounce"] <= search.hit_window
