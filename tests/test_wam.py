import mujoco
import numpy as np
import pytest
import torch

from replan_torch.robots.wam import WAMKinematics, WAMParams, limit_rate, wam_mjcf


def _mujoco_ee(model, data, q):
    out = np.empty((q.shape[0], 3))
    site = model.site("ee_site").id
    for i, qi in enumerate(q):
        data.qpos[:] = qi
        mujoco.mj_kinematics(model, data)
        out[i] = data.site_xpos[site]
    return out


@pytest.mark.parametrize("mount", ["floor", "ceiling"])
def test_torch_kinematics_matches_mujoco(mount):
    p = WAMParams()
    model = mujoco.MjModel.from_xml_string(wam_mjcf(p, mount=mount))
    data = mujoco.MjData(model)
    lo, hi = p.limits
    q = lo + (hi - lo) * torch.rand(1000, 7, dtype=torch.float64)
    ref = _mujoco_ee(model, data, q.numpy())
    base = model.body("wam_base")
    rot = np.empty(9)
    mujoco.mju_quat2Mat(rot, base.quat)
    fk = WAMKinematics(p)
    ee = fk.ee_position(q).numpy() @ rot.reshape(3, 3).T + base.pos  # base frame -> world
    assert np.abs(ee - ref).max() < 1e-5


def test_model_matches_the_table():
    p = WAMParams()
    model = mujoco.MjModel.from_xml_string(wam_mjcf(p))
    assert model.njnt == 7 and model.nu == 7
    np.testing.assert_allclose(model.jnt_range, np.stack([p.lower, p.upper], 1))
    masses = [model.body(f"link{i}").mass[0] for i in range(1, 8)]
    np.testing.assert_allclose(masses, p.mass, rtol=1e-6)
    np.testing.assert_allclose(model.actuator_forcerange[:, 1], p.torque_limit)
    # Zero configuration: the arm points straight up, the elbow offset cancels out.
    data = mujoco.MjData(model)
    mujoco.mj_kinematics(model, data)
    np.testing.assert_allclose(data.site_xpos[model.site("ee_site").id], [0, 0, 0.346 + 0.55 + 0.3 + 0.0609], atol=1e-9)
    with pytest.raises(ValueError, match="q must have last dim 7"):
        WAMKinematics(p).ee_position(torch.zeros(3, 6))


def test_the_rate_limit_brakes_for_a_box_instead_of_being_cut():
    p = WAMParams()
    dt, steps = 0.002, 400
    amax = torch.tensor(p.accel_limit, dtype=torch.float64)
    t = torch.arange(1, steps + 1, dtype=torch.float64)[:, None] * dt
    speed = torch.full((1, 7), 1.0, dtype=torch.float64)
    target = (t * speed)[None]  # leaves the box at 1 rad/s on every joint
    q0, qd0 = torch.zeros(1, 7, dtype=torch.float64), speed.clone()
    box = (torch.full((7,), -0.2, dtype=torch.float64), torch.full((7,), 0.2, dtype=torch.float64))
    q, qd, _ = limit_rate(target, speed.expand(1, steps, 7), q0, qd0, p, dt, box=box)
    assert float(q.max()) <= 0.2 + 1e-12 and float(q[0, -1].min()) > 0.2 - 1e-3  # stops at the bound
    # ... smoothly: the velocity never changes by more than the acceleration limit allows.
    dv = torch.cat([qd0[:, None], qd], 1).diff(dim=1).abs()
    assert bool((dv <= amax * dt + 1e-9).all())
    # Without the box the same target passes the bound (the test can fail).
    free, _, _ = limit_rate(target, speed.expand(1, steps, 7), q0, qd0, p, dt)
    assert float(free.max()) > 0.5


