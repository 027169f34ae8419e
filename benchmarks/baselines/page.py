"""The baselines' page, ``docs/results/baselines.md``, from the stored runs and MORE's stored summaries only.

:func:`render` reads nothing but its arguments' files and gives the same bytes for the same
files: the runs under ``results/baselines/`` (:func:`benchmarks.baselines.load`) and MORE's
``summary.json`` of each task. Where a run of the plan (the sweep, or the chosen setting's seeds
at a budget) is not stored, the page says so and shows no number for it.
"""

from __future__ import annotations

import math
from pathlib import Path

import torch

from replan_torch.pages.verdict import RULE, greater, judge, per_trial, rule_section
from replan_torch.trainers.summary import trial_stats

from . import (
    FINAL_WINDOW,
    METHODS,
    SEEDS,
    SWEEP_GRID,
    SWEEP_SEEDS,
    best_setting,
    budgets,
    learners,
    load,
    setting_id,
    settings,
)
from .tasks import TASKS

IMPROVEMENT = 0.9  # episodes to reach this share of MORE's improvement over the initial policy
CHECKPOINTS = (0.1, 0.25, 0.5, 1.0, 2.0, 5.0, 10.0)  # the return against episodes, in multiples of MORE's budget


def fmt(stat: dict, digits: int = 3) -> str:
    """``mean ± s.e.`` over seeds (the mean alone for one)."""
    if stat["n"] < 2 or not math.isfinite(stat["stderr"]):
        return f"{stat['mean']:.{digits}f}"
    return f"{stat['mean']:.{digits}f} ± {stat['stderr']:.{digits}f}"


def iqm(values: list[float], digits: int = 3) -> str:
    """The interquartile mean over seeds with its 95 % bootstrap interval (TorchRL's
    ``bootstrap_estimate``, seeded: the same values give the same interval)."""
    from torchrl.collectors import bootstrap_estimate

    if len(values) < 2:
        return "–"
    gen = torch.Generator().manual_seed(0)
    out = bootstrap_estimate(torch.tensor(values, dtype=torch.float64), statistic="iqm", num_resamples=10_000,
                             generator=gen)  # fmt: skip
    est, lo, hi = (float(out[k]) for k in ("estimate", "ci_low", "ci_high"))
    return f"{est:.{digits}f} [{lo:.{digits}f}, {hi:.{digits}f}]"


def running(curve: list[float], i: int, window: int = FINAL_WINDOW) -> float:
    """The mean of the ``window`` iterations up to iteration ``i`` (1-based)."""
    part = curve[max(0, i - window) : i]
    return sum(part) / len(part)


def episodes_to(curve: list[float], goal: float, per_iteration: int) -> float:
    """Episodes until the mean of the last :data:`FINAL_WINDOW` iterations first reaches ``goal``
    (``inf``: never)."""
    for i in range(1, len(curve) + 1):
        if running(curve, i) >= goal:
            return float(i * per_iteration)
    return math.inf


def _count(x: float) -> str:
    return "never" if not math.isfinite(x) else f"{x:,.0f}"


