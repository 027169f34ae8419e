"""Does the WAM's table tennis stroke have to start before the bounce? Swing lengths against
the joint velocity and acceleration limits, and the late single plan.

    python -m benchmarks.table_tennis_limits

For swings (stroke start to hit) of several lengths, the planned demonstration's peak joint
velocity and acceleration as shares of the WAM's limits (``WAMParams``; planning refuses a
swing above 100 %), then the nominal ball with the demonstration's mean: hit and return
with the early start (``pre_hit``) and with the late single plan (made as late as the stroke,
compressed into the time left, keeps to the limits: :func:`replan_torch.envs.table_tennis.env.late_plan_lead`).
Beside the quintic's, the time-optimal bound (:func:`replan_torch.robots.wam.time_optimal_swing`): the shortest swing
any trajectory within the limits allows, from the stroke's start and from rest anywhere. With the stricter
set (``STRICT_ACCEL_LIMIT``) that bound exceeds the swing the ball leaves, so the strict robot's only
experiment is the default's stroke played through its rate limiter (``TableTennisConfig.wam``): the
nominal table's last row. Then the same question for every hitting state that returns the
nominal ball, not only the demonstration's (:func:`replan_torch.envs.table_tennis.reach.fastest_return`,
a few minutes): the shortest swing from the waiting pose and the least margin over the time the
ball leaves after its bounce (negative: a swing starting after the bounce reaches that state).
The task's default constants (its camera and contacts), the nominal ball without noise.
"""

from __future__ import annotations

import re
from dataclasses import replace

import torch
from torchrl.envs.utils import ExplorationType, set_exploration_type

from benchmarks._timing import setup
from replan_torch import ReplanningPolicy
from replan_torch.envs.table_tennis import TableTennisConfig, TableTennisEnv, prepare
from replan_torch.envs.table_tennis.env import late_plan_lead
from replan_torch.envs.table_tennis.reach import fastest_return
from replan_torch.envs.table_tennis.stroke import limit_usage
from replan_torch.envs.table_tennis.task import TableTennisOptions, table_tennis_config
from replan_torch.robots.wam import STRICT_ACCEL_LIMIT, WAMParams, time_optimal_swing


def usage(cfg: TableTennisConfig, pre_hit: float) -> tuple[float, float]:
    """Peak |qd| and |qdd| of the swing, as the largest share of any joint's limit."""
    task = prepare(replace(cfg, pre_hit=pre_hit, post_hit=max(pre_hit, cfg.post_hit)))  # may refuse
    return limit_usage(task.stroke.q, cfg.control_dt)


def nominal(cfg: TableTennisConfig, late: bool) -> dict:
    env = TableTennisEnv(n_envs=1, n_plans=1, config=cfg, seed=0, nthread=1, late_start=late)
    policy = ReplanningPolicy(env.context_dim, env.param_dim, 1, False, cfg.initial_params(), 0.1)
    with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
        last = env.rollout(1, policy, break_when_any_done=False)["next"][:, -1]
    env.close()
    return {k: float(last[k][0]) for k in ("hit", "returned", "landing_error", "rate_limited")}


