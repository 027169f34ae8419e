"""The speed page, docs/results/speed.md, from measurements made by this script and by commands.

    python -m benchmarks.speed --thesis-summary runs/thesis/summary.json \\
        --thesis-reference b9a7cf3:docs/results/hole_reaching.md --thesis-page docs/results/hole_reaching.md \\
        --collectors runs/collectors.json --table-tennis runs/tt_w1/summary.json runs/tt_w2/summary.json

Measured here (one thread): ``MORE.step`` before (``fit="full"``, ``dual_solver="lbfgsb"``,
the code paths of the previous release, kept as options) and after (the defaults), the
two interleaved in one process so that the machine's load hits both alike; the
incremental fit's agreement with the full refit, by the Gram matrix's rebuild period; and
the trainer's time per trial-iteration, a configuration's trials batched
(``trainers/batched.py``) vs one trial alone, for hole reaching and table tennis. Read
from files: the hole reaching thesis protocol's ``summary.json`` (its ``command`` and
``wall_seconds``; with ``--thesis-reference``, an earlier full run's page, and
``--thesis-page``, the page ``trainers/report.py`` wrote from this run, the two runs'
times per configuration and results cell by cell), ``python -m benchmarks.collectors --json``
and short table tennis runs' ``summary.json`` files, from which the page extrapolates to
the protocol and to k workers (said so where it does).
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import json
import logging
import math
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch

from benchmarks.core import batch_for
from replan_torch import MORE, QuadraticRewardModel, ReplanningPolicy

ROOT = Path(__file__).resolve().parents[1]
TARGETS = {4: 8.0, 9: 25.0}  # ms: the targets set for MORE.step
THESIS_TARGET_MIN = 12.0  # the target set for the thesis protocol's wall time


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


REFIT_EVERY = (10, 25, 50)  # the Gram matrix's rebuild periods measured (MORE's default: 25)
DRIFT_PLANS, DRIFT_WINDOW = (4, 9), 50


def cholesky_ms(p: int, repeats: int) -> float:
    """Fastest ms of one single-thread LAPACK Cholesky factorisation of a ``p x p`` SPD matrix
    (the part of an update no incremental Gram matrix removes)."""
    import numpy as np
    from scipy.linalg.lapack import dpotrf
    from threadpoolctl import threadpool_limits

    x = np.random.default_rng(0).standard_normal((2 * p, p))
    a = np.asfortranarray(x.T @ x / (2 * p) + 1e-6 * np.eye(p))
    times = []
    with threadpool_limits(limits=1, user_api="blas"):
        for _ in range(repeats):
            t0 = time.perf_counter()
            dpotrf(a, lower=1, clean=1)
            times.append(time.perf_counter() - t0)
    return min(times) * 1e3


def drift(rho: int, updates: int, refit_every: int, window: int = DRIFT_WINDOW) -> float:
    """Largest relative coefficient difference, incremental fit vs the full refit, over the
    ``window`` updates after ``updates`` (every phase of the rebuild cycle). At each of them
    a copy refits in full and the incremental run continues from the copy's policy, so that
    the two fits see the same buffer and coordinates."""
    torch.manual_seed(1)
    policy = ReplanningPolicy(3, 12, rho, init_mean=torch.zeros(12), init_std=0.3)
    more = MORE(
        policy, QuadraticRewardModel(3, 12, rho), epsilon=0.5, gamma=0.999, buffer_size=1000, refit_every=refit_every
    )
    worst = 0.0
    for k in range(updates + window):
        batch = batch_for(policy, 50)
        if k < updates:
            more.step(batch)
            continue
        full = copy.deepcopy(more)
        full._incremental = None
        full.step(batch.clone())
        more.step(batch)
        a, b = more.model.coefficients(), full.model.coefficients()
        worst = max(worst, float((a - b).abs().max() / b.abs().max()))
        policy.module.load_state_dict(full.policy.module.state_dict())
    return worst


def trainer_times(iterations: int, tt_iterations: int) -> list[tuple[str, int, float, float]]:
    """ms per trial-iteration: a configuration's trials batched vs one trial alone (hole
    reaching, perturbed: 10 trials; table tennis, thesis protocol's sizes: 7 trials x 100
    episodes, one MuJoCo thread)."""
    from trainers.configs import TrialConfig
    from trainers.layout import trial_dir
    from trainers.more import run_trial, run_trials_batched

    hole = [
        (f"hole reaching {label}", TrialConfig(name="speed", n_plans=n_plans, stationary=st, n_eval=10), 10)
        for label, n_plans, st in (
            ("nonstationary-r9", 10, False),
            ("nonstationary-r4", 5, False),
            ("stationary-r9", 10, True),
            ("no-replanning", 1, False),
        )
    ]
    tt = TrialConfig(
        name="speed", task="table_tennis", variant="table_tennis", n_plans=3, n_samples=100, buffer_size=500,
        init_std=0.1, n_eval=10, sim_threads=1,
    )  # fmt: skip
    rows = []
    for label, cfg, n_trials in [*hole, ("table tennis nonstationary-r2", tt, 7)]:
        its = tt_iterations if cfg.task == "table_tennis" else iterations
        cfgs = [dataclasses.replace(cfg, seed=s, n_iterations=its) for s in range(n_trials)]
        with tempfile.TemporaryDirectory() as d:
            batched = run_trials_batched(cfgs, [trial_dir(d, cfg.name, s) for s in range(n_trials)], progress=False)
        with tempfile.TemporaryDirectory() as d:
            alone = run_trial(cfgs[0], Path(d), progress=False)
        per_batched = sum(r["wall"] for r in batched) / (n_trials * its) * 1e3
        rows.append((label, n_trials, per_batched, alone["wall"] / its * 1e3))
    return rows


def _loop_seconds(summary: dict, workers: int) -> float:
    """Seconds per trial-iteration of the trials' loops (set-up and evaluation left out), ``workers``
    trials side by side: the mean trial's loop time per iteration over the workers."""
    walls = [s["trial_wall_seconds"]["mean"] * s["trial_wall_seconds"]["n"] for s in summary["configs"].values()]
    trials = sum(s["trial_wall_seconds"]["n"] for s in summary["configs"].values())
    iterations = next(iter(summary["configs"].values()))["config"]["n_iterations"]
    return sum(walls) / (trials * iterations) / workers


