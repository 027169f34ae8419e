"""Robot table tennis with replanning (thesis §5.3; SPEC §6.2), MuJoCo, batched.

A ball cannon behind the opponent's end shoots a ball (noisy position, velocity and
spin) that bounces once on the robot's half. A ceiling-mounted WAM with a racket follows a
DMP (imitated from a planned forehand, :mod:`envs.table_tennis.stroke`) through PD servos
with velocity feed-forward and torque limits, and must return the ball to a target point
on the opponent's half. The policy's action is the DMP's goal (7 joint angles).

Timeline of an episode (times from the launch):
    ``0 .. t_1``: the ball flies, a camera measures its position every ``camera_dt`` with
    Gaussian noise (its level drawn per episode), from a detection delay drawn per episode on,
    missing frames at random and where the ball is near the paddle; an adaptive EKF filters it
    (estimating each ball's noise level from its innovations); the arm waits.
    ``t_1 = t_hit - pre_hit``: the stroke starts, *before* the bounce, because the arm
    needs that long to reach the ball (its joint acceleration limits, enforced on the
    commanded trajectory); first planning step.
    ``t_2 .. t_rho``: replanning steps, spaced uniformly up to ``last_replan_lead`` before
    the nominal hit, each with the filter's newer estimate.
    ``t_hit + end_after_hit``: the simulation of the stroke ends; a returned ball's flight
    is simulated on (ball alone) until it comes down to the table's height.

One TorchRL step is one planning segment (the machinery shared with ball catching is
:class:`envs.ball_task.BallTaskEnv`).

Context: the filtered ball state ``(p, v)`` at the planning step and, with
``trace_context`` (the thesis's non-stationary policy), the filter's uncertainty: by default
``log tr P_pp``, the log of the trace of the covariance's position block (``"state+logtrace"``,
:func:`~replan_torch.ball_tracker.log_position_trace`), or the trace of the whole covariance
(``TableTennisConfig.uncertainty_feature = "trace"``, the earlier ``"state+trace"``).

Reward (at the last step), ordered so that hitting, returning over the net and landing
near the target are rewarded in that order:
    miss: ``-2 - min(d, 1)``, ``d`` the closest distance of the ball to the paddle's face;
    hit, not returned: ``-1 - min(e, 2) / 2``, ``e`` the distance of the point where the ball
    comes down to the table's height from the target;
    returned (over the net onto the opponent's half): ``-min(e, 2) / 2``;
    a simulation that went unstable: ``-3``, and it is counted in ``"unstable"``.
The final step also carries ``hit``, ``returned``, ``landing_error`` (``min(e, 2)`` of a hit
ball, else 0), ``peak_torque`` (the largest motor torque, its gravity compensation included,
over its limit), ``torque_saturated`` (the share of the stroke's control steps at which some
motor is at its limit), ``unstable`` and ``redrawn`` (how often the cannon's launch was drawn again
because its ball hit the net on the way in: such a launch is no episode).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field

import mujoco
import numpy as np
import torch
from torch import Tensor

from replan_torch.ball_filter import BallModel, fit_ball_model
from replan_torch.ball_tracker import log_position_trace
from replan_torch.dmp import DMP
from replan_torch.robots.wam import N_JOINTS

from ..ball_task import BallTaskEnv
from ..motion import peak, saturated
from ..mujoco_batch import BatchedMuJoCo, Segment
from .scene import SceneConfig, table_tennis_mjcf
from .stroke import Stroke, limit_usage, paddle_kinematics, plan_stroke

EPISODE_INFO = ("hit", "returned", "landing_error", "peak_torque", "torque_saturated", "unstable", "redrawn")


@dataclass(frozen=True)
class TableTennisConfig:
    """Constants of the task (times in seconds, lengths in metres)."""

    scene: SceneConfig = field(default_factory=SceneConfig)
    cannon_pos: tuple[float, float, float] = (-1.75, -0.1, 1.2)
    cannon_vel: tuple[float, float, float] = (7.0, 0.3, 0.9)  # the nominal ball clears the net by 13 cm
    cannon_pos_std: float = 0.02
    cannon_vel_std: tuple[float, float, float] = (0.3, 0.2, 0.2)
    cannon_spin_std: float = 60.0  # rad/s about each axis: unobservable, bends flight and bounce
    target: tuple[float, float] = (-0.7, 0.0)  # on the opponent's half
    hit_x: float = 1.4  # the demonstration hits the nominal ball in this plane
    return_flight_time: float = 0.55
    # Stroke start to hit. Within the WAM's acceleration limits the swing needs at least
    # ~0.40 s, far more than the 0.20 s from the nominal bounce to the hit: the first plan
    # must be made before the bounce (measured by planning shorter swings: plan_stroke refuses
    # them; python -m benchmarks.table_tennis_limits prints the table).
    pre_hit: float = 0.45
    post_hit: float = 0.45  # the follow-through to rest (the simulation ends end_after_hit after the hit)
    control_dt: float = 0.002  # the servo setpoints' rate (500 Hz, the WAM's)
    camera_dt: float = 0.01
    meas_std_range: tuple[float, float] = (0.005, 0.03)  # per episode: lighting, distance
    filter_accel_std: float = 0.5  # white process noise for the spin the model lacks (measured best)
    filter_bounce_std: float = 0.5
    # The filter is not told each ball's camera noise: it starts from one level for all (inside
    # meas_std_range) and, with filter_noise_prior (frames of weight), estimates each ball's from
    # its innovations, clamped to filter_noise_bounds (None: keeps filter_meas_std). It starts at
    # the first detection from a generic prior that knows neither the launch point nor the aim.
    filter_meas_std: float = 0.02
    filter_noise_prior: float | None = (
        1.0  # the assumed level weighs as one frame (measured best of 0.5-5 on synthetic flights)
    )
    filter_noise_bounds: tuple[float, float] = (0.001, 0.1)
    # A camera system's measurement process varies from ball to ball: the first detection comes
    # after a delay drawn per episode (a number: fixed), uniformly on camera frames; after it the
    # camera misses each frame with miss_prob, and every frame in which the ball's centre is
    # within occlusion_distance of the paddle's (the racket and arm hide it).
    detection_delay: float | tuple[float, float] = (0.03, 0.08)
    miss_prob: float = 0.05
    occlusion_distance: float = 0.2
    uncertainty_feature: str = "logtrace"  # the trace context's last entry: "logtrace" or "trace"
    prior_velocity_std: float = 10.0  # m/s about zero, on every axis
    last_replan_lead: float = 0.1
    end_after_hit: float = 0.1
    landing_horizon: float = 1.2
    dmp_damping: float = 25.0
    dmp_alpha_s: float = 4.0
    n_basis: int = 10
    ik_reference: tuple[float, ...] = (0.0, 0.8, 0.0, 1.5, 0.0, 0.0, 0.0)
    unstable_reward: float = -3.0

    def __post_init__(self) -> None:
        lo, hi = self.meas_std_range
        if not 0 < lo <= hi:
            raise ValueError(f"meas_std_range must be (low, high) with 0 < low <= high, got {self.meas_std_range!r}")
        if not self.filter_meas_std > 0:
            raise ValueError(f"filter_meas_std must be > 0, got {self.filter_meas_std!r}")
        delay = self.detection_delay
        lo, hi = (delay, delay) if isinstance(delay, (int, float)) else tuple(delay)
        if not 0 <= lo <= hi:
            raise ValueError(f"detection_delay must be >= 0 or (low, high) with 0 <= low <= high, got {delay!r}")
        if not 0 <= self.miss_prob < 1:
            raise ValueError(f"miss_prob must be in [0, 1), got {self.miss_prob!r}")
        if not self.occlusion_distance >= 0:
            raise ValueError(f"occlusion_distance must be >= 0, got {self.occlusion_distance!r}")
        if self.filter_noise_prior is not None and not self.filter_noise_prior > 0:
            raise ValueError(f"filter_noise_prior must be > 0 (frames) or None, got {self.filter_noise_prior!r}")
        if not 0 < self.filter_noise_bounds[0] < self.filter_noise_bounds[1]:
            raise ValueError(
                f"filter_noise_bounds must be (low, high) with 0 < low < high, got {self.filter_noise_bounds!r}"
            )
        if self.uncertainty_feature not in ("logtrace", "trace"):
            raise ValueError(f"uncertainty_feature must be 'logtrace' or 'trace', got {self.uncertainty_feature!r}")

    def initial_params(self) -> Tensor:
        """The DMP goal of the demonstration: the policy's initial mean (§4.2)."""
        return prepare(self).goal.clone()