def main(argv=None) -> None:
    setup(__doc__, argv)
    quiet = {"cannon_pos_std": 1e-9, "cannon_vel_std": (1e-9,) * 3, "cannon_spin_std": 0.0}
    clean = replace(table_tennis_config(TableTennisOptions()), **quiet)  # the task's defaults, the nominal ball
    task = prepare(clean)
    print(
        f"nominal ball: bounce {task.hit_time - task.bounce_time:.2f} s before the hit; configured swing "
        f"{clean.pre_hit} s, last replanning {clean.last_replan_lead} s before the hit\n"
    )
    print("| swing (s) | peak velocity / limit | peak acceleration / limit | plannable |")
    print("|---|---|---|---|")
    for pre in (0.1, 0.2, 0.3, 0.35, 0.4, 0.45, 0.5):
        try:
            v, a = usage(clean, pre)
            print(f"| {pre:.2f} | {v:.0%} | {a:.0%} | yes |")
        except ValueError as err:  # planning refused: the message carries the shares
            v, a = re.search(r"peak velocity (\d+)%, acceleration (\d+)%", str(err)).groups()
            print(f"| {pre:.2f} | {v}% | {a}% | no |")
    # The shortest swing any trajectory within the limits allows (each joint alone, bang-bang), against
    # the quintic's: from the configured stroke's start, and from rest anywhere (the start free).
    stroke = task.stroke
    print("\n| time-optimal bound on the swing (s) | WAM limits | stricter limits (joints 1-3 about half) |")
    print("|---|---|---|")
    strict = WAMParams(accel_limit=STRICT_ACCEL_LIMIT)
    for label, d in (
        ("from the configured stroke's start", stroke.q_hit - stroke.q[0]),
        ("from rest, the start free", None),
    ):
        row = []
        for p in (WAMParams(), strict):
            if d is None:  # accelerate straight to the hitting velocity: |v| / a, the slowest joint
                t = (stroke.qd_hit.abs() / torch.tensor(p.accel_limit, dtype=torch.float64)).max()
            else:
                t = time_optimal_swing(d, stroke.qd_hit, p).max()
            row.append(f"{float(t):.3f}")
        print(f"| {label} | {row[0]} | {row[1]} |")
    print(f"| the nominal ball's bounce before the hit | {task.hit_time - task.bounce_time:.3f} | |")
    # The movement may start once the camera has seen the ball twice (BallTaskEnv._schedule).
    latest_seen = (round(max(clean.detection_delay) / clean.camera_dt) + 2) * clean.camera_dt
    longest = f"{task.hit_time - latest_seen:.3f}"
    print(f"| the longest swing the ball allows (seen twice at the latest detection) | {longest} | {longest} |")
    # Any hitting state that returns the nominal ball, not only the demonstration's (reach.py)
    r = fastest_return(clean)
    print(f"\nOver {r['states']} hitting states that return the nominal ball ({r['reached']} within reach):")
    print("\n| from the waiting pose | s | hit after the bounce (s) | landing (m) | flight (s) |")
    print("|---|---|---|---|---|")
    for label, key, at in (
        ("the shortest swing", r["bound"], r["bound_at"]),
        ("least margin: swing minus time from the bounce", r["least_margin"], r["least_margin_at"]),
        ("least margin, the normal speed alone asked", r["normal_speed_only_least_margin"], r["normal_speed_only_at"]),
    ):
        landing = f"({at['landing'][0]:.1f}, {at['landing'][1]:.1f})"
        print(f"| {label} | {key:.3f} | {at['hit_after_bounce']:.2f} | {landing} | {at['flight_time']:.2f} |")
    print(f"\n{r['after_bounce']} of them can be reached by a swing that starts after the bounce (margin < 0).")
    print("\n| nominal ball, demonstration's mean | hit | returned | landing error (m) | control steps limited |")
    print("|---|---|---|---|---|")
    late_swing = f"late single plan ({late_plan_lead(clean):.2f} s swing, the shortest the limits allow it)"
    on_strict = replace(clean, wam=strict)
    rows = [("early start (configured swing)", clean, False), (late_swing, clean, True)]
    rows.append(("early start on the strict robot (the same stroke, rate-limited)", on_strict, False))
    for label, cfg, late in rows:
        r = nominal(cfg, late)
        outcome = f"{r['hit']:.0f} | {r['returned']:.0f} | {r['landing_error']:.3f} | {r['rate_limited']:.0%}"
        print(f"| {label} | {outcome} |")
    try:
        late_plan_lead(on_strict)
    except ValueError as err:  # the stroke needs longer than pre_hit within the strict limits
        need = re.search(r"swing of ([\d.]+) s", str(err)).group(1)
        print(f"| late single plan on the strict robot | none: the stroke needs a {need} s swing | | | |")


if __name__ == "__main__":
    main()
