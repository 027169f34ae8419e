import dataclasses

import mujoco
import numpy as np
import pytest
import torch
from torchrl.envs.utils import ExplorationType, check_env_specs, set_exploration_type, step_mdp

from replan_torch import ReplanningPolicy
from replan_torch.envs.mujoco_batch import BatchedMuJoCo
from replan_torch.envs.table_tennis import TableTennisConfig, TableTennisEnv, prepare
from replan_torch.envs.table_tennis.env import late_plan_lead
from replan_torch.envs.table_tennis.scene import SceneConfig, table_tennis_mjcf
from replan_torch.envs.table_tennis.stroke import limit_usage, paddle_kinematics, racket_restitution
from replan_torch.robots.wam import STRICT_ACCEL_LIMIT, WAMParams, limit_rate

# The cannon without noise: the nominal ball the demonstration was planned for.
CLEAN = TableTennisConfig(cannon_pos_std=1e-9, cannon_vel_std=(1e-9,) * 3, cannon_spin_std=0.0)


def _rebounds(drops_mm, part="ball"):
    """Highest point of the ball's bottom above the table after its first bounce (mm)."""
    sc = SceneConfig()
    sim = BatchedMuJoCo(mujoco.MjModel.from_xml_string(table_tennis_mjcf(sc, part=part)), nthread=1)
    z = sim.qpos.start + (7 if part == "full" else 0) + 2
    states = np.tile(sim.default_state(), (len(drops_mm), 1))
    states[:, z - 2] = 0.5  # on the robot's half, clear of the net
    states[:, z] = sc.table_top + sc.ball_radius + np.asarray(drops_mm) / 1000
    heights = sim.run(states, nstep=round(1.2 / sc.timestep)).states[:, :, z] - sc.table_top - sc.ball_radius
    first = heights[:, : round(0.8 / sc.timestep)].argmin(1)
    return np.array([1000 * h[f:].max() for h, f in zip(heights, first, strict=True)])


@pytest.mark.parametrize("part", ["ball", "full"])
def test_ball_dropped_from_305_mm_rebounds_240_to_260_mm(part):
    low, rule, high = _rebounds([300, 305, 310], part)
    assert 240 <= rule <= 260, rule
    assert low < rule < high and high - low < 20  # smooth in the drop height, no erratic contact


def test_fast_ball_does_not_pass_through_the_racket():
    sc = SceneConfig()
    model = mujoco.MjModel.from_xml_string(table_tennis_mjcf(sc, part="full"))
    sim = BatchedMuJoCo(model, nthread=1)
    q = prepare(CLEAN).stroke.q_hit.numpy()
    data = mujoco.MjData(model)
    data.qpos[:7] = q
    mujoco.mj_forward(model, data)
    centre = data.site("paddle").xpos.copy()
    normal = data.site("paddle").xmat.reshape(3, 3)[:, 0].copy()
    state = sim.default_state()
    state[sim.qpos][:7] = q
    state[sim.qpos.start + 7 : sim.qpos.start + 10] = centre + 0.1 * normal
    state[sim.qvel.start + 7 : sim.qvel.start + 10] = -20.0 * normal
    steps = round(0.05 / sc.timestep)
    control = np.tile(q, (1, steps, 1))  # the servos hold the racket where it is
    seg = sim.run(state[None], control)
    ball = seg.states[0, :, 8:11]
    side = (ball - centre) @ normal
    assert side.min() > -sc.paddle_half_thickness - sc.ball_radius  # never behind the paddle
    assert seg.states[0, -1, sim.qvel.start + 7 : sim.qvel.start + 10] @ normal > 5.0  # sent back
    assert not seg.unstable.any()


@pytest.mark.parametrize("part", ["ball", "full", "flight"])
def test_the_net_stops_a_low_ball_and_lets_a_high_one_pass(part):
    """The net is a contact body in every part of the scene (the return flight's too)."""
    sc = SceneConfig()
    sim = BatchedMuJoCo(mujoco.MjModel.from_xml_string(table_tennis_mjcf(sc, part=part)), nthread=1)
    ball = sim.qpos.start + (7 if part == "full" else 0)
    vel = sim.qvel.start + (7 if part == "full" else 0)
    net_top = sc.table_top + sc.net_height
    states = np.tile(sim.default_state(), (3, 1))
    for row, (z, speed) in enumerate([(net_top - 0.06, 5.0), (net_top - 0.06, 12.0), (net_top + 0.15, 5.0)]):
        states[row, ball : ball + 3] = (-0.5, 0.0, z)  # the ball's centre below / above the net's top
        states[row, vel : vel + 3] = (speed, 0.0, 0.0)
    timestep = sc.flight_timestep if part == "flight" else sc.timestep
    seg = sim.run(states, nstep=round(0.25 / timestep))
    x = seg.states[:, :, ball]
    reach = sc.net_half_thickness + sc.ball_radius
    assert x[0].max() < reach and x[1].max() < reach  # stopped by the net
    assert x[2, -1] > 0.5  # flew over it
    assert np.abs(seg.states[:2, :, vel : vel + 3]).max() < 12.5 and not seg.unstable.any()


