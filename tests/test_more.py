import numpy as np
import pytest
import torch
from conftest import expected_kl, quadratic_batch

from replan_torch import MORE, QuadraticRewardModel, ReplanningPolicy, WhitenedDual
from replan_torch.dual import DualSolution


def _problem(dt, dc, rho, shared=False):
    nb = 1 if shared else rho
    A = torch.randn(nb, dt, dc, dtype=torch.float64).expand(rho, dt, dc)
    a0 = torch.randn(nb, dt, dtype=torch.float64).expand(rho, dt)
    Q = torch.diag(torch.logspace(-2, 2, dt, dtype=torch.float64))  # condition number 1e4
    rot = torch.linalg.qr(torch.randn(dt, dt, dtype=torch.float64))[0]
    return A, a0, rot @ Q @ rot.T


def _blocks(policy):
    return policy.gain.clone(), policy.bias.clone(), policy.covariance.clone()


def test_non_stationary_meets_bounds_and_converges():
    dt, dc, rho, eps = 4, 2, 3, 0.2
    A, a0, Q = _problem(dt, dc, rho)
    policy = ReplanningPolicy(dc, dt, rho, init_mean=torch.zeros(dt), init_std=1.0)
    more = MORE(policy, epsilon=eps, gamma=0.95, h0=-75.0, buffer_size=400)
    active = 0
    for _ in range(120):
        old = _blocks(policy)
        h_old = float(policy.entropy())
        info = more.step(quadratic_batch(policy, A, a0, Q, 100))
        assert bool(info["solved"]), info["message"]
        new = _blocks(policy)
        kl = expected_kl(old, new, more.buffer[:]["context"])
        assert kl == pytest.approx(float(info["kl"]), rel=1e-6, abs=1e-9)
        assert kl <= eps * (1 + 1e-4)
        if float(info["eta"]) > 1e-6:  # KL bound active: it holds with equality
            assert kl == pytest.approx(eps, rel=1e-4)
            active += 1
        beta = 0.95 * (h_old + 75.0) - 75.0
        assert float(info["beta"]) == pytest.approx(beta, abs=1e-9)
        assert float(policy.entropy()) >= beta - 1e-6
    assert active >= 5
    torch.testing.assert_close(policy.gain, A, atol=1e-3, rtol=0)
    torch.testing.assert_close(policy.bias, a0, atol=1e-3, rtol=0)
    gain, _, cov = policy.stacked()
    off_k = ~torch.block_diag(*[torch.ones(dt, dc)] * rho).bool()
    off_s = ~torch.block_diag(*[torch.ones(dt, dt)] * rho).bool()
    assert torch.count_nonzero(gain[off_k]) == 0 and torch.count_nonzero(cov[off_s]) == 0


def test_stationary_converges_with_identically_distributed_contexts():
    dt, dc, rho = 3, 2, 4
    A, a0, Q = _problem(dt, dc, rho, shared=True)
    policy = ReplanningPolicy(dc, dt, rho, stationary=True, init_mean=torch.zeros(dt), init_std=1.0)
    more = MORE(policy, epsilon=0.5, gamma=0.95, buffer_size=300)
    for _ in range(80):
        old = _blocks(policy)
        info = more.step(quadratic_batch(policy, A, a0, Q, 50))
        # KL of the shared sub-policy with its contexts pooled over the planning steps.
        pooled = more.buffer[:]["context"].reshape(-1, 1, dc)
        assert expected_kl(old, _blocks(policy), pooled) <= 0.5 * (1 + 1e-4)
        assert float(info["kl"]) == pytest.approx(
            expected_kl(old, _blocks(policy), pooled), rel=1e-5, abs=1e-9
        )  # float noise of 1 vs 2 threads: ~2e-6
    torch.testing.assert_close(policy.gain[0], A[0], atol=1e-3, rtol=0)
    torch.testing.assert_close(policy.bias[0], a0[0], atol=1e-3, rtol=0)


def test_dual_gradient_matches_finite_differences():
    nb, d, dz = 3, 4, 2
    a = torch.randn(nb, d, d, dtype=torch.float64)
    Ruu = -(a @ a.transpose(-1, -2)) - 0.1 * torch.eye(d, dtype=torch.float64)
    z = torch.randn(200, nb, dz, dtype=torch.float64)
    dual = WhitenedDual(
        Ruu,
        torch.randn(nb, d, dz, dtype=torch.float64),
        torch.randn(nb, d, dtype=torch.float64),
        z.mean(0),
        torch.einsum("nbi,nbj->bij", z, z) / 200,
        epsilon=0.3,
        beta=-2.0,
    )
    for x in ([0.7, 0.2], [3.0, 0.0], [12.0, 5.0]):
        x = np.array(x)
        _, grad = dual(x)
        h = 1e-6
        fd = [(dual(x + h * e)[0] - dual(x - h * e)[0]) / (2 * h) for e in np.eye(2)]
        np.testing.assert_allclose(grad, fd, rtol=1e-6, atol=1e-7)
    sol = dual.solve()
    assert sol.success
    # Strong duality: at the optimum the bounds hold, tight where their multiplier is positive.
    assert sol.kl == pytest.approx(0.3, rel=1e-5) or sol.eta < 1e-8
    assert sol.entropy >= -2.0 - 1e-8
    if sol.omega > 1e-8:
        assert sol.entropy == pytest.approx(-2.0, abs=1e-6)


