import warnings

import pytest

gym = pytest.importorskip("gymnasium")

import numpy as np  # noqa: E402
import torch  # noqa: E402
from gymnasium.utils.env_checker import check_env  # noqa: E402

import envs.gymnasium_envs  # noqa: E402, F401  (registers the ids)
from envs.hole_reaching import HoleReachingEnv  # noqa: E402


def _check(env):
    with warnings.catch_warnings():
        # The DMP parameters and contexts are unbounded by nature; gymnasium warns about that.
        warnings.filterwarnings("ignore", message=".*(infinity|symmetric and normalized).*")
        check_env(env.unwrapped, skip_render_check=True)


def _episode(env, seed, action):
    obs, _ = env.reset(seed=seed)
    contexts, rewards, terminated = [obs["context"]], [], False
    while not terminated:
        obs, reward, terminated, truncated, info = env.step(action)
        contexts.append(obs["context"])
        rewards.append(reward)
        assert not truncated
    return np.stack(contexts), np.array(rewards), info


@pytest.mark.parametrize("variant", ["static", "perturbed", "partial"])
def test_hole_reaching_passes_gymnasiums_checker_and_seeds(variant):
    env = gym.make("replan_torch/HoleReaching-v0", n_plans=4, variant=variant)
    _check(env)
    theta = env.unwrapped.initial_params
    a, b, c = _episode(env, 5, theta), _episode(env, 5, theta), _episode(env, 6, theta)
    assert len(a[1]) == 4  # one gymnasium step per planning segment, terminated after the last
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[1], b[1])
    assert not np.array_equal(a[0], c[0])


def test_vector_env_is_the_torchrl_batch_and_resets_on_the_next_step():
    vec = gym.make_vec("replan_torch/HoleReaching-v0", num_envs=6, vectorization_mode="vector_entry_point", n_plans=3)
    obs, _ = vec.reset(seed=9)
    theta = np.tile(vec.initial_params, (6, 1))
    total = np.zeros(6)
    for k in range(3):
        assert (obs["plan_step"] == k).all()
        obs, reward, terminated, truncated, _ = vec.step(theta)
        total += reward
        assert terminated.all() == (k == 2) and not truncated.any()
    # The same episodes as the TorchRL env with the same seed.
    env = HoleReachingEnv(n_envs=6, n_plans=3, seed=9)
    td = env.reset()
    ref = 0
    for _ in range(3):
        td = env.step(td.set("action", torch.from_numpy(theta.copy())))
        ref = ref + td["next", "reward"].squeeze(-1)
        td = td["next"]
    np.testing.assert_allclose(total, ref.numpy(), rtol=1e-6)
    # Gymnasium's NEXT_STEP autoreset: the step after the end starts new episodes.
    obs, reward, terminated, _, _ = vec.step(theta)
    assert (obs["plan_step"] == 0).all() and (reward == 0).all() and not terminated.any()
    with pytest.raises(ValueError, match=r"actions must have shape \(6, 12\)"):
        vec.step(theta[:, :5])


@pytest.mark.slow
@pytest.mark.parametrize("name,outcome", [("TableTennis", "hit"), ("BallCatching", "caught")])
def test_mujoco_tasks_pass_gymnasiums_checker(name, outcome):
    pytest.importorskip("mujoco")
    env = gym.make(f"replan_torch/{name}-v0", n_plans=2)
    _check(env)
    theta = env.unwrapped.initial_params
    a, b = _episode(env, 3, theta), _episode(env, 3, theta)
    np.testing.assert_array_equal(a[1], b[1])
    assert len(a[1]) == 2 and outcome in a[2]


def test_raw_observations_for_encoders_are_in_the_observation():
    # Hole reaching: the measured hole always, the depth scan when asked for; both the TorchRL env's.
    env = gym.make("replan_torch/HoleReaching-v0", n_plans=3, variant="perturbed", scan=16)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        check_env(env.unwrapped, skip_render_check=True)
    obs, _ = env.reset(seed=4)
    assert obs["scan"].shape == (16,) and env.observation_space.contains(obs)
    td = HoleReachingEnv(n_envs=1, n_plans=3, variant="perturbed", seed=4, scan=16).reset()
    assert np.array_equal(obs["scan"], td["scan"][0].numpy()) and np.array_equal(
        obs["hole_measured"], td["hole_measured"][0].numpy()
    )
    obs, _, _, _, info = env.step(env.unwrapped.initial_params)
    assert "scan" not in info and "hole_measured" not in info  # observations, not outcomes
    # The ball tasks' camera window, its mask a MultiBinary.
    tt = gym.make("replan_torch/TableTennis-v0", n_plans=2, measurement_window=8, nthread=1)
    obs, _ = tt.reset(seed=0)
    assert obs["measurements"].shape == (8, 3) and obs["measurement_mask"].dtype == np.int8
    assert tt.observation_space.contains(obs) and int(obs["measurement_mask"].sum()) == 8