def test_the_nominal_ball_clears_the_net_and_launches_into_it_are_drawn_again():
    sc = SceneConfig()
    task = prepare(CLEAN)
    sim = BatchedMuJoCo(mujoco.MjModel.from_xml_string(task.xml["ball"]), nthread=1)
    state = sim.default_state()
    state[1:4], state[8:11] = CLEAN.cannon_pos, CLEAN.cannon_vel
    path = sim.run(state[None], nstep=round(0.5 / sc.timestep)).states[0]
    at_net = int(np.argmax(path[:, 1] > 0))
    assert path[at_net, 3] - sc.ball_radius - (sc.table_top + sc.net_height) >= 0.10  # clears by >= 10 cm
    # A cannon aimed low: most of its balls hit the net; each is drawn again until it clears.
    low = TableTennisConfig(cannon_vel=(7.0, 0.3, 0.45), cannon_vel_std=(0.3, 0.2, 0.3))
    env = TableTennisEnv(n_envs=40, n_plans=1, config=low, seed=0, nthread=1)
    env.record = True
    td = _mean_rollout(env, low)
    redrawn = td["next", "redrawn"][:, -1].squeeze(-1)
    assert float(redrawn.sum()) >= 10 and float(redrawn.max()) >= 1
    for flight in (env.trajectory[0]["ball"], env.trajectory[1]["ball"]):
        near = np.abs(flight[..., 0]) <= sc.net_half_thickness + sc.ball_radius
        assert not (near & (flight[..., 2] - sc.table_top - sc.net_height <= sc.ball_radius)).any()
    env.close()


def test_the_stroke_uses_the_simulated_racket_restitution():
    task = prepare(CLEAN)
    speeds = np.array([2.0, 5.0, 10.0, 15.0])
    e = racket_restitution(CLEAN.scene, task.stroke.q_hit, speeds)
    assert ((e > 0.75) & (e < 0.95)).all()  # a lively racket, as MuJoCo simulates it
    assert np.ptp(e) < 0.05  # nearly independent of the speed
    assert 0.75 < task.stroke.restitution < 0.95
    grid = np.linspace(2.0, 15.0, 14)
    near = np.interp(task.stroke.restitution, np.sort(racket_restitution(CLEAN.scene, task.stroke.q_hit, grid)), grid)
    assert 2.0 <= near <= 15.0