def test_gravity_compensation_counts_inside_the_torque_limits():
    """As on the robot, the compensation is part of the motor's torque: with a shoulder limit
    below the arm's weight it can no longer hold the arm (passive compensation outside the limit
    would), and the joint's motor torque never exceeds its limit."""
    from replan_torch.robots.wam import wam_actuators_xml, wam_body_xml

    def hold(p, inside):
        body = wam_body_xml(p, gravcomp=True, gravity_in_limits=inside)
        sensors = "".join(f'<jointactuatorfrc joint="j{i + 1}"/>' for i in range(7))
        xml = (
            '<mujoco><compiler angle="radian" inertiafromgeom="true"/><option timestep="0.002" '
            f'integrator="implicitfast"/><worldbody>{body}</worldbody><actuator>{wam_actuators_xml(p)}'
            f"</actuator><sensor>{sensors}</sensor></mujoco>"
        )
        model = mujoco.MjModel.from_xml_string(xml)
        data = mujoco.MjData(model)
        q0 = np.array([0.0, 1.2, 0.0, 1.0, 0.0, 0.0, 0.0])  # the upper arm near horizontal
        data.qpos[:], data.ctrl[:] = q0, q0
        torque = []
        for _ in range(500):
            mujoco.mj_step(model, data)
            torque.append(data.sensordata.copy())
        return np.abs(data.qpos - q0).max(), np.abs(np.array(torque)).max(0)

    weak = WAMParams(torque_limit=(150.0, 10.0, 40.0, 60.0, 5.0, 5.0, 2.0))
    drift_out, _ = hold(weak, inside=False)
    drift_in, torque = hold(weak, inside=True)
    assert drift_out < 0.02 and drift_in > 0.2  # outside the limit the weight is held for free
    assert (torque <= np.array(weak.torque_limit) * (1 + 1e-9)).all()
    drift, torque = hold(WAMParams(), inside=True)  # the real limits hold it
    assert drift < 0.02 and torque[1] > 10.0  # the shoulder carries the arm's weight
    with pytest.raises(ValueError, match="gravity_in_limits"):
        wam_body_xml(gravcomp=False, gravity_in_limits=True)


def test_the_time_optimal_swing_is_bang_bang_and_its_cases_meet():
    from replan_torch.robots.wam import time_optimal_swing

    p = WAMParams()
    a, vm = torch.tensor(p.accel_limit, dtype=torch.float64), torch.tensor(p.velocity_limit, dtype=torch.float64)
    # From rest to rest over d: the triangle, 2 sqrt(d / a), where its peak stays under the limit.
    d = 0.1 * vm**2 / a
    assert torch.allclose(time_optimal_swing(d, torch.zeros(7), p), 2 * torch.sqrt(d / a))
    # Accelerating all the way to v over exactly v^2 / 2a takes v / a: the forward and back-up cases meet.
    v = 0.5 * vm
    d_edge = v**2 / (2 * a)
    for eps in (-1e-12, 0.0, 1e-12):  # (the back-up time grows as the square root of the shortfall)
        assert torch.allclose(time_optimal_swing(d_edge + eps, v, p), v / a, atol=1e-5)
    # A long move cruises at the velocity limit: accelerate, cruise, brake to rest.
    d_long = 4 * vm**2 / a
    expected = 2 * vm / a + (d_long - vm**2 / a) / vm
    assert torch.allclose(time_optimal_swing(d_long, torch.zeros(7), p), expected)
    # Mirror images take as long; the bound is monotone in the distance at rest-to-rest.
    assert torch.equal(time_optimal_swing(-d, -v, p), time_optimal_swing(d, v, p))
    assert (time_optimal_swing(2 * d, torch.zeros(7), p) > time_optimal_swing(d, torch.zeros(7), p)).all()
    # The bound is a bound: the rate limiter cannot bring a joint to (d, v) sooner.
    T = float(time_optimal_swing(d_edge, v, p)[0])
    steps = int(T / 0.002) - 3
    target_q = torch.zeros(1, steps, 7, dtype=torch.float64) + d_edge
    q, qd, _ = limit_rate(target_q, v.expand(1, steps, 7), torch.zeros(1, 7), torch.zeros(1, 7), p, 0.002)
    assert float(qd[0, -1, 0]) < float(v[0]) or float(q[0, -1, 0]) < float(d_edge[0]) - 1e-6
    with pytest.raises(ValueError, match="velocity limits"):
        time_optimal_swing(torch.zeros(7), 2 * vm, p)
