"""The Barrett WAM (7 DoF), written from its DH table (SPEC §6.2; Barrett WAM manual).

One table of numbers generates both the MuJoCo model (MJCF) and the URDF that
pytorch-kinematics reads, so the two cannot drift apart. Standard DH: frame ``i`` is
frame ``i-1`` times ``Rz(q_i) Tz(d_i) Tx(a_i) Rx(alpha_i)``; joint ``i`` turns about the
z axis of frame ``i-1``. In both files link ``i`` therefore carries joint ``i``, and link
``i+1`` is placed in it at ``(a_i, 0, d_i)`` turned by ``Rx(alpha_i)``. The geometry is
capsules between the frame origins (no third-party meshes).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import torch
from torch import Tensor

N_JOINTS = 7


# The same repository's table tennis file (software/wam_moveit/config/joint_limits_ping_pong.yaml)
# lowers the accelerations of joints 1-3 to 3.41, 5.25 and 8.5 rad/s^2 (about half; joint 4's
# is left empty there and is kept at 21.5 here): a stricter set for the same robot,
# ``WAMParams(accel_limit=STRICT_ACCEL_LIMIT)``.
STRICT_ACCEL_LIMIT = (3.41, 5.25, 8.5, 21.5, 84.0, 110.0, 100.0)


@dataclass(frozen=True)
class WAMParams:
    """DH table, limits and masses of the WAM (libbarrett values where SPEC names them)."""

    a: tuple[float, ...] = (0.0, 0.0, 0.045, -0.045, 0.0, 0.0, 0.0)
    alpha: tuple[float, ...] = (-math.pi / 2, math.pi / 2, -math.pi / 2, math.pi / 2, -math.pi / 2, math.pi / 2, 0.0)
    d: tuple[float, ...] = (0.0, 0.0, 0.55, 0.0, 0.3, 0.0, 0.0609)
    shoulder_height: float = 0.346
    lower: tuple[float, ...] = (-2.6, -2.0, -2.8, -0.9, -4.76, -1.6, -3.0)
    upper: tuple[float, ...] = (2.6, 2.0, 2.8, 3.1, 1.24, 1.6, 3.0)
    mass: tuple[float, ...] = (10.7677, 3.8749, 1.8023, 2.1727, 0.3566, 0.4092, 0.0755)
    torque_limit: tuple[float, ...] = (150.0, 125.0, 40.0, 60.0, 5.0, 5.0, 2.0)
    # Joint velocity (rad/s) and acceleration (rad/s^2) bounds of the commanded trajectory.
    # Barrett publishes no per-joint figures (its manual gives position and torque limits;
    # its safety board trips at 1 m/s measured 350 mm from the elbow, configurable). These are
    # the planning limits of a public WAM MoveIt configuration, CORE Robotics Lab's
    # Wheelchair-Tennis-Robot (software/wam_moveit/config/joint_limits.yaml), not measured
    # figures: that file is used with default velocity and acceleration scaling factors of 0.5,
    # so its robot was planned at half these unless a request asked for more. They are the
    # fastest published set found (the OpenWAM driver's defaults, 2.5 rad/s, are slower); a
    # stricter set is STRICT_ACCEL_LIMIT.
    velocity_limit: tuple[float, ...] = (3.5, 6.3, 10.0, 10.0, 24.0, 19.0, 27.0)
    accel_limit: tuple[float, ...] = (6.82, 11.5, 17.0, 21.5, 84.0, 110.0, 100.0)
    # PD gains of the position servos: chosen for this simulation, not from the manual.
    kp: tuple[float, ...] = (900.0, 2500.0, 600.0, 500.0, 50.0, 50.0, 8.0)
    kd: tuple[float, ...] = (10.0, 20.0, 5.0, 2.0, 0.5, 0.5, 0.05)
    link_radius: tuple[float, ...] = field(default=(0.08, 0.07, 0.06, 0.05, 0.045, 0.04, 0.03))

    @property
    def limits(self) -> tuple[Tensor, Tensor]:
        return torch.tensor(self.lower, dtype=torch.float64), torch.tensor(self.upper, dtype=torch.float64)


def _fmt(values) -> str:
    return " ".join(f"{v:.10g}" for v in values)


def _quat_rx(angle: float) -> tuple[float, float, float, float]:
    return (math.cos(angle / 2), math.sin(angle / 2), 0.0, 0.0)


def _capsule(i: int, p: WAMParams) -> str:
    """A capsule from the origin of link ``i``'s frame to the next frame's origin."""
    a, d = p.a[i], p.d[i]
    length = math.hypot(a, d)
    r = p.link_radius[i]
    if length < 1e-9:  # the joints of the shoulder and wrist share an origin: a sphere
        return f'<geom name="link{i + 1}_geom" type="sphere" size="{r:.4g}" mass="{p.mass[i]:.6g}"/>'
    return (
        f'<geom name="link{i + 1}_geom" type="capsule" fromto="0 0 0 {a:.10g} 0 {d:.10g}" '
        f'size="{r:.4g}" mass="{p.mass[i]:.6g}"/>'
    )


def _motor_limit(p: WAMParams, i: int) -> str:
    """Joint ``i``'s motor torque bound on the sum of its actuators and its gravity compensation."""
    t = p.torque_limit[i]
    return f' actuatorgravcomp="true" actuatorfrclimited="true" actuatorfrcrange="{-t:.6g} {t:.6g}"'


