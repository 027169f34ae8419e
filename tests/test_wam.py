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
