"""Write ``docs/results/table_tennis.md`` from a table tennis run of ``trainers/more.py``.

    python trainers/more.py --experiment table_tennis --out runs/table_tennis
    python trainers/report.py runs/table_tennis --command "python trainers/more.py --experiment table_tennis ..."

Every number on the page comes from the run's ``summary.json``; the pictures come from the
checkpoints of the first trial of each configuration, run on fixed episodes.
"""

from __future__ import annotations

from pathlib import Path

import torch

from envs.table_tennis.plots import plot_paths_3d, record_episode, render_episode
from trainers.report_common import checkpoints_lacking, fmt, header, trial_policy

OUTCOMES = ("hit_rate", "return_rate", "landing_error")


def requirements(run: Path, summary: dict) -> list[str]:
    """What the page needs and the run lacks: a configuration without and one with replanning,
    and the first trials' checkpoints."""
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
    for name, s in summary["configs"].items():
        color = "black" if s["config"]["n_plans"] == 1 else "tab:blue"
        label = name.split("/", 1)[-1]
        series = [("mean return", s["curve_mean"], s["curve_std"])]
        series += [(k.replace("_", " "), s["curves"][k]["mean"], s["curves"][k]["std"]) for k in OUTCOMES[:2]]
        for ax, (title, m, sd) in zip(axes, series, strict=True):
            m, sd = torch.tensor(m), torch.tensor(sd)
            x = torch.arange(1, m.numel() + 1)
            ax.plot(x, m, color=color, label=label, lw=1.2)
            ax.fill_between(x, m - sd, m + sd, color=color, alpha=0.15)
            ax.set_title(f"table tennis: {title} of the iteration's samples", fontsize=10)
            ax.set_xlabel("iteration")
            ax.grid(alpha=0.3)
    axes[0].set_ylabel("mean ± std over trials")
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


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
        "The same 6 balls for both policies (means, first trials): the ball before the stroke (orange), during it "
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


def page(run: Path, summary: dict, command: str, note: str, docs: Path) -> str:
    plot_curves(summary, docs / "table_tennis_curves.png")
    cfgs = summary["configs"]
    any_cfg = next(iter(cfgs.values()))["config"]
    none = next(s for s in cfgs.values() if s["config"]["n_plans"] == 1)
    ns = next(s for s in cfgs.values() if s["config"]["n_plans"] > 1)
    n_trials = none["final_return"]["n"]
    full = summary["wall_seconds"] * (7 / n_trials) * (1000 / any_cfg["n_iterations"]) / 3600
    lines = header("Table tennis results (thesis §5.3)", run, command, note) + [
        f"Protocol of this run: {n_trials} trials x {any_cfg['n_iterations']} iterations x {any_cfg['n_samples']} "
        f"new episodes per iteration, the last {any_cfg['buffer_size']} kept; epsilon {any_cfg['epsilon']}, "
        f"gamma {any_cfg['gamma']}, h0 {any_cfg['h0']}, initial std {any_cfg['init_std']} rad on the DMP goal. "
        f"Wall time {summary['wall_seconds'] / 60:.1f} min on this 2-core machine (2 trials at a time, one MuJoCo "
        f"thread each); the thesis protocol (7 trials x 1000 iterations, `--experiment table_tennis_thesis`) "
        f"would take about {full:.1f} h here.",
        "",
        "The task (`envs/table_tennis/`): a cannon shoots balls with noisy position, velocity and spin; the "
        "camera's noise level is drawn per ball; an EKF filters it. The first plan is made 0.4 s before the "
        "nominal hit, before the bounce; the non-stationary policy replans twice after it, with the filter's "
        "newer estimate and its covariance's trace in the context. Reward: miss `-2 - min(d, 1)`, hit but not "
        "returned `-1 - min(e, 2)/2`, returned `-min(e, 2)/2` (`d`: closest ball-paddle distance, `e`: distance "
        "of the landing point from the target).",
        "",
        "## Final numbers",
        "",
        "Final return: mean over the last 10 iterations of the sampled episodes. The other columns: the mean "
        f"policy (no exploration) on the same {any_cfg['n_eval']} evaluation balls for every trial. Mean ± "
        f"standard error over {n_trials} trials; landing error over the returned balls (m).",
        "",
        "| configuration | planning steps | final return | mean-policy return | hit rate | return rate | "
        "landing error (m) | std of final return over trials | s / trial |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for name, s in cfgs.items():
        e = s["eval"]
        lines.append(
            f"| {name} | {s['config']['n_plans']} | {fmt(s['final_return'])} | {fmt(s['eval_return'])} | "
            f"{fmt(e['hit_rate'])} | {fmt(e['return_rate'])} | {fmt(e['landing_error'])} | "
            f"{s['final_return']['std']:.3f} | {s['trial_wall_seconds']['mean']:.0f} |"
        )
    x, y = ns["eval_return"], none["eval_return"]
    se = (x["stderr"] ** 2 + y["stderr"] ** 2) ** 0.5
    z = (x["mean"] - y["mean"]) / se if se > 0 else float("nan")
    tail = max(1, len(ns["curve_std"]) // 10)
    sd_ns = sum(ns["curve_std"][-tail:]) / tail
    sd_none = sum(none["curve_std"][-tail:]) / tail
    lines += [
        "",
        "The thesis's claims, checked:",
        "",
        f"- replanning is clearly better than no replanning: {'holds' if z > 2 else 'does not hold'} here "
        f"(mean-policy return {x['mean']:.3f} vs {y['mean']:.3f}, {z:+.1f} s.e.; return rate "
        f"{ns['eval']['return_rate']['mean']:.0%} vs {none['eval']['return_rate']['mean']:.0%}).",
        f"- with smaller variance across trials: {'holds' if sd_ns < sd_none else 'does not hold'} here (std over "
        f"trials of the iteration's mean return, averaged over the last {tail} iterations: {sd_ns:.3f} vs "
        f"{sd_none:.3f}; of the final return: {ns['final_return']['std']:.3f} vs {none['final_return']['std']:.3f}).",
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
