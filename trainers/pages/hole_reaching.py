"""The hole reaching page (``hole_reaching.md``, thesis §5.1 and §5.2) from a run of
``--experiment quick`` or ``--experiment thesis``.

    python trainers/more.py --experiment thesis --trials 5 --n-iterations 400 --out runs/thesis
    python trainers/report.py runs/thesis

Every number on the page comes from the run's ``summary.json``; the episode picture comes
from the checkpoint of a first trial.
"""

from __future__ import annotations

import math
from pathlib import Path

import torch

from envs.hole_reaching.plots import plot_episode
from replan_torch import ReplanningPolicy
from trainers.build import make_env
from trainers.configs import TrialConfig
from trainers.layout import checkpoint_path
from trainers.pages.common import checkpoints_lacking, compare
from trainers.summary import plot_learning_curves

# Thesis Table 1 (perturbed hole reaching, final rewards on the thesis's own reward scale),
# quoted for comparison of the ordering, not of the values.
THESIS_TABLE1 = {"stationary": (-70.0, -64.3, -82.8), "nonstationary": (-44.4, -12.2, -50.0), "none": -111.4}


def _fmt(s: dict) -> str:
    return f"{s['mean']:.2f} ± {s['stderr']:.2f}"


def variant_tables(summary: dict, variant: str) -> str:
    cfgs = {name.split("/", 1)[1]: s for name, s in summary["configs"].items() if s["config"]["variant"] == variant}
    replans = sorted({s["config"]["n_plans"] - 1 for k, s in cfgs.items() if k.startswith("stationary")})
    none, oracle = cfgs["no-replanning"], cfgs["oracle"]

    def gap(s):
        lo, hi = none["eval_return"]["mean"], oracle["eval_return"]["mean"]
        return 100.0 * (s["eval_return"]["mean"] - lo) / (hi - lo)

    analogue = {"perturbed": "thesis Table 1 and Fig. 3", "partial": "thesis Fig. 4"}.get(variant, "no thesis figure")
    lines = [
        f"Final return (mean over the last 10 iterations of the sampled episodes), mean ± standard error "
        f"over {none['final_return']['n']} trials; the analogue of {analogue}.",
        "",
        "| replanning steps | " + " | ".join(str(r) for r in replans) + " |",
        "|---|" + "---|" * len(replans),
    ]
    for kind in ("stationary", "nonstationary"):
        row = [_fmt(cfgs[f"{kind}-r{r}"]["final_return"]) for r in replans]
        lines.append(f"| {kind.replace('non', 'non-')} | " + " | ".join(row) + " |")
    if variant == "perturbed" and replans == [1, 4, 9]:
        for kind in ("stationary", "nonstationary"):
            row = " | ".join(f"{v:.1f}" for v in THESIS_TABLE1[kind])
            lines.append(f"| thesis Table 1, {kind.replace('non', 'non-')} (own scale) | {row} |")
        lines.append(f"| thesis Table 1, no replanning (own scale) | {THESIS_TABLE1['none']:.1f} | | |")
    lines += [
        f"| no replanning | {_fmt(none['final_return'])} |" + " |" * (len(replans) - 1),
        f"| oracle (final hole position known) | {_fmt(oracle['final_return'])} |" + " |" * (len(replans) - 1),
        "",
        "Mean policy (no exploration noise) on the same 1000 evaluation episodes for every trial, and the share "
        "of the gap between no replanning and the oracle that each method closes:",
        "",
        "| configuration | planning steps | mean-policy return | gap closed | s / trial |",
        "|---|---|---|---|---|",
    ]
    for name, s in cfgs.items():
        lines.append(
            f"| {name} | {s['config']['n_plans']} | {_fmt(s['eval_return'])} | {gap(s):.0f} % | "
            f"{s['trial_wall_seconds']['mean']:.0f} |"
        )
    lines += ["", "What came out (differences of mean-policy returns in units of their standard error):", ""]
    lines += [f"- {claim}" for claim in orderings(cfgs, replans)]
    lines += ["", "The thesis's claims for this variant, checked (2 s.e.):", ""]
    lines += [f"- {claim}" for claim in thesis_claims(variant, cfgs, replans)]
    return "\n".join(lines)


