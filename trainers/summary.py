"""An experiment's results: ``summary.json`` from its trials, the results table and the learning curves.

:func:`summarise` reduces the trials' results (:func:`replan_torch.trainers.trial.finish_trial`) to
statistics per configuration; the summary records the experiment it ran, so that a results
page (:mod:`replan_torch.pages`) knows what it reads.
"""

from __future__ import annotations

import json
import os
import re
from pathlib import Path

import torch

from replan_torch.trainers.configs import TrialConfig, task_of
from replan_torch.trainers.layout import CURVES, SUMMARY


def trial_stats(values) -> dict:
    """Mean, std, standard error and n of one number per trial (the summary's statistic)."""
    t = torch.as_tensor(values, dtype=torch.float64)
    std = float(t.std()) if t.numel() > 1 else 0.0
    return {"mean": float(t.mean()), "std": std, "stderr": std / max(1, t.numel()) ** 0.5, "n": t.numel()}


def loop_seconds(s: dict) -> float:
    """A configuration's trials' loop times summed (``s``: its entry in ``summary.json``; set-up
    and evaluation left out). A batch of trials shares one rollout, split evenly between them, so
    the sum is the batch's loop time."""
    return s["trial_wall_seconds"]["mean"] * s["trial_wall_seconds"]["n"]


def workers(summary: dict) -> int:
    """The worker processes a run's recorded command asked for (1 where it names none)."""
    found = re.search(r"--workers (\d+)", summary.get("command", ""))
    return int(found.group(1)) if found else 1


def refused(history: dict) -> int | None:
    """The updates a trial's MORE refused (kept the old policy); ``None`` where its history does
    not say (a run resumed from a checkpoint of an earlier version)."""
    solved = history.get("solved", [])
    if any(v != v for v in solved) or len(solved) < len(history["mean_return"]):
        return None
    return int(sum(v == 0 for v in solved))


def _last(curve: list[float], window: int = 10) -> float:
    """A per-iteration metric's value at the end of a trial: the mean of its last ``window`` iterations."""
    tail = curve[-window:]
    return sum(tail) / max(1, len(tail))


