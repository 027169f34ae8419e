"""Ball catching with additive replanning and domain transfer (thesis §5.4; SPEC §6.3).

A thrower about 3 m in front of a floor-mounted WAM throws a table tennis ball; the robot
must catch it in a cup on its end-effector. About 0.5 s pass from the first detection (the
release) to the catch. The camera's frames are filtered by the EKF of
:mod:`replan_torch.robots.ball_filter`; the context of every planning step is the filtered ball
position (3 numbers). The policy's action is the DMP goal (7 joint angles) and replanning
*adds* to it (``g_k = g_{k-1} + a_k``), so ``d_theta = 7``, ``d_c = 3`` and with ``rho = 3``
the policy has 3 x (7 x 3 + 7) = 84 parameters, as in the thesis. The servo setpoints are
limited to +-10 degrees around the start configuration (§5.4); how often the limit is hit
and the torque peaks are reported. The movement starts when the filtered ball crosses the
plane ``x = trigger_x`` (where the nominal throw is ``pre_catch`` before the catch), as on
the thesis's robot, so a slow throw starts the arm later and a fast one earlier.

Throws: a throw model (:class:`Thrower`: a release point, a catch point drawn uniformly in
a disc of 0.5 m diameter in front of the robot, a flight time, the release velocity that
connects them under drag, and release noise) and a dataset of 100 throws recorded once
from it (:func:`write_throws`, shipped as ``envs/data/ball_catching_throws.csv``).

Domains (:class:`CatchDomain`, :func:`make_domain`): ``pretrain`` (the recorded throws,
the camera at 1 cm, no lag, nominal servo gains) and ``deploy`` (the gap the thesis names
between the lab and the real robot: a human thrower whose throws are shifted but overlap
the recorded ones, a noisier camera, one frame of lag, a filter tuned for the lab's camera,
softer servos), and each part of that shift alone.

Reward (at the last step): ``-(d / 0.1)^2 + 0.5 * caught``, ``d`` the closest distance of
the ball's centre to the centre of the cup's opening; ``caught``: the ball ends inside the
cup. The last step also reports ``min_distance``, ``limit_hit``, ``peak_torque`` (the
largest joint torque over the torque limit, constraint torques included), ``stop_torque``,
``torque_saturated``, ``torque_jump``, ``max_excursion``, ``box_reached``, ``jerk_rms``
(§6's motion metrics, :mod:`replan_torch.envs.motion`), ``touched``, ``entered``,
``bounced_out`` (the catch's steps: :func:`~replan_torch.envs.ball_catching.funnel.catch_funnel`)
and ``unstable``. Where the box cuts the
(rate-limited) trajectory the desired velocity is zero, as on the thesis's robot; the box
bounds the command, not the joints (they keep the WAM's ranges), and the torque-limited servo,
its gravity compensation inside the limit, does the braking. The env's ``bound`` picks that
box or one of the alternatives of thesis §6 (:data:`BOUNDS`).
"""

from __future__ import annotations

import csv
import functools
import itertools
import math
from dataclasses import dataclass, field, replace
from pathlib import Path

import mujoco
import numpy as np
import torch
from torch import Tensor

from replan_torch.dmp import DMP
from replan_torch.robots.ball_filter import BallModel, aim_velocity, ballistic_step
from replan_torch.robots.wam import N_JOINTS, WAMParams, WAMToolKinematics, limit_rate, servo_command
from replan_torch.safe_dmp import SafeDMP, safe_band_half_width, servo_excursion_bound, worst_commands

from ..ball_task import BallTaskEnv, cut_at, quintic
from ..motion import continued, excursion, jerk_squares, largest_jump, peak, reached, root_mean, saturated
from ..mujoco_batch import BatchedMuJoCo, Segment
from .choices import BOUNDS, DOMAINS, SAFE_BANDS
from .scene import CatchSceneConfig, ball_catching_mjcf

EPISODE_INFO = (
    "caught",
    "min_distance",
    "limit_hit",
    "peak_torque",
    "stop_torque",
    "torque_saturated",
    "torque_jump",
    "max_excursion",
    "box_reached",
    "jerk_rms",
    "touched",
    "entered",
    "bounced_out",
    "unstable",
)
THROWS_FILE = Path(__file__).resolve().parents[1] / "data" / "ball_catching_throws.csv"


def air_drag(radius: float, mass: float, drag_coefficient: float = 0.47, air_density: float = 1.2) -> float:
    """``k = rho C_d A / (2 m)`` of ``dv/dt = g - k |v| v`` for a sphere."""
    return air_density * drag_coefficient * math.pi * radius**2 / (2 * mass)


@dataclass(frozen=True)
class Thrower:
    """A throw model: release point ``N(release, release_std^2)``, a catch point uniform in
    a disc of ``catch_radius`` (in the plane ``x = catch_point.x``), a flight time uniform in
    ``flight_time``, the drag-aware release velocity that connects them, plus
    ``velocity_std`` of release noise (no spin)."""

    release: tuple[float, float, float] = (3.0, 0.0, 1.3)
    release_std: float = 0.03
    catch_point: tuple[float, float, float] = (0.8, 0.0, 1.3)
    catch_radius: float = 0.25
    flight_time: tuple[float, float] = (0.48, 0.52)
    velocity_std: float = 0.05

    def sample(self, n: int, gen: torch.Generator, drag: float) -> tuple[Tensor, Tensor]:
        """Release positions and velocities ``[n, 3]``."""
        f64 = torch.float64
        release = torch.tensor(self.release, dtype=f64) + self.release_std * torch.randn(n, 3, generator=gen, dtype=f64)
        r = self.catch_radius * torch.rand(n, generator=gen, dtype=f64).sqrt()  # uniform in the disc
        phi = 2 * math.pi * torch.rand(n, generator=gen, dtype=f64)
        target = torch.tensor(self.catch_point, dtype=f64).expand(n, 3).clone()
        target[:, 1] += r * phi.cos()
        target[:, 2] += r * phi.sin()
        lo, hi = self.flight_time
        t = lo + (hi - lo) * torch.rand(n, generator=gen, dtype=f64)
        model = BallModel(drag=drag, bounce_height=-1e9)
        velocity = aim_velocity(release, target, t, model)
        velocity = velocity + self.velocity_std * torch.randn(n, 3, generator=gen, dtype=f64)
        return release, velocity