def test_affine_change_of_returns_gives_the_same_policy():
    dt, dc, rho = 3, 2, 2
    A, a0, Q = _problem(dt, dc, rho)
    policies = []
    for scale, shift in ((1.0, 0.0), (3.0, -7.0)):
        torch.manual_seed(1)
        policy = ReplanningPolicy(dc, dt, rho, init_mean=torch.zeros(dt), init_std=1.0)
        policy.generator = torch.Generator().manual_seed(5)
        more = MORE(policy, epsilon=0.5, buffer_size=200)
        gen = torch.Generator().manual_seed(9)
        for _ in range(8):
            batch = quadratic_batch(policy, A, a0, Q, 60, generator=gen)
            batch["next", "reward"] = scale * batch["next", "reward"] + shift / rho
            more.step(batch)
        policies.append(_blocks(policy))
    for x, y in zip(*policies, strict=True):
        torch.testing.assert_close(x, y, rtol=1e-6, atol=1e-8)


def test_no_context_minimises_a_plain_quadratic():
    dt = 5
    _, a0, Q = _problem(dt, 0, 1)
    A = torch.zeros(1, dt, 0, dtype=torch.float64)
    policy = ReplanningPolicy(context_dim=0, param_dim=dt, init_mean=torch.zeros(dt), init_std=1.0)
    more = MORE(policy, epsilon=0.5, gamma=0.95, buffer_size=200)
    for _ in range(60):
        more.step(quadratic_batch(policy, A, a0, Q, 40))
    torch.testing.assert_close(policy.bias, a0, atol=1e-3, rtol=0)


def test_failed_solve_keeps_the_old_policy(monkeypatch):
    A, a0, Q = _problem(3, 1, 2)
    policy = ReplanningPolicy(1, 3, 2, init_mean=torch.zeros(3))
    more = MORE(policy, buffer_size=100)
    before = _blocks(policy)
    calls = []

    def fail(self, x0=(1.0, 0.0), **kw):
        calls.append(x0)
        return DualSolution(float("nan"), 0.0, float("nan"), 0.0, False, "forced failure")

    monkeypatch.setattr(WhitenedDual, "solve", fail)
    info = more.step(quadratic_batch(policy, A, a0, Q, 30))
    assert not bool(info["solved"]) and "kept the old policy" in info["message"]
    assert len(calls) > 1  # it retried from other starting points
    for x, y in zip(before, _blocks(policy), strict=True):
        assert torch.equal(x, y)
    assert bool(torch.isfinite(policy.scale_tril).all())


def test_bad_batches_raise_and_leave_state_alone():
    A, a0, Q = _problem(3, 2, 2)
    policy = ReplanningPolicy(2, 3, 2, init_mean=torch.zeros(3))
    more = MORE(policy, buffer_size=100)
    more.step(quadratic_batch(policy, A, a0, Q, 20))
    before, n = _blocks(policy), len(more.buffer)
    good = quadratic_batch(policy, A, a0, Q, 20)
    nan = good.clone()
    nan["next", "reward"][3, 1] = float("nan")
    with pytest.raises(ValueError, match=r"non-finite returns for samples \[3\]"):
        more.step(nan)
    with pytest.raises(ValueError, match=r"batch must have shape \[n_samples, n_plans=2\]"):
        more.step(good[:, :1])
    with pytest.raises(ValueError, match=r"batch must have shape"):
        more.step(good[0])
    shuffled = good.clone()
    shuffled["plan_step"] = shuffled["plan_step"].flip(1)
    with pytest.raises(ValueError, match="plan_step must run 0..1"):
        more.step(shuffled)
    wrong = good.clone()
    wrong["context"] = torch.zeros(20, 2, 3)
    with pytest.raises(ValueError, match="context must have last dim context_dim=2"):
        more.step(wrong)
    wrong = good.clone()
    wrong["action"] = torch.zeros(20, 2, 4)
    with pytest.raises(ValueError, match="action must have last dim param_dim=3"):
        more.step(wrong)
    for key in ("context", "action"):  # refused before anything is stored
        wrong = good.clone()
        wrong[key][5, 0, 1] = float("inf") if key == "action" else float("nan")
        with pytest.raises(ValueError, match=rf"non-finite {key} \('{key}'\) for samples \[5\]; nothing was stored"):
            more.step(wrong)
    for key in ("context", "action", "plan_step", ("next", "reward")):
        missing = good.clone()
        del missing[key]
        with pytest.raises(KeyError, match=r"the batch has no .* key .*more\.set_keys\("):
            more.step(missing)
    assert len(more.buffer) == n
    for x, y in zip(before, _blocks(policy), strict=True):
        assert torch.equal(x, y)
    with pytest.raises(ValueError, match="model layout"):
        MORE(policy, QuadraticRewardModel(2, 3, 2, stationary=True))
    with pytest.raises(ValueError, match="gamma must lie in"):
        MORE(policy, gamma=1.5)
    for name in ("epsilon", "gamma", "h0"):
        for value in (float("nan"), float("inf")):
            with pytest.raises(ValueError, match=f"{name} must be finite"):
                MORE(policy, **{name: value})
    with pytest.raises(ValueError, match="buffer_size must be an integer >= 2"):
        MORE(policy, buffer_size=1)
    # Training goes on normally after the refused batches.
    assert bool(more.step(good)["solved"])


