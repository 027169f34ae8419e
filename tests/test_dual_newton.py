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
