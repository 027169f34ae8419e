import dataclasses
import math

import mujoco
import numpy as np
import pytest
import torch
from torchrl.envs.utils import check_env_specs, step_mdp

from replan_torch import ReplanningPolicy
from replan_torch.envs.ball_catching import (
    CUPS,
    SHIFT_PARTS,
    BallCatchingEnv,
    CatchingConfig,
    Thrower,
    air_drag,
    cup_restitution,
    make_domain,
    prepare,
    read_throws,
    write_throws,
)
from replan_torch.envs.ball_catching.scene import CatchSceneConfig, ball_catching_mjcf
from replan_torch.envs.mujoco_batch import BatchedMuJoCo
from replan_torch.robots.wam import WAMParams
from replan_torch.trainers.configs import TrialConfig
from replan_torch.trainers.more import run_experiment


def _drop_into_cup(solref: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Drop a ball from 20 cm above the opening of the cup held still at the catch pose;
    over 1 s: the ball's height above the opening, its horizontal distance from the
    opening's centre and its speed."""
    sc = dataclasses.replace(CatchSceneConfig(), cup_solref=solref)
    sim = BatchedMuJoCo(mujoco.MjModel.from_xml_string(ball_catching_mjcf(sc)), nthread=1)
    q = prepare(CatchingConfig()).catch_q.numpy()
    data = mujoco.MjData(sim.model)
    data.qpos[:7] = q
    mujoco.mj_kinematics(sim.model, data)
    opening = data.site("cup_opening").xpos.copy()
    state = sim.default_state()
    state[1:8] = q
    state[8:11] = opening + np.array([0.005, -0.005, 0.2])
    seg = sim.run(state[None], np.tile(q, (1, 2000, 1)))
    assert not seg.unstable.any()
    ball, rim = seg.states[0, :, 8:11], seg.sensors[0, :, :3]
    speed = np.linalg.norm(seg.states[0, :, sim.qvel.start + 7 : sim.qvel.start + 10], axis=1)
    return ball[:, 2] - rim[:, 2], np.linalg.norm(ball[:, :2] - rim[:, :2], axis=1), speed


def test_the_cups_restitutions_are_their_cited_figures_and_follow_the_damping():
    """The compliant cup (the default) gives back what the ball's cited restitution on a compliant
    surface says (0.78, the racket's; no cup measurement exists), the hard cup (the cup of the runs
    stored before it) the table tennis rules' figure for a steel block (e ~ 0.89-0.92), at the speeds of a drop and a
    catch; a ball dropped into the hard cup bounces out, into a dead one stays; the restitution
    falls with the contact's damping."""
    assert CatchSceneConfig().cup_solref == CUPS["compliant"]
    for speed in (2.45, 5.0):
        assert 0.74 < float(cup_restitution(speed=speed)[0]) < 0.82
        assert 0.85 < float(cup_restitution(solrefs=(CUPS["hard"],), speed=speed)[0]) < 0.93
    # Dropped from 20 cm (2.0 m/s at the opening) into the tilted hard cup, the ball bounces about
    # inside, never faster than it came (no energy gained), and leaves it.
    height, lateral, speed = _drop_into_cup(CUPS["hard"])
    inside = np.arange(len(height)) < int(np.argmax(lateral > 0.06))
    assert inside[400] and speed[inside].max() < 2.05
    assert height[-1] < -0.5  # it fell out
    height, lateral, _ = _drop_into_cup("0.004 0.45")  # the dead cup of e ~ 0.27 keeps it
    assert lateral[-1] < 0.06 and -0.15 < height[-1] < -0.04  # at the bottom after 1 s
    sweep = ("0.02 0.5", "0.02 0.3", "0.02 0.15", "0.02 0.08", "0.02 0.04")
    e = cup_restitution(solrefs=sweep)
    assert np.isfinite(e).all() and (np.diff(e) > 0).all() and e[0] < 0.35 and e[-1] > 0.85
    assert np.isnan(cup_restitution(solrefs=("0.004 0.05",))).all()  # an unstable contact is not a number
    assert 2 * CatchSceneConfig().ball_radius == CatchSceneConfig().cup_half_width  # the opening: radius 2 r


def test_a_ball_that_bounces_out_of_a_tilted_cup_is_a_rebound_not_tunnelling():
    """With the cup tilted (the catch pose) a lively floor sends the ball out over the rim, after
    which it falls past the floor's plane outside the cup: that is a valid rebound, measured;
    only a ball crossing the floor inside the cup's radius is tunnelling."""
    cfg = CatchingConfig()
    solref = "0.02 0.04"
    sc = dataclasses.replace(cfg.scene, cup_solref=solref)
    sim = BatchedMuJoCo(mujoco.MjModel.from_xml_string(ball_catching_mjcf(sc)), nthread=1)
    q = prepare(cfg).catch_q.numpy()
    data = mujoco.MjData(sim.model)
    data.qpos[:7] = q
    mujoco.mj_kinematics(sim.model, data)
    opening, floor = data.site("cup_opening").xpos.copy(), data.site("cup_floor").xpos.copy()
    axis = (opening - floor) / np.linalg.norm(opening - floor)
    state = sim.default_state()
    state[1:8], state[8:11], state[sim.qvel.start + 7 : sim.qvel.start + 10] = q, opening, -2.45 * axis
    ball = sim.run(state[None], np.tile(q, (1, 2000, 1))).states[0, :, 8:11]
    sim.close()
    height = (ball - floor) @ axis
    lateral = np.linalg.norm((ball - floor) - height[:, None] * axis, axis=1)
    out = height < -sc.ball_radius
    assert out.any() and (lateral[out] > sc.cup_half_width + 2 * sc.cup_wall).all()  # it left over the rim
    assert np.isfinite(cup_restitution(cfg, (solref,))).all()  # the old test read this as tunnelling: NaN


def test_shipped_throws_are_the_seeded_throw_model(tmp_path):
    path = write_throws(tmp_path / "throws.csv")
    assert torch.allclose(read_throws(path), read_throws(), atol=1e-6)
    assert read_throws().shape == (100, 6)


def test_throws_cross_the_catch_disc_after_about_half_a_second():
    """The thrower aims with the drag model; MuJoCo's flight (its own fluid model) must agree."""
    sc, thrower = CatchSceneConfig(), Thrower(release_std=0.0, velocity_std=0.0)
    pos, vel = thrower.sample(50, torch.Generator().manual_seed(0), air_drag(sc.ball_radius, sc.ball_mass))
    sim = BatchedMuJoCo(mujoco.MjModel.from_xml_string(ball_catching_mjcf(sc, part="ball")), nthread=1)
    state = np.tile(sim.default_state(), (50, 1))
    state[:, 1:4], state[:, 8:11] = pos.numpy(), vel.numpy()
    path = sim.run(state, nstep=round(0.6 / sc.timestep)).states[:, :, 1:4]
    cross = np.argmax(path[:, :, 0] <= thrower.catch_point[0], axis=1)
    at = path[np.arange(50), cross]
    offset = np.linalg.norm(at[:, 1:] - np.array(thrower.catch_point[1:]), axis=1)
    assert offset.max() < thrower.catch_radius + 0.02 and offset.mean() > 0.1  # spread over the disc
    times = (cross + 1) * sc.timestep
    assert times.min() > 0.45 and times.max() < 0.56


def test_env_specs_policy_size_and_the_joint_box():
    cfg = CatchingConfig()
    env = BallCatchingEnv(n_envs=4, n_plans=3, seed=0, nthread=1)
    check_env_specs(env)
    policy = ReplanningPolicy(env.context_dim, env.param_dim, 3, False, cfg.initial_params(), 0.05, "add")
    n_params = sum(policy.block(k)[0].numel() + policy.block(k)[1].numel() for k in range(3))
    assert (env.context_dim, env.param_dim, n_params) == (3, 7, 84)  # thesis §5.4
    # Huge additive replans: the setpoints stay within +-10 degrees of the start, flagged.
    env.record = True
    td = env.reset()
    for k in range(3):
        td["action"] = (cfg.initial_params() if k == 0 else torch.full((7,), 0.5)).float().expand(4, -1)
        td = step_mdp(env.step(td))
    q_des = np.concatenate([t["q_des"] for t in env.trajectory[1:]], 1)
    qd_des = np.concatenate([t["qd_des"] for t in env.trajectory[1:]], 1)
    start = prepare(cfg).start_q.numpy()
    box = math.radians(10)
    assert np.abs(q_des - start).max() <= box + 1e-9
    assert bool(env.limited.all())
    # Where the box cuts the trajectory the desired velocity is zero (thesis §6) ...
    at_bound = np.isclose(np.abs(q_des - start), box, atol=1e-12)
    assert at_bound.any() and (qd_des[at_bound] == 0).all()
    # ... so the servos brake hard at the bound, with a torque spike. The box has no wall (the
    # joints keep the WAM's ranges): the torque-limited servo brakes, the joints overshoot it, and
    # the excursion reported is the true one.
    q = np.concatenate([t["q"] for t in env.trajectory[1:]], 1)
    assert np.abs(q - start).max() > box + math.radians(1.0)
    assert float(env.excursion.max()) == pytest.approx(np.abs(q - start).max(), rel=1e-6)
    assert float(env.torque_jump.max()) > 0.1
    # Gravity compensation is inside the motors' limits and nothing else pushes the joints here.
    torque = np.concatenate([t["sensors"][..., 9:16] for t in env.trajectory[1:]], 1)
    assert (np.abs(torque) <= np.array(WAMParams().torque_limit) * (1 + 1e-9)).all()
    assert float(env.stop_torque.max()) == 0.0 and float(env.peak_torque.max()) <= 1.0 + 1e-9
    env.close()


def test_constraint_torques_count_in_the_torque_metrics():
    """Unbounded replans drive joints into the WAM's own ranges: the joint-limit constraint
    torques (far beyond the motors' limits) are counted in the peak torque and reported alone."""
    cfg = CatchingConfig()
    env = BallCatchingEnv(n_envs=2, n_plans=3, seed=0, nthread=1, bound="none")
    td = env.reset()
    for k in range(3):
        td["action"] = (cfg.initial_params() if k == 0 else torch.full((7,), 3.0)).float().expand(2, -1)
        out = env.step(td)
        td = step_mdp(out)
    last = out["next"]
    assert (last["stop_torque"] > 5).all()  # several times a motor's limit
    assert (last["peak_torque"] >= last["stop_torque"] - 1.0).all()  # motor within 1, constraint on top
    assert (last["torque_saturated"] > 0).all() and (last["torque_saturated"] <= 1).all()
    env.close()


def _replanned(bound, add=0.2):
    """One episode pair replanned far towards the box's corner; the commanded trajectory."""
    cfg = CatchingConfig()
    env = BallCatchingEnv(n_envs=2, n_plans=3, seed=0, nthread=1, bound=bound)
    env.record = True
    td = env.reset()
    for k in range(3):
        td["action"] = (cfg.initial_params() if k == 0 else torch.full((7,), add)).float().expand(2, -1)
        td = step_mdp(env.step(td))
    q_des = np.concatenate([t["q_des"] for t in env.trajectory[1:]], 1)
    qd_des = np.concatenate([t["qd_des"] for t in env.trajectory[1:]], 1)
    env.close()
    return env, q_des - prepare(cfg).start_q.numpy(), qd_des


def test_the_ways_to_stay_near_the_start():
    box, dt = math.radians(10), CatchingConfig().control_dt
    amax = np.array(WAMParams().accel_limit)
    # The thesis's box cuts the command (zero desired velocity there) ...
    env, dq, qd = _replanned("box")
    assert bool(env.limited.all()) and np.abs(dq).max() <= box + 1e-9
    at = np.isclose(np.abs(dq), box, atol=1e-12)
    assert at.any() and (qd[at] == 0).all()
    jumps = np.abs(np.diff(qd, axis=1)) / dt
    assert (jumps > 10 * amax).any()  # a velocity step the joint cannot make
    # ... braking for it keeps the command inside without a cut, at the acceleration limits ...
    env, dq, qd = _replanned("brake")
    assert not bool(env.limited.any()) and np.abs(dq).max() <= box + 1e-9
    assert (np.abs(np.diff(qd, axis=1)) / dt <= amax + 1e-6).all()
    # ... the safe DMP's plan never reaches it; the clamped goal stays in it; nothing: far out.
    env, dq, qd = _replanned("safe")
    assert not bool(env.limited.any()) and np.abs(dq).max() < box
    env, dq, _ = _replanned("goal")
    assert bool(env.limited.all())
    start = prepare(CatchingConfig()).start_q
    assert bool(((env.goal - start).abs() <= box + 1e-9).all())
    env, dq, _ = _replanned("none")
    assert not bool(env.limited.any()) and np.abs(dq).max() > 2 * box
    assert float(env.excursion.max()) > 2 * box  # no stops at the box either
    with pytest.raises(ValueError, match="bound must be one of"):
        BallCatchingEnv(n_envs=1, bound="clamp")


def test_deployment_domain_differs_from_pretraining_and_its_parts_add_up():
    pre, dep = make_domain("pretrain"), make_domain("deploy")
    assert pre.throws == "dataset" and dep.throws == "model"
    assert dep.meas_std > pre.meas_std and dep.camera_lag > pre.camera_lag and dep.gain_scale < 1.0
    assert dep.thrower.release != pre.thrower.release and dep.filter_meas_std == pre.meas_std
    # The human's throws are shifted but overlap the recorded thrower's: the release points
    # differ by less than the two spreads together.
    shift = np.linalg.norm(np.subtract(dep.thrower.release, pre.thrower.release))
    assert shift < 2 * (dep.thrower.release_std + pre.thrower.release_std)
    parts = {name: make_domain(name) for name in SHIFT_PARTS}
    assert parts["deploy-thrower"].thrower == dep.thrower and parts["deploy-lag"].camera_lag == dep.camera_lag
    assert parts["deploy-camera"].meas_std == dep.meas_std and parts["deploy-servos"].gain_scale == dep.gain_scale
    assert parts["deploy-filter"].filter_meas_std == dep.filter_meas_std
    with pytest.raises(ValueError, match="domain must be one of"):
        make_domain("moon")


def test_transfer_copies_gains_and_biases_and_resets_the_covariance(tmp_path):
    base = TrialConfig.make(
        "ball_catching",
        replan_mode="add",
        n_plans=3,
        n_samples=12,
        buffer_size=60,
        n_eval=12,
        init_std=0.02,
        sim_threads=1,
    )
    pre = base.replace(name="bc/pre", n_iterations=3, init_std=0.05)
    transfer = base.replace(name="bc/transfer", n_iterations=1, domain="deploy", init_from="bc/pre")
    summary = run_experiment([pre, transfer], n_trials=1, out=tmp_path, workers=1)
    assert set(summary["configs"]) == {"bc/pre", "bc/transfer"}
    a = torch.load(tmp_path / "bc/pre/seed0/checkpoint.pt", weights_only=False)["policy"]
    b = torch.load(tmp_path / "bc/transfer/seed0/checkpoint.pt", weights_only=False)["policy"]
    assert summary["configs"]["bc/transfer"]["eval"]["catch_rate"]["n"] == 1
    assert {"stop_torque", "torque_saturated", "peak_torque"} <= set(summary["configs"]["bc/pre"]["eval"])
    # One MORE step moved the transferred policy, but it started from the pretrained K, b:
    # closer to them than to the initial demonstration policy.
    init = ReplanningPolicy(3, 7, 3, False, CatchingConfig().initial_params(), 0.02, "add").state_dict()
    key = next(k for k in a if k.endswith("bias"))
    assert (b[key] - a[key]).norm() < (b[key] - init[key]).norm()


@pytest.mark.parametrize("domain", ["lab", "deploy"])
def test_the_movement_starts_when_the_filtered_ball_crosses_the_plane(domain):
    """The trigger reads the estimates the policy reads: under the deployment camera's lag of one
    frame, the movement starts one frame after the (unseen) newest estimate crossed."""
    env = BallCatchingEnv(n_envs=60, n_plans=3, domain=domain, seed=5, nthread=1)
    env.record = True
    env.reset()
    lag = env.domain.camera_lag
    assert lag == (1 if domain == "deploy" else 0)
    plane = prepare(CatchingConfig()).trigger_x
    now, before = env.estimates[-1 - lag][:, 0], env.estimates[-2 - lag][:, 0]
    assert bool((now <= plane).all() and (before > plane).all())  # the first frame past the plane
    assert torch.equal(env.reset()["context"][:, 0], env.estimates[-1 - lag][:, 0].float())
    start = env.start_frame.numpy()
    assert np.ptp(start) >= 2  # throws of different speeds start the arm at different times
    # The arm starts later for slower throws: the handed-over time follows the start frame.
    assert np.allclose(env.state[:, 0], start * CatchingConfig().camera_dt, atol=1e-9)
    speed = -torch.as_tensor(env.trajectory[0]["ball"][:, 1, 0] - env.trajectory[0]["ball"][:, 0, 0]).numpy()
    assert np.corrcoef(speed, start)[0, 1] < -0.3
    env.close()


def test_pretraining_is_evaluated_on_fresh_throws_of_its_thrower():
    """The recorded throws are the training set: a pretrained policy's final evaluation (and the
    shift's reference) draws fresh throws of the same thrower, the lab."""
    from replan_torch.trainers.build import evaluation_config, make_env

    cfg = TrialConfig.make("ball_catching", replan_mode="add", n_plans=3)
    held_out = evaluation_config(cfg)
    assert held_out.domain == "lab" and evaluation_config(cfg.replace(domain="deploy")).domain == "deploy"
    env = make_env(held_out, 8, 0)
    assert env.throws is None and env.domain.thrower == Thrower()
    assert env.domain.meas_std == make_domain("pretrain").meas_std
    pos, _, _, _ = env._launch(np.arange(8))
    recorded = read_throws()[:, :3]
    assert (torch.cdist(pos, recorded).amin(1) > 1e-4).all()  # none of them is a recorded throw
    env.close()


def test_the_edge_band_lies_inside_the_box_by_the_servo_tracking_error():
    """safe_band="edge" (the band before "worst"; tests/test_safe_band.py tests that):
    bound="safe" with goals 6 half-widths outside the box, on a random side per joint at each
    plan: the commands stay in the safe DMP's band, the box shrunk by the servo's tracking error,
    and the joints' true excursion (``max_excursion``) stays in the box (measured 9.7 degrees;
    the band's half-widths 7.9 to 9.0 degrees, 5.0 for the soft last wrist joint)."""
    from replan_torch.envs.ball_catching.env import safe_half_width, servo_tracking_error

    cfg = CatchingConfig(safe_band="edge")
    env = BallCatchingEnv(n_envs=8, n_plans=3, seed=0, nthread=1, bound="safe", config=cfg)
    start, box = prepare(cfg).start_q, cfg.joint_range
    half = safe_half_width(cfg)
    edge = servo_tracking_error(cfg, "edge", half_width=half)
    assert torch.allclose(env.dmp.delta, half) and torch.allclose(env.dmp.centre, start)
    assert bool((half + edge <= box).all()) and bool((half < box).all())
    assert float(servo_tracking_error(cfg, "demo").max()) < 0.1 * float(edge.min())  # the demo is slow
    env.record = True
    td = env.reset()
    gen = torch.Generator().manual_seed(1)
    goal = start.expand(8, -1)
    for _ in range(3):
        side = torch.where(torch.rand(8, 7, generator=gen) < 0.5, -1.0, 1.0).double()
        new = start + side * 7 * box
        td["action"] = (new - goal).float()  # additive replanning
        goal = goal + td["action"].double()
        td = step_mdp(env.step(td))
    q_des = np.concatenate([t["q_des"] for t in env.trajectory[1:]], 1) - start.numpy()
    q = np.concatenate([t["q"] for t in env.trajectory[1:]], 1) - start.numpy()
    assert (np.abs(q_des) <= half.numpy() + 1e-12).all() and not bool(env.limited.any())
    assert (np.abs(q_des).max((0, 1)) > 0.85 * half.numpy()).all()  # the band is used
    excursion = td["max_excursion"].squeeze(-1).double()
    assert torch.allclose(excursion, torch.as_tensor(np.abs(q).max((1, 2))), rtol=1e-6)
    assert float(excursion.max()) < box
    env.close()


def test_the_catch_steps_are_reported_per_episode():
    """Touched (a contact with the cup), entered (the ball's centre inside it) and bounced out
    (entered, not caught) per episode; the task's outcomes carry them as rates."""
    from replan_torch.envs.outcomes import catch_outcomes

    cfg = CatchingConfig()
    env = BallCatchingEnv(n_envs=24, n_plans=3, domain="lab", seed=2, nthread=1)
    policy = ReplanningPolicy(3, 7, 3, False, cfg.initial_params(), 0.02, "add")
    with torch.no_grad():
        last = env.rollout(3, policy, break_when_any_done=False)["next"][:, -1]
    env.close()
    touched, entered, out, caught = (last[k].squeeze(-1) > 0 for k in ("touched", "entered", "bounced_out", "caught"))
    assert bool((out == (entered & ~caught)).all()) and bool((caught <= entered).all())
    assert bool((entered <= touched).all())  # no way into the cup and out again without a touch
    assert bool(touched.any()) and float(last["min_distance"][touched].max()) < 0.08  # a touch is near the cup
    rates = catch_outcomes(last)
    assert rates["touch_rate"] == pytest.approx(float(touched.double().mean()), abs=1e-6)
    assert rates["entry_rate"] >= rates["catch_rate"] and rates["bounce_out_rate"] == pytest.approx(
        rates["entry_rate"] - rates["catch_rate"], abs=1e-6
    )
    # The contact sensor reads a contact only while the ball touches the cup (a drop into the hard cup).
    sc = dataclasses.replace(CatchSceneConfig(), cup_solref=CUPS["hard"])
    sim = BatchedMuJoCo(mujoco.MjModel.from_xml_string(ball_catching_mjcf(sc)), nthread=1)
    q = prepare(cfg).catch_q.numpy()
    data = mujoco.MjData(sim.model)
    data.qpos[:7] = q
    mujoco.mj_kinematics(sim.model, data)
    state = sim.default_state()
    state[1:8], state[8:11] = q, data.site("cup_opening").xpos + np.array([0.0, 0.0, 0.2])
    seg = sim.run(state[None], np.tile(q, (1, 600, 1)))
    sim.close()
    contact = seg.sensors[0, :, 23] > 0
    assert not contact[:300].any() and contact.any()  # free fall for 0.15 s (17 cm), then the cup


def test_the_cup_and_the_band_are_options_of_the_task():
    from replan_torch.envs.ball_catching.task import catching_config
    from replan_torch.trainers.build import make_env

    cfg = TrialConfig.make("ball_catching", replan_mode="add", n_plans=3, cup="compliant", safe_band="box")
    env = make_env(cfg, 2, 0)
    assert env.config.scene.cup_solref == CUPS["compliant"] and env.config.safe_band == "box"
    env.close()
    assert catching_config() == CatchingConfig()  # the defaults: the hard cup, the "edge" band (the stored runs')
    with pytest.raises(ValueError, match="cup must be one of"):
        catching_config("glass")
    with pytest.raises(ValueError, match="safe_band must be one of"):
        catching_config(safe_band="wide")


def test_the_funnel_says_which_step_loses_the_balls():
    from replan_torch.envs.ball_catching.funnel import catch_funnel, catch_points, reachable

    cfg = CatchingConfig()
    task = prepare(cfg)
    from replan_torch.robots.wam import WAMToolKinematics

    sc = cfg.scene
    tool = WAMToolKinematics(sc.robot_base, "floor", sc.opening_offset, axis=2)
    inside = tool(task.catch_q[None])[0]  # the catch pose lies inside the box
    corner = tool((task.start_q + 1.5 * cfg.joint_range)[None])[0]  # beyond it on every joint
    far = inside + torch.tensor([[0.0, 0.0, 0.5]], dtype=torch.float64)
    ok, d = reachable(cfg, torch.stack([inside, corner, far]))
    assert ok.tolist() == [True, False, False] and float(d[0]) < 1e-4 and float(d[2]) > 0.3
    env = BallCatchingEnv(n_envs=12, n_plans=3, domain="lab", seed=4, nthread=1)
    with pytest.raises(ValueError, match="reset it"):
        catch_points(env)
    policy = ReplanningPolicy(3, 7, 3, False, cfg.initial_params(), 0.02, "add")
    f = catch_funnel(env, policy)
    points = catch_points(env)
    env.close()
    assert points.shape == (12, 1, 3)
    assert np.allclose(points[:, 0, 0].numpy(), 0.8, atol=0.01)  # on the catch disc's plane
    assert 0 < f["reachable"] < 1  # the disc is wider than the box reaches
    assert f["caught"] <= f["entered"] <= 1 and f["lost"]["reach"] == pytest.approx(1 - f["reachable"])
    assert f["weakest"] == max(f["lost"], key=f["lost"].get)


def test_a_stored_configuration_from_before_the_cup_and_band_options_reads_as_it_ran():
    """Today's defaults are the compliant cup and the worst-case band; a configuration stored
    before those options (neither key) is read with the hard cup and the edge band it ran with,
    and one that names them keeps them."""
    from replan_torch.trainers.configs import TrialConfig

    fresh = TrialConfig.make("ball_catching", name="x")
    assert (fresh.cup, fresh.safe_band) == ("compliant", "worst")
    stored = {k: v for k, v in fresh.to_dict().items() if k not in ("cup", "safe_band")}
    old = TrialConfig.from_dict(stored, strict=False)
    assert (old.cup, old.safe_band) == ("hard", "edge")
    assert old.identity() != fresh.identity()  # a checkpoint of the old run does not resume as a new one
    named = TrialConfig.from_dict(fresh.to_dict(), strict=False)
    assert (named.cup, named.safe_band) == ("compliant", "worst")