def _table_rows(markdown: str):
    """``(section, cells)`` of every table row of a results page, under its ``## `` section."""
    section = ""
    for line in markdown.splitlines():
        if line.startswith("## "):
            section = line[3:].strip()
        elif line.startswith("|"):
            yield section, [c.strip() for c in line.strip("|").split("|")]


def page_cells(markdown: str) -> dict[tuple[str, str, int], tuple[float, float]]:
    """The ``mean ± s.e.`` cells of a results page: ``(section, row label, column) -> (mean, se)``
    (the tables of ``trainers/report.py``; the two tables of a section have different columns)."""
    cells = {}
    for section, parts in _table_rows(markdown):
        for col, cell in enumerate(parts[1:], 1):
            m = re.fullmatch(r"(-?[\d.]+) ± ([\d.]+)", cell)
            if m:
                cells[(section, parts[0], col)] = (float(m.group(1)), float(m.group(2)))
    return cells


def compare_pages(old: str, new: str) -> tuple[int, list[tuple[tuple, float]]]:
    """Cells in both pages and each one's difference in combined standard errors."""
    a, b = page_cells(old), page_cells(new)
    common = sorted(set(a) & set(b))
    z = [(k, (b[k][0] - a[k][0]) / max(math.hypot(a[k][1], b[k][1]), 1e-12)) for k in common]
    return len(common), z


