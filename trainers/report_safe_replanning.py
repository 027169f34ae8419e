"""Write ``docs/results/safe_replanning.md`` from a run of ``--experiment safe_replanning``.

    python trainers/more.py --experiment safe_replanning --workers 2 --out runs/safe
    python trainers/report.py runs/safe

Thesis §6 on ball catching: the ways to keep a replanned movement near its start, each
learned as ``ball_catching/pretrain-r2`` is. Every number on the page comes from the run's
``summary.json`` and its trials' checkpoints.
"""

from __future__ import annotations

import math
from pathlib import Path

import torch

from trainers.report_common import checkpoints_lacking, compare, fmt, header, trial_policy

BOUNDS = ("box", "brake", "goal", "safe", "none")
LABELS = {
    "box": "joint box (thesis: cut, zero desired velocity)",
    "brake": "joint box, braking rate limit",
    "goal": "clamped goal",
    "safe": "safe DMP (braking rate limit)",
    "none": "unbounded DMP",
}
COLOURS = {"box": "tab:red", "brake": "tab:purple", "goal": "tab:orange", "safe": "tab:green", "none": "0.3"}
PLOT_THROWS = 3


def requirements(run: Path, summary: dict) -> list[str]:
    """The five configurations and their first trials' checkpoints (the trajectory plot)."""
    names = [f"safe_replanning/{b}" for b in BOUNDS]
    lacking = [f"configuration {n}" for n in names if n not in summary["configs"]]
    return lacking or checkpoints_lacking(run, summary, names)


def plot_curves(cfgs: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(12, 4))
    for b in BOUNDS:
        s = cfgs[f"safe_replanning/{b}"]
        for ax, (m, sd) in zip(
            axes,
            [(s["curve_mean"], s["curve_std"]), (s["curves"]["catch_rate"]["mean"], s["curves"]["catch_rate"]["std"])],
            strict=True,
        ):
            m, sd = torch.tensor(m), torch.tensor(sd)
            x = torch.arange(1, m.numel() + 1)
            ax.plot(x, m, color=COLOURS[b], label=LABELS[b], lw=1.2)
            ax.fill_between(x, m - sd, m + sd, color=COLOURS[b], alpha=0.12)
    for ax, title in zip(axes, ("mean return", "catch rate"), strict=True):
        ax.set_title(f"ball catching, 2 replans by addition: {title} of the iteration's samples", fontsize=10)
        ax.set_xlabel("iteration")
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("mean ± std over trials")
    axes[1].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _episodes(run: Path, cfgs: dict) -> dict:
    """Each bound's trained mean policy (first trial) on the same ``PLOT_THROWS`` throws, recorded."""
    import numpy as np
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    from envs.ball_catching import CatchingConfig, prepare

    start = prepare(CatchingConfig()).start_q.numpy()
    out = {}
    for b in BOUNDS:
        env, policy = trial_policy(run, cfgs[f"safe_replanning/{b}"], PLOT_THROWS, seed=23)
        env.record = True
        with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
            last = env.rollout(env.n_plans, policy, break_when_any_done=False)["next"][:, -1]
        pieces = env.trajectory[1:]
        every = env.substeps
        t = np.concatenate([p["t"] for p in pieces], 1)
        out[b] = {
            "t": t - t[:, :1],
            "q": np.degrees(np.concatenate([p["q"] for p in pieces], 1) - start),
            "q_des": np.degrees(np.concatenate([p["q_des"] for p in pieces], 1) - start),
            "t_des": (t - t[:, :1])[:, every - 1 :: every],
            "torque": np.concatenate([p["sensors"][..., 9:16] for p in pieces], 1) / env.torque_limit.numpy(),
            "caught": last["caught"].squeeze(-1).numpy(),
        }
        env.close()
    return out