@dataclass(frozen=True)
class CatchDomain:
    """Where the throws come from and how the robot perceives and moves."""

    throws: str = "dataset"  # "dataset": the recorded throws; "model": fresh throws of the thrower
    thrower: Thrower = field(default_factory=Thrower)
    meas_std: float = 0.01
    camera_lag: int = 0  # camera frames between a measurement and its use by the policy
    gain_scale: float = 1.0  # servo gains relative to the nominal ones
    filter_meas_std: float | None = None  # the noise the filter assumes (None: the camera's true one)


def make_domain(name: str) -> CatchDomain:
    """The named domains of the transfer experiment (module docstring).

    ``deploy`` models the gap between the lab and the real robot that the thesis names (a
    human's throws vary, the tracking filter differs, so does the robot): a thrower of the
    same kind standing 5 cm to the side and 3 cm lower, less consistent, with a wider spread
    of flight times (shifted, but overlapping the recorded throws); a camera at 2 cm whose
    estimates reach the policy one frame late, tracked by a filter still tuned for the lab's
    1 cm; servos at 85 % of the gains. ``deploy-thrower``, ``deploy-camera``,
    ``deploy-lag``, ``deploy-filter`` and ``deploy-servos`` apply one part of that shift
    alone (fresh throws of the recorded thrower otherwise), to measure what each costs;
    ``lab`` is the pretraining domain on fresh throws of the recorded thrower, the held-out
    reference those parts are measured against.
    """
    lab = Thrower()
    human = Thrower(release=(3.0, 0.05, 1.27), release_std=0.05, flight_time=(0.46, 0.54), velocity_std=0.08)
    parts = {
        "pretrain": CatchDomain(),
        "lab": CatchDomain(throws="model", thrower=lab),
        "deploy": CatchDomain(
            throws="model", thrower=human, meas_std=0.02, camera_lag=1, gain_scale=0.85, filter_meas_std=0.01
        ),
        "deploy-thrower": CatchDomain(throws="model", thrower=human),
        "deploy-camera": CatchDomain(throws="model", thrower=lab, meas_std=0.02),
        "deploy-lag": CatchDomain(throws="model", thrower=lab, camera_lag=1),
        "deploy-filter": CatchDomain(throws="model", thrower=lab, meas_std=0.02, filter_meas_std=0.01),
        "deploy-servos": CatchDomain(throws="model", thrower=lab, gain_scale=0.85),
    }
    if name not in parts:
        raise ValueError(f"domain must be one of {tuple(parts)}, got {name!r}")
    return parts[name]


@dataclass(frozen=True)
class CatchingConfig:
    """Constants of the task (times in seconds, lengths in metres)."""

    scene: CatchSceneConfig = field(default_factory=CatchSceneConfig)
    nominal_flight_time: float = 0.5
    pre_catch: float = 0.35  # the first plan, after 15 camera frames
    last_replan_lead: float = 0.12
    end_after_catch: float = 0.25  # the ball settles in the cup or falls past it
    control_dt: float = 0.002
    camera_dt: float = 0.01
    filter_accel_std: float = 0.5
    joint_range: float = math.radians(10.0)  # around the start configuration
    # SafeDMP's soft margin, a share of the box's half-width: all of it, because the output
    # brakes over the margin and the WAM's shoulder (6.8 rad/s^2) needs ~10 degrees to stop
    # from 1.5 rad/s; a narrower margin asks for more and the rate limit then overshoots the box.
    safe_margin: float = 1.0
    safe_attraction: float = 1.0  # SafeDMP's pull back into the box, a multiple of the DMP's spring
    # SafeDMP's goal_reach: the goal its inner DMP sees stays within the band widened by this many
    # half-widths, so that far-out goals do not wind it up (learned goals lay a median 3.3 half-
    # widths out): with goals 6 half-widths out its output steps at most 2.5 % of the band per
    # control step (8.5 % without; the bound 3.1 %) and, held at a far goal, rests at tanh(1.5) =
    # 90 % of the half-width instead of pinned at the edge.
    safe_goal_reach: float = 1.0
    # SafeDMP's band inside the box, shrunk per joint by the servo's tracking error so that the
    # joints, which lag or overshoot the command by that much, stay in the box (safe_half_width):
    # "edge": by the error of the fastest approaches to the band's edge that bound="safe" commands,
    # measured on the band itself (1.0 to 1.9 degrees, 4.8 for the soft last wrist joint); "demo":
    # by the error while following the demonstration (a slow movement: under 0.04 degrees); "box":
    # not shrunk (the band is the box). "edge" and "demo" are measured with the nominal servos in
    # every domain: the band is part of the policy's DMP, saved with it and transferred unchanged
    # (far goals alternating sides at every camera frame carry the deployment's softer servos to
    # the box in 17 % of episodes). "worst": by the worst case over *every* command the safe DMP
    # can produce through the rate limit, for the nominal and for the softest servos of any
    # domain (safe_half_width): no command sequence carries a joint to the box. "worst" is the
    # default; the runs stored before it were made with "edge".
    safe_band: str = "worst"
    # "worst"'s room between the joints' worst-case excursion and the box (rad): the box_reached
    # criterion's 0.1 degree plus 0.1 degree for the servo's linearisation (the worst commands
    # simulated in the full scene stay within 0.05 degrees of the linear bound: worst_case_check).
    safe_guard: float = math.radians(0.2)
    approach: float = 0.015  # the demonstration moves the cup this far along its axis to the catch
    dmp_damping: float = 25.0
    dmp_alpha_s: float = 4.0
    n_basis: int = 8
    ik_reference: tuple[float, ...] = (0.0, 0.6, 0.0, 1.6, 0.0, 0.5, 0.0)
    distance_scale: float = 0.1
    catch_bonus: float = 0.5
    unstable_reward: float = -10.0

    def initial_params(self) -> Tensor:
        """The demonstration's DMP goal: the first sub-policy's initial mean (§4.2)."""
        return prepare(self).goal.clone()


