"""The safe DMP (thesis §6): inside its band under any replans, continuous, today's DMP when the band is wide."""

import math

import pytest
import torch

from replan_torch import DMP, SafeDMP, SafeDMPState

KW = dict(n_dofs=3, n_basis=5, dt=0.005, tau=0.8, alpha_s=4.0, damping=25.0)
DELTA = math.radians(10)


def _adversarial(dmp, x0, n_plans=5, steps=40, goal_std=2.0, weight_std=100.0, seed=0):
    """Replan with wild goals and weights at every step; returns the stacked trajectory pieces."""
    g = torch.Generator().manual_seed(seed)
    state = dmp.reset(x0)
    n, d = x0.shape
    pieces, plans = [], []
    for k in range(n_plans):
        goal = x0 + (0.05 if k == 0 else goal_std) * torch.randn(n, d, generator=g, dtype=torch.float64)
        weights = (0.0 if k == 0 else weight_std) * torch.randn(n, d, dmp.n_basis, generator=g, dtype=torch.float64)
        traj = dmp.segment(state, goal, weights, steps)
        state = traj.final
        pieces.append(traj)
        plans.append((goal, weights))
    cat = [torch.cat([getattr(p, f) for p in pieces], -2) for f in ("x", "xd", "xdd")]
    return (*cat, plans)


@pytest.mark.parametrize("attraction", [0.0, 1.0])
@pytest.mark.parametrize("margin", [0.25, 1.0])
def test_adversarial_replans_stay_inside_a_band_around_the_first_plan(attraction, margin):
    x0 = 0.3 * torch.randn(200, 3, dtype=torch.float64)
    safe = SafeDMP(**KW, half_width=DELTA, margin=margin, attraction=attraction)
    x, _, _, plans = _adversarial(safe, x0)
    # The band's centre: the same DMP with the first plan and no replanning.
    centre = DMP(**KW).rollout(x0, plans[0][0], plans[0][1], x.shape[-2]).x
    assert float((x - centre).abs().max()) <= DELTA + 1e-12
    # The same replans drive today's DMP far outside (the test can fail).
    plain_x, *_ = _adversarial(DMP(**KW), x0)
    assert float((plain_x - centre).abs().max()) > 10 * DELTA


def test_a_constant_range_holds_and_the_start_must_be_inside():
    low, high = torch.tensor([-0.2, 0.0, 0.5], dtype=torch.float64), torch.tensor([0.2, 0.4, 0.6], dtype=torch.float64)
    safe = SafeDMP(**KW, low=low, high=high)
    x0 = torch.tensor([0.0, 0.1, 0.58], dtype=torch.float64).expand(100, 3)
    x, *_ = _adversarial(safe, x0)
    assert bool(((x >= low - 1e-12) & (x <= high + 1e-12)).all())
    assert float(x[..., 0].max()) > 0.19  # the range is used, not avoided
    with pytest.raises(ValueError, match="strictly inside"):
        safe.reset(torch.tensor([[0.0, 0.1, 0.7]], dtype=torch.float64))


def _steps_ok(x, xd, xdd, dt):
    """No step moves the position by more than the largest velocity allows, or the velocity
    by more than the largest acceleration allows (no jump; 1.2: the output is sampled, its
    derivatives exact, measured ratio 1.04): True per trajectory."""
    dx, dxd = x.diff(dim=-2).abs(), xd.diff(dim=-2).abs()
    pos_ok = dx <= 1.2 * dt * xd.abs().amax(-2, keepdim=True)
    vel_ok = dxd <= 1.2 * dt * xdd.abs().amax(-2, keepdim=True)
    return (pos_ok & vel_ok).flatten(-2).all(-1)


