"""Property tests over random shapes and problems (hypothesis): the model fit, the MORE dual,
the policy's densities and layouts."""

import math

import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from replan_torch import QuadraticRewardModel, ReplanningPolicy
from replan_torch.dual import WhitenedDual

F64 = torch.float64
SETTINGS = settings(max_examples=100, deadline=None, derandomize=True)
layouts = st.tuples(
    st.integers(0, 2),  # context_dim
    st.integers(1, 3),  # param_dim
    st.integers(1, 3),  # n_plans
    st.booleans(),  # stationary
)


def _negative_definite(g: torch.Generator, n_blocks: int, d: int, low: float = 0.1, high: float = 3.0):
    q, _ = torch.linalg.qr(torch.randn(n_blocks, d, d, generator=g, dtype=F64))
    lam = -(low + (high - low) * torch.rand(n_blocks, d, generator=g, dtype=F64))
    return q @ torch.diag_embed(lam) @ q.transpose(-1, -2)


@SETTINGS
@given(layout=layouts, seed=st.integers(0, 2**31 - 1), project=st.booleans())
def test_fit_recovers_any_quadratic(layout, seed, project):
    dc, dt, rho, stationary = layout
    g = torch.Generator().manual_seed(seed)
    truth = QuadraticRewardModel(dc, dt, rho, stationary)
    with torch.no_grad():
        truth.linear.weight.copy_(torch.randn(truth.linear.weight.shape, generator=g, dtype=F64))
        truth.linear.bias.fill_(float(torch.randn(1, generator=g)))
        if project:  # a concave quadratic in theta: the projection must leave it alone
            coef = torch.cat([truth.linear.bias.detach(), truth.linear.weight.detach()[0]])
            tt = torch.cat([torch.zeros(1, dtype=torch.bool), truth._tt_mask.repeat(truth.n_blocks)])
            coef[tt] = truth._vech_coefficients(_negative_definite(g, truth.n_blocks, dt))
            truth._set(coef)
    n = 3 * truth.n_features + 5
    theta = torch.randn(n, rho, dt, generator=g, dtype=F64)
    context = torch.randn(n, rho, dc, generator=g, dtype=F64)
    model = QuadraticRewardModel(dc, dt, rho, stationary, ridge=0.0)
    r2 = model.fit(theta, context, truth(theta, context).detach(), max_eigenvalue=-1e-8 if project else None)
    assert float(r2) > 1 - 1e-9
    fresh_t = torch.randn(50, rho, dt, generator=g, dtype=F64)
    fresh_c = torch.randn(50, rho, dc, generator=g, dtype=F64)
    want, got = truth(fresh_t, fresh_c).detach(), model(fresh_t, fresh_c).detach()
    assert torch.allclose(got, want, atol=1e-7 * (1 + want.abs().max()))
    for a, b in zip(model.matrices(), truth.matrices(), strict=True):
        assert torch.allclose(a, b, atol=1e-7 * (1 + float(b.abs().max()) if b.numel() else 1.0))


@SETTINGS
@given(
    n_blocks=st.integers(1, 3),
    d=st.integers(1, 4),
    dz=st.integers(0, 3),
    epsilon=st.floats(0.01, 2.0),
    entropy_drop=st.floats(0.0, 3.0),
    seed=st.integers(0, 2**31 - 1),
)
def test_dual_solution_meets_the_bounds(n_blocks, d, dz, epsilon, entropy_drop, seed):
    g = torch.Generator().manual_seed(seed)
    Ruu = _negative_definite(g, n_blocks, d, 0.05, 20.0)
    Ruz = torch.randn(n_blocks, d, dz, generator=g, dtype=F64)
    ru = 3.0 * torch.randn(n_blocks, d, generator=g, dtype=F64)
    z = torch.randn(200, n_blocks, dz, generator=g, dtype=F64)
    z_mean, z_second = z.mean(0), torch.einsum("nbi,nbj->bij", z, z) / z.shape[0]
    h_old = 0.5 * n_blocks * d * (math.log(2 * math.pi) + 1)  # N(0, I) in whitened coordinates
    beta = h_old - entropy_drop
    dual = WhitenedDual(Ruu, Ruz, ru, z_mean, z_second, epsilon, beta)
    sol = dual.solve()
    assert sol.success, sol.message
    # The KL and entropy of the new policy, computed from scratch with torch's distributions.
    gain, bias, tril = dual.policy(sol.eta, sol.omega)
    mean = torch.einsum("bij,nbj->nbi", gain, z) + bias
    new = torch.distributions.MultivariateNormal(mean, scale_tril=tril.expand(z.shape[0], -1, -1, -1))
    old = torch.distributions.MultivariateNormal(torch.zeros(d, dtype=F64), torch.eye(d, dtype=F64))
    kl = float(torch.distributions.kl_divergence(new, old).sum(-1).mean())
    entropy = float(new.entropy()[0].sum())
    assert abs(kl - sol.kl) < 1e-8 * (1 + kl) and abs(entropy - sol.entropy) < 1e-8 * (1 + abs(entropy))
    assert kl <= epsilon * (1 + 1e-4)
    assert entropy >= beta - 1e-6
    if sol.eta > 1e-6:  # the KL bound is active
        assert abs(kl - epsilon) < 1e-3 * epsilon
    if sol.omega > 1e-6:  # the entropy bound is active
        assert abs(entropy - beta) < 1e-4


