"""Table tennis (non-stationary, 2 replans): iterations to the thesis-protocol return with MORE's option sets.

    python -m benchmarks.table_tennis_options          # run, store, write the page
    python -m benchmarks.table_tennis_options --page   # the page from the stored data only

The target is the final return of ``table_tennis/nonstationary-r2`` in the stored run of the
table tennis page (``results/table_tennis/<run>/summary.json``: mean over the last 10 of 1000
iterations, 7 trials: the thesis protocol's end), and the thesis's MORE is that run itself
(its mean curve over the trials). Each other MORE option set of ``trainers/configs.py``
(``--more-options``) runs the same configuration for half the protocol's iterations; a trial's
iterations to the target is the first iteration at which the mean return of the last 10
iterations reaches it, and an option set meets the target where its return at that half-way
iteration is above it by the rule of :mod:`replan_torch.pages.verdict`. Trials resume from their
checkpoints under ``--runs``. What the page needs (each trial's return curve, its entropy at
iterations 1, 100 and the last, its final return, the mean policy's return rate, its wall time
and code version; the reference's curve) is stored in ``results/table_tennis_options/data.json``;
the page is made from that file, as ``benchmarks/hole_reaching_options.py`` makes hole reaching's.
The reference run keeps no entropy curve, so the page compares each set's entropy with the least
the thesis's schedule (``gamma``, ``h0``) allows from the set's own first iteration.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import math
import sys
from pathlib import Path

import numpy as np

from benchmarks.hole_reaching_options import entropy_at, entropy_collapse, iterations_to, stderr, trial_record
from replan_torch.option_sets import MORE_OPTION_SETS
from replan_torch.pages.verdict import RULE, judge, per_trial, rule_section, target
from replan_torch.trainers.configs import configurations
from replan_torch.trainers.layout import folder, trial_dir
from replan_torch.trainers.more import run_trial

ROOT = Path(__file__).resolve().parents[1]
CONFIG = "table_tennis/nonstationary-r2"
EXPERIMENT = "table_tennis_thesis"
# The stored protocol run on the task these sets ran on (the earlier camera and contacts).
REFERENCE = ROOT / "results" / "table_tennis" / "tt_thesis"
DATA = ROOT / "results" / "table_tennis_options" / "data.json"
PAGE = ROOT / "docs" / "results" / "table_tennis_options.md"


def reference(run: Path) -> dict:
    """The thesis protocol's ``CONFIG`` in a stored run: its final return (the target), mean curve
    and trials; a one-line error naming the file when the run lacks it."""
    path = run / "summary.json"
    if not path.is_file():
        raise SystemExit(f"{path} is missing: the thesis protocol's run (--experiment {EXPERIMENT}) is stored there")
    summary = json.loads(path.read_text())
    if CONFIG not in summary["configs"]:
        raise SystemExit(f"{path} has no {CONFIG}: run the protocol's configuration and store the run first")
    s = summary["configs"][CONFIG]
    return {
        "run": str(run.relative_to(ROOT)) if run.is_relative_to(ROOT) else str(run),
        "final_return": s["final_return"],
        "curve_mean": s["curve_mean"],
        "n_iterations": s["config"]["n_iterations"],
        "code_versions": s.get("code_versions", summary.get("code_versions", [])),
    }


def reference_trials(ref: dict) -> list[float]:
    """The reference run's final returns per trial, the target's trials: from its stored summary
    (``ref["run"]``, relative to the checkout), which the page's data name."""
    path = ROOT / ref["run"] / "summary.json"
    if not path.is_file():
        raise SystemExit(f"{path} is missing: the page's target is that stored run's final return")
    return json.loads(path.read_text())["configs"][CONFIG]["trials"]["final_return"]