def wam_body_xml(
    p: WAMParams | None = None,
    mount: str = "floor",
    tool: str = "",
    pos=(0.0, 0.0, 0.0),
    gravcomp: bool = False,
    limit_solref: str | None = None,
    gravity_in_limits: bool = False,
) -> str:
    """The WAM's kinematic tree as an MJCF ``<body>`` element.

    Args:
        p: the robot's numbers.
        mount: ``"floor"`` (base below the shoulder, z up) or ``"ceiling"`` (hanging,
            turned upside down about x).
        tool: MJCF inside the last link, expressed in the end-effector frame (frame 7),
            e.g. a racket or a cup.
        pos: position of the base in the world.
        gravcomp: compensate the links' weight (the WAM's controller does). MuJoCo applies it
            as a passive force, outside the actuators' torque limits, unless ``gravity_in_limits``.
        gravity_in_limits: make the compensation part of each joint's motor torque, as on the
            robot, where the controller adds it to the servo's command and the motor's limit
            bounds the sum: MuJoCo's ``actuatorgravcomp`` with the joint's ``actuatorfrcrange``
            at the torque limit, so that servo plus compensation never exceed it.
        limit_solref: MuJoCo ``solreflimit`` of the joint stops at ``p.lower``/``p.upper``
            (time constant and damping ratio; MuJoCo's default ``"0.02 1"`` lets a fast joint
            sink far into its stop).
    """
    p = p or WAMParams()
    if mount not in ("floor", "ceiling"):
        raise ValueError(f"mount must be 'floor' or 'ceiling', got {mount!r}")
    quat = (1.0, 0.0, 0.0, 0.0) if mount == "floor" else (0.0, 1.0, 0.0, 0.0)
    comp = ' gravcomp="1"' if gravcomp else ""
    stop = f' solreflimit="{limit_solref}"' if limit_solref else ""  # how hard the joint stops are
    if gravity_in_limits and not gravcomp:
        raise ValueError("gravity_in_limits needs gravcomp=True")
    lines = [
        f'<body name="wam_base" pos="{_fmt(pos)}" quat="{_fmt(quat)}">',
        '<geom name="base_geom" type="cylinder" size="0.1 0.05" pos="0 0 0.05" mass="10"/>',
        f'<body name="link1" pos="0 0 {p.shoulder_height:.10g}"{comp}>',
    ]
    for i in range(N_JOINTS):
        lines += [
            f'<joint name="j{i + 1}" type="hinge" axis="0 0 1" range="{p.lower[i]:.10g} {p.upper[i]:.10g}" '
            f'limited="true"{stop}{_motor_limit(p, i) if gravity_in_limits else ""} armature="0.01" damping="0.1"/>',
            _capsule(i, p),
        ]
        child = f'pos="{p.a[i]:.10g} 0 {p.d[i]:.10g}" quat="{_fmt(_quat_rx(p.alpha[i]))}"'
        if i + 1 < N_JOINTS:
            lines.append(f'<body name="link{i + 2}" {child}{comp}>')
        else:
            lines.append(f'<body name="ee" {child}{comp}><site name="ee_site" size="0.01"/>{tool}</body>')
    lines += ["</body>"] * N_JOINTS + ["</body>"]
    return "\n".join(lines)