def _z(cfgs: dict, a: str, b: str) -> float | None:
    """Difference of mean-policy returns ``a - b`` in standard errors (None for one trial)."""
    _, z = compare(cfgs[a]["eval_return"], cfgs[b]["eval_return"])
    return None if math.isnan(z) else z


def _better(cfgs: dict, a: str, b: str) -> bool:
    z = _z(cfgs, a, b)
    return z is not None and z > 2


def thesis_claims(variant: str, cfgs: dict, replans: list[int]) -> list[str]:
    def verdict(ok: bool) -> str:
        return "holds here" if ok else "does not hold here"

    if cfgs["no-replanning"]["eval_return"]["n"] < 2:
        return ["not judged: a run of one trial has no standard errors"]
    ns = [f"nonstationary-r{r}" for r in replans]
    st = [f"stationary-r{r}" for r in replans]
    best = max(ns, key=lambda k: cfgs[k]["eval_return"]["mean"])
    if variant == "perturbed":
        order = all(_better(cfgs, n, s) and _better(cfgs, s, "no-replanning") for n, s in zip(ns, st, strict=True))
        return [
            f"non-stationary > stationary > no replanning at every number of replanning steps: {verdict(order)}",
            f"4 replanning steps are best for the non-stationary policy: {verdict(best == 'nonstationary-r4')} "
            f"(best: {best})"
            if len(replans) > 1
            else f"4 replanning steps are best for the non-stationary policy: not tested here (only {replans[0]} "
            "replanning steps were run)",
        ]
    if variant == "partial":
        no_gain = not any(_better(cfgs, s, "no-replanning") for s in st)
        ns_best = all(_better(cfgs, best, k) or k == best for k in st + ["no-replanning"])
        return [
            f"stationary replanning is no better than no replanning: {verdict(no_gain)}",
            f"non-stationary replanning is best: {verdict(ns_best)}",
        ]
    return []


def orderings(cfgs: dict, replans: list[int]) -> list[str]:
    """Pairwise comparisons of the configurations, in standard errors."""

    def cmp(a: str, b: str) -> str:
        z = _z(cfgs, a, b)
        if z is None:  # a single trial: no standard error to judge by
            x, y = cfgs[a]["eval_return"], cfgs[b]["eval_return"]
            return f"{a}: {x['mean']:.2f}, {b}: {y['mean']:.2f} (one trial)"
        word = "better than" if z > 2 else ("worse than" if z < -2 else "not distinguishable from")
        return f"{a} is {word} {b} ({z:+.1f} s.e.)"

    out = []
    for r in replans:
        out.append(cmp(f"nonstationary-r{r}", f"stationary-r{r}"))
        out.append(cmp(f"stationary-r{r}", "no-replanning"))
    ranked = sorted(replans, key=lambda r: -cfgs[f"nonstationary-r{r}"]["eval_return"]["mean"])
    best = ranked[0]
    if len(ranked) > 1:
        out.append(
            f"the best non-stationary policy has {best} replanning steps; "
            + cmp(f"nonstationary-r{best}", f"nonstationary-r{ranked[1]}")
        )
    out.append(cmp("oracle", f"nonstationary-r{best}"))
    return out


def episode_picture(run: Path, summary: dict, path: Path) -> str | None:
    name = "perturbed/nonstationary-r4"
    if name not in summary["configs"]:
        return None
    s = summary["configs"][name]
    cfg = TrialConfig(**{**s["config"], "seed": s["seeds"][0]})
    ckpt = torch.load(checkpoint_path(run, name, cfg.seed), weights_only=False)
    env = make_env(cfg, 200, seed=7)
    policy = ReplanningPolicy(env.context_dim, env.param_dim, cfg.n_plans, cfg.stationary, replan_mode=cfg.replan_mode)
    policy.load_state_dict(ckpt["policy"])
    env.reset()
    # Show an episode whose hole moves far and early enough for a replan to react.
    score = env.hole_shift.abs() * (env.move_step < 100)
    episode = int(score.argmax())
    env.set_seed(7)
    plot_episode(env, policy, path, episode=episode)
    return f"![episode]({path.name})"


