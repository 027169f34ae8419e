"""The ball tasks' context from camera frames on a robot: the envs' contexts from their own
measurements, through a saved policy's filter settings."""

import pytest
import torch
from torchrl.envs.utils import ExplorationType, set_exploration_type

from replan_torch import BallTracker, ReplanningPolicy, load_policy, save_policy
from replan_torch.robots.ball_filter import BallModel


def _recorded(task: str, n_plans: int, config=None, n_envs: int = 2, **options):
    """Episodes of a ball task with a random policy: the env, its contexts per planning step,
    every batch of camera frames it measured and which of them the camera saw (the reset's
    first; the reset's as :meth:`BallTaskEnv._visible` drew them, before the detection) and the
    saved policy. ``config``: a table tennis configuration (the env then built here)."""
    pytest.importorskip("mujoco")
    from replan_torch.trainers.build import make_env
    from replan_torch.trainers.configs import TrialConfig
    from replan_torch.trainers.policy_file import saved_policy_of

    cfg = TrialConfig.make(task, n_plans=n_plans, n_eval=2, **options)
    if config is None:
        env = make_env(cfg, n_envs, 5)
    else:
        from replan_torch.envs.table_tennis import TableTennisEnv

        env = TableTennisEnv(n_envs, n_plans, config=config, seed=5, nthread=1)
    frames, measure = [], env._measure
    env._measure = lambda p: frames.append(measure(p)) or frames[-1]
    visible, visible_of = [], env._visible
    env._visible = lambda b, t: visible.append(visible_of(b, t)) or visible[-1]
    policy = ReplanningPolicy(env.context_dim, env.param_dim, n_plans, False, env.config.initial_params(), 0.05)
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        td = env.rollout(n_plans, policy, break_when_any_done=False)
    saved = saved_policy_of(cfg, policy, env=env)
    return env, td["context"], frames, visible, saved


def _track(tracker, env, frames, visible, episodes):
    """The tracker's contexts at each planning step from the env's frames of ``episodes`` (one
    episode, or several with one detection frame), a missed frame measured as ``None`` (one
    ball) or with ``seen`` (a batch)."""
    one = episodes.dim() == 0
    detect = int(env.detect_frame[episodes].max())
    assert bool((env.detect_frame[episodes] == detect).all())
    start = int(env.start_frame[episodes].max())
    assert bool((env.start_frame[episodes] == start).all())

    def measure(z, seen):
        if one:
            tracker.measure(z if bool(seen) else None)
        else:
            tracker.measure(z, seen=seen)

    tracker.detect(frames[0][episodes, detect])
    for f in range(detect + 1, start + 1):
        measure(frames[0][episodes, f], visible[0][episodes, f])
    contexts = [tracker.context()]
    for z, seen in zip(frames[1:], visible[1:], strict=True):
        for f in range(z.shape[1]):
            measure(z[episodes, f], seen[episodes, f])
        contexts.append(tracker.context())
    return torch.stack(contexts, -2)


def test_table_tennis_contexts_from_its_frames_bit_for_bit(tmp_path):
    """A batch with one detection delay, missed frames and the adaptive noise estimate: the
    batched tracker gives the env's contexts bit for bit."""
    from replan_torch.envs.table_tennis import TableTennisConfig

    config = TableTennisConfig(detection_delay=0.05, miss_prob=0.2)
    env, contexts, frames, visible, saved = _recorded("table_tennis", 3, config=config, n_envs=3)
    assert saved.ball_filter["context"] == "state+logtrace" and saved.ball_filter["noise_prior_frames"] == 1.0
    saved = load_policy(save_policy(tmp_path / "policy.pt", saved))  # the settings survive the file
    assert not bool(torch.cat(visible, 1).all())  # some frames were missed
    std = torch.full((3,), env.filter_meas_std, dtype=torch.float64)  # the env's per-ball tensor: its arithmetic
    tracker = BallTracker.from_settings(saved.ball_filter, meas_std=std)
    got = _track(tracker, env, frames, visible, torch.arange(3))
    assert torch.equal(got, contexts)
    assert torch.equal(tracker.noise, env.noise)  # the noise estimates too
    env.close()