def wam_actuators_xml(p: WAMParams | None = None, ctrl_limited: bool = True) -> str:
    """Position servos (PD in the setpoint) with the WAM's torque limits.

    A servo applies ``kp (u - q) - kd qdot``. With ``u = q_d + (kd / kp) qdot_d`` that is
    PD tracking of a desired velocity too (:func:`servo_command`); such commands may leave
    the joint range, so ``ctrl_limited=False`` lifts the control range.
    """
    p = p or WAMParams()
    return "\n".join(
        f'<position name="servo{i + 1}" joint="j{i + 1}" kp="{p.kp[i]:.6g}" kv="{p.kd[i]:.6g}" '
        + (f'ctrlrange="{p.lower[i]:.10g} {p.upper[i]:.10g}" ' if ctrl_limited else 'ctrllimited="false" ')
        + f'forcerange="{-p.torque_limit[i]:.6g} {p.torque_limit[i]:.6g}" forcelimited="true"/>'
        for i in range(N_JOINTS)
    )


def limit_rate(
    q_target: Tensor,
    qd_target: Tensor,
    q0: Tensor,
    qd0: Tensor,
    p: WAMParams | None = None,
    dt: float = 0.002,
    catch_up: int = 10,
    box: tuple[Tensor, Tensor] | None = None,
) -> tuple[Tensor, Tensor, Tensor]:
    """The commanded trajectory that follows ``q_target, qd_target [B, T, 7]`` as closely as
    the joint velocity and acceleration limits allow, from the command state ``q0, qd0 [B, 7]``.

    Each control step asks for the target's velocity plus a correction that closes the
    position error over ``catch_up`` steps (a first-order follower: no chatter after a
    limit let go), but never faster than it could still brake to a stop at the target
    (``sqrt(2 a |e|)``: no overshoot), bounded by the acceleration limit around the previous
    velocity and by the velocity limit. A target that respects the limits (``q_t = q_{t-1} + dt qd_t``, as the
    DMP integrates) is returned unchanged. Returns positions and velocities ``[B, T, 7]``
    and which steps a limit changed ``[B, T]``.

    ``box = (low, high)``: also never head for a bound faster than the joint can still stop
    before it at its acceleration limit (``v dt + v^2 / 2a <= distance``), so that the command
    stays inside the box however the target leaves it, and brakes smoothly instead of being
    cut; the bound wins over the acceleration limit should the two disagree.
    """
    p = p or WAMParams()
    vmax = torch.tensor(p.velocity_limit, dtype=q_target.dtype)
    amax = torch.tensor(p.accel_limit, dtype=q_target.dtype)
    grad = torch.is_grad_enabled() and any(t.requires_grad for t in (q_target, qd_target, q0, qd0))
    if q_target.dtype == torch.float64 and q_target.device.type == "cpu" and not grad:
        return _limit_rate_numpy(q_target, qd_target, q0, qd0, vmax, amax, dt, catch_up, box)
    dv = amax * dt
    q, qd = q0.to(q_target.dtype), qd0.to(q_target.dtype)
    qs, qds, hit = [], [], []
    for t in range(q_target.shape[-2]):  # a recursion in time; batched over episodes and joints
        v_t = qd_target[..., t, :]
        err = q_target[..., t, :] - q - dt * v_t
        closing = torch.minimum(err.abs() / (catch_up * dt), torch.sqrt(2 * amax * err.abs()))
        want = v_t + torch.sign(err) * closing
        v = torch.minimum(torch.maximum(want, qd - dv), qd + dv).clamp(-vmax, vmax)
        if box is not None:  # the largest speed towards each bound that still stops before it
            room_hi, room_lo = (box[1] - q).clamp_min(0.0), (q - box[0]).clamp_min(0.0)
            stop_hi = -amax * dt + torch.sqrt((amax * dt) ** 2 + 2 * amax * room_hi)
            stop_lo = -amax * dt + torch.sqrt((amax * dt) ** 2 + 2 * amax * room_lo)
            v = torch.minimum(torch.maximum(v, -stop_lo), stop_hi)
        hit.append(((v - want).abs() > 1e-9).any(-1))
        q, qd = q + v * dt, v
        qs.append(q)
        qds.append(v)
    return torch.stack(qs, -2), torch.stack(qds, -2), torch.stack(hit, -1)


