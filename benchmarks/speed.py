"""The speed page, docs/results/speed.md, from measurements made by this script and by commands.

    python benchmarks/speed.py --thesis-summary runs/thesis50/summary.json \\
        --collectors runs/collectors.json --table-tennis runs/tt_w1/summary.json runs/tt_w2/summary.json

Measured here (one thread): ``MORE.step`` before (``fit="full"``, ``dual_solver="lbfgsb"``,
the code paths of the previous release, kept as options) and after (the defaults), the
two interleaved in one process so that the machine's load hits both alike; the
incremental fit's agreement with the full refit after many updates; and the trainer's
time per trial-iteration, a configuration's 10 trials batched (``trainers/batched.py``) vs
one trial alone. Read from files: the hole reaching thesis protocol's ``summary.json``
(its ``command`` and ``wall_seconds``), ``benchmarks/collectors.py --json`` and two table
tennis ``summary.json`` files (``--workers 1`` and ``--workers 2``), from which the page
extrapolates to k workers (said so where it does).
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import json
import logging
import os
import sys
import tempfile
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from core import batch_for  # noqa: E402

from replan_torch import MORE, QuadraticRewardModel, ReplanningPolicy  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
TARGETS = {4: 8.0, 9: 25.0}  # ms, issue 12
THESIS_TARGET_MIN, THESIS_BEFORE_MIN = 12.0, 63.6  # the target and its measurement of the old code


def more_step_times(rho: int, repeats: int) -> tuple[float, float, int]:
    """Fastest ms of MORE.step at buffer 1000 over ``repeats`` (the call least slowed by other
    jobs on a shared machine), before and after, interleaved; the feature count."""
    torch.manual_seed(0)
    mores = {}
    for name, kwargs in (("before", {"fit": "full", "dual_solver": "lbfgsb"}), ("after", {})):
        policy = ReplanningPolicy(3, 12, rho, init_mean=torch.zeros(12), init_std=0.3)
        more = MORE(policy, QuadraticRewardModel(3, 12, rho), epsilon=0.5, gamma=0.999, buffer_size=1000, **kwargs)
        for _ in range(20):  # fill the buffer
            more.step(batch_for(policy, 50))
        mores[name] = more
    times = {"before": [], "after": []}
    for _ in range(repeats):
        for name, more in mores.items():
            batch = batch_for(more.policy, 50)
            t0 = time.perf_counter()
            more.step(batch)
            times[name].append(time.perf_counter() - t0)
    return min(times["before"]) * 1e3, min(times["after"]) * 1e3, more.model.n_features


def drift(rho: int, updates: int) -> float:
    """Largest relative coefficient difference, incremental fit vs the full refit, at the last update."""
    torch.manual_seed(1)
    policy = ReplanningPolicy(3, 12, rho, init_mean=torch.zeros(12), init_std=0.3)
    more = MORE(policy, QuadraticRewardModel(3, 12, rho), epsilon=0.5, gamma=0.999, buffer_size=1000)
    for _ in range(updates - 1):
        more.step(batch_for(policy, 50))
    batch = batch_for(policy, 50)
    full = copy.deepcopy(more)
    full._incremental = None
    full.step(batch.clone())
    more.step(batch)
    a, b = more.model.coefficients(), full.model.coefficients()
    return float((a - b).abs().max() / b.abs().max())


def trainer_times(iterations: int) -> list[tuple[str, float, float]]:
    """ms per trial-iteration: 10 trials batched vs one trial alone (hole reaching, perturbed)."""
    from trainers.batched import run_trials_batched
    from trainers.configs import TrialConfig
    from trainers.more import run_trial

    rows = []
    for label, n_plans, stationary in (
        ("nonstationary-r9", 10, False),
        ("nonstationary-r4", 5, False),
        ("stationary-r9", 10, True),
        ("no-replanning", 1, False),
    ):
        cfg = TrialConfig(name="speed", n_plans=n_plans, stationary=stationary, n_iterations=iterations, n_eval=10)
        cfgs = [dataclasses.replace(cfg, seed=s) for s in range(10)]
        with tempfile.TemporaryDirectory() as d:
            batched = run_trials_batched(cfgs, [Path(d) / f"seed{s}" for s in range(10)], progress=False)
        with tempfile.TemporaryDirectory() as d:
            alone = run_trial(cfgs[0], Path(d), progress=False)
        per_batched = sum(r["wall"] for r in batched) / (10 * iterations) * 1e3
        rows.append((label, per_batched, alone["wall"] / iterations * 1e3))
    return rows


def _trial_iteration_seconds(summary: dict) -> tuple[float, int]:
    """Wall seconds per trial-iteration of a whole run (set-up and evaluation included), and its trials."""
    trials = sum(s["final_return"]["n"] for s in summary["configs"].values())
    iterations = next(iter(summary["configs"].values()))["config"]["n_iterations"]
    return summary["wall_seconds"] / (trials * iterations), trials


def _loop_seconds(summary: dict, workers: int) -> float:
    """Seconds per trial-iteration of the trials' loops (set-up and evaluation left out), ``workers``
    trials side by side: the mean trial's loop time per iteration over the workers."""
    walls = [s["trial_wall_seconds"]["mean"] * s["trial_wall_seconds"]["n"] for s in summary["configs"].values()]
    trials = sum(s["trial_wall_seconds"]["n"] for s in summary["configs"].values())
    iterations = next(iter(summary["configs"].values()))["config"]["n_iterations"]
    return sum(walls) / (trials * iterations) / workers