def test_paddle_kinematics_match_mujoco():
    sc, wam = SceneConfig(), WAMParams()
    model = mujoco.MjModel.from_xml_string(table_tennis_mjcf(sc, part="full"))
    data = mujoco.MjData(model)
    lo, hi = wam.limits
    q = lo + (hi - lo) * torch.rand(50, 7, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    pos, normal = paddle_kinematics(sc, wam)(q)
    for qi, p, n in zip(q.numpy(), pos.numpy(), normal.numpy(), strict=True):
        data.qpos[:7] = qi
        mujoco.mj_kinematics(model, data)
        assert np.abs(data.site("paddle").xpos - p).max() < 1e-6
        assert np.abs(data.site("paddle").xmat.reshape(3, 3)[:, 0] - n).max() < 1e-6


def test_filter_model_is_calibrated_to_the_simulator():
    model = prepare(CLEAN).ball_model
    # 0.5 rho C_d A / m for a 40 mm, 2.7 g ball with C_d = 0.47 in air of 1.2 kg/m^3.
    assert model.drag == pytest.approx(0.5 * 1.2 * 0.47 * np.pi * 0.02**2 / 0.0027, rel=0.05)
    assert 0.85 < model.restitution < 0.97 and 0.5 < model.friction < 0.95


def _mean_rollout(env, config):
    policy = ReplanningPolicy(env.context_dim, env.param_dim, env.n_plans, False, config.initial_params(), 0.05)
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        return env.rollout(env.n_plans, policy, break_when_any_done=False)


def test_env_specs_and_the_demonstrated_stroke_returns_the_nominal_ball():
    env = TableTennisEnv(n_envs=4, n_plans=3, config=CLEAN, seed=0, nthread=1)
    check_env_specs(env)
    assert env.context_dim == 7 and env.param_dim == 7
    td = _mean_rollout(env, CLEAN)
    last = td["next"][:, -1]
    assert bool((last["hit"] == 1).all() and (last["returned"] == 1).all())
    # Within 10 cm of the target: the planner's mirror law ignores the servos' tracking of a
    # wrist-heavy swing (the swing that fits the acceleration limits), measured 8 cm.
    assert float(last["landing_error"].max()) < 0.10
    assert float(td["next", "reward"].sum(1).min()) > -0.06
    assert not bool(last["unstable"].any()) and float(last["rate_limited"].max()) == 0.0  # a feasible swing
    # The filter's uncertainty (the last context entry, log tr P_pp) shrinks while the camera sees
    # the ball fly (first to second plan). (The bounce inflates the velocity block mostly: whether
    # the position's variance is larger at the third plan than at the second differs by ball.)
    trace = td["context"][..., -1]
    assert bool((trace[:, 1] < trace[:, 0]).all())
    # The stroke's motor torques, gravity compensation included, stay inside the limits.
    assert bool(((last["peak_torque"] > 0.05) & (last["peak_torque"] <= 1.0 + 1e-6)).all())
    assert bool(((last["torque_saturated"] >= 0) & (last["torque_saturated"] <= 1)).all())
    env.close()


def test_gravity_compensation_is_part_of_the_motor_torque():
    """The arm held at the stroke's start: each joint's motor torque (the sensor the torque
    metrics read) is the gravity compensation, inside the limit, not a passive force beside it."""
    model = mujoco.MjModel.from_xml_string(prepare(TableTennisConfig()).xml["full"])
    data = mujoco.MjData(model)
    data.qpos[:7] = data.ctrl[:7] = prepare(TableTennisConfig()).stroke.q[0].numpy()
    mujoco.mj_forward(model, data)
    torque = data.sensordata[6:13]
    assert np.allclose(torque, data.qfrc_gravcomp[:7], atol=1e-9) and np.abs(torque[1]) > 1.0
    assert np.allclose(data.qfrc_passive[:7], -0.0, atol=1e-9)  # no compensation outside the motors


def test_the_filter_starts_from_one_noise_level_after_each_balls_detection_delay():
    env = TableTennisEnv(n_envs=8, n_plans=1, seed=4, nthread=1)
    env.record = True
    env.max_lag = 100  # keep every estimate since the launch (before the detection: the first)
    env.reset()
    assert env.meas_std.std() > 0.003  # the cameras' true noise differs from ball to ball ...
    assert bool((env.ekf.meas_std == env.config.filter_meas_std).all())  # ... the filter is not told
    lo, hi = (round(d / env.camera_dt) for d in env.config.detection_delay)
    assert bool(((env.detect_frame >= lo) & (env.detect_frame <= hi)).all()) and env.detect_frame.unique().numel() > 1
    flight, t = env.trajectory[0]["ball"], env.trajectory[0]["t"]
    rows = np.arange(8)
    first = torch.stack(env.estimates, 1)[rows, -1 - env.start_frame + env.detect_frame, :3].numpy()
    step = np.abs(t[0][None] - env.detect_frame.numpy()[:, None] * env.camera_dt).argmin(1)
    seen = flight[rows, step]  # the true ball at each episode's detection
    assert np.abs(first - seen).max() < 0.15 and np.linalg.norm(first - env.launch_pos, axis=1).min() > 0.2
    assert bool((torch.stack(env.estimates, 1)[:, 0, 3:] == 0).all())  # the generic prior: no velocity known
    env.close()


def test_joint_limits_are_enforced_on_the_commanded_trajectory():
    wam = WAMParams()
    dt = 0.002
    vmax, amax = np.array(wam.velocity_limit), np.array(wam.accel_limit)
    # A feasible target passes unchanged; a jump is followed within the limits, smoothly.
    t = torch.arange(1, 301, dtype=torch.float64)[:, None] * dt
    speed = (0.4 * torch.cos(2 * t)).expand(-1, 7)[None]
    slow = torch.cumsum(speed * dt, -2)  # integrated as the DMP does: q_t = q_(t-1) + dt qd_t
    start = torch.zeros(1, 7, dtype=torch.float64)
    q, qd, hit = limit_rate(slow, speed, start, torch.full((1, 7), 0.4, dtype=torch.float64), wam, dt)
    assert torch.allclose(q, slow, atol=1e-12) and not bool(hit.any())
    jump = torch.ones(1, 600, 7, dtype=torch.float64)  # 1 rad at once; J1 needs 0.77 s at its limit
    q, qd, hit = limit_rate(
        jump,
        torch.zeros_like(jump),
        torch.zeros(1, 7, dtype=torch.float64),
        torch.zeros(1, 7, dtype=torch.float64),
        wam,
        dt,
    )
    v = np.diff(np.concatenate([np.zeros((1, 1, 7)), q.numpy()], 1), axis=1) / dt
    a = np.diff(np.concatenate([np.zeros((1, 1, 7)), v], 1), axis=1) / dt
    assert (np.abs(v) <= vmax * (1 + 1e-9)).all() and (np.abs(a) <= amax * (1 + 1e-6)).all() and bool(hit.any())
    assert np.abs(q[0, -1].numpy() - 1.0).max() < 0.01 and float(q.max()) < 1.02  # gets there, overshoot < 2 %
    # In the env: the late single plan is made as late as its time-scaled stroke still keeps to the
    # limits, so it is played as planned (no step limited) and returns the nominal ball.
    lead = late_plan_lead(CLEAN)
    assert CLEAN.last_replan_lead < lead < CLEAN.pre_hit
    env = TableTennisEnv(n_envs=3, n_plans=1, config=CLEAN, seed=0, nthread=1, late_start=True)
    env.record = True
    last = _mean_rollout(env, CLEAN)["next"][:, -1]
    q_des = env.trajectory[1]["q_des"]
    v = np.diff(q_des, axis=1) / dt
    a = np.diff(v, axis=1) / dt
    assert (np.abs(v) <= vmax * (1 + 1e-6)).all() and (np.abs(a) <= amax * (1 + 1e-6)).all()
    assert float(last["rate_limited"].max()) < 0.01 and float(last["hit"].min()) == 1.0
    assert env.plan_times[0] * CLEAN.control_dt == pytest.approx(prepare(CLEAN).hit_time - lead, abs=1e-9)
    env.close()
    # A frame later its stroke would not fit the limits: the compressed command is limited.
    faster = late_plan_lead(CLEAN) - CLEAN.camera_dt
    task = prepare(CLEAN)
    replay = task.dmp.rollout(task.stroke.q[0][None], task.goal[None], task.weights[None], task.stroke.q.shape[0])
    usage = limit_usage(replay.x[0], CLEAN.control_dt)
    assert max(usage[0], usage[1] ** 0.5) * CLEAN.pre_hit > faster
    with pytest.raises(ValueError, match="late_start plans once"):
        TableTennisEnv(n_envs=2, n_plans=2, late_start=True)
    # A single plan at a chosen time (the plan-time sweep): made at the nearest camera frame, with the
    # estimate there; later than the late plan, the time-scaled stroke is held to the limits (the rate
    # limiter acts on most of its steps) and its command stays within them.
    env = TableTennisEnv(n_envs=3, n_plans=1, config=CLEAN, seed=0, nthread=1, late_start=True, plan_lead=0.34)
    env.record = True
    last = _mean_rollout(env, CLEAN)["next"][:, -1]
    assert env.plan_lead == pytest.approx(0.341, abs=1e-9)
    assert env.plan_times[0] * CLEAN.control_dt == pytest.approx(prepare(CLEAN).hit_time - env.plan_lead, abs=1e-9)
    q_des = env.trajectory[1]["q_des"]
    v = np.diff(q_des, axis=1) / dt
    assert float(last["rate_limited"].min()) > 0.5 and (np.abs(v) <= vmax * (1 + 1e-6)).all()
    assert (np.abs(np.diff(v, axis=1) / dt) <= amax * (1 + 1e-6)).all()
    env.close()
    with pytest.raises(ValueError, match="plan_lead must put the plan between"):
        TableTennisEnv(n_envs=2, n_plans=1, config=CLEAN, late_start=True, plan_lead=0.05)
    with pytest.raises(ValueError, match="it needs late_start"):
        TableTennisEnv(n_envs=2, n_plans=1, config=CLEAN, plan_lead=0.3)
    with pytest.raises(ValueError, match="exceeds the WAM's limits"):
        prepare(TableTennisConfig(pre_hit=0.2))


def test_replanned_setpoints_stay_continuous():
    """A new goal at every planning step changes the DMP's acceleration, never its
    position or velocity (SPEC §1): the servo setpoints have no velocity jump at a seam."""
    env = TableTennisEnv(n_envs=3, n_plans=3, config=CLEAN, seed=1, nthread=1)
    env.record = True
    td = env.reset()
    goal = CLEAN.initial_params().float()
    for k in range(3):
        td["action"] = (goal + 0.15 * k * torch.tensor([1.0, -1.0, 1.0, 0.5, -0.5, 1.0, -1.0])).expand(3, -1)
        td = step_mdp(env.step(td))
    segs = [t["q_des"] for t in env.trajectory[1:4]]
    vel = np.diff(np.concatenate(segs, 1), axis=1) / CLEAN.control_dt  # [B, T-1, 7] rad/s
    for seam in (segs[0].shape[1] - 1, segs[0].shape[1] + segs[1].shape[1] - 1):
        assert np.abs(vel[:, seam]).max() > 0.3  # the arm is moving there
        assert np.abs(vel[:, seam] - vel[:, seam - 1]).max() < 0.2  # and its velocity carries on
    env.close()


def test_unstable_simulation_is_detected_and_penalised():
    env = TableTennisEnv(n_envs=3, n_plans=2, config=CLEAN, seed=2, nthread=1)
    td = env.reset()
    env.arm_state[1, env.arm_sim.qvel.start] = 1e9  # a blown-up joint velocity in episode 1
    td["action"] = CLEAN.initial_params().float().expand(3, -1)
    td = step_mdp(env.step(td))
    td["action"] = CLEAN.initial_params().float().expand(3, -1)
    out = env.step(td)["next"]
    assert out["unstable"].squeeze(-1).tolist() == [0.0, 1.0, 0.0]
    assert float(out["reward"][1]) == CLEAN.unstable_reward
    assert bool(torch.isfinite(out["reward"]).all() and torch.isfinite(out["context"]).all())
    assert out["hit"].squeeze(-1).tolist() == [1.0, 0.0, 1.0]


def test_a_ball_flying_off_is_unstable_but_a_fast_spin_is_not():
    model = mujoco.MjModel.from_xml_string(
        "<mujoco><option gravity='0 0 0'/><worldbody><body><freejoint/><geom size='0.02'/></body></worldbody></mujoco>"
    )
    sim = BatchedMuJoCo(model, nthread=1)
    state = np.tile(sim.default_state(), (3, 1))
    v = sim.qvel.start
    state[0, v] = 20.0  # a fast smash
    state[1, v] = 150.0  # a contact that blew up (well below the old 1000 m/s bound)
    state[2, v + 3 : v + 6] = 500.0  # a heavily spun ball
    assert sim.run(state, nstep=5).unstable.tolist() == [False, True, False]


def test_rewards_are_ordered_miss_hit_return():
    config = TableTennisConfig()
    env = TableTennisEnv(n_envs=64, n_plans=1, config=config, seed=3, nthread=1)
    policy = ReplanningPolicy(env.context_dim, env.param_dim, 1, False, config.initial_params(), 0.1)
    policy.generator = torch.Generator().manual_seed(0)
    td = env.rollout(1, policy, break_when_any_done=False)["next"][:, -1]
    r, hit, ret = td["reward"].squeeze(-1), td["hit"].squeeze(-1) > 0, td["returned"].squeeze(-1) > 0
    assert hit.any() and (~hit).any() and ret.any()
    assert bool((r[~hit] <= -2).all() and (r[hit & ~ret] <= -1).all() and (r[hit & ~ret] >= -2).all())
    assert bool((r[ret] >= -1).all())
    assert bool((td["landing_error"].squeeze(-1)[ret] < 2).all())


def test_bad_input_raises():
    env = TableTennisEnv(n_envs=2, n_plans=2, config=CLEAN, seed=0, nthread=1)
    td = env.reset()
    td["action"] = torch.zeros(2, 5)
    with pytest.raises(ValueError, match="action must have shape"):
        env.step(td)
    with pytest.raises(ValueError, match="reset every env"):
        env.reset(td.set("_reset", torch.tensor([[True], [False]])))
    with pytest.raises(ValueError, match="replan_mode"):
        TableTennisEnv(n_envs=2, replan_mode="swap")
    with pytest.raises(ValueError, match="do not fit"):
        TableTennisEnv(n_envs=2, n_plans=40, config=CLEAN)


def test_more_learns_to_hit_more_balls(tmp_path):
    """A short MORE run of the non-stationary policy (2 replans): hits and returns climb."""
    from replan_torch.trainers.configs import TrialConfig
    from replan_torch.trainers.more import run_trial

    cfg = TrialConfig.make(
        "table_tennis",
        name="tt",
        n_plans=3,
        n_iterations=30,
        n_samples=100,
        buffer_size=500,
        init_std=0.1,
        n_eval=100,
        sim_threads=1,
    )
    out = run_trial(cfg, tmp_path, progress=False)
    ret = out["history"]["mean_return"]
    # Slow within the joint limits (a replanned goal saturates the shoulder's acceleration),
    # but clear: the demonstration's mean hits 48 % of these balls.
    assert sum(ret[-5:]) / 5 > sum(ret[:5]) / 5 + 0.1, ret
    assert out["eval"]["hit_rate"] > 0.58, out["eval"]
    assert out["eval"]["unstable_rate"] == 0.0


def test_the_trial_option_sets_the_filters_process_noise():
    """``filter_accel_std`` of a trial reaches the env's filter (the filter sweep's knob): on the
    same balls and camera frames, more process noise trusts the flight model less and leaves
    a larger position covariance at the first plan; 0 keeps the task's own value."""

    from replan_torch.trainers.build import make_env
    from replan_torch.trainers.configs import TrialConfig

    base = TrialConfig.make("table_tennis", n_plans=1, trace="on", sim_threads=1)
    low, high = (make_env(base.replace(filter_accel_std=a), 4, seed=3) for a in (0.125, 2.0))
    assert (low.filter_accel_std, high.filter_accel_std) == (0.125, 2.0)
    ctx_low, ctx_high = low.reset()["context"], high.reset()["context"]
    torch.testing.assert_close(ctx_low[:, :3], ctx_high[:, :3], atol=0.05, rtol=0)  # the same balls
    assert (ctx_high[:, -1] > ctx_low[:, -1]).all()  # log tr P_pp
    assert make_env(base, 2, seed=0).filter_accel_std == TableTennisConfig().filter_accel_std
    with pytest.raises(
        ValueError, match="filter_accel_std is an option of the table_tennis task, not of hole_reaching"
    ):
        TrialConfig.make("hole_reaching", filter_accel_std=1.0)


STRICT = WAMParams(accel_limit=STRICT_ACCEL_LIMIT)


def test_the_default_robot_is_the_wam_with_its_default_limits():
    """``TableTennisConfig.wam`` left out is ``WAMParams()`` given: the same cache key of
    ``prepare``, the same demonstration and scene when prepared afresh, the same episodes."""
    implicit, explicit = TableTennisConfig(), TableTennisConfig(wam=WAMParams())
    assert implicit == explicit and hash(implicit) == hash(explicit)
    cached, fresh = prepare(implicit), prepare.__wrapped__(explicit)  # fresh: planned again, not the cache's
    assert cached.xml == fresh.xml and cached.hit_time == fresh.hit_time
    for a, b in ((cached.stroke.q, fresh.stroke.q), (cached.goal, fresh.goal), (cached.weights, fresh.weights)):
        assert torch.equal(a, b)
    outs = []
    for cfg in (implicit, explicit):
        env = TableTennisEnv(n_envs=4, n_plans=2, config=cfg, seed=2, nthread=1)
        outs.append(_mean_rollout(env, cfg)["next"])
        env.close()
    for key in ("reward", "hit", "returned", "landing_error", "peak_torque", "rate_limited"):
        assert torch.equal(outs[0][key], outs[1][key]), key


def test_a_stricter_robot_plays_the_default_stroke_through_its_rate_limiter():
    """With ``STRICT_ACCEL_LIMIT`` the demonstration is still the one planned for the default
    limits (none within the strict ones reaches the hit in time), which exceeds the strict
    limits: the rate limiter changes the demonstration's mean on most control steps, and what it
    commands keeps to the strict accelerations across the planning steps, from rest on, where
    the default robot plays the same stroke unlimited. A late single plan does not exist there."""
    strict = dataclasses.replace(CLEAN, wam=STRICT)
    demo, default_demo = prepare(strict), prepare(CLEAN)
    assert demo.xml == default_demo.xml  # the rate limits are the controller's, not the model's
    assert torch.equal(demo.stroke.q, default_demo.stroke.q) and torch.equal(demo.goal, default_demo.goal)
    assert limit_usage(demo.stroke.q, CLEAN.control_dt, STRICT)[1] > 1.5  # 164 % of joint 1's strict limit
    limited = {}
    for name, cfg in (("default", CLEAN), ("strict", strict)):
        env = TableTennisEnv(n_envs=2, n_plans=2, config=cfg, seed=0, nthread=1)
        assert env.wam == cfg.wam
        env.record = True
        limited[name] = _mean_rollout(env, cfg)["next", "rate_limited"][:, -1]
        rest = np.tile(demo.stroke.q[0].numpy(), (2, 2, 1))  # the arm at rest at the stroke's start
        q_des = np.concatenate([rest] + [seg["q_des"] for seg in env.trajectory if "q_des" in seg], 1)
        v = np.diff(q_des, axis=1) / cfg.control_dt
        a = np.diff(v, axis=1) / cfg.control_dt
        assert (np.abs(v) <= np.array(cfg.wam.velocity_limit) * (1 + 1e-6)).all()
        assert (np.abs(a) <= np.array(cfg.wam.accel_limit) * (1 + 1e-6)).all(), name
        env.close()
    assert float(limited["default"].max()) == 0.0
    assert float(limited["strict"].min()) > 0.5  # measured 87 % of the movement's control steps
    with pytest.raises(ValueError, match="no late single plan"):
        TableTennisEnv(n_envs=2, n_plans=1, config=strict, late_start=True)


def test_the_trial_option_sets_the_robots_joint_limits():
    """``limits="strict"`` of a trial gives the env the strict robot (with ``filter_accel_std``
    too, where both are set); ``"default"`` the task's own; either is a table tennis option. The
    task's defaults are the lab camera and the measured contacts; with the drawn camera and
    MuJoCo's contact its constants are ``TableTennisConfig()``'s."""
    from replan_torch.envs.table_tennis.env import lab_camera_config
    from replan_torch.envs.table_tennis.task import table_tennis_config
    from replan_torch.trainers.build import make_env
    from replan_torch.trainers.cli import overrides, parse_args
    from replan_torch.trainers.configs import TrialConfig

    fresh = TrialConfig.make("table_tennis", n_plans=1, sim_threads=1)
    assert table_tennis_config(fresh.task_config) == lab_camera_config(scene=SceneConfig.measured())
    base = fresh.replace(camera="drawn", contacts="mujoco")
    assert table_tennis_config(base.task_config) == TableTennisConfig()
    strict = base.replace(limits="strict")
    assert table_tennis_config(strict.task_config) == TableTennisConfig(wam=STRICT)
    both = table_tennis_config(strict.replace(filter_accel_std=1.0).task_config)
    assert both == TableTennisConfig(wam=STRICT, filter_accel_std=1.0)
    env = make_env(strict, 2, seed=0)
    assert env.wam == STRICT and env.config.wam == STRICT
    env.close()
    assert overrides(parse_args(["--experiment", "table_tennis", "--limits", "strict"]))["limits"] == "strict"
    with pytest.raises(ValueError, match="limits is an option of the table_tennis task, not of hole_reaching"):
        TrialConfig.make("hole_reaching", limits="strict")
    with pytest.raises(ValueError, match="limits must be one of 'default', 'strict'"):
        base.replace(limits="tight")


def _limit_rate_torch(*args, **kwargs):
    """limit_rate's torch recursion (taken when a gradient is asked for), the reference of its
    NumPy path."""
    with torch.enable_grad():
        target = args[0].clone().requires_grad_()
        return tuple(t.detach() for t in limit_rate(target, *args[1:], **kwargs))


def test_the_rate_limiters_numpy_path_is_its_torch_recursion_bit_for_bit():
    """Free, limited and braking at the box (from commands near its bounds, moving towards them):
    the float64 path in NumPy gives the torch recursion's numbers to the bit."""
    wam, dt = WAMParams(), 0.002
    low, high = wam.limits
    mid = (low + high) / 2
    t = torch.arange(1, 81, dtype=torch.float64)[None, :, None] * dt
    amplitude = torch.tensor([0.3, 0.3, 6.0, 6.0], dtype=torch.float64)[:, None, None]  # slow and fast
    speed = amplitude * torch.cos(3 * t + torch.arange(7, dtype=torch.float64))
    q0 = mid + torch.tensor([0.0, 0.15, 0.0, -0.15], dtype=torch.float64)[:, None]
    target = q0[:, None] + torch.cumsum(speed * dt, 1)  # integrated as the DMP integrates
    for box in (None, (mid - 0.17, mid + 0.17)):
        got = limit_rate(target, speed, q0, speed[:, 0], wam, dt, box=box)
        ref = _limit_rate_torch(target, speed, q0, speed[:, 0], wam, dt, box=box)
        assert all(torch.equal(a, b) for a, b in zip(got, ref, strict=True))
        assert not bool(got[2][0].any()) and bool(got[2][2:].any())  # the slow one free, the fast ones limited
        if box is not None:  # braked before the bounds: the command stays inside the box
            assert bool(((got[0] >= box[0]) & (got[0] <= box[1])).all())
            assert not torch.equal(got[0], limit_rate(target, speed, q0, speed[:, 0], wam, dt)[0])


def test_the_dmps_numpy_segment_is_its_torch_recursion_bit_for_bit():
    """The env's DMP segments (a shared phase and weights: one forcing term for the batch) in
    NumPy equal the torch recursion (taken with a gradient), positions, velocities and state."""
    task = prepare(CLEAN)
    goal = task.goal + 0.05 * torch.randn(5, 7, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    state = task.dmp.reset(task.stroke.q[0].expand(5, -1))
    for length in (90, 85, 7):
        got = task.dmp.segment(state, goal, task.weights.expand(5, -1, -1), length)
        with torch.enable_grad():
            ref = task.dmp.segment(state, goal.clone().requires_grad_(), task.weights.expand(5, -1, -1), length)
        assert all(torch.equal(a, b.detach()) for a, b in zip(got[:3], ref[:3], strict=True))
        assert all(torch.equal(a, b.detach()) for a, b in zip(got.final, ref.final, strict=True))
        state = got.final


def test_the_unstable_checks_flag_what_the_elementwise_tests_flag():
    """BatchedMuJoCo's checks (each rollout's extremes first) against the tests element by element:
    a NaN, an infinity, a speed or spin beyond its bound, the sentinel's reset, time set back."""
    sim = BatchedMuJoCo(mujoco.MjModel.from_xml_string(prepare(CLEAN).xml["ball"]), nthread=1, sentinel=(2, -50.0))
    rng = np.random.default_rng(0)
    states = rng.standard_normal((400, 7, sim.nstate)) * 3
    states[:, :, 0] = 0.01 * np.arange(1, 8)
    for b, kind in enumerate(rng.integers(0, 9, 400)):  # 7, 8: left alone (or time set back)
        t, sign = rng.integers(7), rng.choice([-1.0, 1.0])
        if kind < 3:  # not finite
            states[b, t, rng.integers(1, sim.nstate)] = (np.nan, np.inf, -np.inf)[kind]
        elif kind == 3:  # a fast ball
            states[b, t, sim.qvel.start + rng.integers(3)] = 150.0 * sign
        elif kind in (4, 5):  # a spin beyond its bound, one within it
            states[b, t, sim.qvel.start + 3 + rng.integers(3)] = (2500.0 if kind == 4 else 1500.0) * sign
        elif kind == 6:  # the sentinel: MuJoCo's reset puts the ball far below
            states[b, t, sim.qpos.start + 2] = -80.0
        elif kind == 7 and rng.random() < 0.5:  # a reset sets the time back
            states[b, t, 0] = 0.0
    initial = np.zeros((400, sim.nstate))
    expected = ~np.isfinite(states).all((1, 2))
    expected |= (np.abs(states[..., sim.qvel]) > sim.max_speed).any((1, 2))
    expected |= (states[..., sim.qpos.start + 2] < -50.0).any(1)
    expected |= (np.diff(np.concatenate([initial[:, None, 0], states[:, :, 0]], 1), axis=1) <= 0).any(1)
    assert 100 < expected.sum() < 400
    assert (sim._unstable(initial, states) == expected).all()
    sim.close()


def test_the_launch_check_reads_only_the_intervals_near_the_net():
    """Launches into the net are found from the samples of the intervals that may reach the net's
    plane: the verdicts of the whole contact-free flight at the scene's step."""
    from replan_torch.envs.table_tennis.physics import hermite_positions

    env = TableTennisEnv(n_envs=2, n_plans=1, seed=0, nthread=1)
    cfg, rng = env.config, np.random.default_rng(0)
    fine = env.frame * env.substeps
    frames = -(-max(env.latest_start * env.substeps, env.launch_check_steps) // fine)
    state = np.tile(env.ball_flight.free.default_state(), (300, 1))
    state[:, 1:4] = np.array(cfg.cannon_pos) + 0.05 * rng.standard_normal((300, 3))
    state[:, 8:11] = np.array(cfg.cannon_vel) + np.array([0.6, 0.3, 0.5]) * rng.standard_normal((300, 3))
    state[:, 11:14] = 60 * rng.standard_normal((300, 3))
    known, _ = env.ball_flight.free_flight(state, frames)
    samples = hermite_positions(known, fine, cfg.camera_dt)
    whole = env._launch_ok(np.concatenate([np.zeros((300, samples.shape[1], 1)), samples], -1))
    assert 20 < (~whole).sum() < 150  # into the net, or short of it
    assert (env._launch_ok(env._net_samples(known, fine)) == whole).all()
    env.close()