@dataclass
class CatchPrepared:
    ball_model: BallModel
    start_q: Tensor
    catch_q: Tensor
    demo: Tensor  # [T, 7]
    dmp: DMP
    weights: Tensor
    goal: Tensor
    trigger_x: float  # the plane whose crossing by the filtered ball starts the movement


def make_dmp(cfg: CatchingConfig, safe_range: tuple[Tensor, Tensor] | None = None) -> DMP:
    """The arm's DMP; with ``safe_range = (low, high)`` the :class:`~replan_torch.SafeDMP` that
    keeps its output in that range shrunk per joint by the servo's tracking error
    (``cfg.safe_band``, :func:`servo_tracking_error`; same basis, so the imitated weights serve
    both)."""
    args = (
        N_JOINTS,
        cfg.n_basis,
        cfg.control_dt,
        cfg.pre_catch + cfg.end_after_catch,
        cfg.dmp_alpha_s,
        cfg.dmp_damping,
    )
    if safe_range is None:
        return DMP(*args)
    low, high = safe_range
    if cfg.safe_band != "box":  # inside the box by the servo's tracking error
        shrink = cfg.joint_range - safe_half_width(cfg)
        low, high = low + shrink, high - shrink
    return SafeDMP(
        *args,
        low=low,
        high=high,
        margin=cfg.safe_margin,
        attraction=cfg.safe_attraction,
        goal_reach=cfg.safe_goal_reach,
    )


@functools.lru_cache(maxsize=4)
def prepare(cfg: CatchingConfig) -> CatchPrepared:
    """Plan the demonstration for the nominal throw and imitate it (once per configuration)."""
    sc = cfg.scene
    ball_model = BallModel(drag=air_drag(sc.ball_radius, sc.ball_mass), bounce_height=-1e9)
    thrower = Thrower()
    release = torch.tensor(thrower.release, dtype=torch.float64)
    catch = torch.tensor(thrower.catch_point, dtype=torch.float64)
    v0 = aim_velocity(release, catch, cfg.nominal_flight_time, ball_model)
    state = torch.cat([release, v0])
    trigger_x = float(release[0])
    for step in range(round(cfg.nominal_flight_time / 0.002)):
        state = ballistic_step(state, 0.002, ball_model)
        if abs((step + 1) * 0.002 - (cfg.nominal_flight_time - cfg.pre_catch)) < 1e-9:
            trigger_x = float(state[0])  # where the nominal ball is when the movement starts
    axis = -state[3:] / state[3:].norm()  # the cup opens against the arriving ball
    tool = WAMToolKinematics(sc.robot_base, "floor", sc.opening_offset, axis=2)
    ref = torch.tensor(cfg.ik_reference, dtype=torch.float64)
    catch_q = tool.inverse(catch, axis, ref, restarts=32, near=10.0)
    # The start: the cup ``approach`` back along its axis, by the smallest joint motion
    # (pseudo-inverse steps), so that the catch lies well inside the +-10 degree box.
    start_q = catch_q.clone()
    for _ in range(3):
        pos, now = tool(start_q[None])
        error = torch.cat([catch - cfg.approach * axis - pos[0], axis - now[0]])
        start_q = start_q + torch.linalg.pinv(tool.jacobian(start_q)) @ error
    n1, n2 = round(cfg.pre_catch / cfg.control_dt), round(cfg.end_after_catch / cfg.control_dt)
    t1 = torch.arange(n1 + 1, dtype=torch.float64) * cfg.control_dt
    zero = torch.zeros(N_JOINTS, dtype=torch.float64)
    demo = torch.cat([quintic(start_q, zero, catch_q, zero, cfg.pre_catch, t1), catch_q.expand(n2, -1)])
    dmp = make_dmp(cfg)
    weights, goal = dmp.imitate(demo)
    return CatchPrepared(ball_model, start_q, catch_q, demo, dmp, weights, goal, trigger_x)


EDGE_DRAWS = 16  # random goal sides of the "edge" movement (each also mirrored)


def servo_tracking_error(
    cfg: CatchingConfig, movement: str = "demo", wam: WAMParams | None = None, half_width: Tensor | None = None
) -> Tensor:
    """The servo's largest tracking error ``|q - q_des|`` per joint (rad, ``[7]``) over a
    movement commanded through :func:`~replan_torch.robots.wam.servo_command` in the full scene
    (whatever :func:`~replan_torch.envs.ball_catching.scene.ball_catching_mjcf` builds for ``wam``, nominal by
    default), from rest at the start; ``q`` at the end of each control step against that step's
    setpoint. Cached per configuration.

    ``movement``: ``"demo"``, the demonstration (``prepare(cfg).demo``, its velocity the backward
    difference, as the DMP integrates). ``"edge"``, the fastest approaches to the band's edge that
    ``bound="safe"`` commands: the :class:`~replan_torch.SafeDMP` on the band ``start +-
    half_width`` (default the box, ``joint_range``; the configuration's margin, attraction and
    goal reach; the demonstration's weights), every joint's goal far outside on one side or the
    other at each of the env's three plans (the movement's start, then ``(pre_catch -
    last_replan_lead) / 2`` apart): the 8 sequences of sides for all joints alike and for
    alternate joints opposite, and :data:`EDGE_DRAWS` random sides per joint and plan, each also
    mirrored (48 movements; within 0.2 degrees of the largest errors of 256 random ones), through
    the rate limit that brakes for the band, as the env commands it: from rest to one edge, and
    across to the other at speed. The demonstration is slow (under 0.4 rad/s): its error
    (hundredths of a degree) says little about the edge, which a replanned movement reaches at
    speed (degrees).
    """
    hw = (
        None
        if half_width is None
        else tuple(torch.as_tensor(half_width, dtype=torch.float64).expand(N_JOINTS).tolist())
    )
    return torch.tensor(_tracking_error(cfg, movement, wam or WAMParams(), hw), dtype=torch.float64)


