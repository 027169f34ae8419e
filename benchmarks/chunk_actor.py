"""The replanning chunk actor on step-based TorchRL envs: its cost per env step, and MORE on dm_control.

``python -m benchmarks.chunk_actor`` (needs the ``gym`` and ``dm_control`` extras) measures
and learns, stores what it found in ``docs/results/dm_control_reacher.json`` and writes
``docs/results/dm_control_reacher.md`` and its learning curves from it;
``python -m benchmarks.chunk_actor --page`` rewrites the page from the stored data only.

- **Overhead**: per env step, the simulator's own step (gymnasium's ``env.step``, dm_control's
  ``env.step``), the TorchRL env's step under a policy that writes a constant action, and the
  same under :class:`~replan_torch.ReplanningActor` (the difference is the actor's cost),
  beside :class:`envs.gym_replanning.GymReplanningEnv` (one TorchRL step per planning
  segment over a gymnasium ``SyncVectorEnv``) on the same episodes.
- **Learning**: dm_control's reacher (``envs/dm_control_reacher.py``) through
  ``DMControlEnv``, no replanning against stationary replanning, MORE on the distance reward;
  the learned mean policies evaluated with TorchRL's ``Evaluator`` on the same seeds, on the
  distance reward and on dm_control's own reward (control steps within the target), and
  compared pair by pair (``paired_comparison``).
"""

from __future__ import annotations

import argparse
import json
import logging
import platform
import subprocess
import time
from pathlib import Path

import torch

OUT = Path(__file__).resolve().parents[1] / "docs" / "results"
DATA, PAGE, CURVES = OUT / "dm_control_reacher.json", OUT / "dm_control_reacher.md", "dm_control_reacher_curves.png"
N_STEPS, SEGMENT = 50, 10  # 1 s episodes of 0.02 s control steps; 5 planning segments of 10 steps
CONFIGS = {  # label: (n_plans, stationary)
    "no replanning": (1, False),
    "stationary, 5 plans": (5, True),
}


def _torchrl_steps(env, const, actor, steps: int) -> dict:
    """The env's cost per step through TorchRL: with a constant action, and with the actor."""
    return {
        "TorchRL env step, constant action": _per_step(
            lambda: env.rollout(N_STEPS, const, break_when_any_done=False), steps
        ),
        "TorchRL env step, ReplanningActor": _per_step(
            lambda: env.rollout(N_STEPS, actor, break_when_any_done=False), steps
        ),
    }


def _zero_action(env):
    from tensordict.nn import TensorDictModule

    shape, dtype = env.action_spec.shape, env.action_spec.dtype
    return TensorDictModule(lambda obs: torch.zeros(shape, dtype=dtype), in_keys=["observation"], out_keys=["action"])


def _per_step(fn, steps: int, repeats: int = 5) -> float:
    fn()  # warm up
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best / steps