def _limit_rate_numpy(
    q_target: Tensor,
    qd_target: Tensor,
    q0: Tensor,
    qd0: Tensor,
    vmax: Tensor,
    amax: Tensor,
    dt: float,
    catch_up: int,
    box: tuple[Tensor, Tensor] | None,
) -> tuple[Tensor, Tensor, Tensor]:
    """:func:`limit_rate` in float64 on NumPy views, its operations in its order (the square roots
    torch's: its vectorised square root is not NumPy's to the bit), into preallocated outputs:
    the same numbers at a fraction of torch's per-operation cost on ``[B, 7]``."""
    steps, d = q_target.shape[-2:]
    lead = torch.broadcast_shapes(q_target.shape[:-2], qd_target.shape[:-2], q0.shape[:-1], qd0.shape[:-1])

    def time_major(x: Tensor) -> np.ndarray:  # each step's rows contiguous
        return np.ascontiguousarray(
            x.to(torch.float64).expand(*lead, steps, d).reshape(-1, steps, d).numpy().transpose(1, 0, 2)
        )

    target, speed = time_major(q_target), time_major(qd_target)
    n = target.shape[1]
    q = q0.to(torch.float64).expand(*lead, d).reshape(n, d).numpy()
    qd = qd0.to(torch.float64).expand(*lead, d).reshape(n, d).numpy()
    # The constants as limit_rate computes them.
    dv, two_amax, neg_vmax = (amax * dt).numpy(), (2 * amax).numpy(), (-vmax).numpy()
    vmax_np, close_dt = vmax.numpy(), catch_up * dt
    if box is not None:
        high = box[1].to(torch.float64).expand(*lead, d).reshape(n, d).numpy()
        low = box[0].to(torch.float64).expand(*lead, d).reshape(n, d).numpy()
        neg_amax_dt, amax_dt_sq = (-amax * dt).numpy(), ((amax * dt) ** 2).numpy()
    qs, qds, wants = np.empty((steps, n, d)), np.empty((steps, n, d)), np.empty((steps, n, d))
    dt_speed = dt * speed  # each step's dt v_t
    err, a, b = np.empty((n, d)), np.empty((n, d)), np.empty((n, d))
    a_t = torch.from_numpy(a)
    for t in range(steps):  # a recursion in time; batched over episodes and joints
        want, v = wants[t], qds[t]
        np.subtract(target[t], q, out=err)
        np.subtract(err, dt_speed[t], out=err)  # err = q_target - q - dt v_t
        np.abs(err, out=a)
        np.divide(a, close_dt, out=b)
        np.multiply(two_amax, a, out=a)
        torch.sqrt(a_t, out=a_t)
        np.minimum(b, a, out=b)  # closing >= 0: sign(err) closing is closing with err's sign
        np.copysign(b, err, out=a)
        np.add(speed[t], a, out=want)
        np.clip(want, qd - dv, qd + dv, out=v)  # max then min, as limit_rate's
        np.clip(v, neg_vmax, vmax_np, out=v)
        if box is not None:  # the largest speed towards each bound that still stops before it
            for upper, stop in ((True, b), (False, a)):  # stop_hi into b, then stop_lo into a
                np.subtract(high, q, out=a) if upper else np.subtract(q, low, out=a)
                np.maximum(a, 0.0, out=a)  # the room to the bound
                np.multiply(two_amax, a, out=a)
                np.add(amax_dt_sq, a, out=a)
                torch.sqrt(a_t, out=a_t)
                np.add(neg_amax_dt, a, out=stop)
            np.negative(a, out=a)
            np.maximum(v, a, out=v)
            np.minimum(v, b, out=v)
        np.multiply(v, dt, out=a)
        np.add(q, a, out=qs[t])
        q, qd = qs[t], v
    hit = (np.abs(qds - wants) > 1e-9).any(-1).T
    out = (*lead, steps)

    def batch_major(x: np.ndarray) -> Tensor:
        return torch.from_numpy(np.ascontiguousarray(x.transpose(1, 0, 2))).reshape(*out, d)

    return batch_major(qs), batch_major(qds), torch.from_numpy(np.ascontiguousarray(hit)).reshape(out)


