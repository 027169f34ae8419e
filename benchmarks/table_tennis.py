"""Speed of table tennis: MuJoCo steps per second through the collector vs raw rollout.

    python benchmarks/table_tennis.py [--threads 1]

For a batch of episodes the env simulates three kinds of MuJoCo steps: the ball alone
before the stroke (0.5 ms), the arm and the ball during it (0.5 ms) and, for balls that
were hit, their free flight (2 ms). "raw" integrates exactly those steps with
``mujoco.rollout`` on the same models, batch and threads, with constant controls and no
Python in between; "collector" is a TorchRL ``Collector`` gathering whole episodes from
the env with the replanning policy (DMP, servo commands, EKF, outcome: everything). The
ratio of the two step rates is the overhead of the env's design (target: >= 80 %).

The peer: a popular MuJoCo table tennis env (2 ms physics step, 2.8 s episodes) runs about
28 episodes/s on this machine; the target is 3x that, with a 4x finer physics step.
"""

from __future__ import annotations

import sys
from pathlib import Path

import mujoco
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from _timing import median_time, setup  # noqa: E402
from torchrl.collectors import Collector  # noqa: E402

from envs.table_tennis import TableTennisEnv  # noqa: E402
from replan_torch import ReplanningPolicy  # noqa: E402


def steps_per_episode(env: TableTennisEnv, hit_rate: float) -> tuple[int, int, int]:
    """Ball-alone, full-scene and flight steps of one episode (the flight for hit balls)."""
    cfg = env.config
    before = env.stroke_start * env.substeps
    stroke = (env.plan_times[-1] - env.plan_times[0]) * env.substeps
    flight = round(cfg.landing_horizon / cfg.scene.flight_timestep)
    return before, stroke, round(hit_rate * flight)


def raw(env: TableTennisEnv, n: int, hit_rate: float) -> float:
    """Seconds for the same MuJoCo steps as one batch of episodes, by plain rollouts."""
    before, stroke, _ = steps_per_episode(env, 1.0)
    flight = round(env.config.landing_horizon / env.config.scene.flight_timestep)
    n_hit = max(1, round(hit_rate * n))
    ball = np.tile(env.ball_sim.default_state(), (n, 1))
    ball[:, 1:4], ball[:, 8:11] = env.config.cannon_pos, env.config.cannon_vel
    full = np.tile(env.full_sim.default_state(), (n, 1))
    full[:, 1:8] = env.task.stroke.q[0].numpy()
    full[:, 8:11], full[:, 22:25] = (0.2, 0.0, 1.0), (5.0, 0.0, -1.0)  # a ball in flight, as in the env
    control = np.tile(env.task.stroke.q[0].numpy(), (n, stroke, 1))
    fly = np.tile(env.flight_sim.default_state(), (n_hit, 1))
    fly[:, 1:4], fly[:, 8:11] = (1.4, 0.0, 1.0), (-4.0, 0.0, 1.5)

    def run():
        env.ball_sim.run(ball, nstep=before)
        env.full_sim.run(full, control)
        env.flight_sim.run(fly, nstep=flight)

    return median_time(run, repeats=5, warmup=1)


def collected(env: TableTennisEnv, n: int) -> tuple[float, float]:
    """Seconds per batch of ``n`` whole episodes through a Collector, and the hit rate."""
    policy = ReplanningPolicy(env.context_dim, env.param_dim, env.n_plans, False, env.config.initial_params(), 0.05)
    collector = Collector(
        env,
        policy,
        frames_per_batch=n * env.n_plans,
        total_frames=-1,
        reset_at_each_iter=True,
        auto_register_policy_transforms=False,
    )
    batches = iter(collector)
    hits = []

    def one():
        batch = next(batches)
        hits.append(float(batch["next", "hit"][:, -1].mean()))

    seconds = median_time(one, repeats=5, warmup=1)
    collector.shutdown()
    return seconds, float(np.mean(hits))


def main() -> None:
    setup(__doc__)
    print(f"mujoco {mujoco.__version__}\n")
    print("| episodes per batch | n_plans | raw MuJoCo steps/s | collector MuJoCo steps/s | ratio | episodes/s |")
    print("|---|---|---|---|---|---|")
    for n in (50, 100, 200):
        for n_plans in (1, 3):
            env = TableTennisEnv(n_envs=n, n_plans=n_plans, seed=0)
            seconds, hit_rate = collected(env, n)
            steps = n * sum(steps_per_episode(env, hit_rate))
            raw_seconds = raw(env, n, hit_rate)
            print(
                f"| {n} | {n_plans} | {steps / raw_seconds:,.0f} | {steps / seconds:,.0f} | "
                f"{raw_seconds / seconds:.0%} | {n / seconds:.0f} |"
            )
            env.close()


if __name__ == "__main__":
    main()
