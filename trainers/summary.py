"""An experiment's results: ``summary.json`` from its trials, the results table and the learning curves.

:func:`summarise` reduces the trials' results (:func:`trainers.trial.finish_trial`) to
statistics per configuration; the summary records the experiment it ran, so that a results
page (:mod:`trainers.pages`) knows what it reads.
"""

from __future__ import annotations

import json
from pathlib import Path

import torch

from trainers.configs import TrialConfig
from trainers.layout import CURVES, SUMMARY


def _stats(values: list[float]) -> dict:
    t = torch.tensor(values, dtype=torch.float64)
    std = float(t.std()) if t.numel() > 1 else 0.0
    return {"mean": float(t.mean()), "std": std, "stderr": std / max(1, t.numel()) ** 0.5, "n": t.numel()}


def summarise(configs: list[TrialConfig], results: list[dict], wall: float) -> dict:
    by_name: dict[str, list[dict]] = {}
    for r in results:
        by_name.setdefault(r["config"]["name"], []).append(r)
    out = {"wall_seconds": wall, "configs": {}}
    for cfg in configs:
        rs = by_name[cfg.name]
        curves = torch.tensor([r["history"]["mean_return"] for r in rs], dtype=torch.float64)
        out["configs"][cfg.name] = {
            "config": rs[0]["config"] | {"seed": cfg.seed},
            "final_return": _stats([r["final_return"] for r in rs]),
            "eval_return": _stats([r["eval_return"] for r in rs]),
            "eval": {k: _stats([r["eval"][k] for r in rs]) for k in rs[0]["eval"]},
            "curves": {
                k: {"mean": c.mean(0).tolist(), "std": (c.std(0) if len(rs) > 1 else torch.zeros(c.shape[1])).tolist()}
                for k in rs[0]["history"]
                if k != "mean_return"
                for c in [torch.tensor([r["history"][k] for r in rs], dtype=torch.float64)]
            },
            "trial_wall_seconds": _stats([r["wall"] for r in rs]),
            "trials": {k: [r[k] for r in rs] for k in ("final_return", "eval_return")},
            "curve_mean": curves.mean(0).tolist(),
            "curve_std": (curves.std(0) if len(rs) > 1 else torch.zeros(curves.shape[1])).tolist(),
            "seeds": [r["config"]["seed"] for r in rs],
        }
    return out


def results_table(summary: dict) -> str:
    extra = list(dict.fromkeys(k for s in summary["configs"].values() for k in s.get("eval", {})))
    rows = [
        "| configuration | planning steps | final return (mean ± s.e.) | mean-policy return (± s.e.) | "
        + "".join(f"{k.replace('_', ' ')} | " for k in extra)
        + "s / trial |",
        "|---|---|---|---|" + "---|" * len(extra) + "---|",
    ]
    for name, s in summary["configs"].items():
        f, e, w = s["final_return"], s["eval_return"], s["trial_wall_seconds"]
        cells = "".join(
            f"{s['eval'][k]['mean']:.3f} ± {s['eval'][k]['stderr']:.3f} | " if k in s.get("eval", {}) else " | "
            for k in extra
        )
        rows.append(
            f"| {name} | {s['config']['n_plans']} | {f['mean']:.3f} ± {f['stderr']:.3f} | "
            f"{e['mean']:.3f} ± {e['stderr']:.3f} | {cells}{w['mean']:.1f} |"
        )
    return "\n".join(rows)


def _curve_style(cfg: dict) -> tuple:
    """The thesis's colours: black without replanning, red stationary, blue non-stationary
    (darker with more replanning steps); the oracle grey and dashed."""
    import matplotlib

    if cfg["oracle"]:
        return "0.5", "--"
    if cfg["n_plans"] == 1:
        return "black", "-"
    shade = min(1.0, 0.45 + 0.06 * cfg["n_plans"])
    return matplotlib.colormaps["Reds" if cfg["stationary"] else "Blues"](shade), "-"


def plot_learning_curves(summary: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    variants = list(dict.fromkeys(s["config"]["variant"] for s in summary["configs"].values()))
    fig, axes = plt.subplots(1, len(variants), figsize=(6.5 * len(variants), 4.5), squeeze=False)
    for ax, variant in zip(axes[0], variants, strict=True):
        for name, s in summary["configs"].items():
            if s["config"]["variant"] != variant:
                continue
            m, sd = torch.tensor(s["curve_mean"]), torch.tensor(s["curve_std"])
            x = torch.arange(1, m.numel() + 1)
            color, style = _curve_style(s["config"])
            ax.plot(x, m, style, color=color, label=name.split("/", 1)[-1], lw=1.2)
            ax.fill_between(x, m - sd, m + sd, color=color, alpha=0.12)
        first = next(s["config"] for s in summary["configs"].values() if s["config"]["variant"] == variant)
        task = "hole reaching" if first.get("task") != "gym" else first["env_id"]
        ax.set_title(
            f"{task}, {variant}" if variant in ("static", "perturbed", "partial") else variant.replace("_", " ")
        )
        ax.set_xlabel("iteration")
        ax.set_ylabel("mean return of the iteration's samples")
        lows = [min(s["curve_mean"][len(s["curve_mean"]) // 10 :]) for s in summary["configs"].values()]
        ax.set_ylim(bottom=max(min(lows) * 1.2, -150), top=0)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def write_summary(summary: dict, out: Path) -> None:
    """``summary.json`` and the learning curves of a run into its folder ``out``."""
    (out / SUMMARY).write_text(json.dumps(summary, indent=1))
    plot_learning_curves(summary, out / CURVES)