def test_position_and_velocity_are_continuous_at_replans():
    x0 = 0.3 * torch.randn(50, 3, dtype=torch.float64)
    safe = SafeDMP(**{**KW, "dt": 0.001}, half_width=DELTA, margin=1.0)
    x, xd, xdd, _ = _adversarial(safe, x0, steps=200, goal_std=0.5, weight_std=10.0)
    assert bool(_steps_ok(x, xd, xdd, 0.001).all())
    # The check sees a jump: restarting at rest at a replan breaks it.
    first = safe.rollout(x0, x0 + 0.3, torch.zeros(50, 3, 5, dtype=torch.float64), 200)
    restarted = safe.rollout(first.x[:, -1], x0 - 0.3, torch.zeros(50, 3, 5, dtype=torch.float64), 200)
    jumpy = [torch.cat([getattr(first, f), getattr(restarted, f)], -2) for f in ("x", "xd", "xdd")]
    assert not bool(_steps_ok(*jumpy, 0.001).any())


def test_an_infinitely_wide_band_is_todays_dmp_bit_for_bit_and_so_is_the_inside():
    x0 = torch.randn(20, 3, dtype=torch.float64)
    for safe in (SafeDMP(**KW, half_width=float("inf")), SafeDMP(**KW, half_width=DELTA)):
        plain = DMP(**KW)
        s1, s2 = safe.reset(x0), plain.reset(x0)
        for k in range(3):  # small replans stay in the identity core of the finite band
            goal = x0 + 0.01 * (k + 1)
            weights = torch.zeros(20, 3, 5, dtype=torch.float64)
            a, b = safe.segment(s1, goal, weights, 30), plain.segment(s2, goal, weights, 30)
            assert torch.equal(a.x, b.x) and torch.equal(a.xd, b.xd) and torch.equal(a.xdd, b.xdd)
            s1, s2 = a.final, b.final
        assert isinstance(s1, SafeDMPState)


def test_the_attraction_pulls_a_wound_up_movement_back_sooner():
    """After an exaggerated goal, replanning back to the start: the inner DMP was pulled
    towards the band, so the output leaves the band's edge earlier than without the pull."""
    x0 = torch.zeros(1, 1, dtype=torch.float64)
    w = torch.zeros(1, 1, 5, dtype=torch.float64)
    leave = []
    for attraction in (0.0, 4.0):
        safe = SafeDMP(**{**KW, "n_dofs": 1}, half_width=DELTA, margin=0.25, attraction=attraction)
        state = safe.rollout(x0, x0, w, 1).final  # the first plan: stay at the start
        out = safe.segment(state, x0 + 5.0, w, 100)  # far out: the output rests at the edge
        back = safe.segment(out.final, x0, w, 300)
        leave.append(int((back.x[0, :, 0] < 0.5 * DELTA).nonzero()[0]))
    assert leave[1] < leave[0]


def test_bad_arguments_are_named():
    with pytest.raises(ValueError, match="either half_width"):
        SafeDMP(**KW)
    with pytest.raises(ValueError, match="margin"):
        SafeDMP(**KW, half_width=0.1, margin=0.0)
    with pytest.raises(ValueError, match="half-width must be > 0"):
        SafeDMP(**KW, half_width=0.0)
    with pytest.raises(TypeError, match="SafeDMPState"):
        SafeDMP(**KW, half_width=0.1).segment(
            DMP(**KW).reset(torch.zeros(1, 3)), torch.zeros(1, 3), torch.zeros(1, 3, 5), 3
        )


def test_the_cut_band_holds_too_but_its_velocity_jumps():
    x0 = torch.zeros(1, 1, dtype=torch.float64)
    w = torch.zeros(1, 1, 5, dtype=torch.float64)
    kw = {**KW, "n_dofs": 1}
    cut = SafeDMP(**kw, half_width=DELTA, attraction=0.0, cut=True)
    smooth = SafeDMP(**kw, half_width=DELTA, margin=1.0)
    steps = {}
    for name, dmp in (("cut", cut), ("smooth", smooth)):
        state = dmp.rollout(x0, x0, w, 1).final
        out = dmp.segment(state, x0 + 1.0, w, 200)  # heads out of the band fast
        assert float((out.x - x0).abs().max()) <= DELTA + 1e-12
        steps[name] = float(out.xd.diff(dim=-2).abs().max())
        if name == "cut":  # the reported acceleration is the velocity's jump over the step
            assert float(out.xdd.abs().max()) == pytest.approx(steps["cut"] / dmp.dt, rel=1e-9)
    assert steps["cut"] > 10 * steps["smooth"]  # measured 20x