def _median(values: list[float]) -> float:
    s = sorted(values)
    n = len(s)
    return s[n // 2] if n % 2 else (s[n // 2 - 1] + s[n // 2]) / 2


def more_reference(task, name: str | None = None) -> dict:
    """What the page shows of MORE's configuration ``name`` (default the task's) from its stored
    summary: its trials' final and mean-policy returns (with their seeds, by which the verdicts
    pair them with a baseline's), its mean curve, its success where it stored one, its wall time."""
    s = task.more(name)
    cfg, seeds = s["config"], s.get("seeds")
    curve = s["curve_mean"]
    final = per_trial(s["trials"]["final_return"], seeds)
    return {
        "command": s["command"].split(" --note ")[0],  # the note is the run's, not the command's
        "n_samples": cfg["n_samples"],
        "n_iterations": cfg["n_iterations"],
        "curve": curve,
        "initial": curve[0],
        "goal": curve[0] + IMPROVEMENT * (final["mean"] - curve[0]),
        "final": final,
        "eval": per_trial(s["trials"]["eval_return"], seeds),
        "seconds_per_episode": s["trial_wall_seconds"]["mean"] / (cfg["n_iterations"] * cfg["n_samples"]),
        "success": _more_success(s),
        "success_curve": s["curves"]["return_rate"]["mean"] if "return_rate" in s.get("curves", {}) else None,
        "outcomes": {k: v["mean"] for k, v in s.get("eval", {}).items()},
    }


def _more_success(s: dict) -> tuple[dict | None, dict | None]:
    """MORE's success rate where its run stored one (table tennis's return rate): the last 10
    iterations' (of its mean curve over trials) and the mean policy's (its trials' values with
    their seeds where the run kept them, else mean ± s.e. only: reported, untested); ``None``
    where it stored none."""
    if "return_rate" not in s.get("eval", {}):
        return None, None
    last = s["curves"]["return_rate"]["mean"][-FINAL_WINDOW:]
    kept = s.get("trials", {}).get("eval", {}).get("return_rate")
    policy = per_trial(kept, s.get("seeds")) if kept is not None else dict(s["eval"]["return_rate"])
    return {"mean": sum(last) / len(last), "stderr": math.nan, "n": 1}, policy


def _runs(records: list[dict], method: str, task: str, budget: int, setting: dict | None) -> list[dict]:
    """The stored complete runs of the plan's seeds of ``method`` on ``task`` at ``budget`` with ``setting``."""
    return sorted(
        (
            r for r in records
            if not r["sweep"] and r["complete"] and r["method"] == method and r["task"] == task
            and r["budget"] == budget and r["seed"] in SEEDS and r["setting"] == setting
        ),
        key=lambda r: r["seed"],
    )  # fmt: skip


def _sweep_runs(records: list[dict], method: str, task: str, setting: dict) -> list[dict]:
    return sorted(
        (
            r for r in records
            if r["sweep"] and r["complete"] and r["method"] == method and r["task"] == task
            and r["setting"] == setting and r["seed"] in SWEEP_SEEDS
        ),
        key=lambda r: r["seed"],
    )  # fmt: skip


def missing(records: list[dict]) -> list[tuple[str, str]]:
    """The runs of the plan not stored (complete): ``(what, command)`` pairs."""
    out = []
    for method, m in METHODS.items():
        for task in m.tasks:
            if m.deep:
                lacking = [
                    s for s in settings(method)
                    if {r["seed"] for r in _sweep_runs(records, method, task, s)} != set(SWEEP_SEEDS)
                ]  # fmt: skip
                if lacking:
                    out.append((
                        f"{m.label} on {TASKS[task].label}: the sweep lacks {len(lacking)} of {len(settings(method))} "
                        "settings",
                        f"python -m benchmarks.baselines --sweep --methods {method} --tasks {task}",
                    ))  # fmt: skip
            best = best_setting(records, method, task)
            for budget in budgets(method, task):
                have = {r["seed"] for r in _runs(records, method, task, budget, best)} if best is not None else set()
                lacking = [s for s in SEEDS if s not in have]
                if lacking:
                    seeds = " ".join(map(str, lacking))
                    out.append((
                        f"{m.label} on {TASKS[task].label} at {budget}x: seeds {', '.join(map(str, lacking))}"
                        + (" (after the sweep)" if best is None else ""),
                        f"python -m benchmarks.baselines --run {method} {task} --seeds {seeds} --budget {budget}",
                    ))  # fmt: skip
    return out


def _versions(records: list[dict]) -> list[str]:
    return sorted({r["code_version"] for r in records})


def _protocol_section() -> list[str]:
    lines = [
        "## The protocol",
        "",
        "Every baseline runs on the env of MORE's thesis-protocol configuration of the task, with its DMP, planning "
        "times and reward, its episodes per iteration and its evaluation episodes; iteration `i` of seed `s` draws the "
        "episodes MORE's trial of seed `s` drew at iteration `i` (`replan_torch.trainers.seeding.seeded`), and the "
        "mean policy is evaluated on MORE's evaluation episodes (`EVAL_SEED`). Budgets are MORE's episodes (its "
        "iterations x its episodes per iteration); the deep methods on hole reaching also run 10x that.",
        "",
        "| task | MORE's configuration | episodes per iteration | budget, episodes (1x) | budgets of the deep "
        "methods | evaluation episodes | success |",
        "|---|---|---|---|---|---|---|",
    ]
    for task in TASKS.values():
        cfg = task.more_config()
        deep = ", ".join(f"{b}x" for b in task.deep_budgets)
        lines.append(
            f"| {task.label} | `{task.config}` of `--experiment {task.experiment}` | {cfg.n_samples} | "
            f"{task.episodes():,} | {deep} | {cfg.n_eval} | {task.success} |"
        )
    lines += [
        "",
        f"- Final return: the mean sampled return of the last {FINAL_WINDOW} iterations (MORE's `final_return`); "
        "mean-policy return: the policy's mean (PPO: the Gaussian's mean; CMA-ES: the distribution's mean) on the "
        "evaluation episodes. Success likewise: the share of the last iterations' sampled episodes, and of the "
        "evaluation episodes.",
        f"- Episodes to {IMPROVEMENT:.0%} of MORE's improvement: the goal is MORE's initial return (its iteration 0, "
        f"the mean over its trials) plus {IMPROVEMENT:.0%} of its gain to its final return; a run reaches it at the "
        f"first iteration at which the mean of its last {FINAL_WINDOW} iterations does (MORE itself: its mean curve "
        "over trials, the only curve its summary keeps).",
        "- Wall time per episode: the loop's (collection and updates; the evaluation left out) over its episodes, one "
        "torch thread, on this machine while other jobs ran; MORE's from its stored trial wall times.",
        f"- Verdicts: {RULE}. The claim tested is \"MORE's value is greater than the baseline's\", on the final "
        "return and on the mean-policy return over the seeds (MORE: its stored trials).",
        "",
    ]
    return lines


def _methods_section() -> list[str]:
    grid = ", ".join(f"{k} {' / '.join(f'{v:g}' for v in vs)}" for k, vs in SWEEP_GRID.items())
    return [
        "## The methods",
        "",
        "Each is built from TorchRL's and pycma's parts (`benchmarks/baselines/learners.py`):",
        "",
        "- **BBRL-PPO** (BBRL, Otto et al., CoRL 2022): a Gaussian policy (TorchRL's `ProbabilisticActor`, "
        "`IndependentNormal`, a state-independent scale, a tanh `MLP`) maps the first context to every planning "
        "segment's DMP parameters at once: one decision per episode, played over MORE's planning times without "
        "looking at later contexts; PPO (`ClipPPOLoss`, a value `MLP`, `GAE`) on that one step.",
        "- **MP3-PPO** (MP3, Otto et al., 2023): the same policy re-sampled at each planning step from the newest "
        "context and the planning step; one PPO step per planning segment, advantages over segments (`GAE`).",
        "- Both papers bound each policy update by differentiable trust-region projection layers (Otto et al., ICLR "
        "2021); TorchRL has none, so **PPO's clipped objective stands in for them** here: the updates are PPO's, "
        "not the papers'.",
        "- **Step-based PPO** on Reacher-v5 itself (TorchRL's `GymWrapper` of gymnasium's env with the moving "
        "target, a `TanhNormal` policy on the torques, one PPO step per control step, the env's own reward).",
        "  It runs on Reacher only: hole reaching and table tennis have no step-based env in the project (their "
        "envs step one planning segment at a time).",
        "- **CMA-ES** (pycma's `CMAEvolutionStrategy`) on one plan's DMP parameters, no context: the simplest "
        "thing a user would try. A generation is one iteration's episodes (population = MORE's episodes per "
        "iteration), each candidate one episode; it starts at MORE's initial DMP with MORE's initial standard "
        "deviation.",
        "",
        "The initial policy of BBRL-PPO and MP3-PPO is MORE's: the network's last layer starts at zero and the "
        "scale at one, in units of MORE's initial standard deviation about MORE's initial DMP "
        "(`K = 0`, `b` the initial DMP, `Sigma = init_std^2 I`). Their settings besides the sweep's: "
        f"{learners.EPOCHS} passes over each batch in "
        + ", ".join(f"{n} minibatch{'es' * (n > 1)} ({k})" for k, n in learners.MINIBATCHES.items())
        + f"; GAE lambda {learners.LAMBDA:g}, gamma "
        + ", ".join(f"{g:g} ({k})" for k, g in learners.GAMMA.items())
        + f" (the segment methods maximise MORE's undiscounted return); {learners.DEPTH} hidden tanh layers for "
        f"the policy and the value; Adam, gradient norm clipped at {learners.MAX_GRAD_NORM:g}; no entropy bonus; "
        "advantages normalised per minibatch; the value learns the return in units of the first batch's mean "
        f"absolute episode return. The policy sees the context (and the planning step) standardised by "
        f"{learners.STATS_EPISODES} reset episodes of a seed of their own (step-based PPO: the observation, by "
        "control steps of random torques); no reward is read there.",
        "",
        f"The sweep: every deep method on every task at the 1x budget, seeds {', '.join(map(str, SWEEP_SEEDS))}, "
        f"over the grid {grid} ({len(settings('mp3-ppo'))} settings); the best (the highest mean final return over "
        f"the sweep's seeds) then runs on the fresh seeds {', '.join(map(str, SEEDS))} at each budget.",
        "",
    ]


def _sweep_section(records: list[dict]) -> list[str]:
    sweep = [r for r in records if r["sweep"] and r["complete"]]
    cost = sum(r["wall"] + r["eval_wall"] for r in sweep)
    lines = [
        "## The sweep",
        "",
        f"{len(sweep)} sweep runs stored, {cost / 3600:.1f} h of wall time in all (loops and evaluations). Final "
        f"return per sweep seed ({', '.join(map(str, SWEEP_SEEDS))}); the chosen setting in bold.",
        "",
    ]
    for method, m in METHODS.items():
        if not m.deep:
            continue
        for task in m.tasks:
            best = best_setting(records, method, task)
            runs = {setting_id(s): _sweep_runs(records, method, task, s) for s in settings(method)}
            spent = sum(r["wall"] + r["eval_wall"] for rs in runs.values() for r in rs)
            lines += [
                f"### {m.label}, {TASKS[task].label}",
                "",
                f"{sum(map(len, runs.values()))} of {len(runs) * len(SWEEP_SEEDS)} runs stored, {spent / 60:.0f} min.",
                "",
                "| setting | final return per seed | mean | mean-policy return, mean | s / episode |",
                "|---|---|---|---|---|",
            ]
            for s in settings(method):
                rs = runs[setting_id(s)]
                name = f"**{setting_id(s)}**" if s == best else setting_id(s)
                if not rs:
                    lines.append(f"| {name} | not run | | | |")
                    continue
                per = ", ".join(f"{r['final_return']:.3f}" for r in rs)
                mean = sum(r["final_return"] for r in rs) / len(rs)
                ev = sum(r["eval_return"] for r in rs) / len(rs)
                spe = sum(r["seconds_per_episode"] for r in rs) / len(rs)
                lines.append(f"| {name} | {per} | {mean:.3f} | {ev:.3f} | {spe * 1000:.2f} ms |")
            lines.append("")
    return lines


def _task_data(task_key: str, records: list[dict]) -> dict:
    """A task's rows: MORE's, and each method's at each budget (its stored runs of the chosen
    setting), with the comparisons against MORE (judged later, with the page's family)."""
    task = TASKS[task_key]
    ref = more_reference(task)
    rows = []
    for method, m in METHODS.items():
        if task_key not in m.tasks:
            continue
        best = best_setting(records, method, task_key)
        for budget in budgets(method, task_key):
            runs = _runs(records, method, task_key, budget, best) if best is not None else []
            row = {"method": m, "budget": budget, "best": best, "runs": runs, "label": f"{m.label} ({budget}x)"}
            if runs:
                seeds = [r["seed"] for r in runs]
                row["final"] = per_trial([r["final_return"] for r in runs], seeds)
                row["eval"] = per_trial([r["eval_return"] for r in runs], seeds)
                row["success"] = (
                    trial_stats([r["final_success"] for r in runs]),
                    per_trial([r["eval_success"] for r in runs], seeds),
                )
                name = row["label"]
                row["verdicts"] = [
                    ("final return", greater(ref["final"], row["final"], "MORE", name)),
                    ("mean-policy return", greater(ref["eval"], row["eval"], "MORE", name)),
                ]
                if ref["success"][1] is not None:
                    more_success = ref["success"][1]
                    row["verdicts"].append(
                        ("mean-policy success", greater(more_success, row["success"][1], "MORE", name))
                    )
            rows.append(row)
    return {"task": task, "ref": ref, "no_plan": more_reference(task, task.no_replanning), "rows": rows}


def _task_lines(data: dict) -> list[str]:
    task, ref, no_plan = data["task"], data["ref"], data["no_plan"]
    per, total = ref["n_samples"], ref["n_iterations"]
    more_to = episodes_to(ref["curve"], ref["goal"], per)
    lines = [
        f"## {task.label}",
        "",
        f"MORE: `{task.config}` ({ref['final']['n']} trials, `{ref['command']}`). Its initial return "
        f"{ref['initial']:.3f} (iteration 0, the mean over its trials), final {ref['final']['mean']:.3f}: the goal of "
        f"{IMPROVEMENT:.0%} of its improvement is {ref['goal']:.3f}.",
        "",
        "| method | budget, episodes | setting | seeds | final return, mean ± s.e. | final return, IQM [95 % "
        f"bootstrap interval] | mean-policy return, mean ± s.e. | success: last {FINAL_WINDOW} iterations / mean "
        f"policy | episodes to {IMPROVEMENT:.0%} of MORE's improvement (median; per seed) | s / episode |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for label, r, to in (("MORE", ref, f"{_count(more_to)} (mean curve)"), ("MORE, no replanning", no_plan, "–")):
        lines.append(
            f"| {label} | {r['n_iterations'] * r['n_samples']:,} | thesis | {r['final']['n']} | {fmt(r['final'])} | "
            f"{iqm(r['final']['values'])} | {fmt(r['eval'])} | {_success(*r['success'])} | {to} | "
            f"{r['seconds_per_episode'] * 1000:.2f} ms |"
        )
    verdicts, curves = [], []
    for row in data["rows"]:
        m, budget, runs = row["method"], row["budget"], row["runs"]
        if not runs:
            why = "the sweep is not complete" if row["best"] is None else "no seed stored"
            lines.append(f"| {m.label} | {budget * total * per:,} | – | 0 | missing: {why} | | | | | |")
            continue
        to = [episodes_to(r["return"], ref["goal"], r["episodes_per_iteration"]) for r in runs]
        spe = sum(r["seconds_per_episode"] for r in runs) / len(runs)
        seeds = ", ".join(str(r["seed"]) for r in runs)
        if len(runs) < len(SEEDS):
            seeds += f" (of {len(SEEDS)})"
        lines.append(
            f"| {m.label} | {budget * total * per:,} | `{setting_id(row['best'])}` | {seeds} | {fmt(row['final'])} | "
            f"{iqm(row['final']['values'])} | {fmt(row['eval'])} | {_success(*row['success'])} | "
            f"{_count(_median(to))}; {', '.join(_count(x) for x in to)} | {spe * 1000:.2f} ms |"
        )
        verdicts.append(f"- {row['label']}: " + "; ".join(f"{what}, MORE greater: {v}" for what, v in row["verdicts"]))
        curves.append((row["label"], budget, runs))
    lines += ["", *_outcomes_table(data), ""]
    if ref["success"][0] is None:
        lines += ["MORE's runs stored no success rate (their env reported no outcome to read it from): a dash.", ""]
    else:
        kept = "values" in ref["success"][1]
        lines += [
            "MORE's success: the last iterations' of its mean curve over trials, and the mean policy's over its trials"
            + (" (paired with a baseline's by seed)." if kept else
               " (its run kept no per-trial value of it: its comparison is reported, not tested)."),
            "",
        ]  # fmt: skip
    if verdicts:
        lines += ["Against MORE (the baseline's seeds paired with MORE's trials of the same seeds):", "", *verdicts, ""]
    lines += _curve_table(ref, curves)
    return lines


def _outcomes_table(data: dict) -> list[str]:
    """The mean policy's outcomes (the task's own) on the evaluation episodes, mean over trials."""
    keys = data["task"].outcomes
    rows = [("MORE", data["ref"]["outcomes"])]
    for row in data["rows"]:
        if row["runs"]:
            values = {k: [r["eval_outcomes"][k] for r in row["runs"] if k in r.get("eval_outcomes", {})] for k in keys}
            rows.append((row["label"], {k: sum(v) / len(v) for k, v in values.items() if v}))
    lines = [
        f"The mean policy's outcomes on the evaluation episodes ({', '.join(f'`{k}`' for k in keys)}: the env's "
        "own; the mean over seeds):",
        "",
        "| method | " + " | ".join(k.replace("_", " ") for k in keys) + " |",
        "|---|" + "---|" * len(keys),
    ]
    for label, values in rows:
        cells = [f"{values[k]:.3f}" if k in values and math.isfinite(values[k]) else "–" for k in keys]
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    return lines


def _success(final: dict | None, ev: dict | None) -> str:
    if final is None:
        return "–"
    return f"{final['mean']:.1%} / {ev['mean']:.1%}" + (f" ± {ev['stderr']:.1%}" if ev["n"] > 1 else "")


def _curve_table(ref: dict, curves: list) -> list[str]:
    """The mean return and success rate (over seeds; each the mean of its last 10 iterations)
    against episodes."""
    if not curves:
        return []
    per, total = ref["n_samples"], ref["n_iterations"]
    top = max(b for _, b, _ in curves)
    points = [c for c in CHECKPOINTS if c <= top]
    header = " | ".join(f"{c * total * per:,.0f}" for c in points)
    lines = []
    for key, what, show in (("return", "Return", lambda x: f"{x:.3f}"), ("success", "Success", lambda x: f"{x:.1%}")):
        more = ref["curve"] if key == "return" else ref["success_curve"]
        lines += [
            f"{what} against episodes (the mean over seeds of the mean of the last {FINAL_WINDOW} iterations):",
            "",
            f"| method | {header} |",
            "|---|" + "---|" * len(points),
        ]
        if more is not None:
            cells = [show(running(more, round(c * total))) if c <= 1 else "" for c in points]
            lines.append("| MORE (mean curve) | " + " | ".join(cells) + " |")
        for label, budget, runs in curves:
            cells = []
            for c in points:
                if c > budget:
                    cells.append("")
                    continue
                values = [running(r[key], round(c * total * per / r["episodes_per_iteration"])) for r in runs]
                cells.append(show(sum(values) / len(values)))
            lines.append(f"| {label} | " + " | ".join(cells) + " |")
        lines.append("")
    return lines


def render(results: Path, command: str = "python -m benchmarks.baselines --page") -> str:
    """The page from the runs stored under ``results`` and MORE's stored summaries."""
    records = load(results)
    versions = _versions(records)
    made = (
        f"Made by the code at commit{'s' if len(versions) > 1 else ''} {', '.join(f'`{v}`' for v in versions)}"
        if versions
        else "No run is stored yet"
    )
    lines = [
        "# Baselines: what a user would pick instead of MORE",
        "",
        "Generated by `benchmarks/baselines` from the runs stored in `results/baselines/` (one JSON file a run, its "
        "command inside) and MORE's stored summaries; made again by",
        "",
        f"    {command}",
        "",
        f"{made}. The runs: `python -m benchmarks.baselines --sweep`, then `python -m benchmarks.baselines --run "
        "METHOD TASK --seeds 0 1 2 3 4 --budget B` for each method, task and budget; `--plan` lists those still "
        "missing.",
        "",
        *_methods_section(),
        *_protocol_section(),
    ]
    lacking = missing(records)
    if lacking:
        lines += [
            "## Missing runs",
            "",
            f"{len(lacking)} parts of the plan are not stored; the tables show no number for them:",
            "",
            *[f"- {what}: `{cmd}`" for what, cmd in lacking],
            "",
        ]
    data = [_task_data(task, records) for task in TASKS]
    family = judge(
        "this page's own comparisons", *(v for d in data for row in d["rows"] for _, v in row.get("verdicts", []))
    )
    for d in data:
        lines += _task_lines(d)
    lines += _sweep_section(records)
    lines += rule_section([family])
    return "\n".join(lines).rstrip("\n") + "\n"
