"""Bad input to the library's constructors and fit gets a clear error naming the argument."""

import pytest
import torch

from envs.hole_reaching import HoleReachingEnv
from replan_torch import QuadraticRewardModel, ReplanningPolicy


@pytest.mark.parametrize("n_envs", [0, -3, 2.5, True, "4", None])
def test_envs_want_a_positive_integer_batch(n_envs):
    with pytest.raises(ValueError, match=f"n_envs must be a positive integer, got {n_envs!r}"):
        HoleReachingEnv(n_envs=n_envs)


@pytest.mark.parametrize("task", ["table_tennis", "ball_catching"])
def test_mujoco_envs_want_a_positive_integer_batch(task):
    from trainers.build import make_env
    from trainers.configs import TrialConfig

    cfg = TrialConfig(task=task, variant=task, n_plans=1)
    for n_envs in (0, 2.5):
        with pytest.raises(ValueError, match=f"n_envs must be a positive integer, got {n_envs!r}"):
            make_env(cfg, n_envs, seed=0)


@pytest.mark.parametrize("std", [0.0, -0.1, float("nan"), float("inf"), True])
def test_policy_wants_a_finite_positive_std(std):
    with pytest.raises(ValueError, match="init_std must be a finite number > 0"):
        ReplanningPolicy(1, 2, init_std=std)
    policy = ReplanningPolicy(1, 2)
    with pytest.raises(ValueError, match="std must be a finite number > 0"):
        policy.reset_covariance(std)


def test_policy_wants_a_finite_mean():
    for bad in (float("nan"), float("inf")):
        with pytest.raises(ValueError, match="init_mean has non-finite values"):
            ReplanningPolicy(1, 2, init_mean=torch.tensor([0.0, bad]))


def test_fit_wants_two_finite_samples():
    model = QuadraticRewardModel(1, 2, n_plans=2)
    for n in (0, 1):
        with pytest.raises(ValueError, match=f"fit needs at least 2 samples, got {n}"):
            model.fit(torch.zeros(n, 2, 2), torch.zeros(n, 2, 1), torch.zeros(n))
    theta, context, returns = torch.randn(30, 2, 2), torch.randn(30, 2, 1), torch.randn(30)
    model.fit(theta, context, returns)
    before = model.linear.weight.clone()
    for name, value in (("theta", theta), ("context", context), ("returns", returns)):
        bad = value.clone()
        bad.view(-1)[7] = float("nan")
        args = {"theta": theta, "context": context, "returns": returns, name: bad}
        with pytest.raises(ValueError, match=f"{name} has non-finite values"):
            model.fit(**args)
    assert torch.equal(model.linear.weight, before)  # the refused fits changed nothing
