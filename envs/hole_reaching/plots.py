"""Pictures of hole reaching episodes, like the thesis's Fig. 2."""

from __future__ import annotations

from pathlib import Path

import torch
from torchrl.envs.utils import ExplorationType, set_exploration_type

from .env import HoleReachingEnv


def _hole_outline(x: float, width: float, depth: float, reach: float = 3.2):
    h = width / 2
    xs = [-0.5, x - h, x - h, x + h, x + h, reach]
    ys = [0.0, 0.0, -depth, -depth, 0.0, 0.0]
    return xs, ys


@torch.no_grad()
def plot_episode(env: HoleReachingEnv, policy, path: Path | str, episode: int = 0, n_poses: int = 6, title: str = ""):
    """Run one batch of episodes with the policy's mean and draw episode ``episode``: arm
    poses, the hole before (grey, dashed) and after its move (black), and the end-effector
    path in red before the move and green after it."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    env.record = True
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        td = env.rollout(env.n_plans, policy, break_when_any_done=False)
    env.record = False
    q = torch.cat([seg["q"][episode] for seg in env.trajectory], 0)  # [T, 3]
    q = torch.cat([env.config.start_q.to(q).unsqueeze(0), q], 0)
    joints, _ = env.kinematics(q)
    ee = joints[:, -1]
    cfg = env.config
    move = int(env.move_step[episode])
    x0 = float(env.hole_start[episode])
    x1 = x0 + float(env.hole_shift[episode])

    fig, ax = plt.subplots(figsize=(6.5, 5.5))
    if x1 != x0:
        ax.plot(*_hole_outline(x0, cfg.hole_width, cfg.hole_depth), "--", color="0.6", lw=1.5, label="hole before")
    ax.plot(*_hole_outline(x1, cfg.hole_width, cfg.hole_depth), "k-", lw=2, label="hole" if x1 == x0 else "hole after")
    for i, t in enumerate(torch.linspace(0, q.shape[0] - 1, n_poses).round().long().tolist()):
        alpha = 0.25 + 0.75 * i / max(1, n_poses - 1)
        ax.plot(joints[t, :, 0], joints[t, :, 1], "o-", color="tab:blue", alpha=alpha, lw=2.5, ms=4)
    split = min(move, q.shape[0] - 1)
    ax.plot(ee[: split + 1, 0], ee[: split + 1, 1], color="tab:red", lw=1.8, label="end-effector before the move")
    if split < q.shape[0] - 1:
        ax.plot(ee[split:, 0], ee[split:, 1], color="tab:green", lw=1.8, label="end-effector after the move")
    for t in env.times[1:-1]:
        ax.plot(ee[t, 0], ee[t, 1], "kx", ms=6)
    ret = float(td["next", "reward"][episode].sum())
    ax.set_title(title or f"hole reaching, {env.n_plans} planning steps (x: replans), return {ret:.2f}")
    ax.set_aspect("equal")
    ax.set_xlim(-0.6, 3.2)
    ax.set_ylim(-1.3, 3.2)
    ax.legend(fontsize=8, loc="upper right")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return ret
