"""Robot table tennis with replanning (thesis §5.3; SPEC §6.2), MuJoCo, batched.

A ball cannon behind the opponent's end shoots a ball (noisy position, velocity and
spin) that bounces once on the robot's half. A ceiling-mounted WAM with a racket follows a
DMP (imitated from a planned forehand, :mod:`envs.table_tennis_stroke`) through PD servos
with velocity feed-forward and torque limits, and must return the ball to a target point
on the opponent's half. The policy's action is the DMP's goal (7 joint angles).

Timeline of an episode (times from the launch):
    ``0 .. t_1``: the ball flies, a camera measures its position every ``camera_dt`` with
    Gaussian noise (its level drawn per episode), an EKF filters it; the arm waits.
    ``t_1 = t_hit - pre_hit``: the stroke starts, *before* the bounce, because the arm
    needs that long to reach the ball (torque limits); first planning step.
    ``t_2 .. t_rho``: replanning steps, spaced uniformly up to ``last_replan_lead`` before
    the nominal hit, each with the filter's newer estimate.
    ``t_hit + end_after_hit``: the simulation of the stroke ends; a returned ball's flight
    is simulated on (ball alone) until it comes down to the table's height.

One TorchRL step is one planning segment, integrated for the whole batch by
``mujoco.rollout`` threads (:class:`envs.mujoco_batch.BatchedMuJoCo`).

Context: the filtered ball state ``(p, v)`` at the planning step and, with
``trace_context`` (the thesis's non-stationary policy), the trace of the filter's covariance.

Reward (at the last step), ordered so that hitting, returning over the net and landing
near the target are rewarded in that order:
    miss: ``-2 - min(d, 1)``, ``d`` the closest distance of the ball to the paddle's face;
    hit, not returned: ``-1 - min(e, 2) / 2``, ``e`` the distance of the point where the ball
    comes down to the table's height from the target;
    returned (over the net onto the opponent's half): ``-min(e, 2) / 2``;
    a simulation that went unstable: ``-3``, and it is counted in ``"unstable"``.
The final step also carries ``hit``, ``returned``, ``landing_error`` (``min(e, 2)`` of a hit
ball, else 0) and ``unstable``.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field

import mujoco
import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torch import Tensor
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.envs import EnvBase

from replan_torch.ball_filter import BallEKF, BallModel, fit_ball_model
from replan_torch.dmp import DMP
from replan_torch.robots.wam import N_JOINTS, WAMParams, servo_command

from .mujoco_batch import BatchedMuJoCo
from .table_tennis_scene import BALL_SENTINEL_Z, SceneConfig, table_tennis_mjcf
from .table_tennis_stroke import Stroke, plan_stroke

EPISODE_INFO = ("hit", "returned", "landing_error", "unstable")


@dataclass(frozen=True)
class TableTennisConfig:
    """Constants of the task (times in seconds, lengths in metres)."""

    scene: SceneConfig = field(default_factory=SceneConfig)
    cannon_pos: tuple[float, float, float] = (-1.75, -0.1, 1.2)
    cannon_vel: tuple[float, float, float] = (7.0, 0.3, 0.5)
    cannon_pos_std: float = 0.02
    cannon_vel_std: tuple[float, float, float] = (0.3, 0.2, 0.2)
    cannon_spin_std: float = 60.0  # rad/s about each axis: unobservable, bends flight and bounce
    target: tuple[float, float] = (-0.7, 0.0)  # on the opponent's half
    hit_x: float = 1.4  # the demonstration hits the nominal ball in this plane
    return_flight_time: float = 0.55
    pre_hit: float = 0.4  # stroke start to hit: the first plan is made before the bounce
    post_hit: float = 0.25
    control_dt: float = 0.002  # the servo setpoints' rate (500 Hz, the WAM's)
    camera_dt: float = 0.01
    meas_std_range: tuple[float, float] = (0.005, 0.03)  # per episode: lighting, distance
    filter_accel_std: float = 0.5  # white process noise for the spin the model lacks (measured best)
    filter_bounce_std: float = 0.5
    last_replan_lead: float = 0.1
    end_after_hit: float = 0.1
    landing_horizon: float = 1.2
    dmp_damping: float = 25.0
    dmp_alpha_s: float = 4.0
    n_basis: int = 10
    ik_reference: tuple[float, ...] = (0.0, 0.8, 0.0, 1.5, 0.0, 0.0, 0.0)
    unstable_reward: float = -3.0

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
    return Prepared(xml, ball_model, stroke, hit_time, dmp, weights, goal)


def make_dmp(cfg: TableTennisConfig) -> DMP:
    duration = cfg.pre_hit + cfg.post_hit
    return DMP(N_JOINTS, cfg.n_basis, cfg.control_dt, duration, cfg.dmp_alpha_s, cfg.dmp_damping)


class TableTennisEnv(EnvBase):
    """Batched table tennis, one TorchRL step per planning segment.

    Args:
        n_envs: episodes simulated at once (the env's batch size).
        n_plans: planning steps ``rho`` (1 = plan once at the stroke's start).
        trace_context: append the trace of the filter's covariance to the context.
        replan_mode: ``"replace"`` (``g_k = action``) or ``"add"`` (``g_k = g_{k-1} + action``).
        config: the task's constants.
        seed: seed of the env's own random generator (cannon, camera).
        nthread: MuJoCo threads (default: all cores).

    Keys: ``"context"`` [6 or 7], ``"plan_step"`` [1], ``"action"`` [7] (DMP goal, rad),
    ``("next", "reward")`` [1] and the episode's outcome ``"hit"``, ``"returned"``,
    ``"landing_error"``, ``"unstable"`` [1] (zero before the last step).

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
    ) -> None:
        if replan_mode not in ("replace", "add"):
            raise ValueError(f"replan_mode must be 'replace' or 'add', got {replan_mode!r}")
        if n_plans < 1:
            raise ValueError(f"n_plans must be >= 1, got {n_plans}")
        if n_envs < 1:
            raise ValueError(f"n_envs must be >= 1, got {n_envs}")
        super().__init__(batch_size=torch.Size([n_envs]))
        self.config = cfg = config or TableTennisConfig()
        self.n_envs, self.n_plans, self.replan_mode = n_envs, n_plans, replan_mode
        self.trace_context = n_plans > 1 if trace_context is None else bool(trace_context)
        self.task = prepare(cfg)
        self.wam = WAMParams()
        self.limits = self.wam.limits
        self.dmp, self.weights = self.task.dmp, self.task.weights.expand(n_envs, -1, -1)
        self.context_dim = 7 if self.trace_context else 6
        self.param_dim = N_JOINTS
        self._schedule()
        self.ball_sim = BatchedMuJoCo(
            mujoco.MjModel.from_xml_string(self.task.xml["ball"]), nthread, sentinel=(2, BALL_SENTINEL_Z / 2)
        )
        self.full_sim = BatchedMuJoCo(
            mujoco.MjModel.from_xml_string(self.task.xml["full"]), nthread, sentinel=(9, BALL_SENTINEL_Z / 2)
        )
        self.flight_sim = BatchedMuJoCo(mujoco.MjModel.from_xml_string(self.task.xml["flight"]), nthread)
        self.record = False
        self.trajectory: list[dict] = []
        self.rng = torch.Generator()
        self.rng.manual_seed(0 if seed is None else int(seed))
        self._make_specs()

    # --- schedule ---------------------------------------------------------------------------
    def _schedule(self) -> None:
        """Planning steps, in control steps from the launch, on camera frames."""
        cfg = self.config
        self.substeps = round(cfg.control_dt / cfg.scene.timestep)
        self.frame = round(cfg.camera_dt / cfg.control_dt)  # control steps per camera frame
        hit = round(self.task.hit_time / cfg.control_dt)
        start = round((self.task.hit_time - cfg.pre_hit) / cfg.camera_dt) * self.frame
        last = round((self.task.hit_time - cfg.last_replan_lead) / cfg.camera_dt) * self.frame
        if start < self.frame:
            raise ValueError("the stroke would start before the first camera frame; lower pre_hit")
        if self.n_plans > 1 and last <= start:
            raise ValueError("no time to replan between the stroke's start and last_replan_lead")
        span = (last - start) / max(1, self.n_plans - 1)
        plans = [start + round(k * span / self.frame) * self.frame for k in range(self.n_plans)]
        if len(set(plans)) != len(plans):
            raise ValueError(f"n_plans = {self.n_plans} planning steps do not fit on distinct camera frames")
        self.plan_times = plans + [hit + round(cfg.end_after_hit / cfg.control_dt)]
        self.stroke_start = start

    def _make_specs(self) -> None:
        b = self.batch_size
        info = {k: Unbounded(shape=(*b, 1), dtype=torch.float32) for k in EPISODE_INFO}
        self.observation_spec = Composite(
            context=Unbounded(shape=(*b, self.context_dim), dtype=torch.float32),
            plan_step=Bounded(low=0, high=self.n_plans - 1, shape=(*b, 1), dtype=torch.int64),
            **info,
            shape=b,
        )
        self.action_spec = Unbounded(shape=(*b, self.param_dim), dtype=torch.float32)
        self.reward_spec = Unbounded(shape=(*b, 1), dtype=torch.float32)

    def _set_seed(self, seed: int | None) -> None:
        self.rng.manual_seed(0 if seed is None else int(seed))

    def _randn(self, *shape: int) -> Tensor:
        return torch.randn(*shape, generator=self.rng, dtype=torch.float64)

    # --- tracking -----------------------------------------------------------------------------
    def _measure(self, positions: np.ndarray) -> Tensor:
        """Noisy camera measurements of true positions ``[B, F, 3]``."""
        p = torch.as_tensor(positions, dtype=torch.float64)
        return p + self.meas_std[:, None, None] * self._randn(*p.shape)

    def _track(self, z: Tensor) -> None:
        for f in range(z.shape[1]):
            self.mean, self.cov = self.ekf.update(*self.ekf.predict(self.mean, self.cov), z[:, f])

    def _context(self) -> Tensor:
        parts = [self.mean]
        if self.trace_context:
            parts.append(torch.diagonal(self.cov, dim1=-2, dim2=-1).sum(-1, keepdim=True))
        return torch.cat(parts, -1).float()

    # --- TorchRL interface ----------------------------------------------------------------------
    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDict:
        mask = None if tensordict is None else tensordict.get("_reset", None)
        if mask is not None and not bool(mask.all()):
            raise ValueError("TableTennisEnv's episodes all last n_plans steps: reset every env at once")
        cfg, n = self.config, self.n_envs
        lo, hi = cfg.meas_std_range
        self.meas_std = lo + (hi - lo) * torch.rand(n, generator=self.rng, dtype=torch.float64)
        state = np.tile(self.ball_sim.default_state(), (n, 1))
        pos = torch.tensor(cfg.cannon_pos, dtype=torch.float64) + cfg.cannon_pos_std * self._randn(n, 3)
        vel = torch.tensor(cfg.cannon_vel, dtype=torch.float64) + torch.tensor(cfg.cannon_vel_std) * self._randn(n, 3)
        spin = cfg.cannon_spin_std * self._randn(n, 3)
        qp, qv = self.ball_sim.qpos, self.ball_sim.qvel
        state[:, qp.start : qp.start + 3] = pos.numpy()
        state[:, qv] = torch.cat([vel, spin], -1).numpy()
        # The flight before the stroke, with the arm standing still: the ball alone.
        steps = self.stroke_start * self.substeps
        seg = self.ball_sim.run(state, nstep=steps)
        every = self.frame * self.substeps  # physics steps per camera frame
        frames = np.concatenate([state[:, None, qp.start : qp.start + 3], seg.states[:, every - 1 :: every, 1:4]], 1)
        self.ekf = BallEKF(
            self.task.ball_model,
            cfg.camera_dt,
            self.meas_std,
            accel_std=cfg.filter_accel_std,
            bounce_std=cfg.filter_bounce_std,
        )
        z = self._measure(frames)
        vel_prior = torch.tensor(cfg.cannon_vel, dtype=torch.float64)
        self.mean, self.cov = self.ekf.init(z[:, 0], vel_prior, velocity_std=3 * max(cfg.cannon_vel_std))
        self._track(z[:, 1:])
        # Hand the ball over to the full scene, with the arm at the stroke's start, at rest.
        ball = seg.final
        self.state = np.tile(self.full_sim.default_state(), (n, 1))
        self.state[:, 0] = ball[:, 0]
        fq, fv = self.full_sim.qpos, self.full_sim.qvel
        self.state[:, fq.start : fq.start + N_JOINTS] = self.task.stroke.q[0].numpy()
        self.state[:, fq.start + N_JOINTS : fq.stop] = ball[:, qp]
        self.state[:, fv.start + N_JOINTS : fv.stop] = ball[:, qv]
        self.unstable = torch.as_tensor(seg.unstable)
        self.min_distance = torch.full((n,), float("inf"), dtype=torch.float64)
        q0 = self.task.stroke.q[0].expand(n, -1)
        self.dmp_state = self.dmp.reset(q0)
        self.goal = self.task.goal.expand(n, -1).clone()
        self.plan_step = 0
        if self.record:
            self.trajectory = [{"ball": seg.states[:, :, 1:4], "t": seg.states[:, :, 0]}]
        zeros = torch.zeros(n, 1)
        return TensorDict(
            context=self._context(),
            plan_step=torch.zeros(n, 1, dtype=torch.int64),
            done=torch.zeros(n, 1, dtype=torch.bool),
            terminated=torch.zeros(n, 1, dtype=torch.bool),
            **{k: zeros.clone() for k in EPISODE_INFO},
            batch_size=self.batch_size,
        )

    def _step(self, tensordict: TensorDictBase) -> TensorDict:
        action = tensordict.get("action")
        n, k = self.n_envs, self.plan_step
        if action.shape != (n, self.param_dim):
            raise ValueError(f"action must have shape ({n}, {self.param_dim}), got {tuple(action.shape)}")
        if not bool(torch.isfinite(action).all()):
            raise ValueError("action contains non-finite values")
        if k >= self.n_plans:
            raise RuntimeError("the episode is over: reset the env")
        action = action.to(torch.float64)
        self.goal = action if self.replan_mode == "replace" or k == 0 else self.goal + action
        length = self.plan_times[k + 1] - self.plan_times[k]
        traj = self.dmp.segment(self.dmp_state, self.goal, self.weights, length)
        self.dmp_state = traj.final
        lo, hi = self.limits
        q_des = torch.minimum(torch.maximum(traj.x, lo), hi)
        u = servo_command(q_des, traj.xd, self.wam).numpy().repeat(self.substeps, axis=1)
        seg = self.full_sim.run(self.state, u)
        self.state = seg.final.copy()
        self.unstable |= torch.as_tensor(seg.unstable)
        ball = seg.states[:, :, 8:11]
        self.min_distance = torch.minimum(self.min_distance, self._paddle_distance(ball, seg.sensors))
        if self.record:
            self.trajectory.append(
                {"ball": ball, "t": seg.states[:, :, 0], "q": seg.states[:, :, 1:8], "q_des": q_des.numpy()}
            )
        self.plan_step = k + 1
        done = self.plan_step == self.n_plans
        info = {key: torch.zeros(n, 1) for key in EPISODE_INFO}
        reward = torch.zeros(n, 1)
        if done:
            reward, info = self._outcome()
        else:
            frames = ball[:, self.frame * self.substeps - 1 :: self.frame * self.substeps]
            self._track(self._measure(frames))
        flag = torch.full((n, 1), done, dtype=torch.bool)
        return TensorDict(
            context=self._context(),
            plan_step=torch.full((n, 1), min(self.plan_step, self.n_plans - 1), dtype=torch.int64),
            reward=reward,
            done=flag,
            terminated=flag.clone(),
            **info,
            batch_size=self.batch_size,
        )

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
        fq, fv = self.full_sim.qpos, self.full_sim.qvel
        ball_q = self.state[:, fq.start + N_JOINTS : fq.stop]
        ball_v = self.state[:, fv.start + N_JOINTS : fv.stop]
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
            "unstable": unstable.float()[:, None],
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

    def close(self, *args, **kwargs) -> None:
        for sim in ("ball_sim", "full_sim", "flight_sim"):
            if hasattr(self, sim):
                getattr(self, sim).close()
        super().close(*args, **kwargs)