def safe_half_width(cfg: CatchingConfig, wam: WAMParams | None = None) -> Tensor:
    """The half-widths ``[7]`` (rad) of bound="safe"'s band around the start, by ``cfg.safe_band``:
    ``"worst"``: the widest band whose worst-case joint excursion over every command the safe DMP
    can produce stays ``cfg.safe_guard`` inside the box, for every servo of :func:`servo_sets`
    (``wam`` ignored; :func:`worst_case_bound`); ``"box"``: ``joint_range``; ``"demo"``: less the
    demonstration's tracking error; ``"edge"``:
    a band ``h`` whose own "edge" tracking error :func:`servo_tracking_error` fits between it and
    the box, ``h + E(h) <= joint_range`` (measured). The error depends on the band (a wider band
    is approached faster; it is roughly constant for the shoulder and elbow, proportional to ``h``
    for the soft wrist), so ``h`` is found by secant steps on ``h + E(h) = 0.98 joint_range``
    for the joints not yet inside, the first assuming ``E`` proportional to ``h`` (at most 6
    rounds; 3 for the nominal WAM). Cached per configuration."""
    # the cup's contact does not move the arm (the ball is far from the cup): one band for every cup
    arm_only = replace(cfg, scene=replace(cfg.scene, cup_solref=CatchSceneConfig().cup_solref))
    return torch.tensor(_safe_half_width(arm_only, wam or WAMParams()), dtype=torch.float64)


@functools.lru_cache(maxsize=8)
def _safe_half_width(cfg: CatchingConfig, wam: WAMParams) -> tuple[float, ...]:
    if cfg.safe_band not in SAFE_BANDS:
        raise ValueError(f"safe_band must be one of {SAFE_BANDS}, got {cfg.safe_band!r}")
    box = torch.full((N_JOINTS,), cfg.joint_range, dtype=torch.float64)
    if cfg.safe_band == "worst":
        return tuple(_worst_band(cfg).tolist())
    if cfg.safe_band == "box":
        return tuple(box.tolist())
    if cfg.safe_band == "demo":
        return tuple((box - servo_tracking_error(cfg, "demo", wam)).tolist())
    target = 0.98 * box
    h, before = box.clone(), None
    for _ in range(6):
        error = servo_tracking_error(cfg, "edge", wam, h)
        over = h + error > box
        if not bool(over.any()):
            return tuple(h.tolist())
        # E(h') ~ error + slope (h' - h): the slope from the last two rounds (first: error / h).
        slope = error / h if before is None else (error - before[1]) / (h - before[0]).where(h != before[0], 1.0)
        slope = slope.clamp(0.0, 0.99)
        before = h, error
        h = torch.where(over, (target - error + slope * h) / (1 + slope), h)
        if not bool((h > 0).all()):
            break
    raise RuntimeError(f"no band fits the servo's tracking error inside the box (half-widths {h.tolist()} rad)")


def servo_sets() -> tuple[WAMParams, ...]:
    """The servos a policy's band must hold for: the nominal WAM's and each domain's gains
    (:class:`CatchDomain`'s ``gain_scale``; the deployment's are the softest)."""
    nominal = WAMParams()
    scales = sorted({make_domain(d).gain_scale for d in DOMAINS}, reverse=True)
    return tuple(
        replace(nominal, kp=tuple(k * g for k in nominal.kp), kd=tuple(k * g for k in nominal.kd)) for g in scales
    )


def movement_steps(cfg: CatchingConfig) -> int:
    """Control steps of the arm's movement (the safe DMP's whole output: from the start to the end)."""
    return round((cfg.pre_catch + cfg.end_after_catch) / cfg.control_dt)


def linear_servo(cfg: CatchingConfig, wam: WAMParams) -> dict:
    """The servo of the full scene linearised at the start configuration, as
    :func:`~replan_torch.safe_dmp.servo_excursion_bound` takes it: the arm's inertia (armature
    included; the cup and the ball far away), the servo gains and the joints' damping."""
    model = mujoco.MjModel.from_xml_string(ball_catching_mjcf(cfg.scene, wam, "full"))
    data = mujoco.MjData(model)
    data.qpos[:N_JOINTS] = prepare(cfg).start_q.numpy()
    mujoco.mj_forward(model, data)
    full = np.zeros((model.nv, model.nv))
    mujoco.mj_fullM(model, data, full)
    return {
        "mass": full[:N_JOINTS, :N_JOINTS],
        "kp": np.array(wam.kp),
        "kd": np.array(wam.kd),
        "damping": model.dof_damping[:N_JOINTS].copy(),
    }


REACHED = math.radians(0.1)  # the joints "reach the box" within this of it (box_reached)


def _worst_band(cfg: CatchingConfig) -> Tensor:
    return _worst_band_checked(cfg)[0]


@functools.lru_cache(maxsize=4)
def _worst_band_checked(cfg: CatchingConfig) -> tuple[Tensor, Tensor, Tensor]:
    """safe_band="worst" (:func:`safe_half_width`): the band from the linear worst case
    (:func:`~replan_torch.safe_dmp.safe_band_half_width`, every servo of :func:`servo_sets`,
    ``cfg.safe_guard`` inside the box), then checked in the plant (:func:`worst_case_check`):
    where the worst commands simulated carry a joint within ``REACHED`` of the box, that joint's
    guard becomes ``REACHED`` plus twice the plant's excess over the linear bound (the
    linearisation's error, doubled because the plant's own worst command may differ), and the
    band is made again (at most 3 times)."""
    wam, steps = WAMParams(), movement_steps(cfg)
    servos = [linear_servo(cfg, w) for w in servo_sets()]
    guard = torch.full((N_JOINTS,), float(cfg.safe_guard), dtype=torch.float64)
    for _ in range(3):
        h = safe_band_half_width(
            servos, cfg.joint_range, wam.velocity_limit, wam.accel_limit, cfg.control_dt, steps, guard
        )
        simulated, bound = _check(cfg, h)
        if bool((simulated <= cfg.joint_range - REACHED).all()):
            return h, simulated, bound
        guard = torch.maximum(guard, REACHED + 2 * (simulated - bound).clamp_min(0.0).amax(0))
    raise RuntimeError(f"the worst commands reach the box with every guard tried (last {guard.tolist()} rad)")


