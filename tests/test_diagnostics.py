import re

import pytest
import torch
from tensordict import TensorDict

from replan_torch import MORE, QuadraticRewardModel, ReplanningPolicy, describe


def _step(**options):
    policy = ReplanningPolicy(context_dim=1, param_dim=2, n_plans=2, init_mean=torch.ones(2), init_std=0.5)
    more = MORE(policy, QuadraticRewardModel(1, 2, 2, stationary=False), buffer_size=100, **options)
    gen = torch.Generator().manual_seed(0)
    batch = TensorDict(
        context=torch.randn(40, 2, 1, generator=gen, dtype=torch.float64),
        plan_step=torch.arange(2).expand(40, 2),
        batch_size=[40, 2],
    )
    batch = policy(batch)
    batch["next", "reward"] = -(batch["action"] ** 2).sum(-1, keepdim=True)
    return more.step(batch), more


def test_a_step_reads_as_one_line_with_its_bounds():
    info, more = _step(epsilon=0.5)
    line = describe(info, more)
    pattern = (
        r"return -\d+\.\d\d \| kl 0\.\d{3} \(bound 0\.5\) \| entropy -?\d+\.\d\d \(bound -?\d+\.\d\d\)"
        r" \| eta \S+ omega \S+ \| model r2 \d\.\d\d"
    )
    assert re.fullmatch(pattern, line), line
    assert f"kl {float(info['kl']):.3f}" in line and f"bound {float(info['beta']):.2f}" in line
    assert describe(info) == line.replace(" (bound 0.5)", "")  # the KL's bound is MORE's, not info's


def test_split_bounds_and_cas_say_what_bounds_what():
    info, more = _step(epsilon_mean=0.1, epsilon_cov=0.2)
    assert re.search(r"kl \S+ \(mean \S+, bound 0\.1; covariance \S+, bound 0\.2\)", describe(info, more))
    info, more = _step(entropy_control="cas")
    assert "entropy" in describe(info, more) and "no bound: set by the step-size path" in describe(info, more)


@pytest.mark.parametrize("solved", [True, False])
def test_a_kept_policy_says_why(solved):
    info = TensorDict(
        mean_return=torch.tensor(-3.0), solved=torch.tensor(solved), message="dual not solved (x); kept the old policy"
    )
    line = describe(info)
    assert line.startswith("return -3.00")
    assert line.endswith(" | not updated: dual not solved (x); kept the old policy") != solved