def overhead(n_envs: int = 8) -> dict:
    """Microseconds per env step (one control step of one episode) of each way of running an episode."""
    import gymnasium as gym
    import numpy as np
    from dm_control import suite
    from torchrl.envs import GymEnv, GymWrapper, InitTracker, SerialEnv, TransformedEnv

    from envs.dm_control_reacher import REACHER, make_reacher
    from envs.gym_replanning import GymReplanningEnv
    from envs.gym_tasks import ARM_TASKS
    from replan_torch import ReplanningActor, ReplanningPolicy

    task = ARM_TASKS["Reacher-v5"]
    rows = {}
    steps = n_envs * N_STEPS

    def policy_for(t):
        return ReplanningPolicy(2, t.param_dim, N_STEPS // SEGMENT, init_mean=t.initial_params(), init_std=0.3)

    raw = gym.make("Reacher-v5")
    raw.reset(seed=0)
    zero = np.zeros(2, dtype=np.float32)

    def raw_gym():
        for _ in range(n_envs):
            raw.reset()
            for _ in range(N_STEPS):
                raw.step(zero)

    env = TransformedEnv(SerialEnv(n_envs, lambda: GymEnv("Reacher-v5")), InitTracker())
    actor = ReplanningActor.for_arm(task, policy_for(task), dt=0.02, segment_steps=SEGMENT, action_spec=env.action_spec)
    const = _zero_action(env)
    wrapper = GymReplanningEnv(task, n_envs=n_envs, n_plans=N_STEPS // SEGMENT, seed=0)
    rows["Reacher-v5 (gymnasium)"] = {
        "simulator step": _per_step(raw_gym, steps),
        **_torchrl_steps(env, const, actor, steps),
        "GymReplanningEnv (one step per segment)": _per_step(
            lambda: wrapper.rollout(N_STEPS // SEGMENT, policy_for(task), break_when_any_done=False), steps
        ),
    }
    # The same episodes as one TorchRL env over gymnasium's own vector env (no SerialEnv of envs).
    vec = gym.vector.SyncVectorEnv(
        [lambda: gym.make("Reacher-v5")] * n_envs, autoreset_mode=gym.vector.AutoresetMode.SAME_STEP
    )
    env = TransformedEnv(GymWrapper(vec), InitTracker())
    actor = ReplanningActor.for_arm(task, policy_for(task), dt=0.02, segment_steps=SEGMENT, action_spec=env.action_spec)
    const = _zero_action(env)
    rows["Reacher-v5 (gymnasium), GymWrapper(SyncVectorEnv)"] = _torchrl_steps(env, const, actor, steps)
    dmc = suite.load("reacher", "easy", task_kwargs={"random": 0, "time_limit": 1.0})
    action = np.zeros(2)

    def raw_dmc():
        for _ in range(n_envs):
            dmc.reset()
            for _ in range(N_STEPS):
                dmc.step(action)

    env = make_reacher(n_envs)
    actor = ReplanningActor.for_arm(
        REACHER, policy_for(REACHER), dt=0.02, segment_steps=SEGMENT, action_spec=env.action_spec
    )
    const = _zero_action(env)
    rows["reacher-easy (dm_control)"] = {
        "simulator step": _per_step(raw_dmc, steps),
        **_torchrl_steps(env, const, actor, steps),
    }
    return {name: {k: round(v * 1e6, 1) for k, v in row.items()} for name, row in rows.items()}


def learn(n_iterations: int, n_envs: int, n_eval: int, seed: int = 0) -> dict:
    """MORE on dm_control's reacher for each of :data:`CONFIGS`; curves and the paired evaluation."""
    from torchrl.collectors import Collector, Evaluator, bootstrap_estimate, paired_comparison

    from envs.dm_control_reacher import REACHER, make_reacher
    from replan_torch import MORE, PlanningSegments, QuadraticRewardModel, ReplanningActor, ReplanningPolicy

    results, episodes = {}, {}
    for label, (n_plans, stationary) in CONFIGS.items():
        torch.manual_seed(seed)
        segment = N_STEPS // n_plans
        env = make_reacher(n_envs)
        env.set_seed(seed)
        policy = ReplanningPolicy(2, REACHER.param_dim, n_plans, stationary=stationary,
                                  init_mean=REACHER.initial_params(), init_std=0.5)  # fmt: skip
        actor = ReplanningActor.for_arm(REACHER, policy, dt=0.02, segment_steps=segment, action_spec=env.action_spec)
        model = QuadraticRewardModel(2, REACHER.param_dim, n_plans, stationary=stationary)
        more = MORE(policy, model, epsilon=0.5, gamma=0.99, h0=-75.0, buffer_size=10 * n_envs)
        frames = n_envs * N_STEPS
        collector = Collector(env, actor, frames_per_batch=frames, total_frames=n_iterations * frames,
                              auto_register_policy_transforms=False)  # fmt: skip
        segments = PlanningSegments(n_plans)
        curve, hits = [], []
        t0 = time.perf_counter()
        for batch in collector:
            info = more.step(segments(batch))
            curve.append(round(float(info["mean_return"]), 3))
            hits.append(round(float(batch["next", "in_target"].sum()) / n_envs, 3))
            print(f"{label}: iteration {len(curve)}, mean return {curve[-1]:.2f}, in target {hits[-1]:.2f}", flush=True)
        wall = time.perf_counter() - t0
        collector.shutdown()
        # The mean policy on the same seeds, on the distance reward and on dm_control's own.
        evals = {}
        for name, dense in (("distance", True), ("in_target", False)):
            evaluator = Evaluator(make_reacher(n_envs, dense=dense), actor, num_trajectories=n_eval, max_steps=N_STEPS)
            evals[name] = evaluator.evaluate_episodes(seed=1000 + seed)["episode_reward"].to(torch.float64)
            evaluator.shutdown()
        episodes[label] = evals
        results[label] = {
            "n_plans": n_plans,
            "stationary": stationary,
            "curve": curve,
            "in_target_curve": hits,
            "wall_s": round(wall, 1),
            "eval_distance": [round(float(x), 4) for x in evals["distance"]],
            "eval_in_target": [round(float(x), 4) for x in evals["in_target"]],
        }
    # A reference: one plan whose goal is the target's inverse kinematics (the elbow bent one way).
    reference = {}
    actor = _ik_reference()
    for name, dense in (("distance", True), ("in_target", False)):
        evaluator = Evaluator(make_reacher(n_envs, dense=dense), actor, num_trajectories=n_eval, max_steps=N_STEPS)
        reference[name] = evaluator.evaluate_episodes(seed=1000 + seed)["episode_reward"].to(torch.float64)
        evaluator.shutdown()
    generator = torch.Generator().manual_seed(0)
    first, second = list(CONFIGS)
    comparison = {}
    for name in ("distance", "in_target"):
        cmp = paired_comparison(episodes[second][name], episodes[first][name], generator=generator)
        comparison[name] = {k: round(float(v), 3) for k, v in cmp.items()}
        for label in CONFIGS:
            est = bootstrap_estimate(episodes[label][name], statistic="mean", generator=generator)
            results[label][f"eval_{name}_mean"] = {k: round(float(v), 3) for k, v in est.items()}
    ik = {f"eval_{name}_mean": {k: round(float(v), 3) for k, v in
          bootstrap_estimate(reference[name], statistic="mean", generator=generator).items()}
          for name in reference}  # fmt: skip
    return {"configs": results, "paired": {"first": second, "second": first, **comparison}, "ik_reference": ik}


def _ik_reference():
    """The actor of one plan, no forcing term, whose goal is the target's inverse kinematics."""
    from envs.dm_control_reacher import LINKS, REACHER
    from replan_torch import PDController, ReplanningActor, ReplanningPolicy
    from replan_torch.chunk_actor import arm_dmp

    def goal(obs, q):
        angle, radius = REACHER.context(obs, q).unbind(-1)
        elbow = torch.acos(((radius**2 - LINKS[0] ** 2 - LINKS[1] ** 2) / (2 * LINKS[0] * LINKS[1])).clamp(-1, 1))
        shoulder = angle - torch.atan2(LINKS[1] * elbow.sin(), LINKS[0] + LINKS[1] * elbow.cos())
        return torch.stack([shoulder, elbow], -1)

    policy = ReplanningPolicy(2, REACHER.param_dim, 1, init_mean=torch.zeros(REACHER.param_dim), init_std=1e-6)
    policy.module.gain[0, -2:] = torch.eye(2, dtype=torch.float64)  # theta's goal = the "context", the IK goal
    pd = PDController(REACHER.kp, REACHER.kd, -1.0, 1.0)
    dmp = arm_dmp(REACHER, 0.02, N_STEPS)
    return ReplanningActor(policy, dmp, N_STEPS, REACHER.joint_state, context_fn=goal, pd=pd)


def _commit() -> str:
    try:
        out = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, check=True)
        return out.stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def render(data: dict) -> str:
    """The page, from the stored data only (the same data give the same bytes)."""
    s = data["settings"]
    lines = [
        "# Replanning on dm_control's reacher, and the chunk actor's cost per env step",
        "",
        f"Made by `python -m benchmarks.chunk_actor` (last: `{data['command']}` at commit `{data['commit']}`) on "
        f"{data['machine']}, a 2-core machine shared with other jobs (the times are what it gave then).",
        "",
        "A replanning DMP policy on TorchRL envs that step once per control step, as an action-chunk actor",
        "(`replan_torch.ReplanningActor` under TorchRL's `MultiStepActorWrapper`, one chunk per planning",
        "segment of 10 control steps) and MORE on the collected steps (`replan_torch.PlanningSegments`).",
        "",
        "## Cost per env step",
        "",
        f"Microseconds per control step of one episode ({s['overhead_envs']} episodes at once, the best of 5",
        "runs; one episode = 50 control steps). *Simulator step*: the env's own `step` without TorchRL;",
        "*constant action*: the TorchRL env (a `SerialEnv` of the episodes, or one `GymWrapper` over gymnasium's",
        "`SyncVectorEnv`) under a policy that writes a constant action; *ReplanningActor*: the same env under",
        "the chunk actor, whose cost is the difference; `GymReplanningEnv`: the same episodes in the",
        "project's wrapper env, one TorchRL step per planning segment.",
        "",
    ]
    ov = data["overhead"]
    cols = list(dict.fromkeys(k for row in ov.values() for k in row))
    lines += ["| env | " + " | ".join(cols) + " | actor's cost |", "|---" * (len(cols) + 2) + "|"]
    for name, row in ov.items():
        cost = row["TorchRL env step, ReplanningActor"] - row["TorchRL env step, constant action"]
        cells = [f"{row[c]:.1f}" if c in row else "-" for c in cols]
        lines.append(f"| {name} | " + " | ".join(cells) + f" | {cost:.1f} |")
    lines += [
        "",
        "## Learning on dm_control's reacher",
        "",
        "dm_control's `reacher-easy` through TorchRL's `DMControlEnv` (`envs/dm_control_reacher.py`): a",
        "2-joint arm with weak motors, the target at a random angle and radius, the joints at random angles;",
        "episodes of 1 s (50 control steps). dm_control's reward is 1 while the fingertip is in the target",
        "and 0 elsewhere; MORE learns on minus the fingertip's distance to the target (few early episodes",
        "earn any of the sparse reward), and both are reported. The context is the target in polar",
        "coordinates around the base; the DMP has 3 basis functions a joint (8 parameters a plan), tracked",
        "by a PD law (kp 1, kd 0.05) on the torques.",
        "",
        f"One trial a configuration, {s['n_iterations']} iterations of {s['n_envs']} episodes, a buffer of the",
        f"last {10 * s['n_envs']} episodes, KL bound 0.5, entropy schedule gamma 0.99, initial std 0.5. After",
        f"training, the mean policy on {s['n_eval']} episodes of fixed seeds (`Evaluator.evaluate_episodes`),",
        "the same episodes for both configurations; mean with a 95 % bootstrap interval.",
        "",
        f"![learning curves]({CURVES})",
        "",
        "| configuration | plans | return (distance), mean policy | steps in the target, mean policy "
        "| last iteration's mean return | wall time (s) |",
        "|---|---|---|---|---|---|",
    ]
    for label, r in data["learning"]["configs"].items():
        d, h = r["eval_distance_mean"], r["eval_in_target_mean"]
        lines.append(
            f"| {label} | {r['n_plans']} | {d['estimate']:.2f} [{d['ci_low']:.2f}, {d['ci_high']:.2f}] "
            f"| {h['estimate']:.2f} [{h['ci_low']:.2f}, {h['ci_high']:.2f}] "
            f"| {r['curve'][-1]:.2f} | {r['wall_s']:.0f} |"
        )
    ik = data["learning"].get("ik_reference")
    if ik is not None:
        d, h = ik["eval_distance_mean"], ik["eval_in_target_mean"]
        lines.append(
            f"| reference: the goal at the target's inverse kinematics | 1 | {d['estimate']:.2f} "
            f"[{d['ci_low']:.2f}, {d['ci_high']:.2f}] | {h['estimate']:.2f} [{h['ci_low']:.2f}, {h['ci_high']:.2f}] "
            "| - | - |"
        )
    p = data["learning"]["paired"]
    lines += [
        "",
        f"Paired on the same episodes, {p['first']} minus {p['second']} (TorchRL's `paired_comparison`):",
        "",
        "| reward | mean difference | 95 % interval | share of episodes better |",
        "|---|---|---|---|",
    ]
    for name, label in (("distance", "distance"), ("in_target", "steps in the target")):
        c = p[name]
        lines.append(
            f"| {label} | {c['estimate']:+.2f} | [{c['ci_low']:+.2f}, {c['ci_high']:+.2f}] "
            f"| {c['probability_of_improvement']:.0%} |"
        )
    lines += ["", data["note"], ""]
    return "\n".join(lines)


def plot(data: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 3.2))
    for label, r in data["learning"]["configs"].items():
        axes[0].plot(range(1, len(r["curve"]) + 1), r["curve"], label=label)
        axes[1].plot(range(1, len(r["in_target_curve"]) + 1), r["in_target_curve"], label=label)
    axes[0].set_ylabel("mean return (minus distance, summed)")
    axes[1].set_ylabel("steps in the target per episode")
    for ax in axes:
        ax.set_xlabel("iteration")
    axes[1].legend(loc="center left", bbox_to_anchor=(1.02, 0.5))
    fig.suptitle(f"dm_control reacher-easy, one trial, {data['settings']['n_envs']} episodes an iteration")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def write_page(data: dict) -> None:
    PAGE.write_text(render(data))
    plot(data, OUT / CURVES)


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--page", action="store_true", help="rewrite the page from the stored data only")
    p.add_argument(
        "--part",
        choices=["all", "overhead", "learning"],
        default="all",
        help="measure only this part, keeping the stored data of the other",
    )
    p.add_argument("--n-iterations", type=int, default=40)
    p.add_argument("--n-envs", type=int, default=16)
    p.add_argument("--n-eval", type=int, default=32)
    p.add_argument("--note", default="", help="what the run found, in words (stored with the data)")
    args = p.parse_args(argv)
    logging.getLogger("torchrl").setLevel(logging.WARNING)
    torch.set_num_threads(1)
    if not args.page:
        data = json.loads(DATA.read_text()) if args.part != "all" and DATA.exists() else {}
        command = "python -m benchmarks.chunk_actor" + (f" --part {args.part}" if args.part != "all" else "")
        data.update(command=command, commit=_commit(), machine=f"{platform.machine()}, 1 torch thread")
        settings = data.setdefault("settings", {"overhead_envs": 8})
        if args.part in ("all", "overhead"):
            data["overhead"] = overhead(settings["overhead_envs"])
        if args.part in ("all", "learning"):
            settings.update(n_iterations=args.n_iterations, n_envs=args.n_envs, n_eval=args.n_eval)
            data["learning"] = learn(args.n_iterations, args.n_envs, args.n_eval)
        data.setdefault("note", args.note)
        DATA.write_text(json.dumps(data, indent=1) + "\n")
    data = json.loads(DATA.read_text())
    if args.note:
        data["note"] = args.note
        DATA.write_text(json.dumps(data, indent=1) + "\n")
    write_page(data)
    print(render(data))


if __name__ == "__main__":
    main()
