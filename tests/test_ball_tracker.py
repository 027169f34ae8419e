"""The ball tasks' context from camera frames on a robot: the envs' contexts from their own
measurements, through a saved policy's filter settings."""

import pytest
import torch
from torchrl.envs.utils import ExplorationType, set_exploration_type

from replan_torch import BallTracker, ReplanningPolicy, load_policy, save_policy
from replan_torch.ball_filter import BallModel


def _recorded(task: str, n_plans: int, **options):
    """Two episodes of a ball task with a random policy: the env, its contexts per planning
    step, every batch of camera frames it measured (the reset's first) and the saved policy."""
    pytest.importorskip("mujoco")
    from trainers.build import make_env
    from trainers.configs import TrialConfig
    from trainers.policy_file import saved_policy_of

    cfg = TrialConfig(task=task, variant=task, n_plans=n_plans, n_eval=2, **options)
    env = make_env(cfg, 2, 5)
    frames, measure = [], env._measure
    env._measure = lambda p: frames.append(measure(p)) or frames[-1]
    policy = ReplanningPolicy(env.context_dim, env.param_dim, n_plans, False, env.config.initial_params(), 0.05)
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        td = env.rollout(n_plans, policy, break_when_any_done=False)
    saved = saved_policy_of(cfg, policy, env=env)
    return env, td["context"], frames, saved


def _track(tracker, env, frames, episodes):
    """The tracker's contexts at each planning step from the env's frames of ``episodes``."""
    first = frames[0][episodes, env.detection_frames :]
    k = env.start_frame[episodes] - env.detection_frames  # frames filtered before the movement
    tracker.detect(first[..., 0, :])
    for f in range(1, int(k.max()) + 1):
        tracker.measure(first[..., f, :])
    contexts = [tracker.context()]
    for z in frames[1:]:
        for f in range(z.shape[1]):
            tracker.measure(z[episodes, f])
        contexts.append(tracker.context())
    return torch.stack(contexts, -2)


def test_table_tennis_contexts_from_its_frames_bit_for_bit(tmp_path):
    env, contexts, frames, saved = _recorded("table_tennis", 3)
    assert saved.ball_filter["context"] == "state+trace"
    saved = load_policy(save_policy(tmp_path / "policy.pt", saved))  # the settings survive the file
    assert bool((env.start_frame == env.start_frame[0]).all())  # one start: the env's batch replayed
    std = torch.full((2,), env.filter_meas_std, dtype=torch.float64)  # the env's per-ball tensor: its arithmetic
    tracker = BallTracker.from_settings(saved.ball_filter, meas_std=std)
    got = _track(tracker, env, frames, torch.arange(2))
    env.close()
    assert torch.equal(got, contexts)


@pytest.mark.parametrize("domain", ["pretrain", "deploy-lag"])
def test_ball_catching_contexts_from_its_frames_one_ball_at_a_time(domain):
    """Each episode alone (its own start, by the trigger): the env's contexts to float64
    rounding, with the camera's lag where the domain has one."""
    env, contexts, frames, saved = _recorded("ball_catching", 4, domain=domain)
    assert saved.ball_filter["context"] == "position"
    assert saved.ball_filter["lag"] == (1 if domain == "deploy-lag" else 0)
    true_std = env.meas_std.clone()
    for i in range(2):
        std = true_std[i] if saved.ball_filter["meas_std"] is None else None  # the env knew the true noise
        tracker = BallTracker.from_settings(saved.ball_filter, meas_std=std)
        got = _track(tracker, env, frames, torch.tensor(i))
        torch.testing.assert_close(got, contexts[i], rtol=0, atol=1e-6)
    env.close()


def test_a_lagged_context_is_the_estimate_that_many_frames_old():
    tracker = BallTracker(BallModel(), 0.01, 0.02, 0.5, 1.0, torch.zeros(3), 2.0, context="position", lag=2)
    tracker.detect(torch.tensor([0.0, 0.0, 1.0]))
    first = tracker.context().clone()
    means = []
    for f in range(1, 5):
        tracker.measure(torch.tensor([0.05 * f, 0.0, 1.0]))
        means.append(tracker.mean[:3].float())
        if f < 2:  # fewer frames than the lag: the first estimate
            assert torch.equal(tracker.context(), first)
    assert torch.equal(tracker.context(), means[-3])


def test_bad_settings_are_refused_by_name():
    args = (BallModel(), 0.01, 0.02, 0.5, 1.0, torch.zeros(3), 2.0)
    with pytest.raises(ValueError, match="context must be one of"):
        BallTracker(*args, context="velocity")
    with pytest.raises(ValueError, match="lag"):
        BallTracker(*args, context="state", lag=1)
    with pytest.raises(ValueError, match="prior_velocity"):
        BallTracker(*args[:5], torch.zeros(2), 2.0)
    tracker = BallTracker(*args)
    with pytest.raises(RuntimeError, match="detect"):
        tracker.measure(torch.zeros(3))
    with pytest.raises(ValueError, match=r"z must be a measured position \[\*, 3\]"):
        tracker.detect(torch.zeros(2))
    settings = {
        "model": {},
        "camera_dt": 0.01,
        "meas_std": None,
        "accel_std": 0.5,
        "bounce_std": 1.0,
        "prior_velocity": torch.zeros(3),
        "prior_std": 2.0,
        "context": "position",
        "lag": 0,
    }
    with pytest.raises(ValueError, match="pass meas_std"):
        BallTracker.from_settings(settings)


def test_one_ball_is_filtered_in_numpy_as_the_batched_filter_does():
    """A single ball takes the NumPy path: the batched torch filter's estimates to float64
    rounding, through a bounce on the table (the Jacobian's flip and the covariance's inflation)."""
    from replan_torch.ball_filter import ballistic_step

    model = BallModel()
    state = torch.tensor([-1.0, 0.1, 1.1, 4.0, 0.2, 0.5], dtype=torch.float64)
    frames, bounced = [], False
    for _ in range(80):
        frames.append(state[:3].clone())
        for _ in range(5):
            after = ballistic_step(state, 0.002, model)
            bounced |= bool(state[5] < 0 < after[5])
            state = after
    assert bounced
    noise = 0.005 * torch.randn(80, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    frames = torch.stack(frames) + noise
    args = (model, 0.01, 0.02, 0.5, 1.0, torch.zeros(3), 2.0)
    one, batch = BallTracker(*args, context="state+trace"), BallTracker(*args, context="state+trace")
    one.detect(frames[0])
    batch.detect(frames[:1])
    assert one._one is not None and batch._one is None
    for f in range(1, 80):
        one.measure(frames[f])
        batch.measure(frames[f : f + 1])
        torch.testing.assert_close(one.mean, batch.mean[0], rtol=0, atol=1e-12)
        torch.testing.assert_close(one.cov, batch.cov[0], rtol=1e-12, atol=1e-15)
    assert one.context().shape == (7,)
