"""The safe DMP (thesis §6): inside its band under any replans, continuous, the plain DMP when the band is wide."""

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
    # The same replans drive the plain DMP far outside (the test can fail).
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


@pytest.mark.parametrize("goal_reach", [math.inf, 1.0])
def test_position_and_velocity_are_continuous_at_replans(goal_reach):
    x0 = 0.3 * torch.randn(50, 3, dtype=torch.float64)
    safe = SafeDMP(**{**KW, "dt": 0.001}, half_width=DELTA, margin=1.0, goal_reach=goal_reach)
    x, xd, xdd, _ = _adversarial(safe, x0, steps=200, goal_std=0.5, weight_std=10.0)
    assert bool(_steps_ok(x, xd, xdd, 0.001).all())
    # The check sees a jump: restarting at rest at a replan breaks it.
    first = safe.rollout(x0, x0 + 0.3, torch.zeros(50, 3, 5, dtype=torch.float64), 200)
    restarted = safe.rollout(first.x[:, -1], x0 - 0.3, torch.zeros(50, 3, 5, dtype=torch.float64), 200)
    jumpy = [torch.cat([getattr(first, f), getattr(restarted, f)], -2) for f in ("x", "xd", "xdd")]
    assert not bool(_steps_ok(*jumpy, 0.001).any())


def test_an_infinitely_wide_band_is_todays_dmp_bit_for_bit_and_so_is_the_inside():
    x0 = torch.randn(20, 3, dtype=torch.float64)
    for safe in (
        SafeDMP(**KW, half_width=float("inf")),
        SafeDMP(**KW, half_width=float("inf"), goal_reach=0.0),  # an infinite band reaches any goal
        SafeDMP(**KW, half_width=DELTA),
        SafeDMP(**KW, half_width=DELTA, goal_reach=1.0),  # goals within reach: not bounded
    ):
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


def _largest_step(dmp, goal_out, every, n_steps=300, seed=0):
    """The output's largest change over one step, goals ``goal_out`` half-widths outside the band
    ``+-DELTA`` around 0 on a random side per DoF, replanned every ``every`` steps."""
    g = torch.Generator().manual_seed(seed)
    x0 = torch.zeros(40, 3, dtype=torch.float64)
    state, pieces = dmp.reset(x0), [x0.unsqueeze(-2)]
    for _ in range(n_steps // every):
        side = torch.where(torch.rand(40, 3, generator=g) < 0.5, -1.0, 1.0).double()
        traj = dmp.segment(state, side * (1 + goal_out) * DELTA, torch.zeros(40, 3, 5, dtype=torch.float64), every)
        state = traj.final
        pieces.append(traj.x)
    return float(torch.cat(pieces, -2).diff(dim=-2).abs().max())


def test_a_bounded_goal_keeps_far_out_goals_from_winding_the_inner_dmp_up():
    """Goals 6 half-widths outside, replanned every 2, 5 or 25 control steps (2 ms, the ball
    catching task's DMP): with ``goal_reach = r`` the inner DMP's input stays within ``(1 + r)
    delta`` of the centre, so its speed stays below ``(2 omega / e) (1 + r) delta`` (the critically
    damped spring's velocity impulse response has L1 norm ``2 omega / e``, ``omega = sqrt(C) / tau``)
    and the output, never faster than ``z``, moves less than ``dt`` times that per step: 3.1 % of
    the band at ``r = 1`` (measured 2.5 %). Without the bound the inner DMP winds up and the output
    steps 8.5 % of the band (2.8 times the bound)."""
    kw = {**KW, "dt": 0.002, "tau": 0.6}
    box = {"low": torch.full((3,), -DELTA, dtype=torch.float64), "high": torch.full((3,), DELTA, dtype=torch.float64)}
    omega = math.sqrt(25.0**2 / 4) / kw["tau"]
    bound = kw["dt"] * 2 * omega / math.e * (1 + 1.0) * DELTA
    bounded = SafeDMP(**kw, **box, margin=1.0, attraction=1.0, goal_reach=1.0)
    wound = SafeDMP(**kw, **box, margin=1.0, attraction=1.0)
    for every in (2, 5, 25):
        assert _largest_step(bounded, 6.0, every) <= bound
    assert _largest_step(wound, 6.0, 25) > 2 * bound


def test_a_bounded_goal_around_a_resting_plan_is_the_fixed_range_s():
    """Around a first plan that stays at the start the band is the fixed range: the goal
    bounded at every step around the moving centre gives the same output as bounded once."""
    x0 = torch.zeros(20, 3, dtype=torch.float64)
    w = torch.zeros(20, 3, 5, dtype=torch.float64)
    box = {"low": torch.full((3,), -DELTA, dtype=torch.float64), "high": torch.full((3,), DELTA, dtype=torch.float64)}
    plan, fixed = SafeDMP(**KW, half_width=DELTA, goal_reach=0.5), SafeDMP(**KW, **box, goal_reach=0.5)
    a, b = plan.rollout(x0, x0, w, 1), fixed.rollout(x0, x0, w, 1)
    for goal in (5 * DELTA, -3 * DELTA, 0.2 * DELTA):
        a, b = plan.segment(a.final, x0 + goal, w, 60), fixed.segment(b.final, x0 + goal, w, 60)
        torch.testing.assert_close(a.x, b.x, rtol=0, atol=1e-12)
    assert float(b.x.abs().max()) > 0.5 * DELTA
    unbounded = SafeDMP(**KW, **box)
    c = unbounded.segment(unbounded.rollout(x0, x0, w, 1).final, x0 + 5 * DELTA, w, 60)
    assert float((c.final.z - b.final.z).abs().min()) > DELTA  # the bound acted (5 -> 1.5 half-widths)


def test_a_bounded_goal_follows_a_moving_centre_to_its_rest():
    """Around a first plan that moves 3 half-widths, a goal 50 out held until the phase has
    decayed: the inner DMP rests where the bounded goal's spring and the attraction balance,
    ``C (c + (1 + r) delta - z) = kappa C (z - c - delta)``: ``z - c = delta (1 + r / (1 + kappa))``."""
    x0 = torch.zeros(4, 3, dtype=torch.float64)
    w = torch.zeros(4, 3, 5, dtype=torch.float64)
    safe = SafeDMP(**KW, half_width=DELTA, goal_reach=0.5, attraction=1.0)
    first = safe.rollout(x0, x0 + 3 * DELTA, w, 1)
    end = safe.segment(first.final, x0 + 50 * DELTA, w, 800).final  # 5 tau: the phase is 2e-9
    torch.testing.assert_close(end.c, x0 + 3 * DELTA, rtol=0, atol=1e-6)
    torch.testing.assert_close(end.z - end.c, torch.full_like(x0, 1.25 * DELTA), rtol=0, atol=1e-6)


def test_bad_arguments_are_named():
    with pytest.raises(ValueError, match="either half_width"):
        SafeDMP(**KW)
    with pytest.raises(ValueError, match="margin"):
        SafeDMP(**KW, half_width=0.1, margin=0.0)
    with pytest.raises(ValueError, match="goal_reach"):
        SafeDMP(**KW, half_width=0.1, goal_reach=-1.0)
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