def _seconds_per_trial(markdown: str) -> dict[str, float]:
    """The ``s / trial`` column of a hole reaching page's mean-policy tables: ``(section, name) -> s``."""
    out, col = {}, {}
    for section, parts in _table_rows(markdown):
        if "s / trial" in parts:
            col[section] = parts.index("s / trial")
        elif section in col and len(parts) > col[section] and re.fullmatch(r"[\d.]+", parts[col[section]]):
            out[f"{section}/{parts[0]}"] = float(parts[col[section]])
    return out


def _read(spec: str) -> str:
    """A file, or ``REV:PATH`` of this repository's history (``git show``)."""
    if Path(spec).exists() or ":" not in spec:
        return Path(spec).read_text()
    return subprocess.run(["git", "show", spec], cwd=ROOT, check=True, capture_output=True, text=True).stdout


def _thesis_section(args) -> list[str]:
    """The hole reaching thesis protocol: its wall time against the target, each configuration's
    time per trial against the reference page's, and the results table against the reference's."""
    s = json.loads(Path(args.thesis_summary).read_text())
    iterations = next(iter(s["configs"].values()))["config"]["n_iterations"]
    trials = sum(c["final_return"]["n"] for c in s["configs"].values())
    minutes = s["wall_seconds"] / 60 * (1000 / iterations)
    how = "" if iterations == 1000 else f"; the protocol's 1000 iterations: {minutes:.1f} min, extrapolated linearly"
    met = "met" if minutes <= THESIS_TARGET_MIN else f"missed: {minutes / THESIS_TARGET_MIN:.1f}x the target"
    before = ""
    if args.thesis_reference:  # the reference page's own wall time, as that page states it
        found = re.search(r"Total wall time ([0-9.]+) min", _read(args.thesis_reference))
        before = f" (the reference page's run: {found.group(1)} min)" if found else ""
    out = [
        "",
        "## Hole reaching thesis protocol",
        "",
        f"`{s.get('command', '?')}`: {trials} trials x {iterations} iterations, {s['wall_seconds'] / 60:.1f} min "
        f"wall{how}. The target: {THESIS_TARGET_MIN:.0f} min{before} - {met}.",
    ]
    if not args.thesis_reference:
        return out
    old = _read(args.thesis_reference)
    before = _seconds_per_trial(old)
    out += [
        "",
        f"Per configuration, seconds of one trial's loop: the reference page `{args.thesis_reference}` (the "
        "previous full run, trial by trial, 2 workers) against this run (batched: each trial's share of its "
        "configuration's batch).",
        "",
        "| configuration | before s / trial | after s / trial | after / before |",
        "|---|---|---|---|",
    ]
    for name, c in s["configs"].items():
        after, b = c["trial_wall_seconds"]["mean"], before.get(name)
        out.append(f"| {name} | {b if b is not None else ''} | {after:.1f} | {after / b if b else math.nan:.2f} |")
    if args.thesis_page:
        n, z = compare_pages(old, Path(args.thesis_page).read_text())
        far = [(k, v) for k, v in z if abs(v) > 2]
        out += [
            "",
            f"Results against the reference: the {n} mean ± s.e. cells of `{args.thesis_page}` (written by "
            "`trainers/report.py` from this run) and of the reference page, each cell's difference in combined "
            f"standard errors: largest |z| {max(abs(v) for _, v in z):.2f}, "
            f"{sum(abs(v) <= 2 for _, v in z)} of {n} within 2 s.e"
            + (
                ""
                if not far
                else "; beyond: " + ", ".join(f"{k[0]}/{k[1]} column {k[2]} (z = {v:+.1f})" for k, v in far)
            )  # fmt: skip
            + ". The runs share their seeds, but this one's fit rounds differently (the incremental Gram matrix, "
            "Newton on the dual), and over 1000 iterations the difference grows: agreement is statistical.",
        ]
    return out


def _workers(summary: dict) -> int:
    m = re.search(r"--workers (\d+)", summary.get("command", ""))
    return int(m.group(1)) if m else 1


