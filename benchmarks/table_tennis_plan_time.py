"""Table tennis: one plan made later and later, against replanning (thesis §5.3's waiting sentence).

    python -m benchmarks.table_tennis_plan_time            # run, store, write the page
    python -m benchmarks.table_tennis_plan_time --page     # the page from the stored data only

Thesis §5.3: waiting for an accurate estimate before planning "is infeasible because of the robot's
physical limitations". Here each of a sweep of plan times gets one plan (the late single plan of
``table_tennis/late-single-plan`` with ``plan_lead``: the filter's estimate at that camera frame,
the demonstrated stroke time-scaled into the time left and held to the joint limits by the rate
limiter), from the first plan's time, past the latest time the time-scaled stroke keeps to the
limits, down to just above the time-optimal bound (the shortest swing any shape could make from the
stroke's start pose), one camera frame per plan time. Each lead runs ``--trials`` trials of
``--iterations`` iterations at the protocol's other settings; the reference is the table tennis
page's stored run (``results/table_tennis/<run>/summary.json``): its replanning policy's final
return after 1000 iterations, its trials the test's. Whether a lead's curves have flattened is
reported (the change of the mean return over the last 100 iterations). Trials resume from their
checkpoints under ``--runs``; what the page needs is stored in
``results/table_tennis_plan_time/data.json``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import sys
from pathlib import Path

import numpy as np

from benchmarks.hole_reaching_options import stderr
from replan_torch.pages.verdict import RULE, greater, judge, per_trial, rule_section
from replan_torch.trainers.configs import configurations
from replan_torch.trainers.layout import folder, trial_dir
from replan_torch.trainers.more import run_trial

ROOT = Path(__file__).resolve().parents[1]
EXPERIMENT = "table_tennis_thesis"
LATE, REPLANNING, NONE = "table_tennis/late-single-plan", "table_tennis/nonstationary-r2", "table_tennis/no-replanning"
REFERENCE = ROOT / "results" / "table_tennis" / "tt_measured"  # the table tennis page's stored run
DATA = ROOT / "results" / "table_tennis_plan_time" / "data.json"
PAGE = ROOT / "docs" / "results" / "table_tennis_plan_time.md"
# Seconds before the nominal hit, each moved to its camera frame (10 ms apart): the first plan's
# time (0.45; its frame, 0.444, is also the latest the time-scaled stroke keeps to the limits on the
# task's defaults), then about 10 and 20 ms steps down to the time-optimal bound from the stroke's
# start pose (0.355): a plan later than that cannot hit in time whatever its shape.
LEADS = (0.45, 0.43, 0.42, 0.40, 0.38, 0.36)
TAIL = 100  # iterations over which a lead's curves are checked for having flattened (at most half the run)


def timing(cfg) -> dict:
    """The task's times for ``cfg`` (a configuration of the table tennis task): the first plan's,
    the latest the time-scaled stroke keeps to the limits, the time-optimal bound from the stroke's
    start pose (s before the nominal hit)."""
    from replan_torch.envs.table_tennis.env import late_plan_lead, prepare
    from replan_torch.envs.table_tennis.task import table_tennis_config
    from replan_torch.robots.wam import time_optimal_swing

    tt = table_tennis_config(cfg.task_config)
    stroke = prepare(tt).stroke
    bound = float(time_optimal_swing(stroke.q_hit - stroke.q[0], stroke.qd_hit, tt.wam).max())
    return {"first_plan": tt.pre_hit, "late_plan": late_plan_lead(tt), "time_optimal": bound}


def reference(run: Path) -> dict:
    """The stored protocol run's configurations this page compares with: final returns per trial,
    mean curves, code versions; a one-line error naming the file where it lacks them."""
    path = run / "summary.json"
    if not path.is_file():
        raise SystemExit(
            f"{path} is missing: the table tennis protocol's run (--experiment {EXPERIMENT}) is stored there"
        )
    summary = json.loads(path.read_text())
    missing = [n for n in (REPLANNING, NONE, LATE) if n not in summary["configs"]]
    if missing:
        raise SystemExit(
            f"{path} lacks {', '.join(missing)}: run the protocol's configurations and store the run first"
        )
    out = {"run": str(run.relative_to(ROOT)) if run.is_relative_to(ROOT) else str(run), "configs": {}}
    for name in (REPLANNING, NONE, LATE):
        s = summary["configs"][name]
        out["configs"][name] = {
            "final_return": s["trials"]["final_return"],
            "seeds": s["seeds"],
            "curve_mean": [float(f"{v:.6g}") for v in s["curve_mean"]],
            "n_iterations": s["config"]["n_iterations"],
            "code_versions": s.get("code_versions", []),
        }
    return out


def measure(args, argv) -> dict:
    """Run (or resume) every lead's trials; what the page needs of them."""
    from replan_torch.envs.table_tennis.env import plan_lead_at
    from replan_torch.envs.table_tennis.task import table_tennis_config
    from replan_torch.trainers.version import code_version

    logging.getLogger("torchrl").setLevel(logging.WARNING)
    ref = reference(args.reference_run)
    base = next(c for c in configurations(EXPERIMENT) if c.name == LATE)
    cfgs = [base.replace(plan_lead=lead, n_iterations=args.iterations, n_eval=args.n_eval, sim_threads=1)
            for lead in args.leads]  # fmt: skip
    frames = [plan_lead_at(table_tennis_config(c.task_config), c.plan_lead) for c in cfgs]
    if len({round(f, 9) for f in frames}) < len(frames):
        raise SystemExit(
            f"--leads {' '.join(map(str, args.leads))} put two plans at the same camera frame "
            f"({', '.join(f'{f:.3f}' for f in frames)} s before the hit): give one lead per frame"
        )
    leads = {}
    for lead, cfg, at in zip(args.leads, cfgs, frames, strict=True):
        trials = []
        for seed in range(args.trials):
            r = run_trial(dataclasses.replace(cfg, seed=seed), trial_dir(args.runs, f"lead-{lead:.3f}", seed),
                          progress=False)  # fmt: skip
            trials.append({
                "seed": seed,
                "mean_return": [float(f"{v:.6g}") for v in r["history"]["mean_return"]],
                "final_return": r["final_return"],
                "return_rate": r["eval"]["return_rate"],
                "wall": r["wall"],
                "code_versions": r["code_versions"],
            })  # fmt: skip
            print(f"lead {lead} (plan at {at:.3f} s) seed {seed}: final return {r['final_return']:.3f}", flush=True)
        leads[f"{lead:.3f}"] = {"plan_at": at, "trials": trials}
    return {
        "command": " ".join(["python -m benchmarks.table_tennis_plan_time", *argv]),
        "code_version": code_version(),
        "timing": timing(base),
        "n_iterations": args.iterations,
        "config": {k: getattr(base, k) for k in ("n_samples", "buffer_size", "epsilon", "init_std")},
        "reference": ref,
        "leads": leads,
    }


