"""The gymnasium results page (``docs/results/gymnasium.md``) from a ``--task gym`` run.

    python trainers/more.py --experiment gym --out runs/gym
    python trainers/report.py runs/gym

Besides the run's numbers (from ``summary.json``) the page measures, when it is made:
the step rate of the plain gymnasium env against the episodes per second of the
replanning wrapper, and, for ``Reacher-v5``, a hand-made reference policy whose goal is the
exact inverse kinematics of the target it sees, with and without replanning (what chasing
the moved target is worth under the env's own reward).
"""

from __future__ import annotations

import math
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch

from envs.gym_replanning import GymReplanningEnv
from envs.gym_tasks import MovingTarget, arm_task
from replan_torch import ReplanningPolicy
from trainers.more import plot_learning_curves
from trainers.report_common import compare, fmt, header

IK_EPISODES = 500  # episodes of the inverse-kinematics reference per row
IK_SEED = 1_000_003
SPEED_STEPS = 3000  # control steps of the plain env's timing
SPEED_BATCHES = 6  # batches of 50 episodes of the wrapper's timing


def requirements(run: Path, summary: dict) -> list[str]:
    """What the page needs that the run lacks: a no-replanning configuration and complete trials."""
    lacking = []
    cfgs = summary["configs"]
    if not any(s["config"]["n_plans"] == 1 for s in cfgs.values()):
        lacking.append("a configuration without replanning (n_plans 1)")
    if len({s["config"]["env_id"] for s in cfgs.values()}) != 1:
        lacking.append("a single env_id over all configurations")
    for name, s in cfgs.items():
        if not all(math.isfinite(v) for v in s["trials"]["eval_return"]):
            lacking.append(f"finished trials of {name} (an evaluation is missing)")
    return lacking


