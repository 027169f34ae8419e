"""The table tennis page (``table_tennis.md``, thesis §5.3) from a run of ``--experiment table_tennis``.

    python trainers/more.py --experiment table_tennis --out runs/table_tennis
    python trainers/report.py runs/table_tennis --command "python trainers/more.py --experiment table_tennis ..."

Every number on the page comes from the run's ``summary.json``; the pictures come from the
checkpoints of the first trial of each configuration, run on fixed episodes.
"""

from __future__ import annotations

from pathlib import Path

from envs.table_tennis.plots import plot_paths_3d, record_episode, render_episode
from trainers.pages.common import (
    checkpoints_lacking,
    compare,
    fmt,
    header,
    plot_band,
    save_figure,
    std_ratio_interval,
    trial_policy,
)

OUTCOMES = ("hit_rate", "return_rate", "landing_error")


def requirements(runs: list[Path], summaries: list[dict]) -> list[str]:
    """What the page needs and the run lacks: a configuration without and one with replanning,
    and the first trials' checkpoints."""
    (run,), (summary,) = runs, summaries
    plans = [s["config"]["n_plans"] for s in summary["configs"].values()]
    lacking = [] if 1 in plans else ["a configuration without replanning (n_plans 1)"]
    lacking += [] if any(n > 1 for n in plans) else ["a configuration with replanning (n_plans > 1)"]
    return lacking + checkpoints_lacking(run, summary, list(summary["configs"]))