def plot(data: dict, path: Path) -> None:
    """Final return against the plan's time, each trial and the mean, beside the reference's."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4))
    at = [v["plan_at"] for v in data["leads"].values()]
    finals = [np.array([t["final_return"] for t in v["trials"]]) for v in data["leads"].values()]
    for x, f in zip(at, finals, strict=True):
        ax.plot([x] * len(f), f, ".", color="tab:orange", alpha=0.5)
    ax.plot(at, [f.mean() for f in finals], "o-", color="tab:orange", label=f"one plan, {data['n_iterations']} it.")
    colours = {REPLANNING: "tab:blue", NONE: "0.3", LATE: "tab:red"}
    for name, s in data["reference"]["configs"].items():
        ax.axhline(np.mean(s["final_return"]), color=colours[name], ls="--", lw=1,
                   label=f"{name.split('/', 1)[-1]}, {s['n_iterations']} it. (stored run)")  # fmt: skip
    t = data["timing"]
    ax.axvline(t["late_plan"], color="tab:red", ls=":", lw=1)
    ax.axvline(t["time_optimal"], color="k", ls=":", lw=1)
    ax.set_xlabel("plan made this long before the nominal hit (s)")
    ax.set_ylabel("final return (last 10 iterations)")
    ax.invert_xaxis()  # later plans to the right
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _change(curve: list[float], tail: int, w: int) -> float:
    """How much a return curve rose over its last ``tail`` iterations (means of ``w`` iterations at both ends)."""
    n = len(curve)
    return float(np.mean(curve[n - w :]) - np.mean(curve[n - tail : n - tail + w]))


def _best_sentence(data: dict) -> str:
    """Where the best single plan lies in the sweep, and whether the sweep found where waiting stops paying."""
    leads = data["leads"]
    at = {k: v["plan_at"] for k, v in leads.items()}
    mean = {k: float(np.mean([tr["final_return"] for tr in v["trials"]])) for k, v in leads.items()}
    first, last, best = max(at, key=at.get), min(at, key=at.get), max(mean, key=mean.get)
    out = f"The best single plan is made {at[best]:.3f} s before the hit"
    if best == last and len(leads) > 1:
        out += (
            f", the latest plan time tested: a single plan's return still rises as it waits ({mean[first]:.3f} at "
            f"{at[first]:.3f} s, {mean[last]:.3f} at {at[last]:.3f} s), so this sweep does not find the time at which "
            "waiting stops paying"
        )
    replanning = float(np.mean(data["reference"]["configs"][REPLANNING]["final_return"]))
    if replanning > max(mean.values()):
        out += f"; replanning's mean ({replanning:.3f}) stays above every single plan's"
    return out + "."


def render(data: dict, picture: str) -> str:
    """The page, from the stored data only (the same data give the same bytes)."""
    ref, t, n_it = data["reference"], data["timing"], data["n_iterations"]
    versions = sorted({v for lead in data["leads"].values() for tr in lead["trials"] for v in tr["code_versions"]})
    refs = {name: per_trial(s["final_return"], s["seeds"]) for name, s in ref["configs"].items()}
    n_trials = len(next(iter(data["leads"].values()))["trials"])
    tail = min(TAIL, n_it // 2)
    lines = [
        "# Table tennis: one plan made later and later, against replanning",
        "",
        "Generated by `benchmarks/table_tennis_plan_time.py` from the run",
        "",
        f"    {data['command'].strip()}",
        "    python -m benchmarks.table_tennis_plan_time --page",
        "",
        f"Made by the code at commit{'s' if len(versions) > 1 else ''} {', '.join(f'`{v}`' for v in versions)}; "
        f"the reference run (`{ref['run']}`) by "
        f"{', '.join(sorted({v for s in ref['configs'].values() for v in s['code_versions']}))}. The numbers are "
        "stored in `results/table_tennis_plan_time/data.json`.",
        "",
        "Thesis §5.3: waiting until the ball's estimate is accurate before planning \"is infeasible because of the "
        "robot's physical limitations\". Each row is one plan, made at a camera frame this long before the nominal "
        "hit with the filter's estimate there, the demonstrated stroke time-scaled into the time left and held to "
        f"the joint limits by the rate limiter. The first plan is made {t['first_plan']:.3f} s before the hit (no "
        f"replanning's time); the time-scaled stroke keeps to the limits down to {t['late_plan']:.3f} s (the "
        f"protocol's late single plan); no swing of any shape reaches the hitting state from the stroke's start "
        f"pose in under {t['time_optimal']:.3f} s (the time-optimal bound), so a plan later than that cannot hit "
        f"in time whatever its shape. {n_trials} trials x {n_it} iterations per plan time at the protocol's other "
        f"settings ({data['config']['n_samples']} episodes per iteration, the last {data['config']['buffer_size']} "
        f"kept, epsilon {data['config']['epsilon']}, initial std {data['config']['init_std']}); the stored run's "
        f"configurations ran {ref['configs'][REPLANNING]['n_iterations']} iterations.",
        "",
        f"![final return against the plan time]({picture})",
        "",
        f"| plan made (s before the hit) | final return, mean ± s.e. | per trial | return rate of the mean policy | "
        f"change over the last {tail} iterations | curves flattened? |",
        "|---|---|---|---|---|---|",
    ]
    verdicts = {}
    for lead in data["leads"].values():
        trials = lead["trials"]
        f = np.array([tr["final_return"] for tr in trials])
        rate = np.array([tr["return_rate"] for tr in trials])
        # the change of each trial's mean return over the last TAIL iterations (10-iteration means at both ends)
        w = min(10, max(1, tail // 2))
        change = np.array([_change(tr["mean_return"], tail, w) for tr in trials])
        rising = change.mean() > 2 * stderr(change) if len(change) > 1 else bool(change.mean() > 0)
        lines.append(
            f"| {lead['plan_at']:.3f} | {f.mean():.3f} ± {stderr(f):.3f} | {', '.join(f'{x:.3f}' for x in f)} | "
            f"{rate.mean():.2f} | {change.mean():+.3f} ± {stderr(change):.3f} | "
            f"{'no: still rising by more than 2 s.e.' if rising else 'yes'} |"
        )
        at = f"{lead['plan_at']:.3f}"
        verdicts[at] = greater(refs[REPLANNING], per_trial(f.tolist()), "replanning", f"one plan at {at} s")
    family = judge("this page's comparisons", *verdicts.values())
    lines += [
        "",
        f"The stored run's final returns ({refs[REPLANNING]['n']} trials): "
        + ", ".join(f"{name.split('/', 1)[-1]} {s['mean']:.3f} ± {s['stderr']:.3f}" for name, s in refs.items())
        + ".",
        "",
        f"Replanning ({ref['configs'][REPLANNING]['n_iterations']} iterations) above one plan at each time "
        f"({n_it} iterations: the single plans had fewer iterations, so a difference favours replanning where a "
        f"single plan's curves are still rising), Welch's t-test on the trials ({RULE}):",
        "",
        *[f"- one plan at {key} s: {v}" for key, v in verdicts.items()],
        "",
        _best_sentence(data),
        "",
        *rule_section([family]),
    ]
    return "\n".join(lines)


def main(argv=None) -> None:
    argv = sys.argv[1:] if argv is None else list(argv)
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--page", action="store_true", help="write the page from the stored data only")
    p.add_argument("--leads", type=float, nargs="+", default=list(LEADS), help="plan times, s before the hit")
    p.add_argument("--trials", type=int, default=3)
    p.add_argument("--iterations", type=int, default=300)
    p.add_argument("--n-eval", type=int, default=100, help="evaluation episodes of each trial's mean policy")
    p.add_argument("--runs", type=folder, default=ROOT / "runs" / "tt_plan_time")
    p.add_argument("--reference-run", type=Path, default=REFERENCE, help="the stored protocol run (its summary.json)")
    p.add_argument("--data", type=Path, default=DATA, help="where the numbers are stored")
    p.add_argument("--out", type=Path, default=PAGE, help="the page (its picture beside it)")
    args = p.parse_args(argv)
    if args.trials < 1 or args.iterations < 4:
        p.error("--trials must be at least 1 and --iterations at least 4 (the flattening check compares its halves)")
    if not args.page:
        args.data.parent.mkdir(parents=True, exist_ok=True)
        args.data.write_text(json.dumps(measure(args, argv), indent=1) + "\n")
    if not args.data.is_file():
        p.error(f"{args.data} is missing: run python -m benchmarks.table_tennis_plan_time")
    data = json.loads(args.data.read_text())
    picture = args.out.with_suffix(".png")
    plot(data, picture)
    args.out.write_text(render(data, picture.name))


if __name__ == "__main__":
    main()