def _random_policy(g, dc, dt, rho, stationary):
    policy = ReplanningPolicy(dc, dt, rho, stationary)
    m = policy.module
    with torch.no_grad():
        m.gain.copy_(torch.randn(m.gain.shape, generator=g, dtype=F64))
        m.bias.copy_(torch.randn(m.bias.shape, generator=g, dtype=F64))
        tril = torch.randn(m.scale_tril.shape, generator=g, dtype=F64).tril(-1)
        diag = 0.2 + torch.rand(m.n_blocks, dt, generator=g, dtype=F64)
        m.scale_tril.copy_(tril + torch.diag_embed(diag))
    return policy


@SETTINGS
@given(layout=layouts, batch=st.lists(st.integers(1, 4), min_size=0, max_size=2), seed=st.integers(0, 2**31 - 1))
def test_log_prob_equals_torchs_multivariate_normal(layout, batch, seed):
    dc, dt, rho, stationary = layout
    g = torch.Generator().manual_seed(seed)
    policy = _random_policy(g, dc, dt, rho, stationary)
    m = policy.module
    context = torch.randn(*batch, dc, generator=g, dtype=F64)
    step = torch.randint(0, rho, tuple(batch), generator=g)
    action = torch.randn(*batch, dt, generator=g, dtype=F64)
    block = torch.zeros_like(step) if stationary else step
    mean = torch.einsum("...ij,...j->...i", m.gain[block], context) + m.bias[block]
    want = torch.distributions.MultivariateNormal(mean, scale_tril=m.scale_tril[block]).log_prob(action)
    assert torch.allclose(m.log_prob(action, context, step), want, atol=1e-10)


@SETTINGS
@given(layout=layouts, seed=st.integers(0, 2**31 - 1))
def test_stacked_layout_is_the_hand_built_block_diagonal_gaussian(layout, seed):
    dc, dt, rho, stationary = layout
    g = torch.Generator().manual_seed(seed)
    policy = _random_policy(g, dc, dt, rho, stationary)
    m = policy.module
    blocks = [0] * rho if stationary else list(range(rho))
    K = torch.zeros(rho * dt, rho * dc, dtype=F64)
    S = torch.zeros(rho * dt, rho * dt, dtype=F64)
    for k, j in enumerate(blocks):
        K[k * dt : (k + 1) * dt, k * dc : (k + 1) * dc] = m.gain[j]
        S[k * dt : (k + 1) * dt, k * dt : (k + 1) * dt] = m.scale_tril[j] @ m.scale_tril[j].T
    b = torch.cat([m.bias[j] for j in blocks])
    gain, bias, cov = m.stacked()
    assert torch.allclose(gain, K) and torch.allclose(bias, b) and torch.allclose(cov, S, atol=1e-12)
    # An episode's log-density is the sum over its planning steps.
    context = torch.randn(7, rho, dc, generator=g, dtype=F64)
    theta = torch.randn(7, rho, dt, generator=g, dtype=F64)
    joint = torch.distributions.MultivariateNormal(context.reshape(7, -1) @ K.T + b, covariance_matrix=S)
    steps = torch.arange(rho).expand(7, rho)
    assert torch.allclose(m.log_prob(theta, context, steps).sum(-1), joint.log_prob(theta.reshape(7, -1)), atol=1e-9)
    # MORE's entropy: of the stacked policy, or of the one shared block.
    one = torch.distributions.MultivariateNormal(torch.zeros(dt, dtype=F64), scale_tril=m.scale_tril[0])
    want = float(one.entropy()) if stationary else float(joint.entropy()[0])
    assert abs(float(m.entropy()) - want) < 1e-9