def plot_trajectories(episodes: dict, box_deg: float, path: Path) -> int:
    """Commanded and actual angle of the joint that moves furthest, and its servo torque, for
    every bound on the same throws; returns that joint's index."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    spread = sum(abs(e["q_des"]).max((0, 1)) for e in episodes.values())
    joint = int(spread.argmax())
    fig, axes = plt.subplots(2, PLOT_THROWS, figsize=(4.6 * PLOT_THROWS, 6.5), sharex=True, squeeze=False)
    for i in range(PLOT_THROWS):
        top, bottom = axes[0, i], axes[1, i]
        for b, e in episodes.items():
            n = min(e["t_des"].shape[1], e["q_des"].shape[1])
            top.plot(e["t_des"][i, :n], e["q_des"][i, :n, joint], "--", color=COLOURS[b], lw=0.9)
            caught = "caught" if e["caught"][i] > 0 else "missed"
            top.plot(e["t"][i], e["q"][i, :, joint], color=COLOURS[b], lw=1.2, label=f"{LABELS[b]} ({caught})")
            every = e["t"].shape[1] // max(e["t_des"].shape[1], 1)  # the torque at the control rate
            bottom.plot(
                e["t"][i, every - 1 :: every], e["torque"][i, every - 1 :: every, joint], color=COLOURS[b], lw=1.0
            )
        for y in (-box_deg, box_deg):
            top.axhline(y, color="k", lw=0.7, ls=":")
        top.set_title(f"throw {i + 1}: joint {joint + 1} (solid: actual, dashed: commanded)", fontsize=9)
        bottom.set_xlabel("time since the movement started (s)")
        top.grid(alpha=0.3)
        bottom.grid(alpha=0.3)
        top.legend(fontsize=6, loc="best")
    axes[0, 0].set_ylabel("angle from the start (deg)")
    axes[1, 0].set_ylabel("servo torque (share of its limit)")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return joint


def page(run: Path, summary: dict, command: str, note: str, docs: Path) -> str:
    from envs.ball_catching import CatchingConfig

    cfgs = summary["configs"]
    any_cfg = cfgs["safe_replanning/box"]["config"]
    n_trials = len(cfgs["safe_replanning/box"]["seeds"])
    box_deg = math.degrees(CatchingConfig().joint_range)
    plot_curves(cfgs, docs / "safe_replanning_curves.png")
    joint = plot_trajectories(_episodes(run, cfgs), box_deg, docs / "safe_replanning_trajectories.png")
    cc = CatchingConfig()
    lines = header("Safe replanning on ball catching (thesis §6)", run, command, note) + [
        f"Protocol: every bound learned as `ball_catching/pretrain-r2` is: {n_trials} trials x "
        f"{any_cfg['n_iterations']} iterations x {any_cfg['n_samples']} episodes (the last {any_cfg['buffer_size']} "
        f"kept), epsilon {any_cfg['epsilon']}, initial std {any_cfg['init_std']} rad on the DMP goal, 3 planning "
        "steps adding to the goal, the 100 recorded throws. The commanded trajectory is held to the WAM's joint "
        f"velocity and acceleration limits in every configuration. The bounds, all about the same ±{box_deg:.0f}° "
        "around the start:",
        "",
        "- **joint box** (the thesis): the commanded trajectory cut at the box, the desired velocity zero where "
        "it is cut; the simulated joints stop at the box.",
        "- **joint box, braking rate limit**: the same box and stops, but the rate limit never heads for the box "
        "faster than the joint can stop before it at its acceleration limit, so the box never cuts.",
        "- **clamped goal**: the DMP goal clamped to the box after every plan; no box on the trajectory.",
        f"- **safe DMP** (`replan_torch.SafeDMP`): its output kept in the box's range by construction (soft "
        f"margin {cc.safe_margin:g} of the half-width, attraction {cc.safe_attraction:g} C), braking rate limit "
        "and stops as above.",
        "- **unbounded DMP**: none of these (the WAM's own joint ranges).",
        "",
        f"Wall time {summary['wall_seconds'] / 60:.1f} min on this 2-core machine.",
        "",
        "![learning curves](safe_replanning_curves.png)",
        "",
        "## Final numbers",
        "",
        f"The mean policy of every trial on the same {any_cfg['n_eval']} evaluation throws; mean ± standard error "
        f"over {n_trials} trials. Limit: share of episodes in which the box cut the command (clamped goal: the goal "
        f"was clamped); at the box: the joints came within 0.1° of ±{box_deg:.0f}°; torque jump: the largest "
        "change of a servo torque within one 2 ms control step, as a share of its limit, per episode (mean over "
        "episodes; worst: the largest over all evaluation episodes, mean over trials); jerk: RMS of the joints' "
        "jerk over the movement.",
        "",
        "| bound | final return | mean-policy return | catch rate | limit | at the box | peak torque | "
        "torque jump | worst torque jump | jerk RMS (rad/s³) | max excursion (deg) |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for b in BOUNDS:
        s = cfgs[f"safe_replanning/{b}"]
        e = s["eval"]
        lines.append(
            f"| {LABELS[b]} | {fmt(s['final_return'])} | {fmt(s['eval_return'])} | {fmt(e['catch_rate'])} | "
            f"{fmt(e['limit_rate'], 2)} | {fmt(e['box_reached'], 2)} | {fmt(e['peak_torque'], 2)} | "
            f"{fmt(e['torque_jump'], 3)} | {fmt(e['torque_jump_max'], 3)} | {e['jerk_rms']['mean']:.0f} ± "
            f"{e['jerk_rms']['stderr']:.0f} | {math.degrees(e['max_excursion']['mean']):.1f} |"
        )
    safe, box = cfgs["safe_replanning/safe"]["eval"], cfgs["safe_replanning/box"]["eval"]
    text, z = compare(safe["catch_rate"], box["catch_rate"])
    ratio = box["torque_jump"]["mean"] / safe["torque_jump"]["mean"]
    worst = box["torque_jump_max"]["mean"] / safe["torque_jump_max"]["mean"]
    held = "holds" if abs(z) <= 2 else "does not hold"
    cut = "met" if ratio >= 5 else f"missed (by a factor {5 / ratio:.1f})"
    brake = cfgs["safe_replanning/brake"]["eval"]
    bt, bz = compare(safe["torque_jump"], brake["torque_jump"])
    lines += [
        "",
        "## Verdicts",
        "",
        f"- Target 1, the safe DMP catches as well as the joint box (within 2 s.e.): catch rate {text}; it {held}.",
        f"- Target 2, its largest torque jump at least 5x smaller than the box's: {ratio:.1f}x smaller per "
        f"episode ({box['torque_jump']['mean']:.3f} vs {safe['torque_jump']['mean']:.3f}), {worst:.1f}x in the "
        f"worst episode; the target is {cut}.",
        f"- What the braking rate limit alone does (same box, no safe DMP): torque jump safe DMP vs braking box {bt}.",
        "",
        "## The same throws under every bound",
        "",
        f"The first trial's mean policy of each bound on {PLOT_THROWS} throws, joint {joint + 1} (the one the "
        "bounds move furthest): commanded (dashed) and simulated (solid) angle from the start, and its servo "
        f"torque. Dotted: ±{box_deg:.0f}°.",
        "",
        "![trajectories](safe_replanning_trajectories.png)",
        "",
    ]
    return "\n".join(lines)