@dataclass
class Prepared:
    """What every env of one configuration shares: models, nominal flight, stroke, DMP."""

    xml: dict[str, str]
    ball_model: BallModel
    stroke: Stroke
    hit_time: float  # nominal, from the launch
    net_time: float  # the nominal ball crosses the net's plane, from the launch
    bounce_time: float  # the nominal ball bounces on the robot's half, from the launch
    dmp: DMP
    weights: Tensor  # [7, n_basis]
    goal: Tensor  # [7]


@functools.lru_cache(maxsize=4)
def prepare(cfg: TableTennisConfig) -> Prepared:
    """Simulate the nominal ball, calibrate the filter's ball model to it, plan and imitate
    the stroke (a few seconds, once per configuration and process)."""
    xml = {part: table_tennis_mjcf(cfg.scene, part=part) for part in ("full", "ball", "flight")}
    sim = BatchedMuJoCo(mujoco.MjModel.from_xml_string(xml["ball"]), nthread=1)
    state = sim.default_state()
    state[sim.qpos.start : sim.qpos.start + 3] = cfg.cannon_pos
    state[sim.qvel.start : sim.qvel.start + 3] = cfg.cannon_vel
    seg = sim.run(state[None], nstep=round(1.2 / cfg.scene.timestep))
    sim.close()
    times = torch.as_tensor(seg.states[0, :, 0])
    ball = torch.as_tensor(np.concatenate([seg.states[0, :, 1:4], seg.states[0, :, 8:11]], -1))
    template = BallModel(
        bounce_height=cfg.scene.table_top + cfg.scene.ball_radius,
        table_x=(-cfg.scene.half_length, cfg.scene.half_length),
        table_y=(-cfg.scene.table_width / 2, cfg.scene.table_width / 2),
    )
    ball_model = fit_ball_model(times, ball, template)
    target = torch.tensor([*cfg.target, template.bounce_height], dtype=torch.float64)
    stroke, hit_time = plan_stroke(
        times,
        ball,
        cfg.scene,
        target,
        cfg.hit_x,
        cfg.return_flight_time,
        cfg.pre_hit,
        cfg.post_hit,
        cfg.control_dt,
        torch.tensor(cfg.ik_reference, dtype=torch.float64),
        ball_model,
    )
    dmp = make_dmp(cfg)
    weights, goal = dmp.imitate(stroke.q)
    net_time = float(times[int(np.argmax(seg.states[0, :, 1] > 0))])
    vz = seg.states[0, :, 10]
    bounce_time = float(times[int(np.argmax((vz[1:] > 0) & (vz[:-1] < 0))) + 1])
    return Prepared(xml, ball_model, stroke, hit_time, net_time, bounce_time, dmp, weights, goal)