def worst_case_bound(cfg: CatchingConfig, half_width: Tensor | None = None) -> Tensor:
    """``[len(servo_sets()), 7]``: each servo's linear worst-case joint excursion from the start
    (rad) over every command the safe DMP can produce in the band ``half_width`` (default
    :func:`safe_half_width`) through the rate limit (:func:`~replan_torch.safe_dmp.servo_excursion_bound`)."""
    h = safe_half_width(cfg) if half_width is None else torch.as_tensor(half_width, dtype=torch.float64)
    wam, steps = WAMParams(), movement_steps(cfg)
    out = []
    for w in servo_sets():
        s = linear_servo(cfg, w)
        e = servo_excursion_bound(s["mass"], s["kp"], s["kd"], h, wam.velocity_limit, wam.accel_limit,
                                  cfg.control_dt, steps, damping=s["damping"])  # fmt: skip
        out.append(e.sum(1))
    return torch.stack(out)


def worst_case_check(cfg: CatchingConfig, half_width: Tensor | None = None) -> tuple[Tensor, Tensor]:
    """The linear bound against the plant: for each servo of :func:`servo_sets` and each joint, the
    command that carries that joint farthest in the linearised servo
    (:func:`~replan_torch.safe_dmp.worst_commands`), simulated in the full scene (nonlinear: its
    inertia changes over the band, velocity products, torque limits). Returns the simulated
    excursions (each joint under its own worst command) and the bounds
    (:func:`worst_case_bound`), each ``[servos, 7]`` (rad); for safe_band="worst"'s own band
    (``half_width`` None) those that made it (cached)."""
    if half_width is None and cfg.safe_band == "worst":
        arm_only = replace(cfg, scene=replace(cfg.scene, cup_solref=CatchSceneConfig().cup_solref))
        return _worst_band_checked(arm_only)[1:]
    h = safe_half_width(cfg) if half_width is None else torch.as_tensor(half_width, dtype=torch.float64)
    return _check(cfg, h)


def _check(cfg: CatchingConfig, h: Tensor) -> tuple[Tensor, Tensor]:
    wam, steps, start = WAMParams(), movement_steps(cfg), prepare(cfg).start_q
    simulated = []
    for w in servo_sets():
        s = linear_servo(cfg, w)
        args = (s["mass"], s["kp"], s["kd"], h, wam.velocity_limit, wam.accel_limit, cfg.control_dt, steps)
        y = worst_commands(*args, damping=s["damping"])  # [7 (the joint carried), steps, 7]
        qd_des = torch.diff(y, dim=1, prepend=torch.zeros_like(y[:, :1])) / cfg.control_dt
        q = _simulate_commands(cfg, w, start + y, qd_des)
        simulated.append((q - start).abs().amax(1).diagonal())
    return torch.stack(simulated), worst_case_bound(cfg, h)


def _simulate_commands(cfg: CatchingConfig, wam: WAMParams, q_des: Tensor, qd_des: Tensor) -> Tensor:
    """The joints ``[B, T * substeps, 7]`` under the setpoints ``q_des, qd_des [B, T, 7]`` in the full
    scene (the ball far from the cup), from rest at the start."""
    sc = cfg.scene
    sim = BatchedMuJoCo(mujoco.MjModel.from_xml_string(ball_catching_mjcf(sc, wam, "full")))
    substeps = round(cfg.control_dt / sc.timestep)
    state = np.tile(sim.default_state(), (q_des.shape[0], 1))
    arm = sim.qpos.start
    state[:, arm : arm + N_JOINTS] = prepare(cfg).start_q.numpy()
    state[:, arm + N_JOINTS : arm + N_JOINTS + 3] = np.add(sc.thrower, (0.0, 0.0, 1.0))
    seg = sim.run(state, servo_command(q_des, qd_des, wam).numpy().repeat(substeps, axis=1))
    sim.close()
    if seg.unstable.any():
        raise FloatingPointError("the simulation of the commands was unstable")
    return torch.as_tensor(seg.states[:, :, arm : arm + N_JOINTS])


@functools.lru_cache(maxsize=32)
def _tracking_error(
    cfg: CatchingConfig, movement: str, wam: WAMParams, half_width: tuple[float, ...] | None
) -> tuple[float, ...]:
    task = prepare(cfg)
    start = task.start_q
    if movement == "demo":
        q_des = task.demo[1:].unsqueeze(0)
        qd_des = task.demo.diff(dim=0).unsqueeze(0) / cfg.control_dt
    elif movement == "edge":
        hw = torch.tensor(half_width or (cfg.joint_range,) * N_JOINTS, dtype=torch.float64)
        band = (start - hw, start + hw)
        dmp = make_dmp(replace(cfg, safe_band="box"), band)
        gen = torch.Generator().manual_seed(0)
        drawn = torch.where(torch.rand(3, EDGE_DRAWS, N_JOINTS, generator=gen) < 0.5, -1.0, 1.0).double()
        seq = torch.tensor(list(itertools.product((1.0, -1.0), repeat=3)), dtype=torch.float64).T  # [plans, 8]
        alike = seq.unsqueeze(-1).expand(-1, -1, N_JOINTS)
        sides = torch.cat([alike, alike * (-1.0) ** torch.arange(N_JOINTS), drawn, -drawn], 1)  # [plans, n, 7]
        n = sides.shape[1]
        gap = round((cfg.pre_catch - cfg.last_replan_lead) / 2 / cfg.control_dt)
        steps = round((cfg.pre_catch + cfg.end_after_catch) / cfg.control_dt)
        far = 50 * cfg.joint_range  # beyond any goal reach
        state, pieces = dmp.reset(start.expand(n, -1)), []
        for k, length in enumerate((gap, gap, steps - 2 * gap)):
            piece = dmp.segment(state, start + far * sides[k], task.weights, length)
            state = piece.final
            pieces.append(piece)
        x, xd = torch.cat([p.x for p in pieces], 1), torch.cat([p.xd for p in pieces], 1)
        zero = torch.zeros(n, N_JOINTS, dtype=torch.float64)
        q_des, qd_des, _ = limit_rate(x, xd, start.expand(n, -1), zero, wam, cfg.control_dt, box=band)
        q_des, qd_des, _ = cut_at(q_des, qd_des, band)  # the env's cut (never here)
    else:
        raise ValueError(f"movement must be 'demo' or 'edge', got {movement!r}")
    sc = cfg.scene
    sim = BatchedMuJoCo(mujoco.MjModel.from_xml_string(ball_catching_mjcf(sc, wam, "full")))
    substeps = round(cfg.control_dt / sc.timestep)
    state = np.tile(sim.default_state(), (q_des.shape[0], 1))
    arm = sim.qpos.start
    state[:, arm : arm + N_JOINTS] = start.numpy()
    state[:, arm + N_JOINTS : arm + N_JOINTS + 3] = np.add(sc.thrower, (0.0, 0.0, 1.0))  # the ball, far from the cup
    u = servo_command(q_des, qd_des, wam).numpy().repeat(substeps, axis=1)
    seg = sim.run(state, u)
    sim.close()
    if seg.unstable.any():
        raise FloatingPointError(f"the simulation of the {movement} movement was unstable")
    q = torch.as_tensor(seg.states[:, substeps - 1 :: substeps, arm : arm + N_JOINTS])
    return tuple((q - q_des).abs().amax((0, 1)).tolist())