def _table_tennis_section(paths: list[str]) -> list[str]:
    """The table tennis thesis protocol's time from short runs' summary.json (their commands say
    the workers and whether the trials were batched), extrapolated to k Ray workers."""
    from trainers.experiments import experiments

    exp = experiments()["table_tennis_thesis"]
    shape = (len(exp.configs), exp.n_trials, exp.configs[0].n_iterations)
    protocol = math.prod(shape)
    runs = [json.loads(Path(p).read_text()) for p in paths]
    out = [
        "",
        "## Table tennis thesis protocol ({} configurations x {} trials x {} iterations)".format(*shape),
        "",
        "From the trials' loop times in each run's summary.json (set-up and the final evaluation left out), "
        "times the protocol's trial-iterations.",
        "",
        "| command | s / trial-iteration | protocol wall time |",
        "|---|---|---|",
    ]
    per = {}
    for s in runs:
        w = _workers(s)
        sec = _loop_seconds(s, w)
        per.setdefault((w, "--batch-trials true" in s.get("command", "")), sec)
        out.append(f"| `{s.get('command', '?')}` | {sec:.2f} | {protocol * sec / 3600:.1f} h |")
    if (1, False) in per and (2, False) in per:
        one_core = 2 * per[(2, False)]  # a worker's own time per trial-iteration on one core
        out += [
            "",
            f"Two workers against one: {per[(1, False)] / per[(2, False)]:.2f}x (one worker's MuJoCo runs on both "
            f"cores, two workers' on one each). Extrapolated to k Ray workers of one core each, on machines of "
            f"their own: a worker's speed in the 2-worker run ({one_core:.2f} s per trial-iteration) held, at most "
            f"{exp.n_trials * len(exp.configs)} tasks (trials) side by side:",
            "",
            "| Ray workers | protocol wall time |",
            "|---|---|",
        ]
        for k in (4, 8, 16, exp.n_trials * len(exp.configs)):
            out.append(f"| {k} | {protocol * one_core / k / 3600:.1f} h |")
    return out


