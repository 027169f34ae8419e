"""Where a ball catching policy loses its balls: reach, entry, retention.

A ball is caught when three steps succeed in turn:

1. **reach**: some joint configuration inside the +-10 degree box puts the cup's opening on the
   ball's catch point, where its free flight crosses the catch disc's plane (:func:`catch_points`,
   :func:`reachable`; the orientation left free, so this is the most the box allows there, an
   upper bound of what a policy catching at the disc can catch);
2. **entry**: the ball's centre enters the cup (the env's ``entered``; ``touched``: it touched
   the cup at all);
3. **retention**: it is still inside at the end (``caught``; entered and not caught:
   ``bounced_out``).

:func:`catch_funnel` rolls a policy out and says what share of the throws each step keeps and
which step loses the most; :func:`run_funnel` does so for every trial of a stored run.
"""

from __future__ import annotations

import math
from pathlib import Path

import torch
from torch import Tensor

from replan_torch.robots.ball_filter import ballistic_step
from replan_torch.robots.wam import N_JOINTS, WAMToolKinematics


def catch_points(env, half_window: float = 0.0, dt: float = 0.002) -> Tensor:
    """``[n, P, 3]``: each episode's ball on its free flight (from its launch, drag-aware, as the
    env's ball model flies it) where it crosses the plane of the catch disc (``Thrower.catch_point``'s
    x; the first sample past it): its catch point (``P = 1``); with ``half_window > 0`` also every
    ``dt`` within that many seconds of it (the flight a cup could meet it on, a looser reach)."""
    from .env import Thrower

    if not hasattr(env, "launch_vel"):
        raise ValueError("the env has no launches yet: reset it (or roll it out) first")
    state = torch.cat([torch.as_tensor(env.launch_pos, dtype=torch.float64), env.launch_vel], -1)
    plane = Thrower().catch_point[0]
    steps = round(1.0 / dt)
    path = [state[:, :3]]
    for _ in range(steps):
        state = ballistic_step(state, dt, env.task.ball_model)
        path.append(state[:, :3])
    path = torch.stack(path, 1)  # [n, steps + 1, 3]
    crossed = (path[..., 0] <= plane).double().argmax(1)  # the first sample past the plane
    k = round(half_window / dt)
    index = (crossed[:, None] + torch.arange(-k, k + 1)).clamp(0, steps)
    return path.gather(1, index[..., None].expand(-1, -1, 3))


def reachable(
    cfg, points: Tensor, tolerance: float = 0.01, restarts: int = 4, iterations: int = 40, seed: int = 0
) -> tuple[Tensor, Tensor]:
    """Whether some configuration inside the box (``cfg.joint_range`` around the start) puts the
    centre of the cup's opening within ``tolerance`` (m) of one of each episode's ``points [n, P,
    3]``; and that smallest distance ``[n]``. Damped Gauss-Newton steps (forward-difference
    Jacobians, batched over the episodes, their points and ``restarts`` starts: the start
    configuration, then random ones in the box) in coordinates that map onto the box
    (``q = start + range tanh(z)``: inside by construction; a point out of reach drives ``z`` to
    the box's edge, where the distance settles at its smallest)."""
    from .env import prepare

    if points.ndim != 3 or points.shape[-1] != 3:
        raise ValueError(f"points must have shape [n, P, 3], got {tuple(points.shape)}")
    sc = cfg.scene
    tool = WAMToolKinematics(sc.robot_base, "floor", sc.opening_offset, axis=2)
    start = prepare(cfg).start_q
    n, p = points.shape[:2]
    gen = torch.Generator().manual_seed(seed)
    z = torch.cat([torch.zeros(n * p, 1, N_JOINTS, dtype=torch.float64),
                   torch.randn(n * p, restarts - 1, N_JOINTS, generator=gen, dtype=torch.float64)], 1)  # fmt: skip
    z = z.reshape(-1, N_JOINTS)
    target = points.reshape(n * p, 1, 3).expand(-1, restarts, -1).reshape(-1, 3)

    def residual(z: Tensor) -> Tensor:  # [m, k, 3] for z [m, k, 7]
        return tool(start + cfg.joint_range * torch.tanh(z))[0] - target[:, None]

    eps, damping = 1e-6, 1e-6
    eye = torch.eye(N_JOINTS, dtype=torch.float64)
    with torch.no_grad():
        for _ in range(iterations):
            r = residual(z[:, None])[:, 0]
            shifted = z[:, None, :] + eps * eye  # [m, 7, 7]: one joint moved per row
            jac = ((residual(shifted) - r[:, None]) / eps).mT  # [m, 3, 7]
            step = torch.linalg.solve(jac.mT @ jac + damping * eye, -(jac.mT @ r[..., None]))[..., 0]
            z = z + step.clamp(-1.0, 1.0)  # no leap across the tanh's saturation
        best = residual(z[:, None])[:, 0].norm(dim=-1).reshape(n, p * restarts).amin(-1)
    return best <= tolerance, best