def test_buffer_is_a_fifo_of_the_last_episodes():
    A, a0, Q = _problem(2, 1, 1)
    policy = ReplanningPolicy(1, 2, 1, init_mean=torch.zeros(2))
    more = MORE(policy, buffer_size=50)
    batches = [quadratic_batch(policy, A, a0, Q, 20) for _ in range(4)]
    for b in batches:
        more.step(b)
    stored = more.buffer[:]["returns"]
    expected = torch.cat([b["next", "reward"].sum((1, 2)) for b in batches])[-50:]
    assert len(more.buffer) == 50
    assert torch.equal(torch.sort(stored).values, torch.sort(expected.double()).values)


def test_set_keys_reads_renamed_entries():
    A, a0, Q = _problem(2, 1, 2)
    policy = ReplanningPolicy(1, 2, 2, init_mean=torch.zeros(2))
    more = MORE(policy, buffer_size=100).set_keys(reward=("next", "task_reward"), context="obs")
    batch = quadratic_batch(policy, A, a0, Q, 30)
    batch.rename_key_(("next", "reward"), ("next", "task_reward"))
    batch.rename_key_("context", "obs")
    info = more.step(batch)
    assert bool(info["solved"]) and len(more.buffer) == 30
    with pytest.raises(ValueError, match="is not a MORE key"):
        more.set_keys(rewards="x")


@pytest.mark.parametrize("solver", ["newton", "lbfgsb"])
def test_step_many_equals_each_step_alone_bit_for_bit(solver, monkeypatch):
    """The duals of several MOREs solved together give each MORE's own update exactly."""
    sizes = []
    solve_many = WhitenedDual.solve_many

    def counted(duals, starts, *args):
        sizes.append(len(duals))
        return solve_many(duals, starts, *args)

    monkeypatch.setattr(WhitenedDual, "solve_many", staticmethod(counted))
    torch.manual_seed(0)
    rho, dt, dc = 3, 2, 1
    A, a0, Q = _problem(dt, dc, rho)

    def make(seed):
        torch.manual_seed(seed)
        policy = ReplanningPolicy(dc, dt, rho, init_std=1.0)
        return MORE(policy, epsilon=0.3, gamma=0.99, buffer_size=60, refit_every=3, dual_solver=solver)

    alone, together = [make(s) for s in range(3)], [make(s) for s in range(3)]
    for it in range(6):
        batches = [quadratic_batch(m.policy, A, a0, Q, 25, generator=torch.Generator().manual_seed(10 * it + i))
                   for i, m in enumerate(alone)]  # fmt: skip
        infos_alone = [m.step(b.clone()) for m, b in zip(alone, batches, strict=True)]
        sizes.clear()
        infos_many = MORE.step_many(together, [b.clone() for b in batches])
        assert sizes == ([3] if solver == "newton" else [])  # one solve for the three duals
        for ia, im, ma, mm in zip(infos_alone, infos_many, alone, together, strict=True):
            assert bool(ia["solved"]) and ia["message"] == im["message"]
            for k in ("eta", "omega", "kl", "entropy", "r2", "mean_return"):
                assert torch.equal(ia[k], im[k]), k
            for k, v in ma.policy.state_dict().items():
                assert torch.equal(v, mm.policy.state_dict()[k]), k
    with pytest.raises(ValueError, match="one batch per MORE"):
        MORE.step_many(together, batches[:2])