def make_dmp(cfg: TableTennisConfig, pre_hit: float | None = None) -> DMP:
    """The stroke's DMP. With a shorter ``pre_hit`` the same weights replay the whole stroke
    faster, time-scaled so that the hit comes ``pre_hit`` after its start (a DMP's shape does
    not depend on its time constant)."""
    pre = cfg.pre_hit if pre_hit is None else pre_hit
    duration = (cfg.pre_hit + cfg.post_hit) * pre / cfg.pre_hit
    return DMP(N_JOINTS, cfg.n_basis, cfg.control_dt, duration, cfg.dmp_alpha_s, cfg.dmp_damping)


def late_plan_lead(cfg: TableTennisConfig) -> float:
    """How long before the nominal hit the late single plan is made: at the latest camera frame
    from which the demonstrated stroke, time-scaled into the time left (:func:`make_dmp`), keeps
    to the joint velocity and acceleration limits. Scaling the swing's duration by ``k`` scales
    its velocities by ``1 / k`` and its accelerations by ``1 / k^2``, so the shortest executable
    swing is ``pre_hit * max(v, sqrt(a))`` with ``v, a`` the configured swing's peak shares of the
    limits (:func:`~envs.table_tennis.stroke.limit_usage`), measured on the DMP's own replay of the
    stroke (the imitation's accelerations exceed the demonstration's by a few per cent)."""
    task = prepare(cfg)
    n = task.stroke.q.shape[0]
    replay = task.dmp.rollout(task.stroke.q[0][None], task.goal[None], task.weights[None], n).x[0]
    v, a = limit_usage(replay, cfg.control_dt)
    shortest = cfg.pre_hit * max(v, math.sqrt(a))
    frame = math.floor((task.hit_time - shortest) / cfg.camera_dt + 1e-9)  # the latest frame early enough
    return task.hit_time - frame * cfg.camera_dt