def full_hours(summary: dict) -> float:
    cfg = next(iter(summary["configs"].values()))
    scale = (10 / cfg["final_return"]["n"]) * (1000 / cfg["config"]["n_iterations"]) * (16 / len(summary["configs"]))
    return summary["wall_seconds"] * scale / 3600


def requirements(runs: list[Path], summaries: list[dict]) -> list[str]:
    """What a hole reaching page needs and the run lacks (empty: the page can be made)."""
    (run,), (summary,) = runs, summaries
    lacking = []
    variants = list(dict.fromkeys(s["config"]["variant"] for s in summary["configs"].values()))
    for variant in variants:
        names = {n.split("/", 1)[1] for n, s in summary["configs"].items() if s["config"]["variant"] == variant}
        lacking += [f"configuration {variant}/{k}" for k in ("no-replanning", "oracle") if k not in names]
        st = {k.split("-r", 1)[1] for k in names if k.startswith("stationary-r")}
        ns = {k.split("-r", 1)[1] for k in names if k.startswith("nonstationary-r")}
        if not st or st != ns:
            lacking.append(f"stationary and non-stationary configurations of {variant} with the same replanning steps")
    name = "perturbed/nonstationary-r4"
    if name in summary["configs"]:
        lacking += checkpoints_lacking(run, summary, [name])
    return lacking


def make(runs: list[Path], summaries: list[dict], commands: list[str], note: str, docs: Path) -> str:
    (run,), (summary,) = runs, summaries
    plot_learning_curves(summary, docs / "hole_reaching_curves.png")
    picture = episode_picture(run, summary, docs / "hole_reaching_episode.png")
    variants = list(dict.fromkeys(s["config"]["variant"] for s in summary["configs"].values()))
    any_cfg = next(iter(summary["configs"].values()))["config"]
    n_trials = next(iter(summary["configs"].values()))["final_return"]["n"]
    hours = full_hours(summary)
    page = [
        "# Hole reaching results (thesis §5.1, §5.2)",
        "",
        "Generated by `trainers/report.py` from the run",
        "",
        *(f"    {c}" for c in commands),
        "",
        *([note.strip(), ""] if note.strip() else []),
        f"Protocol of this run: {len(summary['configs'])} configurations x {n_trials} trials x "
        f"{any_cfg['n_iterations']} iterations x {any_cfg['n_samples']} new episodes per "
        f"iteration, the last {any_cfg['buffer_size']} kept; epsilon {any_cfg['epsilon']}, gamma {any_cfg['gamma']}, "
        f"h0 {any_cfg['h0']}, initial std {any_cfg['init_std']}. Replanning steps are the planning steps after the "
        "first (4 replanning steps = 5 planning steps), spaced uniformly over the 200 control steps. "
        f"Total wall time {summary['wall_seconds'] / 60:.1f} min on this 2-core machine"
        + (
            "."
            if abs(hours * 3600 - summary["wall_seconds"]) < 1
            else f"; the full protocol (16 configurations x 10 trials x 1000 iterations) would take about "
            f"{hours:.1f} h here (this run's wall time scaled by configurations, trials and iterations)."
        ),
        "",
    ]
    for variant in variants:
        page += [f"## {variant}", "", variant_tables(summary, variant), ""]
    page += ["## Learning curves", "", "Mean ± std over trials of each iteration's mean sampled return.", ""]
    page += ["![learning curves](hole_reaching_curves.png)", ""]
    if picture:
        page += [
            "## A learned episode (cf. Fig. 2)",
            "",
            "The mean of a non-stationary policy with 4 replans after training; the hole (grey, dashed) moves "
            "during the episode (black); the end-effector path is red before the move and green after it; "
            "crosses mark the replanning steps.",
            "",
            picture,
            "",
        ]
    return "\n".join(page)