def curve_noise(curve: list[float]) -> float | None:
    """How noisy a trial's mean-return curve is at its end: the standard deviation of its changes
    from one iteration to the next over the second half of the trial, divided by sqrt(2) (the noise
    of one iteration's mean where the underlying curve changes slowly; the thesis's "noise" of the
    average rewards, §5.1). ``None`` for a trial too short to have two changes in its second half
    (JSON's null, which compares equal to itself where NaN would not)."""
    tail = torch.tensor(curve[len(curve) // 2 :], dtype=torch.float64)
    if tail.numel() < 3:
        return None
    return float(tail.diff().std() / 2**0.5)


def summarise(configs: list[TrialConfig], results: list[dict], wall: float) -> dict:
    by_name: dict[str, list[dict]] = {}
    for r in results:
        by_name.setdefault(r["config"]["name"], []).append(r)
    # The machine's cores, so that a page can say what its wall times were measured on.
    out = {"wall_seconds": wall, "cpus": os.cpu_count(), "configs": {}}
    for cfg in configs:
        rs = by_name[cfg.name]
        curves = torch.tensor([r["history"]["mean_return"] for r in rs], dtype=torch.float64)
        out["configs"][cfg.name] = {
            "config": rs[0]["config"] | {"seed": cfg.seed},
            "final_return": trial_stats([r["final_return"] for r in rs]),
            "eval_return": trial_stats([r["eval_return"] for r in rs]),
            "eval": {k: trial_stats([r["eval"][k] for r in rs]) for k in rs[0]["eval"]},
            "curves": {
                k: {"mean": c.mean(0).tolist(), "std": (c.std(0) if len(rs) > 1 else torch.zeros(c.shape[1])).tolist()}
                for k in rs[0]["history"]
                if k != "mean_return"
                for c in [torch.tensor([r["history"][k] for r in rs], dtype=torch.float64)]
            },
            "trial_wall_seconds": trial_stats([r["wall"] for r in rs]),
            # Every number a table prints, per trial, so that a page computes its statistics and tests from them.
            "trials": {
                "final_return": [r["final_return"] for r in rs],
                "eval_return": [r["eval_return"] for r in rs],
                "eval": {k: [r["eval"][k] for r in rs] for k in rs[0]["eval"]},
                "refused": [refused(r["history"]) for r in rs],
                "curve_noise": [curve_noise(r["history"]["mean_return"]) for r in rs],
                "final": {k: [_last(r["history"][k]) for r in rs] for k in rs[0]["history"] if k != "mean_return"},
            },
            "curve_mean": curves.mean(0).tolist(),
            "curve_std": (curves.std(0) if len(rs) > 1 else torch.zeros(curves.shape[1])).tolist(),
            "seeds": [r["config"]["seed"] for r in rs],
            "code_versions": sorted({v for r in rs for v in r.get("code_versions", ["unrecorded"])}),
        }
    # Every version any trial ran under: a page is made only of a run of one (replan_torch.trainers.version).
    out["code_versions"] = sorted({v for s in out["configs"].values() for v in s["code_versions"]})
    return out


def fmt(stat: dict, digits: int = 3) -> str:
    """A statistic over trials: ``mean ± s.e.``, the mean alone for one trial, a dash where
    there is no value (e.g. a landing error when no ball came back). The table's and the pages'."""
    if stat["mean"] != stat["mean"]:  # NaN
        return "–"
    if stat.get("n", 2) < 2:
        return f"{stat['mean']:.{digits}f}"
    return f"{stat['mean']:.{digits}f} ± {stat['stderr']:.{digits}f}"


def results_table(summary: dict) -> str:
    """The results as a Markdown table: a row per configuration, mean ± standard error over
    its trials (the mean alone where a configuration ran one trial)."""
    extra = list(dict.fromkeys(k for s in summary["configs"].values() for k in s.get("eval", {})))
    several = any(s["final_return"]["n"] > 1 for s in summary["configs"].values())
    spread = " (mean ± s.e.)" if several else " (one trial)"
    rows = [
        f"| configuration | planning steps | final return{spread} | mean-policy return | "
        + "".join(f"{k.replace('_', ' ')} | " for k in extra)
        + "s / trial |",
        "|---|---|---|---|" + "---|" * len(extra) + "---|",
    ]
    for name, s in summary["configs"].items():
        cells = "".join(f"{fmt(s['eval'][k])} | " if k in s.get("eval", {}) else " | " for k in extra)
        rows.append(
            f"| {name} | {s['config']['n_plans']} | {fmt(s['final_return'])} | {fmt(s['eval_return'])} | "
            f"{cells}{s['trial_wall_seconds']['mean']:.1f} |"
        )
    return "\n".join(rows)


def _curve_style(cfg: dict) -> tuple:
    """The thesis's colours: black without replanning, red stationary, blue non-stationary
    (darker with more replanning steps); the oracle grey and dashed."""
    import matplotlib

    if cfg.get("oracle", False):  # a context the policy could not have: the reference above all
        return "0.5", "--"
    if cfg["n_plans"] == 1:
        return "black", "-"
    shade = min(1.0, 0.45 + 0.06 * cfg["n_plans"])
    return matplotlib.colormaps["Reds" if cfg["stationary"] else "Blues"](shade), "-"


def _distinct_styles(cfgs: list[dict]) -> list[tuple]:
    """The thesis's colour of each configuration, and the next free colour of matplotlib's
    cycle where two configurations of one panel would share one (e.g. the ablations)."""
    import matplotlib

    palette = [matplotlib.colors.to_rgba(c) for c in matplotlib.colormaps["tab10"].colors]
    styles, used = [], set()
    for cfg in cfgs:
        color, style = _curve_style(cfg)
        if matplotlib.colors.to_rgba(color) in used:
            color = next(c for c in palette if c not in used)
        used.add(matplotlib.colors.to_rgba(color))
        styles.append((color, style))
    return styles


def _panel(config: dict) -> str:
    """The title of a configuration's panel: its task's label (:meth:`replan_torch.tasks.Task.label`)."""
    cfg = TrialConfig.from_dict(config, strict=False)
    return task_of(cfg.task).label(cfg.task_config)


def plot_learning_curves(summary: dict, path: Path) -> None:
    """The mean sampled return per iteration of each configuration, a panel per task and variant
    (its task's label); the band is the standard deviation over the trials (n in the legend)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = {name: _panel(s["config"]) for name, s in summary["configs"].items()}
    titles = list(dict.fromkeys(panels.values()))
    fig, axes = plt.subplots(1, len(titles), figsize=(8.0 * len(titles), 4.5), squeeze=False)
    for ax, title in zip(axes[0], titles, strict=True):
        panel = {name: s for name, s in summary["configs"].items() if panels[name] == title}
        for (name, s), (color, style) in zip(
            panel.items(), _distinct_styles([s["config"] for s in panel.values()]), strict=True
        ):
            m, sd = torch.tensor(s["curve_mean"]), torch.tensor(s["curve_std"])
            x = torch.arange(1, m.numel() + 1)
            n = s["final_return"]["n"]
            ax.plot(x, m, style, color=color, label=f"{name.split('/', 1)[-1]} (n = {n})", lw=1.2)
            if n > 1:
                ax.fill_between(x, m - sd, m + sd, color=color, alpha=0.12, lw=0)
        ax.set_title(title)
        ax.set_xlabel("iteration")
        ax.set_ylabel("mean return of the iteration's episodes\n(line: mean over trials, band: ± 1 std)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def write_summary(summary: dict, out: Path) -> None:
    """``summary.json`` and the learning curves of a run into its folder ``out``."""
    (out / SUMMARY).write_text(json.dumps(summary, indent=1))
    plot_learning_curves(summary, out / CURVES)