def test_gated_contexts_from_its_frames_bit_for_bit_and_one_ball_at_a_time(tmp_path):
    """The gated uncertainty features (s, l, l s): the saved settings say so, the batched
    tracker gives the env's contexts bit for bit, one ball alone to float32 rounding."""
    from replan_torch.envs.table_tennis import TableTennisConfig

    config = TableTennisConfig(detection_delay=0.05, miss_prob=0.2, uncertainty_feature="gated")
    env, contexts, frames, visible, saved = _recorded("table_tennis", 3, config=config, n_envs=3)
    assert saved.ball_filter["context"] == "state+gated" and contexts.shape[-1] == 13
    saved = load_policy(save_policy(tmp_path / "policy.pt", saved))
    std = torch.full((3,), env.filter_meas_std, dtype=torch.float64)
    got = _track(BallTracker.from_settings(saved.ball_filter, meas_std=std), env, frames, visible, torch.arange(3))
    assert torch.equal(got, contexts)
    one = _track(BallTracker.from_settings(saved.ball_filter), env, frames, visible, torch.tensor(1))
    torch.testing.assert_close(one, contexts[1], rtol=1e-6, atol=1e-6)
    env.close()


def test_table_tennis_contexts_one_ball_at_a_time_with_its_own_delay_and_misses():
    """The drawn camera (a detection delay per ball, missed frames, the adaptive noise
    estimate): each episode alone through the NumPy filter gives the env's contexts to float32
    rounding of float64 results, and the tracker's noise estimate is the env's."""
    env, contexts, frames, visible, saved = _recorded("table_tennis", 3, n_envs=6, camera="drawn")
    assert len(set(env.detect_frame.tolist())) > 1  # the delays differ
    assert not bool(torch.cat(visible, 1).all())
    for i in range(6):
        tracker = BallTracker.from_settings(saved.ball_filter)
        got = _track(tracker, env, frames, visible, torch.tensor(i))
        assert tracker._one is not None  # the NumPy path
        torch.testing.assert_close(got, contexts[i], rtol=1e-6, atol=1e-6)
        torch.testing.assert_close(tracker.noise, env.noise[i], rtol=1e-9, atol=0)
    env.close()


@pytest.mark.parametrize("domain", ["pretrain", "deploy-lag"])
def test_ball_catching_contexts_from_its_frames_one_ball_at_a_time(domain):
    """Each episode alone (its own start, by the trigger): the env's contexts to float64
    rounding, with the camera's lag where the domain has one."""
    env, contexts, frames, visible, saved = _recorded("ball_catching", 4, domain=domain)
    assert saved.ball_filter["context"] == "position"
    assert saved.ball_filter["lag"] == (1 if domain == "deploy-lag" else 0)
    assert saved.ball_filter["noise_prior_frames"] is None  # ball catching: a fixed noise ...
    assert bool(torch.cat(visible, 1).all())  # ... and no missed frame
    true_std = env.meas_std.clone()
    for i in range(2):
        std = true_std[i] if saved.ball_filter["meas_std"] is None else None  # the env knew the true noise
        tracker = BallTracker.from_settings(saved.ball_filter, meas_std=std)
        got = _track(tracker, env, frames, visible, torch.tensor(i))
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
    from replan_torch.robots.ball_filter import ballistic_step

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
    missed = {5, 6, 7, 30, 41, 42}  # a run of misses early, one at the bounce's side, ...
    for adaptive in (None, 5.0):
        kw = {"noise_prior_frames": adaptive}
        one, batch = (
            BallTracker(*args, context="state+logtrace", **kw),
            BallTracker(*args, context="state+logtrace", **kw),
        )
        one.detect(frames[0])
        batch.detect(frames[:1])
        assert one._one is not None and batch._one is None
        for f in range(1, 80):
            seen = f not in missed
            one.measure(frames[f] if seen else None)
            batch.measure(frames[f : f + 1], seen=torch.tensor([seen]))
            torch.testing.assert_close(one.mean, batch.mean[0], rtol=0, atol=1e-12)
            torch.testing.assert_close(one.cov, batch.cov[0], rtol=1e-12, atol=1e-15)
            if adaptive:
                torch.testing.assert_close(one.noise, batch.noise[0], rtol=1e-12, atol=0)
        assert one.context().shape == (7,)
        torch.testing.assert_close(one.context(), batch.context()[0])
    assert 0.003 < float(one.noise[0].sqrt()) < 0.008  # the adaptive run moved from 2 cm toward the true 5 mm