# --- speed ------------------------------------------------------------------------------
def plain_step_rate(env_id: str, n_steps: int, n_envs: int = 50) -> dict[str, float]:
    """Control steps per CPU second of the plain env with random actions: one ``gymnasium.make``
    env, and a ``SyncVectorEnv`` of ``n_envs`` (steps of all sub-envs counted). CPU time of this
    process, not wall time, so that other work on a shared machine does not enter."""
    env = gym.make(env_id)
    env.reset(seed=0)
    env.action_space.seed(0)
    t0 = time.process_time()
    for _ in range(n_steps):
        _, _, terminated, truncated, _ = env.step(env.action_space.sample())
        if terminated or truncated:
            env.reset()
    single = n_steps / (time.process_time() - t0)
    env.close()
    vec = gym.vector.SyncVectorEnv([lambda: gym.make(env_id)] * n_envs)
    vec.reset(seed=0)
    vec.action_space.seed(0)
    rounds = max(1, n_steps // n_envs)
    t0 = time.process_time()
    for _ in range(rounds):
        vec.step(vec.action_space.sample())
    vector = rounds * n_envs / (time.process_time() - t0)
    vec.close()
    return {"single": single, "vector": vector}


def wrapper_rate(env_id: str, n_plans: int, n_batches: int, n_envs: int = 50) -> dict[str, float]:
    """Episodes (and control steps) per CPU second of :class:`GymReplanningEnv` with a sampling policy."""
    env = GymReplanningEnv(env_id, n_envs=n_envs, n_plans=n_plans, variant="static", seed=0)
    policy = ReplanningPolicy(env.context_dim, env.param_dim, n_plans, init_mean=env.config.initial_params())
    policy.generator = torch.Generator().manual_seed(0)
    env.rollout(n_plans, policy, break_when_any_done=False)  # warm up
    t0 = time.process_time()
    for _ in range(n_batches):
        env.rollout(n_plans, policy, break_when_any_done=False)
    cpu = time.process_time() - t0
    env.close()
    episodes = n_batches * n_envs / cpu
    return {"episodes": episodes, "steps": episodes * env.n_steps}


# --- the inverse kinematics reference (Reacher) ---------------------------------------------
def reacher_links() -> tuple[float, float]:
    """The reacher's link lengths, read from its MuJoCo model: base to elbow, elbow to fingertip."""
    env = gym.make("Reacher-v5")
    model = env.unwrapped.model
    lengths = float(np.linalg.norm(model.body("body1").pos)), float(np.linalg.norm(model.body("fingertip").pos))
    env.close()
    return lengths


def reacher_reward_weights() -> tuple[float, float]:
    """Reacher-v5's weights of the distance and of the control cost, read from the env."""
    env = gym.make("Reacher-v5")
    weights = float(env.unwrapped._reward_dist_weight), float(env.unwrapped._reward_control_weight)
    env.close()
    return weights


def reacher_ik_return(variant: str, n_plans: int, n_envs: int, seed: int) -> dict[str, float]:
    """Mean return and final distance of the policy whose goal is the exact elbow-up inverse
    kinematics of the context (no forcing term), over ``n_envs`` episodes."""
    l1, l2 = reacher_links()
    env = GymReplanningEnv("Reacher-v5", n_envs=n_envs, n_plans=n_plans, variant=variant, seed=seed)
    td = env.reset()
    total = torch.zeros(n_envs, dtype=torch.float64)
    for _ in range(n_plans):
        angle, r = td["context"].double().unbind(-1)
        r = r.clamp(abs(l1 - l2) + 1e-6, l1 + l2 - 1e-6)  # the nearest reachable point
        q2 = torch.acos(((r**2 - l1**2 - l2**2) / (2 * l1 * l2)).clamp(-1, 1))
        q1 = angle - torch.atan2(l2 * q2.sin(), l1 + l2 * q2.cos())
        goal = torch.stack([q1, q2], -1)
        theta = torch.cat([torch.zeros(n_envs, env.param_dim - 2, dtype=torch.float64), goal], -1)
        td = env.step(td.set("action", theta.float()))
        total += td["next", "reward"].squeeze(-1).double()
        td = td["next"]
    out = {"return": float(total.mean()), "stderr": float(total.std() / n_envs**0.5)}
    out["final_distance"] = float(td["final_distance"].mean())
    env.close()
    return out


def move_protocol() -> str:
    wrapper = MovingTarget(gym.make("Reacher-v5"), index=2)
    lo, hi = wrapper.move_steps
    a, b = wrapper.angle_range
    wrapper.close()
    return f"once per episode, at a control step drawn uniformly from {lo}..{hi}, turned about the base by {a}..{b} rad"


# --- the page ---------------------------------------------------------------------------
def _label(s: dict) -> str:
    c = s["config"]
    if c["n_plans"] == 1:
        return "no replanning"
    kind = "stationary" if c["stationary"] else "non-stationary"
    return f"{kind}, {c['n_plans'] - 1} replans ({c['replan_mode']})"


def page(run: Path, summary: dict, command: str, note: str, docs: Path) -> str:
    cfgs = summary["configs"]
    first = next(iter(cfgs.values()))["config"]
    env_id = first["env_id"]
    task = arm_task(env_id)
    plot_learning_curves(summary, docs / "gymnasium_curves.png")
    probe = GymReplanningEnv(env_id, n_envs=1, n_plans=1, seed=0)
    n_steps, dt = probe.n_steps, probe.dt
    probe.close()
    trials = next(iter(cfgs.values()))["final_return"]["n"]
    lines = header(f"Gymnasium: replanning DMPs learned by MORE on {env_id}", run, command, note)
    lines += [
        f"`envs/gym_replanning.py` runs a DMP ({task.n_basis} basis functions and a goal per joint, "
        f"{task.param_dim} parameters a plan) tracked by a PD law (kp {task.kp}, kd {task.kd}, torques clipped "
        f"to the action space) on `gymnasium.make({env_id!r})`, {n_steps} control steps of {dt:g} s; the reward of "
        "a planning segment is the sum of the env's step rewards, so an episode's return is the env's own "
        f"return. Context: the target in polar coordinates about the base. `perturbed`: the target moves "
        f"{move_protocol()} (`envs.gym_tasks.MovingTarget`). Protocol: {trials} trials x {first['n_iterations']} "
        f"iterations x {first['n_samples']} episodes, the last {first['buffer_size']} kept; epsilon "
        f"{first['epsilon']}, gamma {first['gamma']}, h0 {first['h0']}, initial std {first['init_std']}; "
        f"evaluation of each trial's mean policy on {first['n_eval']} fixed episodes. Wall time "
        f"{summary['wall_seconds'] / 60:.1f} min on this 2-core machine.",
        "",
        "## Final returns",
        "",
        "Mean ± standard error over trials. *Final*: mean sampled return of the last 10 iterations; "
        "*mean policy*: the mean of the trained policy on the evaluation episodes; *final distance*: "
        "fingertip to target at the last control step of the mean policy's episodes.",
        "",
        "| configuration | variant | planning steps | final return | mean-policy return | final distance (m) | "
        "s / trial |",
        "|---|---|---|---|---|---|---|",
    ]
    for s in cfgs.values():
        dist = s["eval"].get("final_distance")
        lines.append(
            f"| {_label(s)} | {s['config']['variant']} | {s['config']['n_plans']} | {fmt(s['final_return'], 2)} | "
            f"{fmt(s['eval_return'], 2)} | {fmt(dist, 4) if dist else 'n/a'} | "
            f"{s['trial_wall_seconds']['mean']:.0f} |"
        )
    lines.append("")
    verdicts = []
    for variant in dict.fromkeys(s["config"]["variant"] for s in cfgs.values()):
        group = {n: s for n, s in cfgs.items() if s["config"]["variant"] == variant}
        base = next((s for s in group.values() if s["config"]["n_plans"] == 1), None)
        if base is None:
            continue
        for s in group.values():
            if s is base:
                continue
            text, z = compare(s["eval_return"], base["eval_return"], 2)
            d_text, _ = compare(s["eval"]["final_distance"], base["eval"]["final_distance"], 3)
            word = "better than" if z > 2 else "worse than" if z < -2 else "not distinguishable from"
            verdicts.append(
                f"- {variant}, {_label(s)}: mean-policy return {text}: {word} no replanning; final distance {d_text}."
            )
    lines += ["Against no replanning (difference in standard errors of the two means):", "", *verdicts, ""]
    if env_id == "Reacher-v5":
        seed, n = IK_SEED, IK_EPISODES
        plans = sorted({s["config"]["n_plans"] for s in cfgs.values()} | {1})
        lines += [
            "## What replanning is worth here: an inverse-kinematics reference",
            "",
            f"A hand-made policy, not learned: each plan's goal is the exact inverse kinematics (elbow up, "
            f"link lengths read from the MuJoCo model) of the target the context shows, no forcing term; "
            f"{n} episodes, computed by this page's script when it is made.",
            "",
            "| variant | planning steps | return (± s.e.) | final distance (m) |",
            "|---|---|---|---|",
        ]
        ik = {}
        for variant in ("static", "perturbed"):
            for k in plans:
                r = ik[variant, k] = reacher_ik_return(variant, k, n, seed)
                lines.append(f"| {variant} | {k} | {r['return']:.2f} ± {r['stderr']:.2f} | {r['final_distance']:.4f} |")
        w_dist, w_ctrl = reacher_reward_weights()
        once, most = ik["perturbed", 1], ik["perturbed", max(plans)]
        pays = "pays" if most["return"] > once["return"] else "does not pay"
        lines += [
            "",
            f"Reaching the moved target costs torque, and Reacher-v5's reward charges `sum(u^2)` per step at "
            f"weight {w_ctrl:g} against the fingertip's distance at weight {w_dist:g}. With exact inverse "
            f"kinematics, replanning {max(plans) - 1} times cuts the final distance on the moving target from "
            f"{once['final_distance']:.4f} m to {most['final_distance']:.4f} m and changes the return from "
            f"{once['return']:.2f} to {most['return']:.2f}: under this reward, chasing the target at this DMP's "
            f"speed {pays}.",
            "",
        ]
    lines += [
        f"`Pusher-v5` is the second built-in arm ({arm_task('Pusher-v5').n_dofs} torque-controlled joints, its "
        "tracking tested in `tests/test_gym_replanning.py`); it has no moving-target variant and is not learned "
        "on this page.",
        "",
    ]
    lines += [
        "## Learning curves",
        "",
        "Mean ± std over trials of each iteration's mean sampled return.",
        "",
        "![learning curves](gymnasium_curves.png)",
        "",
    ]
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # as trainers/more.py trains
    try:
        plain = plain_step_rate(env_id, SPEED_STEPS)
        rates = {
            k: wrapper_rate(env_id, k, SPEED_BATCHES) for k in sorted({s["config"]["n_plans"] for s in cfgs.values()})
        }
    finally:
        torch.set_num_threads(threads)
    lines += [
        "## Speed",
        "",
        "Measured when this page was made, in CPU seconds of the measuring process (the machine is shared, "
        "so wall time would count other work); `SyncVectorEnv` of 50 sub-envs, torch on one thread as in training.",
        "",
        "| what | control steps / CPU s | episodes / CPU s |",
        "|---|---|---|",
        f"| plain `gymnasium.make({env_id!r})`, random actions, one env | {plain['single']:.0f} | "
        f"{plain['single'] / n_steps:.0f} |",
        f"| plain `SyncVectorEnv`, random actions | {plain['vector']:.0f} | {plain['vector'] / n_steps:.0f} |",
    ]
    for k, r in rates.items():
        lines.append(
            f"| `GymReplanningEnv`, {k} planning step{'s' if k > 1 else ''}, DMP + PD + policy | {r['steps']:.0f} | "
            f"{r['episodes']:.0f} |"
        )
    lines += [
        "",
        f"The wrapper runs at {min(r['steps'] for r in rates.values()) / plain['vector']:.2f}x to "
        f"{max(r['steps'] for r in rates.values()) / plain['vector']:.2f}x the plain vector env's step rate.",
        "",
    ]
    return "\n".join(lines)