def time_optimal_swing(displacement: Tensor, velocity: Tensor, p: WAMParams | None = None) -> Tensor:
    """The shortest time ``[..., 7]`` in which each joint, alone at its acceleration and velocity
    limits, moves from rest by ``displacement [..., 7]`` and arrives with ``velocity [..., 7]``:
    a lower bound on the duration of any swing within the limits (the slowest joint's).

    Bang-bang with a cruise at the velocity limit where needed. With ``d >= 0`` (signs flipped
    otherwise): the joint accelerates to a peak ``v_p = sqrt(a d + v^2 / 2)`` and brakes to ``v``,
    ``T = (2 v_p - v) / a`` (``T = (2 v_m - v) / a + (d - (2 v_m^2 - v^2) / 2a) / v_m`` when
    ``v_p`` exceeds the limit ``v_m``), unless ``v > sqrt(2 a d)``: then it cannot reach ``v``
    within ``d`` from rest and first backs up to ``-w``, ``w = sqrt((v^2 - 2 a d) / 2)``,
    ``T = (2 w + v) / a``. The cases meet at ``v = sqrt(2 a d)``, ``T = v / a``.

    Examples:
        >>> t = time_optimal_swing(torch.zeros(7), torch.tensor(WAMParams().accel_limit) * 0.1)
        >>> torch.allclose(t, torch.full((7,), 0.1 * (1 + 2**0.5), dtype=torch.float64))  # back up, then accelerate
        True
    """
    p = p or WAMParams()
    d, v = torch.as_tensor(displacement, dtype=torch.float64), torch.as_tensor(velocity, dtype=torch.float64)
    a = torch.tensor(p.accel_limit, dtype=torch.float64)
    vm = torch.tensor(p.velocity_limit, dtype=torch.float64)
    if bool((v.abs() > vm * (1 + 1e-12)).any()):
        raise ValueError(f"velocity exceeds the joint velocity limits {p.velocity_limit}: {v.tolist()}")
    flip = torch.where(d != 0, d.sign(), torch.where(v != 0, v.sign(), torch.ones_like(d)))
    d, v = d * flip, v * flip  # d >= 0 now
    vp = torch.sqrt(a * d + v**2 / 2)
    forward = (v <= 0) | (v**2 <= 2 * a * d)
    t_forward = (2 * vp - v) / a
    t_cruise = (2 * vm - v) / a + (d - (2 * vm**2 - v**2) / (2 * a)) / vm
    w = torch.sqrt(((v**2 - 2 * a * d) / 2).clamp_min(0.0))
    t_back = (2 * w + v) / a
    return torch.where(forward, torch.where(vp > vm, t_cruise, t_forward), t_back)


def servo_command(q_desired: Tensor, qd_desired: Tensor, p: WAMParams | None = None) -> Tensor:
    """The servo input ``u = q_d + (kd / kp) qdot_d`` that makes :func:`wam_actuators_xml`'s
    servos track a desired joint position *and* velocity (PD with velocity feed-forward)."""
    p = p or WAMParams()
    ratio = torch.tensor(p.kd, dtype=q_desired.dtype) / torch.tensor(p.kp, dtype=q_desired.dtype)
    return q_desired + ratio * qd_desired


