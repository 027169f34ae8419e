"""Newton's method on the MORE dual reaches the L-BFGS-B optimum (replan_torch.dual_newton)."""

import math

import numpy as np
import pytest
import torch

from replan_torch.dual import WhitenedDual

F64 = torch.float64


def _dual(seed):
    g = torch.Generator().manual_seed(seed)
    nb, d, dz = (int(torch.randint(lo, hi, (1,), generator=g)) for lo, hi in ((1, 4), (1, 13), (0, 4)))
    a = torch.randn(nb, d, d, generator=g, dtype=F64)
    scale = 10 ** float(torch.empty(1, dtype=F64).uniform_(-3, 3, generator=g))
    Ruu = -scale * (a @ a.transpose(-1, -2)) - 0.05 * torch.eye(d, dtype=F64)
    z = torch.randn(200, nb, dz, generator=g, dtype=F64)
    eps = float(torch.empty(1, dtype=F64).uniform_(0.01, 2, generator=g))
    beta = 0.5 * nb * d * (math.log(2 * math.pi) + 1) - float(torch.empty(1, dtype=F64).uniform_(0, 3, generator=g))
    ru = 3 * scale**0.5 * torch.randn(nb, d, generator=g, dtype=F64)
    Ruz = torch.randn(nb, d, dz, generator=g, dtype=F64)
    return WhitenedDual(Ruu, Ruz, ru, z.mean(0), torch.einsum("nbi,nbj->bij", z, z) / 200, eps, beta)


def test_newton_reaches_the_lbfgsb_optimum():
    duals = [_dual(seed) for seed in range(150)]
    by_size = {}
    for dual in duals:
        by_size.setdefault(dual.n, []).append(dual)
    # Each size at once, as for a batch of trials: one vectorised Newton solve.
    pairs = [
        pair
        for group in by_size.values()
        for pair in zip(group, WhitenedDual.solve_many(group, [(1.0, 0.0)] * len(group)), strict=True)
    ]
    assert max(len(g) for g in by_size.values()) > 5
    for dual, newton in pairs:
        ref = dual.solve(method="lbfgsb")
        assert newton.success and ref.success
        value_n, value_r = dual(np.array([newton.eta, newton.omega]))[0], dual(np.array([ref.eta, ref.omega]))[0]
        assert value_n <= value_r + 1e-12 * abs(value_r)  # at least as good an optimum, to rounding
        assert value_n == pytest.approx(value_r, rel=1e-12, abs=1e-12)
        assert newton.eta == pytest.approx(ref.eta, rel=1e-6)
        assert newton.omega == pytest.approx(ref.omega, rel=1e-5, abs=1e-6 * ref.eta)
        # L-BFGS-B stops at ~1e-8 relative in (eta, omega): KL and entropy agree to that order.
        assert newton.kl == pytest.approx(ref.kl, rel=1e-6, abs=1e-10)
        assert newton.entropy == pytest.approx(ref.entropy, rel=1e-7, abs=1e-7)


def test_solve_checks_its_method_and_sizes():
    with pytest.raises(ValueError, match="method"):
        _dual(0).solve(method="bfgs")
    a, b = _dual(0), _dual(1)
    if a.n != b.n:
        with pytest.raises(ValueError, match="same size"):
            WhitenedDual.solve_many([a, b], [(1.0, 0.0)] * 2)


@pytest.mark.parametrize("method", ["newton", "lbfgsb"])
def test_a_huge_whitened_curvature_is_still_solved(method):
    """A collapsed search distribution can leave one whitened curvature of ~1e11 (seen in table
    tennis with the full option set): the update is feasible only for eta beyond 1e12, where a
    fixed bound on the multipliers refused it; the bound scales with the curvature."""
    lam = -np.array([7e11, *np.linspace(13.0, 400.0, 20)])
    ruu = torch.diag(torch.as_tensor(lam, dtype=F64)).unsqueeze(0)
    n = lam.size
    beta = 0.5 * n * (math.log(2 * math.pi) + 1) - 1.7  # the old policy's entropy is 29.80
    dual = WhitenedDual(ruu, torch.zeros(1, n, 1, dtype=F64), torch.zeros(1, n, dtype=F64),
                        torch.zeros(1, 1, dtype=F64), torch.ones(1, 1, 1, dtype=F64), 0.1, beta)  # fmt: skip
    assert dual.kl(1e12, 0.0) > 0.1  # the old bound: no feasible multiplier below it
    sol = dual.solve((1.0, 0.0), method=method)
    assert sol.success, sol.message
    assert sol.eta > 1e12 and sol.kl <= 0.1 * (1 + 1e-4) and sol.entropy >= beta - 1e-6