class TableTennisEnv(BallTaskEnv):
    """Batched table tennis, one TorchRL step per planning segment.

    Args:
        n_envs: episodes simulated at once (the env's batch size).
        n_plans: planning steps ``rho`` (1 = plan once at the stroke's start).
        trace_context: append the filter's uncertainty to the context, as
            ``config.uncertainty_feature`` says (default: with replanning, as the thesis's
            non-stationary policy).
        late_start: plan once, as late as the stroke can still be played within the joint
            limits in the time left (:func:`late_plan_lead`), time-scaled into it (the *late
            single plan* baseline: the best information an executable stroke can wait for);
            needs ``n_plans = 1``.
        measurement_window: ``W > 0`` adds the raw camera window ``"measurements"`` ``[W, 3]``,
            ``"measurement_times"`` ``[W]`` and ``"measurement_mask"`` ``[W]`` to the observation
            (:class:`~envs.ball_task.BallTaskEnv`), for learned context encoders.
        replan_mode: ``"replace"`` (``g_k = action``) or ``"add"`` (``g_k = g_{k-1} + action``).
        config: the task's constants.
        seed: seed of the env's own random generator (cannon, camera).
        nthread: MuJoCo threads (default: all cores).

    Keys: ``"context"`` [6 or 7], ``"plan_step"`` [1], ``"action"`` [7] (DMP goal, rad),
    ``("next", "reward")`` [1] and the episode's outcome ``"hit"``, ``"returned"``,
    ``"landing_error"``, ``"peak_torque"``, ``"torque_saturated"``, ``"unstable"`` [1] (zero
    before the last step).

    Examples:
        >>> env = TableTennisEnv(n_envs=4, n_plans=2, seed=0)      # doctest: +SKIP
        >>> td = env.rollout(2, break_when_any_done=False)        # doctest: +SKIP
    """

    def __init__(
        self,
        n_envs: int = 100,
        n_plans: int = 3,
        trace_context: bool | None = None,
        replan_mode: str = "replace",
        config: TableTennisConfig | None = None,
        seed: int | None = None,
        nthread: int | None = None,
        late_start: bool = False,
        measurement_window: int = 0,
        trial_seeds: list[int] | None = None,
    ) -> None:
        self.config = cfg = config or TableTennisConfig()
        self.task = task = prepare(cfg)
        if late_start and n_plans != 1:
            raise ValueError(f"late_start plans once: n_plans must be 1, got {n_plans}")
        self.late_start = bool(late_start)
        pre_hit = late_plan_lead(cfg) if late_start else cfg.pre_hit
        self.trace_context = n_plans > 1 if trace_context is None else bool(trace_context)
        super().__init__(
            n_envs,
            n_plans,
            replan_mode,
            task.xml,
            make_dmp(cfg, pre_hit) if late_start else task.dmp,
            task.weights,
            task.goal,
            task.stroke.q[0],
            task.hit_time,
            pre_hit,
            cfg.last_replan_lead,
            cfg.end_after_hit,
            cfg.control_dt,
            cfg.camera_dt,
            cfg.scene.timestep,
            task.ball_model,
            cfg.filter_accel_std,
            cfg.filter_bounce_std,
            context_dim=7 if self.trace_context else 6,
            info_keys=EPISODE_INFO,
            seed=seed,
            nthread=nthread,
            filter_meas_std=cfg.filter_meas_std,
            detection_delay=cfg.detection_delay,
            measurement_window=measurement_window,
            trial_seeds=trial_seeds,
            miss_prob=cfg.miss_prob,
            occlusion_distance=cfg.occlusion_distance,
            filter_noise_prior=cfg.filter_noise_prior,
            filter_noise_bounds=cfg.filter_noise_bounds,
        )
        # The paddle while the arm rests at the stroke's start (the flight before the movement
        # is simulated without the arm): where it may hide the ball then.
        self.rest_tool = paddle_kinematics(cfg.scene, self.wam)(task.stroke.q[0][None])[0][0]
        self.flight_sim = BatchedMuJoCo(mujoco.MjModel.from_xml_string(task.xml["flight"]), nthread)
        self.torque_limit = torch.tensor(self.wam.torque_limit, dtype=torch.float64)
        # Launches are checked until well after the nominal ball has passed the net.
        self.launch_check_steps = round((task.net_time + 0.15) / cfg.scene.timestep)

    def _launch_ok(self, states: np.ndarray) -> np.ndarray:
        """A launch is an episode only if its ball passes the net without touching it: a
        ball that hits the net on its way in is the cannon's miss, drawn again."""
        sc = self.config.scene
        x, z = states[:, :, 1], states[:, :, 3]
        reach = sc.net_half_thickness + sc.ball_radius
        low = (np.abs(x) <= reach) & (z - (sc.table_top + sc.net_height) <= sc.ball_radius)
        return (x[:, -1] > reach) & ~low.any(1)

    def _launch(self, idx: np.ndarray) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        cfg = self.config
        lo, hi = cfg.meas_std_range
        meas_std = lo + (hi - lo) * self._draw(idx, lambda g, k: torch.rand(k, generator=g, dtype=torch.float64))
        pos = torch.tensor(cfg.cannon_pos, dtype=torch.float64) + cfg.cannon_pos_std * self._randn(idx, 3)
        vel = torch.tensor(cfg.cannon_vel, dtype=torch.float64) + torch.tensor(cfg.cannon_vel_std) * self._randn(idx, 3)
        spin = cfg.cannon_spin_std * self._randn(idx, 3)
        return pos, vel, spin, meas_std

    def _prior_velocity(self) -> tuple[Tensor, float]:
        return torch.zeros(3, dtype=torch.float64), self.config.prior_velocity_std

    def _context(self) -> Tensor:
        parts = [self.mean]
        if self.trace_context and self.config.uncertainty_feature == "logtrace":
            parts.append(log_position_trace(self.cov)[:, None])
        elif self.trace_context:
            parts.append(torch.diagonal(self.cov, dim1=-2, dim2=-1).sum(-1, keepdim=True))
        return torch.cat(parts, -1).float()

    def _context_form(self) -> tuple[str, int]:
        if not self.trace_context:
            return "state", 0
        return ("state+logtrace" if self.config.uncertainty_feature == "logtrace" else "state+trace"), 0

    def _begin(self) -> None:
        self.min_distance = torch.full((self.n_envs,), float("inf"), dtype=torch.float64)
        self.peak_torque = torch.zeros(self.n_envs, dtype=torch.float64)
        self.saturated_steps = torch.zeros(self.n_envs, dtype=torch.float64)

    def _observe(self, seg: Segment) -> None:
        ball = seg.states[:, :, self.ball_qpos.start : self.ball_qpos.start + 3]
        self.min_distance = torch.minimum(self.min_distance, self._paddle_distance(ball, seg.sensors))
        share = torch.as_tensor(seg.sensors[:, self.substeps - 1 :: self.substeps, 6:13]) / self.torque_limit
        self.peak_torque = peak(self.peak_torque, share)
        self.saturated_steps += saturated(share)

    # --- outcome ----------------------------------------------------------------------------
    def _paddle_distance(self, ball: np.ndarray, sensors: np.ndarray) -> Tensor:
        """Closest distance of the ball's surface to the paddle's disc over a segment, ``[B]``."""
        sc = self.config.scene
        rel = torch.as_tensor(ball - sensors[..., :3])
        normal = torch.as_tensor(sensors[..., 3:6])
        along = (rel * normal).sum(-1)
        radial = (rel - along[..., None] * normal).norm(dim=-1)
        gap = torch.sqrt(
            along.abs().sub(sc.paddle_half_thickness).clamp_min(0) ** 2 + (radial - sc.paddle_radius).clamp_min(0) ** 2
        )
        return (gap - sc.ball_radius).clamp_min(0).amin(-1)

    def _outcome(self) -> tuple[Tensor, dict[str, Tensor]]:
        cfg, sc = self.config, self.config.scene
        ball_q, ball_v = self.state[:, self.ball_qpos], self.state[:, self.ball_qvel]
        unstable = self.unstable.clone()
        hit = torch.as_tensor(ball_v[:, 0] < 0) & ~unstable  # only the racket can send it back
        landing = torch.full((self.n_envs, 2), float("nan"), dtype=torch.float64)
        over_net = torch.zeros(self.n_envs, dtype=torch.bool)
        if bool(hit.any()):
            idx = hit.nonzero().squeeze(-1).numpy()
            start = np.tile(self.flight_sim.default_state(), (idx.size, 1))
            start[:, self.flight_sim.qpos] = ball_q[idx]
            start[:, self.flight_sim.qvel] = ball_v[idx]
            flight = self.flight_sim.run(start, nstep=round(cfg.landing_horizon / sc.flight_timestep))
            unstable[idx] |= torch.as_tensor(flight.unstable)
            path = torch.as_tensor(np.concatenate([ball_q[idx, None, :3], flight.states[:, :, 1:4]], 1))
            land, net_ok = self._landing(path)
            landing[idx], over_net[idx] = land, net_ok
            if self.record:
                self.trajectory.append({"flight": path.numpy(), "flight_index": idx})
        target = torch.tensor(cfg.target, dtype=torch.float64)
        error = (landing - target).norm(dim=-1)
        in_half = (landing[:, 0] > -sc.half_length) & (landing[:, 0] < 0) & (landing[:, 1].abs() < sc.table_width / 2)
        returned = hit & over_net & in_half
        capped = torch.nan_to_num(error, nan=2.0).clamp_max(2.0) / 2
        reward = torch.where(
            returned, -capped, torch.where(hit, -1.0 - capped, -2.0 - self.min_distance.clamp_max(1.0))
        )
        reward = torch.where(unstable, torch.full_like(reward, cfg.unstable_reward), reward)
        hit, returned = hit & ~unstable, returned & ~unstable
        info = {
            "hit": hit.float()[:, None],
            "returned": returned.float()[:, None],
            "landing_error": torch.where(hit, 2 * capped, 0.0).float()[:, None],
            "peak_torque": self.peak_torque.float()[:, None],
            "torque_saturated": (self.saturated_steps / self.movement_steps).float()[:, None],
            "unstable": unstable.float()[:, None],
            "redrawn": self.redrawn.float()[:, None],
        }
        return reward.float()[:, None], info

    def _landing(self, path: Tensor) -> tuple[Tensor, Tensor]:
        """Where paths ``[M, T, 3]`` first come down to the table's height (interpolated), and
        whether they crossed the net's plane above the net."""
        sc = self.config.scene
        h = sc.table_top + sc.ball_radius
        z = path[..., 2]
        down = (z[:, 1:] < h) & (z[:, :-1] >= h)
        has = down.any(1)
        j = down.float().argmax(1)
        rows = torch.arange(path.shape[0])
        a, b = path[rows, j], path[rows, j + 1]
        w = ((a[:, 2] - h) / (a[:, 2] - b[:, 2]).clamp_min(1e-12))[:, None]
        land = torch.where(has[:, None], a[:, :2] + w * (b[:, :2] - a[:, :2]), torch.full_like(a[:, :2], float("nan")))
        x = path[..., 0]
        cross = (x[:, 1:] <= 0) & (x[:, :-1] > 0)
        jc = cross.float().argmax(1)
        net_top = sc.table_top + sc.net_height + sc.ball_radius
        clears = cross.any(1) & (path[rows, jc, 2] > net_top) & (path[rows, jc + 1, 2] > net_top)
        return land, clears | ~cross.any(1)
