"""The incremental fit of MORE.step equals the full refit (replan_torch.incremental_fit)."""

import copy

import pytest
import torch
from tensordict import TensorDict

from replan_torch import MORE, QuadraticRewardModel, ReplanningPolicy
from replan_torch.incremental_fit import feature_transform


def _batch(policy, n, gen):
    rho, dc = policy.n_plans, policy.context_dim
    td = TensorDict(
        context=torch.rand(n, rho, dc, generator=gen), plan_step=torch.arange(rho).expand(n, rho), batch_size=[n, rho]
    )
    td = policy(td)
    target = 0.3 * td["context"].sum(-1, keepdim=True) + 0.1 * torch.arange(td["action"].shape[-1])
    # Not a quadratic in theta (a quartic term): the fit has residuals and R^2 < 1.
    err = (td["action"] - target).pow(2).sum(-1)
    td["next", "reward"] = -(err + 0.05 * err.pow(2)).unsqueeze(-1)
    return td


@pytest.mark.parametrize(
    "rho, stationary, buffer, transform",
    [(3, False, 120, "standardise"), (2, True, 90, "rank"), (4, False, 200, "robust")],
)
def test_incremental_fit_equals_the_full_refit_at_every_update(rho, stationary, buffer, transform):
    torch.manual_seed(0)
    dt, dc = 4, 2
    gen = torch.Generator().manual_seed(1)
    policy = ReplanningPolicy(dc, dt, rho, stationary, init_mean=torch.zeros(dt), init_std=0.5)
    policy.generator = torch.Generator().manual_seed(2)
    more = MORE(
        policy,
        epsilon=0.5,
        gamma=0.99,
        buffer_size=buffer,
        refit_every=4,
        return_transform=transform,
        fit="incremental",
    )
    assert more._incremental is not None
    worst = 0.0
    for _ in range(25):  # several re-anchorings and FIFO wrap-arounds (30 new episodes per update)
        batch = _batch(policy, 30, gen)
        full = copy.deepcopy(more)
        full._incremental = None  # the same MORE, refitting from scratch
        info_full = full.step(batch.clone())
        info = more.step(batch)
        a, b = more.model.coefficients(), full.model.coefficients()
        worst = max(worst, float((a - b).abs().max() / b.abs().max()))
        assert float(info["r2"]) == pytest.approx(float(info_full["r2"]), abs=1e-9)
        for k in ("gain", "bias", "scale_tril"):
            torch.testing.assert_close(getattr(policy.module, k), getattr(full.policy.module, k), rtol=1e-6, atol=1e-7)
    assert worst < 1e-6  # measured: <= 1e-8 (n < p early on), ~1e-13 later


def test_options_without_an_incremental_route_use_the_full_refit():
    policy = ReplanningPolicy(1, 2, 2, init_mean=torch.zeros(2))
    assert MORE(policy, model_structure="auto", fit="incremental")._incremental is None
    assert MORE(policy, model_prior=0.1, fit="incremental")._incremental is None
    assert MORE(policy, fit="full")._incremental is None
    # "auto": incremental for large models only (its bookkeeping costs more than a small refit).
    assert MORE(policy)._incremental is None
    big = ReplanningPolicy(3, 12, 4, init_mean=torch.zeros(12))
    assert MORE(big)._incremental is not None
    with pytest.raises(ValueError, match="fit must be one of"):
        MORE(policy, fit="fast")
    with pytest.raises(ValueError, match="refit_every"):
        MORE(policy, refit_every=0)


def test_quadratic_features_of_an_affine_map_are_a_linear_map_of_the_features():
    g = torch.Generator().manual_seed(3)
    model = QuadraticRewardModel(2, 3, 2)
    d = 5
    A = torch.randn(2, d, d, generator=g, dtype=torch.float64)
    a = torch.randn(2, d, generator=g, dtype=torch.float64)
    x = torch.randn(7, 2, d, generator=g, dtype=torch.float64)
    B, c = feature_transform(A, a, model._rows, model._cols)
    mapped = torch.einsum("bij,nbj->nbi", A, x) + a
    phi = model.step_features(x[..., :3], x[..., 3:])
    torch.testing.assert_close(
        model.step_features(mapped[..., :3], mapped[..., 3:]), c + torch.einsum("bij,nbj->nbi", B, phi)
    )
