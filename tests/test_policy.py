import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, set_exploration_type

from replan_torch import ReplanningPolicy


def _randomise(policy):
    g = policy.module
    g.gain.copy_(torch.randn_like(g.gain))
    g.bias.copy_(torch.randn_like(g.bias))
    a = torch.randn_like(g.scale_tril)
    g.scale_tril.copy_(torch.linalg.cholesky(a @ a.transpose(-1, -2) + 0.5 * torch.eye(g.param_dim)))


@pytest.mark.parametrize("stationary", [False, True])
def test_log_prob_matches_torch(stationary):
    policy = ReplanningPolicy(context_dim=3, param_dim=5, n_plans=4, stationary=stationary)
    _randomise(policy)
    n = 64
    td = TensorDict(
        context=torch.randn(n, 4, 3, dtype=torch.float64), plan_step=torch.arange(4).expand(n, 4), batch_size=[n, 4]
    )
    td = policy(td)
    assert td["action"].shape == (n, 4, 5) and td["action_log_prob"].shape == (n, 4)
    for k in range(4):
        gain, bias, cov = policy.block(k)
        ref = torch.distributions.MultivariateNormal(td["context"][:, k] @ gain.T + bias, covariance_matrix=cov)
        torch.testing.assert_close(
            td["action_log_prob"][:, k], ref.log_prob(td["action"][:, k]), rtol=1e-10, atol=1e-10
        )


def test_stationary_shares_one_block():
    stat = ReplanningPolicy(context_dim=3, param_dim=12, n_plans=9, stationary=True)
    single = ReplanningPolicy(context_dim=3, param_dim=12, n_plans=1)
    count = lambda p: sum(b.numel() for b in p.module.buffers())  # noqa: E731
    assert count(stat) == count(single)
    _randomise(stat)
    c = torch.randn(10, 3)
    means = [stat.mean(c, torch.full((10,), k)) for k in range(9)]
    assert all(torch.equal(means[0], m) for m in means[1:])


def test_non_stationary_blocks_differ_and_stack_block_diagonally():
    policy = ReplanningPolicy(context_dim=2, param_dim=3, n_plans=3)
    _randomise(policy)
    gain, bias, cov = policy.stacked()
    assert gain.shape == (9, 6) and bias.shape == (9,) and cov.shape == (9, 9)
    mask = torch.block_diag(*[torch.ones(3, 2)] * 3).bool()
    assert torch.count_nonzero(gain[~mask]) == 0
    cmask = torch.block_diag(*[torch.ones(3, 3)] * 3).bool()
    assert torch.count_nonzero(cov[~cmask]) == 0
    for k in range(3):
        gk, bk, ck = policy.block(k)
        assert torch.equal(gain[3 * k : 3 * k + 3, 2 * k : 2 * k + 2], gk)
        torch.testing.assert_close(cov[3 * k : 3 * k + 3, 3 * k : 3 * k + 3], ck)
    # The stacked Gaussian's log-density is the sum of the sub-policies' log-densities.
    c = torch.randn(3, 2, dtype=torch.float64)
    td = policy(TensorDict(context=c[None], plan_step=torch.arange(3)[None], batch_size=[1, 3]))
    full = torch.distributions.MultivariateNormal(gain @ c.reshape(-1) + bias, covariance_matrix=cov)
    torch.testing.assert_close(td["action_log_prob"].sum(), full.log_prob(td["action"].reshape(-1)))


@pytest.mark.parametrize("shape", [(7,), (7, 4), (2, 3, 4)])
def test_batch_shapes(shape):
    policy = ReplanningPolicy(context_dim=3, param_dim=12, n_plans=4, init_mean=torch.ones(12), init_std=0.5)
    plan_step = torch.randint(0, 4, shape + (1,))
    td = policy(TensorDict(context=torch.rand(*shape, 3), plan_step=plan_step, batch_size=list(shape)))
    assert td["action"].shape == shape + (12,) and td["action"].dtype == torch.float32
    assert td["action_log_prob"].shape == shape


def test_deterministic_exploration_gives_the_mean():
    policy = ReplanningPolicy(context_dim=3, param_dim=4, n_plans=2)
    _randomise(policy)
    c, k = torch.randn(5, 3, dtype=torch.float64), torch.ones(5, dtype=torch.long)
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        td = policy(TensorDict(context=c, plan_step=k, batch_size=[5]))
    torch.testing.assert_close(td["action"], policy.mean(c, k))
    td = policy(TensorDict(context=c, plan_step=k, batch_size=[5]))
    assert (td["action"] - policy.mean(c, k)).abs().min() > 0


def test_initialisation_replace_and_add():
    theta0 = torch.arange(12.0)
    rep = ReplanningPolicy(3, 12, 4, init_mean=theta0, init_std=0.3)
    add = ReplanningPolicy(3, 12, 4, init_mean=theta0, init_std=0.3, replan_mode="add")
    assert torch.equal(rep.bias, theta0.double().expand(4, 12))
    assert torch.equal(add.bias[0], theta0.double()) and torch.count_nonzero(add.bias[1:]) == 0
    for p in (rep, add):
        assert torch.count_nonzero(p.gain) == 0
        torch.testing.assert_close(p.covariance, 0.09 * torch.eye(12, dtype=torch.float64).expand(4, 12, 12))
    with pytest.raises(ValueError, match="replan_mode='add' needs stationary=False"):
        ReplanningPolicy(3, 12, 4, stationary=True, replan_mode="add")


def test_no_context():
    policy = ReplanningPolicy(context_dim=0, param_dim=3, n_plans=1, init_mean=torch.ones(3), init_std=0.1)
    td = policy(TensorDict(context=torch.zeros(100, 0), plan_step=torch.zeros(100, dtype=torch.long), batch_size=[100]))
    assert (td["action"].mean(0) - 1).abs().max() < 0.05


def test_bad_input_is_named():
    policy = ReplanningPolicy(context_dim=3, param_dim=12, n_plans=4)
    k = torch.zeros(5, dtype=torch.long)
    with pytest.raises(ValueError, match="context must have last dim context_dim=3"):
        policy(TensorDict(context=torch.zeros(5, 2), plan_step=k, batch_size=[5]))
    with pytest.raises(ValueError, match=r"plan_step must lie in \[0, n_plans=4\)"):
        policy(TensorDict(context=torch.zeros(5, 3), plan_step=k + 4, batch_size=[5]))
    with pytest.raises(ValueError, match="plan_step must have shape"):
        policy.mean(torch.zeros(5, 3), torch.zeros(4, dtype=torch.long))
    with pytest.raises(ValueError, match="plan_step must be an integer"):
        policy.mean(torch.zeros(5, 3), torch.zeros(5))
    with pytest.raises(ValueError, match="action must have shape"):
        policy.log_prob(torch.zeros(5, 11), torch.zeros(5, 3), k)
    with pytest.raises(ValueError, match="init_mean must have shape"):
        ReplanningPolicy(3, 12, 4, init_mean=torch.zeros(11))