def wam_mjcf(p: WAMParams | None = None, mount: str = "floor", tool: str = "", timestep: float = 0.002) -> str:
    """A complete MuJoCo model of the WAM alone (a floor or ceiling mount)."""
    p = p or WAMParams()
    base_z = 0.0 if mount == "floor" else 2.5
    return f"""<mujoco model="wam">
<compiler angle="radian" inertiafromgeom="true"/>
<option timestep="{timestep}" integrator="implicitfast" gravity="0 0 -9.81"/>
<worldbody>
{wam_body_xml(p, mount, tool, pos=(0.0, 0.0, base_z))}
</worldbody>
<actuator>
{wam_actuators_xml(p)}
</actuator>
</mujoco>"""


def wam_urdf(p: WAMParams | None = None) -> str:
    """The same kinematic chain as a URDF (for pytorch-kinematics); base frame = MJCF's ``wam_base``."""
    p = p or WAMParams()
    parts = ['<robot name="wam">', '<link name="wam_base"/>']
    parent = "wam_base"
    origin = f'xyz="0 0 {p.shoulder_height:.10g}" rpy="0 0 0"'
    for i in range(N_JOINTS):
        link = f"link{i + 1}"
        parts += [
            f'<link name="{link}"/>',
            f'<joint name="j{i + 1}" type="revolute"><parent link="{parent}"/><child link="{link}"/>'
            f'<origin {origin}/><axis xyz="0 0 1"/>'
            f'<limit lower="{p.lower[i]:.10g}" upper="{p.upper[i]:.10g}" effort="{p.torque_limit[i]:.6g}" '
            f'velocity="10"/></joint>',
        ]
        parent = link
        origin = f'xyz="{p.a[i]:.10g} 0 {p.d[i]:.10g}" rpy="{p.alpha[i]:.10g} 0 0"'
    parts += [
        '<link name="ee"/>',
        f'<joint name="ee_fixed" type="fixed"><parent link="link7"/><child link="ee"/><origin {origin}/></joint>',
        "</robot>",
    ]
    return "\n".join(parts)


class WAMKinematics:
    """Batched forward kinematics of the WAM in torch (pytorch-kinematics on :func:`wam_urdf`).

    Examples:
        >>> fk = WAMKinematics()
        >>> fk.ee_position(torch.zeros(4, 7)).shape
        torch.Size([4, 3])
    """

    def __init__(self, p: WAMParams | None = None, dtype: torch.dtype = torch.float64) -> None:
        import pytorch_kinematics as pk

        self.params = p or WAMParams()
        self.chain = pk.build_serial_chain_from_urdf(wam_urdf(self.params), "ee").to(dtype=dtype)
        self.dtype = dtype

    def ee_transform(self, q: Tensor) -> Tensor:
        """Homogeneous end-effector transforms ``[*, 4, 4]`` in the base frame for ``q [*, 7]``."""
        if q.shape[-1] != N_JOINTS:
            raise ValueError(f"q must have last dim {N_JOINTS}, got {tuple(q.shape)}")
        batch = q.shape[:-1]
        m = self.chain.forward_kinematics(q.reshape(-1, N_JOINTS).to(self.dtype)).get_matrix()
        return m.reshape(*batch, 4, 4)

    def ee_position(self, q: Tensor) -> Tensor:
        return self.ee_transform(q)[..., :3, 3]