def cup_restitution(
    cfg: CatchingConfig | None = None, solrefs=None, speed: float = 2.45, solimp: str | None = None
) -> np.ndarray:
    """The cup's restitution for each contact ``solref``: a ball sent from the opening's
    centre at ``speed`` along the cup's axis onto its floor, the cup held at the catch pose;
    its rebound speed along the axis over its impact speed. The default speed is a drop from
    305 mm, the height of the table tennis rules' bounce test. NaN where the contact is
    unstable: the simulation blows up, the ball gains energy, or it tunnels (passes the cup
    floor's plane within the cup's radius while still inside the cup: a ball that bounces out
    over the rim and falls past the floor's plane outside the cup is a valid rebound)."""
    cfg = cfg or CatchingConfig()
    solrefs = (cfg.scene.cup_solref,) if solrefs is None else tuple(solrefs)
    q = prepare(cfg).catch_q.numpy()
    out = []
    for solref in solrefs:
        sc = replace(cfg.scene, cup_solref=solref, cup_solimp=cfg.scene.cup_solimp if solimp is None else solimp)
        sim = BatchedMuJoCo(mujoco.MjModel.from_xml_string(ball_catching_mjcf(sc)), nthread=1)
        data = mujoco.MjData(sim.model)
        data.qpos[:N_JOINTS] = q
        mujoco.mj_kinematics(sim.model, data)
        opening, floor = data.site("cup_opening").xpos.copy(), data.site("cup_floor").xpos.copy()
        axis = (opening - floor) / np.linalg.norm(opening - floor)
        state = sim.default_state()
        state[sim.qpos.start : sim.qpos.start + N_JOINTS] = q
        ball, vel = sim.qpos.start + N_JOINTS, sim.qvel.start + N_JOINTS
        state[ball : ball + 3] = opening
        state[vel : vel + 3] = -speed * axis
        seg = sim.run(state[None], np.tile(q, (1, round(1.0 / sc.timestep), 1)))
        sim.close()
        along = seg.states[0, :, vel : vel + 3] @ axis
        rel = seg.states[0, :, ball : ball + 3] - floor
        height = rel @ axis
        lateral = np.linalg.norm(rel - height[:, None] * axis, axis=-1)
        impact = int(np.argmax(along > 0))  # the first time the ball moves out again
        rebound = along[impact : impact + round(0.05 / sc.timestep)].max()
        # Through the floor: the ball's centre below the floor's plane by its radius while within
        # the cup's outer radius (a ball that left over the rim falls past that plane outside it).
        tunnelled = ((height < -sc.ball_radius) & (lateral < sc.cup_half_width + 2 * sc.cup_wall)).any()
        ok = impact > 0 and not seg.unstable.any() and rebound < speed and not tunnelled
        out.append(rebound / -along[:impact].min() if ok else float("nan"))
    return np.array(out)


def write_throws(path: Path = THROWS_FILE, n: int = 100, seed: int = 2015) -> Path:
    """Record ``n`` throws of the nominal thrower once, with its seed (the thesis pretrained
    on 100 recorded throws): columns release x, y, z (m) and velocity x, y, z (m/s)."""
    sc = CatchSceneConfig()
    gen = torch.Generator().manual_seed(seed)
    pos, vel = Thrower().sample(n, gen, air_drag(sc.ball_radius, sc.ball_mass))
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("w", newline="") as f:
        out = csv.writer(f)
        out.writerow(["x", "y", "z", "vx", "vy", "vz"])
        for row in torch.cat([pos, vel], -1).tolist():
            out.writerow([f"{v:.6f}" for v in row])
    return path


def read_throws(path: Path = THROWS_FILE) -> Tensor:
    """The recorded throws ``[n, 6]`` (release position, velocity)."""
    with path.open() as f:
        rows = list(csv.reader(f))[1:]
    return torch.tensor([[float(v) for v in row] for row in rows], dtype=torch.float64)