def catch_funnel(env, policy, tolerance: float = 0.01) -> dict:
    """Roll ``policy`` out on ``env`` (a :class:`~replan_torch.envs.ball_catching.BallCatchingEnv`,
    its mean: no exploration) and follow its balls through the catch's steps. Returns the shares
    of all throws that are ``reachable`` (:func:`reachable`), ``touched``, ``entered`` and
    ``caught``; the share each step loses (``lost``: unreachable; reachable but not entered, the
    aim; entered but bounced out, the retention) and the step that loses the most (``weakest``)."""
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
        last = env.rollout(env.n_plans, policy, break_when_any_done=False)["next"][:, -1]
    reach, _ = reachable(env.config, catch_points(env), tolerance)
    flag = {k: last[k].squeeze(-1) > 0 for k in ("touched", "entered", "caught")}
    reach_f = reach.double()
    entered, caught = flag["entered"].double(), flag["caught"].double()
    lost = {
        "reach": float(1.0 - reach_f.mean()),
        "entry": float((reach_f * (1.0 - entered)).mean()),
        "retention": float((entered * (1.0 - caught)).mean()),
    }
    return {
        "reachable": float(reach_f.mean()),
        **{k: float(v.double().mean()) for k, v in flag.items()},
        "lost": lost,
        "weakest": max(lost, key=lost.get),
    }


def run_funnel(run: Path, s: dict, domain: str | None = None, n: int = 200, seed: int = 17) -> dict:
    """:func:`catch_funnel` for every trial of the stored configuration ``s`` (a summary's entry),
    on ``n`` throws of ``domain`` (default: where the configuration is evaluated), with the cup
    the run used (runs made before the ``cup`` option: the hard one): each share's mean over
    trials, the trials' values and the step that loses the most on average."""
    from replan_torch.pages.common import trained_policy
    from replan_torch.trainers.configs import TrialConfig

    from .choices import HELD_OUT
    from .env import BallCatchingEnv
    from .task import catching_config

    c = s["config"]
    domain = domain or HELD_OUT.get(c["domain"], c["domain"])
    options = TrialConfig.from_dict(c, strict=False)  # an option the run predates: the value it ran with
    config = catching_config(options.cup, options.safe_band)
    bound = c.get("bound", "auto")
    per = []
    for trial_seed in s["seeds"]:
        env = BallCatchingEnv(n, c["n_plans"], domain=domain, replan_mode=c["replan_mode"], config=config, seed=seed,
                              bound="box" if bound == "auto" else bound)  # fmt: skip
        per.append(catch_funnel(env, trained_policy(run, s, trial_seed, env)))
        env.close()
    keys = ("reachable", "touched", "entered", "caught")
    out = {k: sum(p[k] for p in per) / len(per) for k in keys}
    out["lost"] = {k: sum(p["lost"][k] for p in per) / len(per) for k in per[0]["lost"]}
    out["weakest"] = max(out["lost"], key=out["lost"].get)
    out["trials"] = per
    if not math.isfinite(out["caught"]):
        raise FloatingPointError("the funnel's shares are not finite")
    return out