def measure(args, argv) -> dict:
    """Run (or resume) every option set's trials; what the page needs of them."""
    from replan_torch.trainers.version import code_version

    logging.getLogger("torchrl").setLevel(logging.WARNING)
    ref = reference(args.reference_run)
    goal = ref["final_return"]["mean"]
    base = next(c for c in configurations(EXPERIMENT) if c.name == CONFIG)
    n_iter = ref["n_iterations"] // 2
    sets = {}
    for name in args.sets:
        cfg = dataclasses.replace(base, more_options=name, n_iterations=n_iter, n_eval=100, sim_threads=1)
        trials = []
        for seed in range(args.trials):
            r = run_trial(dataclasses.replace(cfg, seed=seed), trial_dir(args.runs, name, seed), progress=False)
            curve = r["history"]["mean_return"]
            trials.append(trial_record(r, seed, (1, 100, n_iter), return_rate=r["eval"]["return_rate"]))
            print(name, seed, iterations_to(curve, goal), r["final_return"], flush=True)
        sets[name] = {"n_iterations": n_iter, "options": MORE_OPTION_SETS[name], "trials": trials}
    return {
        "command": " ".join(["python -m benchmarks.table_tennis_options", *argv]),
        "code_version": code_version(),
        "target": goal,
        "reference": ref,
        "config": {k: getattr(base, k) for k in ("n_samples", "buffer_size", "epsilon", "gamma", "h0", "init_std")},
        "sets": sets,
    }