class WAMToolKinematics:
    """A tool point and one of its axes in the world, for joint angles ``q [*, 7]``.

    Args:
        base: the base's position in the world.
        mount: ``"floor"`` or ``"ceiling"`` (as :func:`wam_body_xml`).
        offset: the tool point along the end-effector's z axis (m), e.g. a paddle's or a
            cup's centre.
        axis: the end-effector axis (0, 1, 2 = x, y, z) returned in world coordinates,
            e.g. a paddle's face normal or a cup's opening direction.
        p: the robot's numbers.
    """

    def __init__(self, base, mount: str = "floor", offset: float = 0.0, axis: int = 2, p: WAMParams | None = None):
        if mount not in ("floor", "ceiling"):
            raise ValueError(f"mount must be 'floor' or 'ceiling', got {mount!r}")
        if axis not in (0, 1, 2):
            raise ValueError(f"axis must be 0, 1 or 2, got {axis}")
        self.fk = WAMKinematics(p)
        self.params = self.fk.params
        self.base = torch.as_tensor(base, dtype=torch.float64)
        flip = (1.0, -1.0, -1.0) if mount == "ceiling" else (1.0, 1.0, 1.0)  # the ceiling mount is Rx(pi)
        self.rotation = torch.diag(torch.tensor(flip, dtype=torch.float64))
        self.offset, self.axis = float(offset), axis

    def __call__(self, q: Tensor) -> tuple[Tensor, Tensor]:
        m = self.fk.ee_transform(q)
        rot = self.rotation @ m[..., :3, :3]
        pos = self.base + (self.rotation @ m[..., :3, 3:4]).squeeze(-1) + self.offset * rot[..., :, 2]
        return pos, rot[..., :, self.axis]

    def jacobian(self, q: Tensor) -> Tensor:
        """``d(point, axis) / dq``: ``[6, 7]`` for one configuration ``q [7]``."""

        def f(x):
            pos, axis = self(x.unsqueeze(0))
            return torch.cat([pos[0], axis[0]])

        return torch.autograd.functional.jacobian(f, q)  # pytorch-kinematics' FK has no functorch rule

    def inverse(
        self, point: Tensor, direction: Tensor, q_ref: Tensor, restarts: int = 64, near: float = 1e-2
    ) -> Tensor:
        """Joint angles with the tool point on ``point [3]`` and its axis along ``direction
        [3]``, near ``q_ref``, inside the joint limits: the best of ``restarts`` L-BFGS runs
        (one batch) in coordinates that map onto the limits. The cost is the pose error in
        mm and centiradians squared plus ``near`` times ``|q - q_ref|^2``."""
        q, total, _, _ = self.inverse_all(point[None], direction[None], q_ref, restarts, near)
        return q[0, total[0].argmin()]

    def inverse_all(
        self, point: Tensor, direction: Tensor, q_ref: Tensor, restarts: int = 64, near: float = 1e-2
    ) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """:meth:`inverse` for ``point, direction [N, 3]`` at once, keeping every restart (they
        land on different points of the arm's self-motion): ``q [N, restarts, 7]``, the cost,
        the position error (m) and the axis error (``|axis - direction|``) ``[N, restarts]``."""
        lo, hi = self.params.limits
        n = point.shape[0]
        gen = torch.Generator().manual_seed(0)
        noise = 0.5 * torch.randn(n, restarts - 1, N_JOINTS, dtype=torch.float64, generator=gen)
        starts = torch.cat([q_ref.expand(n, 1, N_JOINTS), q_ref + noise], 1)
        z = torch.atanh((2 * (starts - lo) / (hi - lo) - 1).clamp(-0.95, 0.95)).requires_grad_(True)
        point, direction = point[:, None], direction[:, None]

        def cost(z):
            q = lo + (hi - lo) * (torch.tanh(z) + 1) / 2  # inside the limits by construction
            pos, axis = self(q)
            per = ((pos - point) / 0.001).pow(2).sum(-1) + ((axis - direction) / 0.01).pow(2).sum(-1)
            return per + near * (q - q_ref).pow(2).sum(-1), q, pos, axis

        opt = torch.optim.LBFGS([z], max_iter=300, line_search_fn="strong_wolfe", tolerance_grad=1e-12)

        def closure():
            opt.zero_grad()
            c = cost(z)[0].sum()
            c.backward()
            return c

        opt.step(closure)
        with torch.no_grad():
            total, q, pos, axis = cost(z)
        return q.detach(), total, (pos - point).norm(dim=-1), (axis - direction).norm(dim=-1)