class BallCatchingEnv(BallTaskEnv):
    """Batched ball catching, one TorchRL step per planning segment.

    Args:
        n_envs: episodes simulated at once.
        n_plans: planning steps ``rho`` (the thesis: 3).
        domain: ``"pretrain"`` or ``"deploy"`` (or a :class:`CatchDomain`).
        replan_mode: ``"add"`` (the thesis) or ``"replace"``.
        config: the task's constants.
        seed: seed of the env's own generator (throws drawn, camera noise).
        nthread: MuJoCo threads.
        bound: how the trajectory is kept near the start (:data:`BOUNDS`): ``"box"`` (the
            thesis: the setpoints cut at +-``joint_range`` with zero desired velocity; the
            servo brakes the joints there), ``"brake"`` (the same box, but the rate limit brakes for
            it at the acceleration limits, so it never cuts), ``"goal"`` (the DMP goal clamped
            to the box), ``"safe"`` (:class:`~replan_torch.SafeDMP` on the box's range shrunk by
            the servo's tracking error, ``config.safe_band``, braking as ``"brake"`` for that
            band) or ``"none"``.
        measurement_window: ``W > 0`` adds the raw camera window ``"measurements"``,
            ``"measurement_times"``, ``"measurement_mask"`` to the observation
            (:class:`~replan_torch.envs.ball_task.BallTaskEnv`); it lags by the domain's ``camera_lag``
            as the context does.

    Keys: ``"context"`` [3] (filtered ball position), ``"plan_step"`` [1], ``"action"``
    [7], ``("next", "reward")`` [1] and the outcomes ``"caught"``, ``"min_distance"``,
    ``"limit_hit"``, ``"peak_torque"`` (the largest joint torque over its limit: the motor's,
    servo and gravity compensation, plus the joint-limit constraint's), ``"stop_torque"`` (the
    joint-limit constraint's alone), ``"torque_saturated"`` (the share of control steps at
    which some motor is at its limit), ``"torque_jump"`` (the largest change of a joint's
    torque within a control step, over its limit), ``"max_excursion"`` (the joints' largest
    actual distance from the start, rad), ``"box_reached"`` (the joints came within 0.1
    degree of the box), ``"jerk_rms"`` (the joints' RMS jerk, rad/s^3), ``"touched"`` (the ball
    touched the cup), ``"entered"`` (its centre was inside the cup at some physics step),
    ``"bounced_out"`` (entered but not caught), ``"unstable"`` [1] (zero before the last step).
    ``"limit_hit"``: the box cut the setpoints (``"goal"``: the goal was clamped).
    """

    def __init__(
        self,
        n_envs: int = 40,
        n_plans: int = 3,
        domain: str | CatchDomain = "pretrain",
        replan_mode: str = "add",
        config: CatchingConfig | None = None,
        seed: int | None = None,
        nthread: int | None = None,
        bound: str = "box",
        measurement_window: int = 0,
        trial_seeds: list[int] | None = None,
    ) -> None:
        if bound not in BOUNDS:
            raise ValueError(f"bound must be one of {BOUNDS}, got {bound!r}")
        self.config = cfg = config or CatchingConfig()
        self.bound = bound
        self.domain = make_domain(domain) if isinstance(domain, str) else domain
        self.task = task = prepare(cfg)
        nominal = WAMParams()
        wam = replace(nominal, kp=tuple(k * self.domain.gain_scale for k in nominal.kp))
        wam = replace(wam, kd=tuple(k * self.domain.gain_scale for k in nominal.kd))
        box = (task.start_q - cfg.joint_range, task.start_q + cfg.joint_range)
        self.box = box
        limits = box if bound in ("box", "brake", "safe") else None
        dmp = make_dmp(cfg, box) if bound == "safe" else task.dmp
        if bound == "safe":  # the rate limit brakes for the safe DMP's band (inside the box), not the box
            limits = (dmp.centre - dmp.delta, dmp.centre + dmp.delta)
        # The box bounds the command only: the joints keep the WAM's own ranges (the robot has no
        # wall at the box), so a joint arriving at speed is braked by its torque-limited servo and
        # may overshoot; max_excursion reports by how much.
        xml = {part: ball_catching_mjcf(cfg.scene, wam, part) for part in ("full", "ball")}
        self.throws = read_throws() if self.domain.throws == "dataset" else None
        # The raw window and the movement's trigger lag as the filtered context does.
        self.window_lag = self.trigger_lag = self.domain.camera_lag
        super().__init__(
            n_envs,
            n_plans,
            replan_mode,
            xml,
            dmp,
            task.weights,
            task.goal,
            task.start_q,
            cfg.nominal_flight_time,
            cfg.pre_catch,
            cfg.last_replan_lead,
            cfg.end_after_catch,
            cfg.control_dt,
            cfg.camera_dt,
            cfg.scene.timestep,
            task.ball_model,
            cfg.filter_accel_std,
            1.0,  # no bounce to be unsure about
            context_dim=3,
            info_keys=EPISODE_INFO,
            wam=wam,
            joint_limits=limits,
            seed=seed,
            nthread=nthread,
            filter_meas_std=self.domain.filter_meas_std,
            goal_bounds=box if bound == "goal" else None,
            brake_at_limits=bound in ("brake", "safe"),
            measurement_window=measurement_window,
            trial_seeds=trial_seeds,
        )
        self.torque_limit = torch.tensor(wam.torque_limit, dtype=torch.float64)
        # Thesis §5.4: the movement starts when the filtered ball crosses a plane (where the
        # nominal throw is pre_catch before the catch), not at a fixed time after the release.
        self.trigger = (0, task.trigger_x, -1.0)

    def _launch(self, idx: np.ndarray) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        sc = self.config.scene
        n = len(idx)
        if self.throws is not None:
            m = self.throws.shape[0]
            rows = self.throws[self._draw(idx, lambda g, k: torch.randint(m, (k,), generator=g))]
            pos, vel = rows[:, :3], rows[:, 3:]
        else:
            drag = air_drag(sc.ball_radius, sc.ball_mass)
            pv = self._draw(idx, lambda g, k: torch.cat(self.domain.thrower.sample(k, g, drag), -1))
            pos, vel = pv[:, :3], pv[:, 3:]
        spin = torch.zeros(n, 3, dtype=torch.float64)
        # each episode's last drawn throw (a redraw replaces it): the free flight catch_funnel reaches for
        if not hasattr(self, "launch_vel") or self.launch_vel.shape[0] != self.n_envs:
            self.launch_vel = torch.zeros(self.n_envs, 3, dtype=torch.float64)
        self.launch_vel[torch.as_tensor(idx)] = vel
        return pos, vel, spin, torch.full((n,), self.domain.meas_std, dtype=torch.float64)

    def _prior_velocity(self) -> tuple[Tensor, float]:
        t = Thrower()
        direction = torch.tensor(t.catch_point, dtype=torch.float64) - torch.tensor(t.release, dtype=torch.float64)
        return direction / self.config.nominal_flight_time, 2.0

    def _context(self) -> Tensor:
        lag = min(self.domain.camera_lag, len(self.estimates) - 1)
        return self.estimates[-1 - lag][:, :3].float()

    def _context_form(self) -> tuple[str, int]:
        return "position", self.domain.camera_lag

    def _begin(self) -> None:
        self.min_distance = torch.full((self.n_envs,), float("inf"), dtype=torch.float64)
        self.peak_torque = torch.zeros(self.n_envs, dtype=torch.float64)
        self.torque_jump = torch.zeros(self.n_envs, dtype=torch.float64)
        self.excursion = torch.zeros(self.n_envs, dtype=torch.float64)
        self.stop_torque = torch.zeros(self.n_envs, dtype=torch.float64)
        self.saturated_steps = torch.zeros(self.n_envs, dtype=torch.float64)
        self._prev_torque = None
        self.jerk_sq, self.jerk_steps, self._prev_qd = torch.zeros(self.n_envs, dtype=torch.float64), 0, None
        self.touched = torch.zeros(self.n_envs, dtype=torch.bool)
        self.entered = torch.zeros(self.n_envs, dtype=torch.bool)

    def _observe(self, seg: Segment) -> None:
        ball = torch.as_tensor(seg.states[:, :, self.ball_qpos.start : self.ball_qpos.start + 3])
        sensors = torch.as_tensor(seg.sensors)
        distance = (ball - sensors[..., :3]).norm(dim=-1).amin(-1)
        self.min_distance = torch.minimum(self.min_distance, distance)
        # Each joint's torque over its limit, [B, T, 7]: its motor's (servo and gravity compensation)
        # plus its joint-limit constraint's, every torque the joint's structure carries from the
        # arm (the ball's contacts with the cup weigh 2.7 g and are left out).
        motor, stop = sensors[..., 9:16] / self.torque_limit, sensors[..., 16:23] / self.torque_limit
        share = motor + stop
        self.peak_torque = peak(self.peak_torque, share)
        self.stop_torque = peak(self.stop_torque, stop)
        self.saturated_steps += saturated(motor[:, self.substeps - 1 :: self.substeps])
        # The largest change of a servo torque within one control step (a share of its limit):
        # the spikes a cut trajectory causes (thesis §6).
        per_step = continued(self._prev_torque, share[:, self.substeps - 1 :: self.substeps])
        self.torque_jump = largest_jump(self.torque_jump, per_step)
        self._prev_torque = per_step[:, -1:]
        q = torch.as_tensor(seg.states[:, :, 1 : 1 + N_JOINTS])
        self.excursion = torch.maximum(self.excursion, excursion(q, self.start_q))
        # Joint jerk: second differences of the joint velocities at the control rate.
        qv = self.full_sim.qvel.start
        qd = torch.as_tensor(seg.states[:, self.substeps - 1 :: self.substeps, qv : qv + N_JOINTS])
        qd = continued(self._prev_qd, qd)
        if qd.shape[1] > 2:
            self.jerk_sq += jerk_squares(qd, 2, self.config.control_dt)
            self.jerk_steps += qd.shape[1] - 2
        self._prev_qd = qd[:, -2:]
        self._last_sensors = sensors[:, -1]
        # The catch's steps (the funnel of catch_funnel): the ball touched the cup (a contact at
        # some physics step: the contact sensor), its centre entered the cup's inside.
        self.touched |= (sensors[..., 23] > 0).any(-1)
        self.entered |= self._inside(ball, sensors).any(-1)

    def _inside(self, ball: Tensor, sensors: Tensor) -> Tensor:
        """Whether the ball's centre ``[..., 3]`` is inside the cup (above its floor, below its
        opening, within its inner radius) for the sensor readings ``[..., nsensordata]``."""
        sc = self.config.scene
        axis, floor = sensors[..., 3:6], sensors[..., 6:9]
        rel = ball - floor
        height = (rel * axis).sum(-1)
        lateral = (rel - height[..., None] * axis).norm(dim=-1)
        return (height > 0) & (height < sc.cup_depth) & (lateral < sc.cup_half_width)

    def inside_cup(self) -> Tensor:
        """Whether the ball is inside the cup now, ``[n]``."""
        return self._inside(torch.as_tensor(self.state[:, self.ball_qpos][:, :3]), self._last_sensors)

    def _outcome(self) -> tuple[Tensor, dict[str, Tensor]]:
        cfg = self.config
        unstable = self.unstable.clone()
        caught = self.inside_cup() & ~unstable
        reward = -((self.min_distance / cfg.distance_scale) ** 2) + cfg.catch_bonus * caught
        reward = torch.where(unstable, torch.full_like(reward, cfg.unstable_reward), reward)
        info = {
            "caught": caught.float()[:, None],
            "min_distance": self.min_distance.float()[:, None],
            "limit_hit": self.limited.float()[:, None],
            "peak_torque": self.peak_torque.float()[:, None],
            "stop_torque": self.stop_torque.float()[:, None],
            "torque_saturated": (self.saturated_steps / self.movement_steps).float()[:, None],
            "torque_jump": self.torque_jump.float()[:, None],
            "max_excursion": self.excursion.float()[:, None],
            # the joints reached the +-10 degree box (within 0.1 degree), whatever keeps them near it
            "box_reached": reached(self.excursion, cfg.joint_range - math.radians(0.1)).float()[:, None],
            "jerk_rms": root_mean(self.jerk_sq, max(self.jerk_steps * N_JOINTS, 1)).float()[:, None],
            # the catch's steps: touched the cup, entered it, and left it again (entered, not caught)
            "touched": (self.touched & ~unstable).float()[:, None],
            "entered": (self.entered & ~unstable).float()[:, None],
            "bounced_out": (self.entered & ~caught & ~unstable).float()[:, None],
            "unstable": unstable.float()[:, None],
        }
        return reward.float()[:, None], info