def render(data: dict) -> str:
    """The page, from the stored data only (the same data give the same bytes)."""
    goal, base, sets, ref = data["target"], data["config"], data["sets"], data["reference"]
    n_trials = len(next(iter(sets.values()))["trials"])
    limit = next(iter(sets.values()))["n_iterations"]
    versions = sorted({v for s in sets.values() for t in s["trials"] for v in t["code_versions"]})
    curve = ref["curve_mean"]
    # The reference reaches its own final return by its last iteration: the tolerance is the stored
    # curve's rounding (6 significant digits), which can put its last 10 a hair below the target.
    reached = iterations_to(curve, goal - 1e-5 * abs(goal))
    lines = [
        "# Table tennis: iterations to the thesis-protocol return with MORE's option sets",
        "",
        "Generated by `benchmarks/table_tennis_options.py` from the run",
        "",
        f"    {data['command'].strip()}",
        "    python -m benchmarks.table_tennis_options --page",
        "",
        f"Made by the code at commit{'s' if len(versions) > 1 else ''} {', '.join(f'`{v}`' for v in versions)}; "
        f"the reference run by {', '.join(f'`{v}`' for v in ref['code_versions'])}. The numbers are stored in "
        "`results/table_tennis_options/data.json`.",
        "",
        f"Configuration `{CONFIG}` of `--experiment {EXPERIMENT}` ({base['n_samples']} new episodes per iteration, "
        f"the last {base['buffer_size']} kept, epsilon {base['epsilon']}, gamma {base['gamma']}, h0 {base['h0']}, "
        f"initial std {base['init_std']}), {n_trials} trials (seeds 0..{n_trials - 1}). Target: the final return "
        f"**{goal:.3f}** of that configuration in the stored protocol run on the same task (`{ref['run']}`, "
        f"{ref['final_return']['n']} trials x {ref['n_iterations']} iterations: the thesis protocol's end), "
        "whose thesis MORE is the reference row. Iterations to the target: the first iteration at which the mean "
        f"sampled return of the last 10 iterations reaches it. The option sets run {limit} iterations (50 %).",
        "",
        *[f"- {name}: `{s['options']}`" for name, s in sets.items()],
        "",
        f"| option set | iterations to the target, per trial | median | return at iteration {limit} (last 10 "
        "iterations), mean ± s.e. | return rate of the mean policy (100 balls) | policy entropy at iteration "
        f"100 / {limit} | wall s / trial (with whatever else ran on the machine) |",
        "|---|---|---|---|---|---|---|",
        f"| thesis (the page's run, its mean curve over {ref['final_return']['n']} trials) | "
        f"{reached:.0f} (of its mean curve) | | {np.mean(curve[limit - 10 : limit]):.3f} | | | |",
    ]
    at_limit = {}
    for name, s in sets.items():
        trials = s["trials"]
        its = [iterations_to(t["mean_return"], goal) for t in trials]
        at = np.array([np.mean(t["mean_return"][limit - 10 : limit]) for t in trials])
        rate = np.array([t["return_rate"] for t in trials])
        at_limit[name] = per_trial(at.tolist())
        med = np.median(its)
        counts = ", ".join("never" if not math.isfinite(i) else f"{i:.0f}" for i in its)
        lines.append(
            f"| {name} | {counts} | {'never' if not math.isfinite(med) else f'{med:.0f}'} | "
            f"{at.mean():.3f} ± {stderr(at):.3f} | {rate.mean():.3f} ± {stderr(rate):.3f} | "
            f"{entropy_at(trials, 100):.0f} / {entropy_at(trials, limit):.0f} | "
            f"{np.mean([t['wall'] for t in trials]):.0f} |"
        )
    # The target is a measured run's mean: each set against the reference run's trials (Welch's test), one family.
    reference = per_trial(reference_trials(ref))
    verdicts = {name: target(at_limit[name], reference, what=f"return at iteration {limit}") for name in sets}
    family = judge("this page's own targets", *verdicts.values())
    lines += [
        "",
        f"Target of each option set: the thesis protocol's return within {limit} iterations (50 %), judged on the "
        f"return at iteration {limit} over the trials against the reference run's {reference['n']} trials ({RULE}).",
        "",
    ]
    lines += [f"- {name}: {verdict}" for name, verdict in verdicts.items()]
    # What the entropy did. The reference run keeps no entropy curve; the thesis's schedule bounds
    # each update's entropy below by gamma (H - h0) + h0, so from a set's own entropy H_1 after its
    # first iteration the least it allows after i iterations is h0 + gamma^(i-1) (H_1 - h0).
    h0, gamma = base["h0"], base["gamma"]
    for name, s in sets.items():
        trials = s["trials"]
        floor = {i: h0 + gamma ** (i - 1) * (entropy_at(trials, 1) - h0) for i in (100, limit)}
        if entropy_at(trials, 100) < floor[100] - 20:
            drop = (entropy_at(trials, 1) - entropy_at(trials, 100)) / 99
            lines.append(
                f"- {name}: its policy entropy at iteration 100 is {entropy_at(trials, 100):.0f}, where the thesis's "
                f"schedule (gamma {gamma}, h0 {h0}) allows no less than {floor[100]:.0f} from the same start "
                f"(iteration {limit}: {entropy_at(trials, limit):.0f} vs {floor[limit]:.0f}). "
                + entropy_collapse(s["options"], drop)
            )
    return "\n".join([*lines, "", *rule_section([family])])


def main(argv=None) -> None:
    argv = sys.argv[1:] if argv is None else list(argv)
    sets = [s for s in MORE_OPTION_SETS if s != "thesis"]  # the thesis's MORE is the reference run
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--page", action="store_true", help="write the page from the stored data only")
    p.add_argument("--trials", type=int, default=3)
    p.add_argument("--sets", nargs="+", default=sets, choices=sets)
    p.add_argument("--runs", type=folder, default=ROOT / "runs" / "tt_options")
    p.add_argument(
        "--reference-run",
        type=Path,
        default=REFERENCE,
        help="the stored run of the thesis protocol whose final return is the target (its summary.json)",
    )
    args = p.parse_args(argv)
    if not args.page:
        DATA.parent.mkdir(parents=True, exist_ok=True)
        DATA.write_text(json.dumps(measure(args, argv), indent=1) + "\n")
    if not DATA.is_file():
        p.error(f"{DATA} is missing: run python -m benchmarks.table_tennis_options")
    PAGE.write_text(render(json.loads(DATA.read_text())))


if __name__ == "__main__":
    main()