def plot_curves(summary: dict, path: Path) -> None:
    """Fig. 6: mean return per iteration (mean ± std over trials), hit and return rates."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(15, 4.2))
    palette = iter(["tab:orange", "tab:green", "tab:purple", "tab:brown", "tab:pink"])
    for name, s in summary["configs"].items():
        short = name.split("/", 1)[-1]
        # The thesis's pair keeps its colours: black without replanning, blue with it.
        color = {"no-replanning": "black", "nonstationary-r2": "tab:blue"}.get(short) or next(palette)
        label = name.split("/", 1)[-1]
        series = [("mean return", s["curve_mean"], s["curve_std"])]
        series += [(k.replace("_", " "), s["curves"][k]["mean"], s["curves"][k]["std"]) for k in OUTCOMES[:2]]
        for ax, (title, m, sd) in zip(axes, series, strict=True):
            plot_band(ax, m, sd, color, label, alpha=0.15)
            ax.set_title(f"table tennis: {title} of the iteration's samples", fontsize=10)
            ax.set_xlabel("iteration")
            ax.grid(alpha=0.3)
    axes[0].set_ylabel("mean ± std over trials")
    axes[0].legend(fontsize=8)
    save_figure(fig, path)


def pictures(run: Path, summary: dict, docs: Path) -> list[str]:
    """A rendered learned stroke (Fig. 5) and 3-D paths of both policies on the same balls."""
    lines = []
    recs = {}
    for name, s in summary["configs"].items():
        env, policy = trial_policy(run, s, 12, seed=11)
        recs[name] = (env, record_episode(env, policy))
    name = max(recs, key=lambda k: summary["configs"][k]["config"]["n_plans"])
    env, rec = recs[name]
    returned = rec["returned"].nonzero()[0]
    failure = "no ball of the recorded episodes was returned" if not returned.size else None
    if failure is None:
        failure = render_episode(env, rec, int(returned[0]), docs / "table_tennis_scene.png")
    if failure is not None:
        print(f"table tennis page: no rendered scene ({failure}); the 3-D plots stand in")
    else:
        lines += [
            f"A learned stroke of `{name}` (its mean, first trial), rendered by MuJoCo offscreen at the hit: "
            "the ball's path before the stroke (orange), during it (red), after the hit (green), the paddle's "
            "path (blue). Cf. thesis Fig. 5.",
            "",
            "![scene](table_tennis_scene.png)",
            "",
        ]
    lines += [
        "The same 6 balls for every configuration (means, first trials): the ball before the stroke (orange), "
        "during it "
        "(red), after the hit until it comes down to the table's height (green), the paddle (blue; dots mark the "
        "planning steps), the target (star).",
        "",
    ]
    for name, (env, rec) in recs.items():
        short = name.split("/", 1)[-1]
        file = f"table_tennis_paths_{short}.png"
        title = f"{short}: 6 balls, {int(rec['hit'][:6].sum())} hit, {int(rec['returned'][:6].sum())} returned"
        plot_paths_3d(env, rec, list(range(6)), docs / file, title)
        lines += [f"![{short}]({file})", ""]
        env.close()
    return lines


def _find(cfgs: dict, suffix: str) -> dict | None:
    return next((s for name, s in cfgs.items() if name.split("/", 1)[-1] == suffix), None)


def make(runs: list[Path], summaries: list[dict], commands: list[str], note: str, docs: Path) -> str:
    from envs.table_tennis import TableTennisConfig, prepare
    from replan_torch.robots.wam import WAMParams

    (run,), (summary,) = runs, summaries
    plot_curves(summary, docs / "table_tennis_curves.png")
    cfgs = summary["configs"]
    any_cfg = next(iter(cfgs.values()))["config"]
    none = _find(cfgs, "no-replanning")
    ns = next(s for s in cfgs.values() if s["config"]["n_plans"] > 1 and s["config"].get("trace", "auto") != "off")
    n_trials = none["final_return"]["n"]
    full = summary["wall_seconds"] * (7 / n_trials) * (1000 / any_cfg["n_iterations"]) / 3600
    tt = TableTennisConfig()
    task, wam = prepare(tt), WAMParams()
    redrawn = sum(s["eval"].get("redrawn", {"mean": 0.0})["mean"] for s in cfgs.values()) / len(cfgs)
    lines = header("Table tennis results (thesis §5.3)", commands, note) + [
        f"Protocol of this run: {n_trials} trials x {any_cfg['n_iterations']} iterations x {any_cfg['n_samples']} "
        f"new episodes per iteration, the last {any_cfg['buffer_size']} kept; epsilon {any_cfg['epsilon']}, "
        f"gamma {any_cfg['gamma']}, h0 {any_cfg['h0']}, initial std {any_cfg['init_std']} rad on the DMP goal. "
        f"Wall time {summary['wall_seconds'] / 60:.1f} min on this 2-core machine; the thesis protocol (7 trials x "
        f"1000 iterations, `--experiment table_tennis_thesis`) would take about {full:.1f} h here.",
        "",
        "The task (`envs/table_tennis/`): a cannon shoots balls with noisy position, velocity and spin over a net "
        "that collides (the nominal ball clears it by 13 cm; a launch whose ball hits the net on the way in is "
        f"drawn again: {redrawn:.3f} redraws per evaluation episode). The camera's noise is drawn per ball; the "
        f"EKF does not know it: it assumes {tt.filter_meas_std * 100:.0f} cm for every ball, and starts "
        f"{tt.detection_delay * 1000:.0f} ms after the launch from a prior that knows neither the launch point nor "
        f"the aim (velocity 0 ± {tt.prior_velocity_std:.0f} m/s). The commanded joint trajectory is held to joint "
        f"velocity limits {wam.velocity_limit} rad/s and acceleration limits {wam.accel_limit} rad/s^2 (Barrett "
        "publishes no per-joint figures; these are the empirically determined limits of a WAM swinging a racket, "
        "from CORE Robotics Lab's wheelchair tennis robot, see `replan_torch/robots/wam.py`). Within them the swing "
        "to the hit needs at least 0.40 s (`python -m benchmarks.table_tennis_limits`), while the nominal ball "
        f"bounces {task.hit_time - task.bounce_time:.2f} s before the hit: the first plan is made "
        f"{tt.pre_hit} s before the nominal hit, before the bounce. The stroke planner uses the racket's "
        f"restitution measured in the simulation ({task.stroke.restitution:.3f} at the demonstration's impact). "
        "The non-stationary policy replans twice, with the filter's newer estimate and (unless `no-trace`) its "
        "covariance's trace in the context. Reward: miss `-2 - min(d, 1)`, hit but not returned "
        "`-1 - min(e, 2)/2`, returned `-min(e, 2)/2` (`d`: closest ball-paddle distance, `e`: distance of the "
        "landing point from the target).",
        "",
        "## Final numbers",
        "",
        "Final return: mean over the last 10 iterations of the sampled episodes. The other columns: the mean "
        f"policy (no exploration) on the same {any_cfg['n_eval']} evaluation balls for every trial. Mean ± "
        f"standard error over {n_trials} trials; landing error over the returned balls (m); limited: the share of "
        "control steps whose command the joint limits changed.",
        "",
        "| configuration | planning steps | final return | mean-policy return | hit rate | return rate | "
        "landing error (m) | limited | std of final return over trials | s / trial |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name, s in cfgs.items():
        e = s["eval"]
        limited = fmt(e["rate_limited"], 2) if "rate_limited" in e else ""
        lines.append(
            f"| {name} | {s['config']['n_plans']} | {fmt(s['final_return'])} | {fmt(s['eval_return'])} | "
            f"{fmt(e['hit_rate'])} | {fmt(e['return_rate'])} | {fmt(e['landing_error'])} | {limited} | "
            f"{s['final_return']['std']:.3f} | {s['trial_wall_seconds']['mean']:.0f} |"
        )
    text, z = compare(ns["eval_return"], none["eval_return"])
    lines += ["", "The thesis's claims, checked (mean-policy returns; 2 s.e.):", ""]
    lines.append(
        f"- replanning is clearly better than no replanning: {'holds' if z > 2 else 'does not hold'} here "
        f"({text}; return rate {ns['eval']['return_rate']['mean']:.0%} vs {none['eval']['return_rate']['mean']:.0%})."
    )
    plain = _find(cfgs, ns["config"]["name"].split("/", 1)[-1] + "-no-trace")
    if plain is not None:
        text, z = compare(plain["eval_return"], none["eval_return"])
        lines.append(
            f"- the same with replanning whose context lacks the trace: {'holds' if z > 2 else 'does not hold'} "
            f"({text}; return rate {plain['eval']['return_rate']['mean']:.0%} vs "
            f"{none['eval']['return_rate']['mean']:.0%})."
        )
    if "trials" in ns and n_trials > 2:
        ratio, lo, hi = std_ratio_interval(ns["trials"]["final_return"], none["trials"]["final_return"])
        verdict = "holds" if hi < 1 else ("does not hold" if lo > 1 else "is not supported by this run")
        lines.append(
            f"- with smaller variance across trials: {verdict} (std of the final return over trials, replanning "
            f"over no replanning: {ratio:.2f}, 95 % bootstrap interval [{lo:.2f}, {hi:.2f}] from {n_trials} trials "
            "each; the claim needs the whole interval below 1)."
        )
    lines += ["", "What the trace and the timing buy (ablations):", ""]
    pairs = [
        ("the trace, with replanning", ns, _find(cfgs, ns["config"]["name"].split("/", 1)[-1] + "-no-trace")),
        ("the trace, without replanning", _find(cfgs, "no-replanning-trace"), none),
        ("planning early (no replanning) over one late plan", none, _find(cfgs, "late-single-plan")),
        ("replanning over one late plan", ns, _find(cfgs, "late-single-plan")),
    ]
    for label, a, b in pairs:
        if a is None or b is None:
            continue
        text, z = compare(a["eval_return"], b["eval_return"])
        word = "helps" if z > 2 else ("hurts" if z < -2 else "makes no difference measurable here")
        short_a, short_b = (c["config"]["name"].split("/", 1)[-1] for c in (a, b))
        lines.append(f"- {label}: {word} ({short_a} vs {short_b}: {text}).")
    lines += [
        "",
        "## Learning curves (cf. Fig. 6)",
        "",
        "![learning curves](table_tennis_curves.png)",
        "",
        "## Pictures",
        "",
    ]
    lines += pictures(run, summary, docs)
    return "\n".join(lines)