def page(args, core_rows, drift_value, trainer_rows) -> str:
    load = os.getloadavg()
    out = [
        "# Speed",
        "",
        f"Written by `python -m benchmarks.speed` ({' '.join(sys.argv[1:]) or 'no arguments'}); torch "
        f"{torch.__version__}, one thread, {os.cpu_count()} cores (load average {load[0]:.1f} / {load[1]:.1f} / "
        f"{load[2]:.1f} at the end of the run, this script included; on a shared machine the absolute times "
        "inflate, the before/after ratios much less, since the two were measured interleaved).",
        "",
        "## MORE.step, buffer 1000, 50 new episodes",
        "",
        "Before: the full refit (torch features and Gram matrix, MKL) and SciPy's L-BFGS-B on the dual "
        '(`MORE(fit="full", dual_solver="lbfgsb")`). After: the incremental Gram matrix in anchor coordinates, '
        "single-thread OpenBLAS Cholesky, Newton on the dual (the defaults).",
        "",
        f"Fastest of {args.repeats} calls each (the call least slowed by anything else on the machine).",
        "",
        "| n_plans | features | before ms | after ms | of which one Cholesky ms | speed-up | target ms | target met |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for rho, before, after, p in core_rows:
        target = TARGETS.get(rho)
        met = "" if target is None else ("yes" if after <= target else f"no: {after / target:.2f}x the target")
        chol = cholesky_ms(p, args.repeats)
        out.append(
            f"| {rho} | {p} | {before:.1f} | {after:.1f} | {chol:.1f} | {before / after:.1f}x | {target or ''} "
            f"| {met} |"
        )
    out += [
        "",
        "Each update factors the features' system once (the Cholesky column: the same factorisation timed alone). "
        "No incremental Gram matrix removes it: the ridge penalty is defined in the current whitened coordinates, "
        "so the system changes as a whole every update. The rest of an update is bookkeeping: the Gram "
        "matrix's two rank-50 updates, the feature transforms between the anchor and the current coordinates, "
        "the triangular solves, the eigenvalue projection, the dual.",
        "",
        f"Agreement with the full refit: the largest relative coefficient difference over the {DRIFT_WINDOW} "
        f"updates after {args.drift_updates} (every phase of the Gram matrix's rebuild cycle), by rebuild period:",
        "",
        "| rebuild every | " + " | ".join(f"n_plans = {rho}" for rho in DRIFT_PLANS) + " |",
        "|---|" + "---|" * len(DRIFT_PLANS),
        *(
            f"| {r}{' (default)' if r == 25 else ''} | "
            + " | ".join(f"{drift_value[(rho, r)]:.1e}" for rho in DRIFT_PLANS)
            + " |"
            for r in REFIT_EVERY
        ),
        "",
        "The rebuild period does not change the agreement; at 9 planning steps the features outnumber the "
        "buffer's episodes (1216 > 1000) and the system's condition number (~1e9, set by the ridge) bounds it.",
        "",
        f"## Trainer: ms per trial-iteration, a configuration's trials batched vs one trial alone "
        f"({args.trainer_iterations} iterations; table tennis {args.tt_iterations})",
        "",
        "| configuration | trials | batched | one trial alone | speed-up |",
        "|---|---|---|---|---|",
    ]
    for label, n_trials, batched, alone in trainer_rows:
        out.append(f"| {label} | {n_trials} | {batched:.0f} | {alone:.0f} | {alone / batched:.2f}x |")
    out += [
        "",
        "Batched, the env, the collector and the sampling run once for all the trials, and their duals are "
        "solved together (`MORE.step_many`); each trial's model fit is still its own dense solve (stacking the "
        "trials would not change its flops), so the gain is largest where the env's Python dominates (few "
        "planning steps) and small where the fit or the physics does (the non-stationary r9 policy; table "
        "tennis, whose MuJoCo steps are the same work batched or not).",
    ]
    if args.thesis_summary:
        out += _thesis_section(args)
    if args.collectors:
        c = json.loads(Path(args.collectors).read_text())
        out += [
            "",
            f"## Table tennis collectors, {c['samples']} episodes per iteration (MORE.step and "
            "update_policy_weights_ in the loop)",
            "",
            f"`{c.get('command', 'python -m benchmarks.collectors --json ...')}` (load average {c['load']:.1f} "
            "at its end).",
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
        out += _table_tennis_section(args.table_tennis)
    return "\n".join(out) + "\n"


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--thesis-summary", default=None, help="summary.json of a hole reaching thesis run")
    p.add_argument(
        "--thesis-reference", default=None, help="a hole reaching page of an earlier full run (a file or REV:PATH)"
    )
    p.add_argument("--thesis-page", default=None, help="the hole reaching page written from --thesis-summary's run")
    p.add_argument("--collectors", default=None, help="the JSON of python -m benchmarks.collectors --json")
    p.add_argument(
        "--table-tennis", nargs="+", default=None, help="summary.json of short table tennis thesis runs (any workers)"
    )
    p.add_argument("--repeats", type=int, default=15)
    p.add_argument("--drift-updates", type=int, default=100)
    p.add_argument("--trainer-iterations", type=int, default=20)
    p.add_argument("--tt-iterations", type=int, default=3, help="table tennis iterations of the trainer timing")
    p.add_argument("--out", type=Path, default=ROOT / "docs" / "results" / "speed.md")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    logging.getLogger("torchrl").setLevel(logging.WARNING)
    core_rows = [(rho, *more_step_times(rho, args.repeats)) for rho in (1, 4, 9)]
    drift_value = {
        (rho, r): drift(rho, args.drift_updates, r, DRIFT_WINDOW) for rho in DRIFT_PLANS for r in REFIT_EVERY
    }
    trainer_rows = trainer_times(args.trainer_iterations, args.tt_iterations)
    text = page(args, core_rows, drift_value, trainer_rows)
    args.out.write_text(text)
    print(text)


if __name__ == "__main__":
    main()
