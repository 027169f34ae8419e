import pytest
import torch

from replan_torch import QuadraticRewardModel
from replan_torch.reward_model import project_negative_definite


def _sym(n, nb):
    a = torch.randn(nb, n, n, dtype=torch.float64)
    return a + a.transpose(-1, -2)


@pytest.mark.parametrize("stationary", [False, True])
def test_recovers_a_noise_free_quadratic(stationary):
    dt, dc, rho, n = 4, 2, 3, 600
    nb = 1 if stationary else rho
    true = dict(
        Rtt=_sym(dt, nb),
        Rtc=torch.randn(nb, dt, dc, dtype=torch.float64),
        Rcc=_sym(dc, nb),
        rt=torch.randn(nb, dt, dtype=torch.float64),
        rc=torch.randn(nb, dc, dtype=torch.float64),
    )
    theta = torch.randn(n, rho, dt, dtype=torch.float64)
    c = torch.randn(n, rho, dc, dtype=torch.float64)
    idx = torch.zeros(rho, dtype=torch.long) if stationary else torch.arange(rho)
    r = (
        torch.einsum("nki,kij,nkj->n", theta, true["Rtt"][idx], theta)
        + torch.einsum("nki,kij,nkj->n", theta, true["Rtc"][idx], c)
        + torch.einsum("nki,kij,nkj->n", c, true["Rcc"][idx], c)
        + torch.einsum("nki,ki->n", theta, true["rt"][idx])
        + torch.einsum("nki,ki->n", c, true["rc"][idx])
        + 1.5
    )
    model = QuadraticRewardModel(dc, dt, rho, stationary=stationary, ridge=0.0)
    per_block = dt + dc + (dt + dc) * (dt + dc + 1) // 2
    assert model.n_features == 1 + nb * per_block
    r2 = model.fit(theta, c, r)
    assert r2 > 1 - 1e-12
    got = model.matrices()
    for name, value in true.items():
        torch.testing.assert_close(getattr(got, name), value, rtol=1e-8, atol=1e-8, msg=name)
    torch.testing.assert_close(got.r0, torch.tensor(1.5, dtype=torch.float64), rtol=1e-8, atol=1e-8)
    torch.testing.assert_close(model(theta, c), r, rtol=1e-8, atol=1e-8)


def test_projection_to_negative_definite_then_refit():
    dt, dc, n = 3, 1, 400
    theta = torch.randn(n, 2, dt, dtype=torch.float64)
    c = torch.randn(n, 2, dc, dtype=torch.float64)
    # One direction of positive curvature that the projection must remove.
    r = -(theta[..., 0] ** 2).sum(1) + 0.5 * (theta[..., 1] ** 2).sum(1) + 2 * theta[..., 2].sum(1) + c[..., 0].sum(1)
    model = QuadraticRewardModel(dc, dt, 2, ridge=0.0)
    model.fit(theta, c, r, max_eigenvalue=-1e-3)
    m = model.matrices()
    lam = torch.linalg.eigvalsh(m.Rtt)
    assert lam.max() <= -1e-3 + 1e-12
    expected = torch.diag(torch.tensor([-1.0, -1e-3, -1e-3 + 0.0], dtype=torch.float64))
    expected[2, 2] = -1e-3
    torch.testing.assert_close(m.Rtt, expected.expand(2, 3, 3), atol=1e-8, rtol=0)
    # The rest is the least-squares fit given the projected quadratic: here still exact
    # for the linear terms, which are orthogonal to the removed curvature.
    torch.testing.assert_close(m.rt, torch.tensor([[0.0, 0.0, 2.0]] * 2, dtype=torch.float64), atol=0.1, rtol=0)
    torch.testing.assert_close(m.rc, torch.ones(2, 1, dtype=torch.float64), atol=0.1, rtol=0)
    # And it is no worse than any other fit with that quadratic: compare with lstsq.
    fixed = torch.einsum("nki,kij,nkj->n", theta, m.Rtt, theta)
    resid_model = (r - model(theta, c)).pow(2).sum()
    model_free = QuadraticRewardModel(dc, dt, 2, ridge=0.0)
    phi = torch.cat([torch.ones(n, 1, dtype=torch.float64), model_free.features(theta, c)], 1)
    keep = torch.cat([torch.ones(1, dtype=torch.bool), ~model_free._tt_mask.repeat(2)])
    sol = torch.linalg.lstsq(phi[:, keep], (r - fixed)[:, None]).solution
    resid_lstsq = (r - fixed - (phi[:, keep] @ sol).squeeze(-1)).pow(2).sum()
    assert resid_model <= resid_lstsq * (1 + 1e-8) + 1e-10


def test_projection_stays_negative_definite_across_a_wide_curvature_range():
    # Curvatures spanning 1e10 with directions of positive curvature: the matrix rebuilt from
    # eigenvalues clamped at an absolute -1e-8 alone came out indefinite in 47 of 50 seeds.
    dt, n = 6, 300
    for seed in range(10):
        gen = torch.Generator().manual_seed(seed)
        theta = torch.randn(n, 1, dt, dtype=torch.float64, generator=gen)
        Q = torch.linalg.qr(torch.randn(dt, dt, dtype=torch.float64, generator=gen))[0]
        R = Q @ torch.diag(torch.tensor([-1e10, -1e6, 1.0, 5.0, -1.0, 2.0], dtype=torch.float64)) @ Q.T
        r = torch.einsum("ni,ij,nj->n", theta[:, 0], R, theta[:, 0])
        model = QuadraticRewardModel(0, dt, 1, ridge=0.0)
        model.fit(theta, torch.zeros(n, 1, 0, dtype=torch.float64), r, max_eigenvalue=-1e-8)
        lam = torch.linalg.eigvalsh(model.matrices().Rtt)
        assert bool((lam < 0).all()), (seed, lam)
        assert float(lam.min()) == pytest.approx(-1e10, rel=1e-6)  # the strong curvature is kept
    # The projection both fits use (the incremental fit's too), on the matrix itself.
    R = torch.diag(torch.tensor([-1e12, 3.0, -1e-12], dtype=torch.float64)).expand(2, 3, 3)
    Q = torch.linalg.qr(torch.randn(3, 3, dtype=torch.float64, generator=gen))[0]
    lam = torch.linalg.eigvalsh(project_negative_definite(Q @ R @ Q.T, -1e-8))
    assert bool((lam < 0).all()), lam
    torch.testing.assert_close(lam[:, -1], torch.full((2,), -100.0, dtype=torch.float64), rtol=1e-3, atol=0)


def test_shape_errors():
    model = QuadraticRewardModel(3, 12, 4)
    with pytest.raises(ValueError, match=r"theta and context must have shapes \[\*N, 4, 12\]"):
        model.features(torch.zeros(10, 4, 11), torch.zeros(10, 4, 3))
    with pytest.raises(ValueError, match="returns must have shape"):
        model.fit(torch.zeros(10, 4, 12), torch.zeros(10, 4, 3), torch.zeros(9))