def _per_configuration(before_dir: Path, after: dict) -> list[str]:
    """Seconds per trial (its loop), by configuration: the trials a stopped "before" run finished
    (their checkpoints) against the "after" run's summary (batched: each trial's share)."""
    import torch as _torch

    rows = [
        "",
        "| configuration | before: s / trial (trials done) | after: s / trial | after / before |",
        "|---|---|---|---|",
    ]
    for name, s in after["configs"].items():
        walls = []
        for ckpt in sorted((before_dir / name).glob("seed*/checkpoint.pt")):
            state = _torch.load(ckpt, weights_only=False, map_location="cpu")
            if state["iteration"] == s["config"]["n_iterations"]:
                walls.append(state["wall"])
        a = s["trial_wall_seconds"]["mean"]
        if walls:
            b = sum(walls) / len(walls)
            rows.append(f"| {name} | {b:.1f} ({len(walls)}) | {a:.1f} | {a / b:.2f} |")
        else:
            rows.append(f"| {name} | not reached | {a:.1f} | |")
    return rows


def page(args, core_rows, drift_value, trainer_rows) -> str:
    load = os.getloadavg()
    out = [
        "# Speed",
        "",
        f"Written by `python benchmarks/speed.py` ({' '.join(sys.argv[1:]) or 'no arguments'}); torch "
        f"{torch.__version__}, one thread, {os.cpu_count()} cores shared with other jobs (load average "
        f"{load[0]:.1f} / {load[1]:.1f} / {load[2]:.1f} at the end of the run: the absolute times are inflated by "
        "that load, the before/after ratios much less so, since the two were measured interleaved).",
        "",
        "## MORE.step, buffer 1000, 50 new episodes",
        "",
        "Before: the full refit (torch features and Gram matrix, MKL) and SciPy's L-BFGS-B on the dual "
        '(`MORE(fit="full", dual_solver="lbfgsb")`). After: the incremental Gram matrix in anchor coordinates, '
        "single-thread OpenBLAS Cholesky, Newton on the dual (the defaults).",
        "",
        f"Fastest of {args.repeats} calls each (the machine is shared: medians swing 2-3x with the other jobs).",
        "",
        "| n_plans | features | before ms | after ms | speed-up | target ms | target met |",
        "|---|---|---|---|---|---|---|",
    ]
    for rho, before, after, p in core_rows:
        target = TARGETS.get(rho)
        met = "" if target is None else ("yes" if after <= target else f"no: {after / target:.1f}x the target")
        out.append(f"| {rho} | {p} | {before:.1f} | {after:.1f} | {before / after:.1f}x | {target or ''} | {met} |")
    out += [
        "",
        "Where the after time misses its target: at 1216 features most of it is one dense Cholesky factorisation "
        "of the features' system per update (p^3/3 flops, about 0.6 GFLOP), which no incremental Gram matrix "
        "removes (the ridge penalty is defined in the current whitened coordinates, so the system changes as a "
        "whole every update); at 541 features the factorisation is small and the rest is per-update bookkeeping "
        "(the feature transforms, the dual, the Python around them). The machine's load (see above) inflates both.",
        "",
        f"Agreement with the full refit after {args.drift_updates} updates at n_plans = 4 (Gram matrix re-accumulated "
        f"every 10 updates): largest relative coefficient difference {drift_value:.1e}.",
        "",
        f"## Trainer: ms per trial-iteration, hole reaching (perturbed), {args.trainer_iterations} iterations",
        "",
        "| configuration | 10 trials batched | one trial alone | speed-up |",
        "|---|---|---|---|",
    ]
    for label, batched, alone in trainer_rows:
        out.append(f"| {label} | {batched:.0f} | {alone:.0f} | {alone / batched:.2f}x |")
    out += [
        "",
        "Batched, the env, the collector and the sampling run once for the 10 trials; MORE still runs per trial "
        "(its fit is a dense solve per trial), so the gain is largest where the env dominates (few planning "
        "steps) and small for the non-stationary r9 policy, whose fit dominates.",
    ]
    if args.thesis_summary:
        out += ["", "## Hole reaching thesis protocol", ""]
        runs = [("after", args.thesis_summary)] + ([("before", args.thesis_before)] if args.thesis_before else [])
        minutes = {}
        for label, path in runs:
            s = json.loads(Path(path).read_text())
            per, trials = _trial_iteration_seconds(s)
            minutes[label] = per * trials * 1000 / 60
            where = " (in a checkout of the commit before this work)" if label == "before" else ""
            out.append(
                f"- {label}: `{s.get('command', '?')}`{where}: "
                f"{s['wall_seconds']:.0f} s wall for {trials} trials x "
                f"{next(iter(s['configs'].values()))['config']['n_iterations']} iterations; extrapolated linearly to "
                f"the protocol's 1000 iterations: {minutes[label]:.0f} min."
            )
        if args.thesis_before_dir:
            out += [
                "",
                f"Before, per configuration: the same command with `--out {args.thesis_before_dir}`, run in a "
                "checkout of the commit before this work (`git archive 7f3ed5a`) and stopped after 12 minutes; "
                "its finished trials' loop times (checkpoints) against this run's (batched: each trial's share).",
            ]
            out += _per_configuration(Path(args.thesis_before_dir), json.loads(Path(args.thesis_summary).read_text()))
        full_min = minutes["after"]
        out += [
            "",
            "The 1000-iteration figures are extrapolations (the first 20 iterations fit a buffer that is not yet "
            "full, so the true protocol costs somewhat more). "
            + (f"After / before: {minutes['after'] / minutes['before']:.2f}. " if "before" in minutes else "")
            + f"The issue's target is {THESIS_TARGET_MIN:.0f} min (its measurement before: {THESIS_BEFORE_MIN} min, on "
            "a quieter machine) "
            + (
                "(met)."
                if full_min <= THESIS_TARGET_MIN
                else f"(missed by {full_min / THESIS_TARGET_MIN:.1f}x here; the machine was shared, see the load "
                "above, and the non-stationary r9 fits, a dense 1351-feature solve per trial and iteration, are "
                "not made cheaper by batching)."
            ),
        ]
    if args.collectors:
        c = json.loads(Path(args.collectors).read_text())
        out += [
            "",
            f"## Table tennis collectors, {c['samples']} episodes per iteration (MORE.step and "
            "update_policy_weights_ in the loop)",
            "",
            f"`python benchmarks/collectors.py --json ...` (load average {c['load']:.1f} during it).",
            "",
            "| backend | collectors | s / iteration | of which collection | episodes/s |",
            "|---|---|---|---|---|",
        ]
        for r in c["rows"]:
            if "error" in r:
                out.append(f"| {r['backend']} | {r['collectors']} | failed: {r['error']} | | |")
            else:
                out.append(
                    f"| {r['backend']} | {r['collectors']} | {r['seconds']:.2f} | {r['collect_seconds']:.2f} | "
                    f"{r['episodes_per_s']:.0f} |"
                )
    if args.table_tennis:
        (one, two) = (json.loads(Path(p).read_text()) for p in args.table_tennis)
        per1, per2 = _loop_seconds(one, 1), _loop_seconds(two, 2)
        speedup = per1 / per2
        protocol = 5 * 7 * 1000  # table_tennis_thesis: 5 configurations x 7 trials x 1000 iterations
        out += [
            "",
            "## Table tennis thesis protocol (5 configurations x 7 trials x 1000 iterations)",
            "",
            f"Measured: `{one.get('command', '?')}` {per1:.2f} s per trial-iteration; "
            f"`{two.get('command', '?')}` {per2:.2f} s (2-worker speed-up {speedup:.2f}x). Both from the trials' "
            "loop times in summary.json (set-up and the final evaluation left out).",
            "",
            "| workers | protocol wall time | how |",
            "|---|---|---|",
            f"| 1 | {protocol * per1 / 3600:.1f} h | measured speed x the protocol's trial-iterations |",
            f"| 2 | {protocol * per2 / 3600:.1f} h | measured speed x the protocol's trial-iterations |",
        ]
        efficiency = speedup / 2
        for k in (4, 8, 16, 35):
            hours = protocol * per1 / (k * efficiency) / 3600
            out.append(
                f"| {k} Ray workers | {hours:.1f} h | extrapolation: the 2-worker efficiency ({efficiency:.0%}) "
                "held at k workers of one core each, at most 35 tasks (trials) side by side |"
            )
    return "\n".join(out) + "\n"


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--thesis-summary", default=None, help="summary.json of a hole reaching thesis run")
    p.add_argument("--thesis-before", default=None, help="summary.json of the same run with the code before")
    p.add_argument(
        "--thesis-before-dir", default=None, help="output folder of that run, stopped early: its finished trials"
    )
    p.add_argument("--collectors", default=None, help="the JSON of benchmarks/collectors.py --json")
    p.add_argument("--table-tennis", nargs=2, default=None, help="summary.json of --workers 1 and --workers 2")
    p.add_argument("--repeats", type=int, default=15)
    p.add_argument("--drift-updates", type=int, default=200)
    p.add_argument("--trainer-iterations", type=int, default=20)
    p.add_argument("--out", type=Path, default=ROOT / "docs" / "results" / "speed.md")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    logging.getLogger("torchrl").setLevel(logging.WARNING)
    core_rows = [(rho, *more_step_times(rho, args.repeats)) for rho in (1, 4, 9)]
    drift_value = drift(4, args.drift_updates)
    trainer_rows = trainer_times(args.trainer_iterations)
    text = page(args, core_rows, drift_value, trainer_rows)
    args.out.write_text(text)
    print(text)


if __name__ == "__main__":
    main()
