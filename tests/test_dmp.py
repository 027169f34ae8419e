import math

import pytest
import torch

from replan_torch import DMP


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_at_rest_without_forcing(dtype):
    dmp = DMP(n_dofs=3, n_basis=4, dt=0.01, tau=1.0)
    x0 = torch.randn(5, 2, 3, dtype=dtype)
    traj = dmp.rollout(x0, goal=x0, weights=torch.zeros(5, 2, 3, 4, dtype=dtype), n_steps=200)
    assert traj.x.shape == (5, 2, 200, 3) and traj.x.dtype == dtype
    assert torch.equal(traj.x, x0.unsqueeze(-2).expand_as(traj.x))
    assert torch.count_nonzero(traj.xd) == 0


def test_converges_to_goal_with_forcing():
    dmp = DMP(n_dofs=2, n_basis=5, dt=0.01, tau=1.0)
    x0 = torch.zeros(4, 2, dtype=torch.float64)
    goal = torch.randn(4, 2, dtype=torch.float64)
    traj = dmp.rollout(x0, goal, weights=torch.randn(4, 2, 5, dtype=torch.float64), n_steps=400)
    assert (traj.x[:, -1] - goal).abs().max() < 1e-3
    assert traj.xd[:, -1].abs().max() < 1e-2


def _max_velocity_step(xd):
    return (xd[..., 1:, :] - xd[..., :-1, :]).abs().max()


def test_goal_replan_keeps_velocity_continuous():
    dmp = DMP(n_dofs=3, n_basis=3, dt=0.01, tau=1.0)
    x0 = torch.zeros(1, 3, dtype=torch.float64)
    w = 0.3 * torch.randn(1, 3, 3, dtype=torch.float64)
    g1, g2 = torch.full((1, 3), 1.0, dtype=torch.float64), torch.full((1, 3), 1.5, dtype=torch.float64)
    plain = dmp.rollout(x0, g1, w, 200)
    first = dmp.rollout(x0, g1, w, 30)
    second = dmp.segment(first.final, g2, w, 170)  # replan the goal mid-movement
    xd = torch.cat([first.xd, second.xd], -2)
    x = torch.cat([first.x, second.x], -2)
    # No jump: the largest per-step velocity change stays of the size it has without a
    # replan, and positions move by at most |velocity| * dt per step.
    assert _max_velocity_step(xd) < 2.0 * _max_velocity_step(plain.xd)
    dx = (x[..., 1:, :] - x[..., :-1, :]).abs()
    assert bool((dx <= xd[..., 1:, :].abs() * dmp.dt + 1e-12).all())
    # The metric does see a jump: restarting at rest at the replan point makes one.
    restarted = dmp.rollout(first.x[:, -1], g2, w, 170)
    jumpy = torch.cat([first.xd, restarted.xd], -2)
    assert _max_velocity_step(jumpy) > 3.0 * _max_velocity_step(plain.xd)
    # And the replanned movement reaches the new goal.
    tail = dmp.segment(second.final, g2, w, 300)
    assert (tail.x[:, -1] - g2).abs().max() < 1e-3


def test_weight_replan_keeps_velocity_continuous():
    dmp = DMP(n_dofs=2, n_basis=4, dt=0.01, tau=1.0)
    x0 = torch.zeros(1, 2, dtype=torch.float64)
    g = torch.ones(1, 2, dtype=torch.float64)
    w1, w2 = torch.zeros(1, 2, 4, dtype=torch.float64), torch.full((1, 2, 4), 0.5, dtype=torch.float64)
    plain = dmp.rollout(x0, g, w1, 200)
    first = dmp.rollout(x0, g, w1, 80)
    second = dmp.segment(first.final, g, w2, 120)
    xd = torch.cat([first.xd, second.xd], -2)
    assert _max_velocity_step(xd) < 2.0 * _max_velocity_step(plain.xd)


def test_imitation_reproduces_a_smooth_demo():
    dt, n = 0.01, 101
    dmp = DMP(n_dofs=2, n_basis=25, dt=dt, tau=1.0)
    t = torch.linspace(0, 1, n, dtype=torch.float64)
    blend = 10 * t**3 - 15 * t**4 + 6 * t**5  # minimum jerk: starts and ends at rest
    demo = torch.stack([0.3 + 1.2 * blend, -0.5 * blend + 0.2 * torch.sin(math.pi * t) ** 2], -1)
    weights, goal = dmp.imitate(demo)
    assert torch.allclose(goal, demo[-1])
    traj = dmp.rollout(demo[0], goal, weights, n - 1)
    err = (traj.x - demo[1:]).abs().max()
    assert err < 0.01 * (demo.max() - demo.min())


def test_params_round_trip_and_errors():
    dmp = DMP(n_dofs=3, n_basis=3, dt=0.01)
    theta = torch.randn(7, dmp.param_dim)
    assert dmp.param_dim == 12
    w, g = dmp.split_params(theta)
    assert w.shape == (7, 3, 3) and g.shape == (7, 3)
    assert torch.equal(dmp.join_params(w, g), theta)
    with pytest.raises(ValueError, match="theta must have last dim 12"):
        dmp.split_params(torch.randn(7, 11))
    with pytest.raises(ValueError, match="x0 must have last dim"):
        dmp.reset(torch.zeros(2, 4))
    with pytest.raises(ValueError, match="weights"):
        dmp.rollout(torch.zeros(2, 3), torch.zeros(2, 3), torch.zeros(2, 3, 4), 5)
