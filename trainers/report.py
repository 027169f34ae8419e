"""Write a results page under ``docs/results/`` (or ``--out-dir``) from a run of ``trainers/more.py``.

    python trainers/more.py --experiment thesis --trials 5 --n-iterations 400 --out runs/thesis
    python trainers/report.py runs/thesis
    python trainers/report.py runs/quick --out-dir /tmp/pages

Hole reaching runs give ``hole_reaching.md``, table tennis runs ``table_tennis.md``
(:mod:`trainers.report_table_tennis`), ball catching runs ``ball_catching.md``
(:mod:`trainers.report_ball_catching`), ``--experiment safe_replanning`` runs
``safe_replanning.md`` (:mod:`trainers.report_safe_replanning`), gymnasium runs ``gymnasium.md``
(:mod:`trainers.report_gym`; one run per gymnasium env, ``python trainers/report.py runs/gym
runs/gym_pusher``, a section each), ``--experiment neural_context`` runs
``neural_context.md`` (:mod:`trainers.report_neural_context`). Every number on the page comes from the run's
``summary.json``; the episode pictures come from the checkpoints of the first trials.
The page quotes the command that made the run (recorded in ``summary.json`` by
``trainers/more.py``; ``--command`` overrides it).

A page and its pictures never disagree: the run is checked for everything the page needs
before anything is written, the page is built in a staging folder, and only then moved in
(pictures of the page that the new page no longer shows are removed).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import sys
import tempfile
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from envs.hole_reaching.plots import plot_episode  # noqa: E402
from replan_torch import ReplanningPolicy  # noqa: E402
from trainers.build import make_env  # noqa: E402
from trainers.configs import TrialConfig  # noqa: E402
from trainers.report_common import checkpoints_lacking, compare  # noqa: E402
from trainers.summary import plot_learning_curves  # noqa: E402

DOCS = Path(__file__).resolve().parents[1] / "docs" / "results"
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
    ckpt = torch.load(run / name / f"seed{cfg.seed}" / "checkpoint.pt", weights_only=False)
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


def requirements(run: Path, summary: dict) -> list[str]:
    """What a hole reaching page needs and the run lacks (empty: the page can be made)."""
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


def hole_reaching_page(run: Path, summary: dict, command: str, note: str, docs: Path) -> str:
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
        f"    {command}",
        f"    python trainers/report.py {run}",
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


def publish(stage: Path, out_dir: Path, prefix: str) -> list[Path]:
    """Move the staged page and pictures into ``out_dir``; remove ``prefix*`` pictures the page
    no longer has. Returns the files written."""
    out_dir.mkdir(parents=True, exist_ok=True)
    staged = sorted(p for p in stage.iterdir() if p.is_file())
    names = {p.name for p in staged}
    for old in out_dir.glob(f"{prefix}*.png"):
        if old.name not in names:
            old.unlink()
    written = []
    for p in staged:
        os.replace(p, out_dir / p.name)  # the stage lies in out_dir: a rename, never half a file
        written.append(out_dir / p.name)
    return written


def main(argv=None) -> None:
    p = argparse.ArgumentParser(prog="trainers/report.py", description=__doc__.split("\n\n")[0])
    p.add_argument(
        "run",
        type=Path,
        nargs="+",
        help="output folder of trainers/more.py (with summary.json); the gymnasium page takes one run per env_id",
    )
    p.add_argument(
        "--command", default=None, help="the command that produced the run (default: the one in summary.json)"
    )
    p.add_argument("--note", default="", help="a sentence on how the run differs from the thesis protocol")
    p.add_argument(
        "--out-dir", type=Path, default=DOCS, help="where the page goes (default: docs/results/ of this checkout)"
    )
    args = p.parse_args(argv)
    summaries = []
    for run in args.run:
        path = run / "summary.json"
        if not path.exists():
            raise SystemExit(f"trainers/report.py: error: {path} does not exist: run trainers/more.py --out {run}")
        summaries.append(json.loads(path.read_text()))
    tasks = []
    for summary in summaries:
        task = next(iter(summary["configs"].values()))["config"].get("task", "hole_reaching")
        if any(name.startswith("safe_replanning/") for name in summary["configs"]):
            task = "safe_replanning"  # the page is the experiment's, on ball catching and hole reaching
        if any(name.startswith("neural_context/") for name in summary["configs"]):
            task = "neural_context"  # the experiment's page, a section per task
        tasks.append(task)
    task = tasks[0]
    if len(args.run) > 1 and set(tasks) != {"gym"}:
        raise SystemExit(
            "trainers/report.py: error: several runs make one page only for gym runs (one per env_id), got tasks "
            + ", ".join(tasks)
        )
    if len(args.run) > 1 and args.command is not None:
        raise SystemExit("trainers/report.py: error: --command names the command of a single run")
    if task in ("table_tennis", "ball_catching", "safe_replanning", "gym", "neural_context"):
        try:
            if task == "table_tennis":
                from trainers import report_table_tennis as module
            elif task == "safe_replanning":
                from trainers import report_safe_replanning as module
            elif task == "gym":
                from trainers import report_gym as module
            elif task == "neural_context":
                from trainers import report_neural_context as module
            else:
                from trainers import report_ball_catching as module
        except ImportError as err:  # mujoco (or gymnasium) missing: name the extra
            extra = "gym" if task == "gym" else "robots"
            raise SystemExit(
                f"trainers/report.py: error: a {task} page needs the {extra} extra (pip install -e '.[{extra}]'): {err}"
            ) from None
        if task == "gym":
            make, lacking = module.page, module.requirements(args.run, summaries)
        else:
            make, lacking = module.page, module.requirements(args.run[0], summaries[0])
    else:
        make, lacking = hole_reaching_page, requirements(args.run[0], summaries[0])
    if lacking:
        runs = " ".join(str(r) for r in args.run)
        raise SystemExit(
            f"trainers/report.py: error: {runs} cannot make the {task} page; it lacks: " + "; ".join(lacking)
        )
    commands = [args.command or s.get("command") or "(command not recorded in summary.json)" for s in summaries]
    args.out_dir.mkdir(parents=True, exist_ok=True)
    stage = Path(tempfile.mkdtemp(prefix=".staging-", dir=args.out_dir))
    try:
        if task == "gym":
            text = make(args.run, summaries, commands, args.note, stage)
        else:
            text = make(args.run[0], summaries[0], commands[0], args.note, stage)
        page_name = "gymnasium" if task == "gym" else task
        (stage / f"{page_name}.md").write_text(text)
        publish(stage, args.out_dir, page_name)
    finally:
        shutil.rmtree(stage, ignore_errors=True)
    print(f"wrote {args.out_dir / f'{page_name}.md'}")


if __name__ == "__main__":
    main()
