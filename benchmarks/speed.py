"""The speed page, docs/results/speed.md, from measurements stored in results/speed/.

    python -m benchmarks.speed --measure      # measure MORE.step and the trainer here, store, write the page
    python -m benchmarks.speed                # the page from what is stored

Stored (each file written by the command that measures it; the page says which):

- ``results/speed/measured.json``, by ``--measure`` (one thread): ``MORE.step`` before
  (``fit="full"``, ``dual_solver="lbfgsb"``, the code paths of the previous release, kept as
  options) and after (the defaults), the two interleaved in one process so that the
  machine's load hits both alike; one Cholesky factorisation of the same size; the
  incremental fit's agreement with the full refit, by the Gram matrix's rebuild period; the
  trainer's time per trial-iteration, a configuration's trials batched
  (``trainers/batched.py``) vs one trial alone, for hole reaching and table tennis.
- ``results/speed/collectors.json``: ``python -m benchmarks.collectors --ray --json ...``.
- ``results/speed/controller_latency.json``: ``python -m benchmarks.controller_latency --json ...``.
- ``results/speed/chunk_actor.json``: ``python -m benchmarks.chunk_actor --json ...``.
- ``results/speed/table_tennis_timing/*.json``: the ``summary.json`` of short table tennis
  thesis runs (``--store-timing RUN ...`` copies them), from which the page extrapolates to
  the protocol and to k workers (said so where it does).
- The hole reaching thesis protocol: its stored run (``results/hole_reaching/thesis2``, its
  ``command`` and ``wall_seconds``), the page ``replan_torch.pages.report`` wrote from it
  (``docs/results/hole_reaching.md``) and an earlier full run's page
  (``results/speed/hole_reaching_reference.md``): the two runs' times per configuration
  and results cell by cell.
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
import shutil
import sys
import tempfile
import time
from pathlib import Path

import torch

from benchmarks.core import batch_for
from replan_torch import MORE, QuadraticRewardModel, ReplanningPolicy
from replan_torch.pages.verdict import hypothesis, timing_cell, timing_target
from replan_torch.trainers.layout import NOTE, output_file
from replan_torch.trainers.summary import loop_seconds, workers

ROOT = Path(__file__).resolve().parents[1]
STORE = ROOT / "results" / "speed"
THESIS_RUN = ROOT / "results" / "hole_reaching" / "thesis2"
THESIS_PAGE = ROOT / "docs" / "results" / "hole_reaching.md"
REFERENCE = STORE / "hole_reaching_reference.md"
REFERENCE_SOURCE = "b9a7cf3:docs/results/hole_reaching.md"  # where the reference page was copied from
TARGETS = {4: 8.0, 9: 25.0}  # ms: the targets set for MORE.step
THESIS_TARGET_MIN = 12.0  # the target set for the thesis protocol's wall time
TT_RUN = ROOT / "results" / "table_tennis" / "tt_measured"  # the table tennis thesis protocol's stored run (its newest)
TT_TARGET_H = 2.5  # the target set for the table tennis protocol's wall time on this 2-core machine
# s per trial-iteration: the bound set for the protocol's slowest configuration once its contacts and
# camera became the measured ones (the speed the physics round was to keep).
TT_ITERATION_TARGET_S = 0.63


def more_step_times(rho: int, repeats: int) -> tuple[float, float, int]:
    """Fastest ms of MORE.step at buffer 1000 over ``repeats`` (the call least slowed by other
    jobs on a shared machine), before and after, interleaved; the feature count."""
    torch.manual_seed(0)
    mores = {}
    for name, kwargs in (("before", {"fit": "full", "dual_solver": "lbfgsb"}), ("after", {})):
        policy = ReplanningPolicy(3, 12, rho, init_mean=torch.zeros(12), init_std=0.3)
        more = MORE(policy, QuadraticRewardModel(3, 12, rho), epsilon=0.5, gamma=0.999, buffer_size=BUFFER, **kwargs)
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
BUFFER = 1000  # episodes MORE keeps in the timed updates and the agreement runs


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
        policy, QuadraticRewardModel(3, 12, rho), epsilon=0.5, gamma=0.999, buffer_size=BUFFER, refit_every=refit_every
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
    from replan_torch.trainers.configs import TrialConfig
    from replan_torch.trainers.layout import trial_dir
    from replan_torch.trainers.more import run_trial, run_trials_batched

    hole = [
        (
            f"hole reaching {label}",
            TrialConfig.make("hole_reaching", name="speed", n_plans=n_plans, stationary=st, n_eval=10),
            10,
        )
        for label, n_plans, st in (
            ("nonstationary-r9", 10, False),
            ("nonstationary-r4", 5, False),
            ("stationary-r9", 10, True),
            ("no-replanning", 1, False),
        )
    ]
    tt = TrialConfig.make(
        "table_tennis", name="speed", n_plans=3, n_samples=100, buffer_size=500, init_std=0.1, n_eval=10, sim_threads=1
    )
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
    walls = [loop_seconds(s) for s in summary["configs"].values()]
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
    (the tables of ``replan_torch.pages.report``; the two tables of a section have different columns)."""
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


def _thesis_section() -> list[str]:
    """The hole reaching thesis protocol: its wall time against the target, each configuration's
    time per trial against the reference page's, and the results table against the reference's."""
    s = json.loads((THESIS_RUN / "summary.json").read_text())
    iterations = next(iter(s["configs"].values()))["config"]["n_iterations"]
    trials = sum(c["final_return"]["n"] for c in s["configs"].values())
    minutes = s["wall_seconds"] / 60 * (1000 / iterations)
    how = "" if iterations == 1000 else f"; the protocol's 1000 iterations: {minutes:.1f} min, extrapolated linearly"
    met = timing_target(minutes, THESIS_TARGET_MIN, " min")
    old = REFERENCE.read_text()
    found = re.search(r"Total wall time ([0-9.]+) min", old)
    before = f" (the reference page's run: {found.group(1)} min)" if found else ""
    rel = lambda path: path.relative_to(ROOT).as_posix()  # noqa: E731
    out = [
        "",
        "## Hole reaching thesis protocol",
        "",
        f"`{s.get('command', '?')}` (stored in `{rel(THESIS_RUN)}`): {trials} trials x {iterations} iterations, "
        f"{s['wall_seconds'] / 60:.1f} min wall{how}. The target: {THESIS_TARGET_MIN:.0f} min{before}: {met}.",
        "",
        f"Per configuration, seconds of one trial's loop: the reference page `{rel(REFERENCE)}` (the previous full "
        f"run's page, `{REFERENCE_SOURCE}`: trial by trial, 2 workers) against this run (batched: each trial's "
        "share of its configuration's batch).",
        "",
        "| configuration | before s / trial | after s / trial | after / before |",
        "|---|---|---|---|",
    ]
    per_trial = _seconds_per_trial(old)
    for name, c in s["configs"].items():
        after, b = c["trial_wall_seconds"]["mean"], per_trial.get(name)
        out.append(f"| {name} | {b if b is not None else ''} | {after:.1f} | {after / b if b else math.nan:.2f} |")
    n, z = compare_pages(old, THESIS_PAGE.read_text())
    far = [(k, v) for k, v in z if abs(v) > 2]
    out += [
        "",
        f"Results against the reference: the {n} mean ± s.e. cells of `{rel(THESIS_PAGE)}` (written by "
        "`replan_torch.pages.report` from this run) and of the reference page, each cell's difference in combined "
        f"standard errors: largest |z| {max(abs(v) for _, v in z):.2f}, "
        f"{sum(abs(v) <= 2 for _, v in z)} of {n} within 2 s.e"
        + ("" if not far else "; beyond: " + ", ".join(f"{k[0]}/{k[1]} column {k[2]} (z = {v:+.1f})" for k, v in far))
        + ". The runs share their seeds. These differences describe, they test nothing: the reference page keeps "
        "only each cell's mean and standard error, no per-trial values, so by the verdict rule "
        "(`replan_torch.pages.verdict`) the agreement is reported, untested. "
        + hypothesis(
            "this one's fit rounds differently (the incremental Gram matrix, Newton on the dual), and over the "
            "iterations the difference grows, so the agreement can only be statistical."
        ),
        "",
        "The two runs were made at different times on a shared machine. "
        + hypothesis(
            "its speed changes with its other jobs, so these times compare the machine as much as the code; "
            "side-by-side measurements (MORE.step above) are the ones to compare code by."
        ),
    ]
    return out


def _table_tennis_section(runs: list[dict]) -> list[str]:
    """The table tennis thesis protocol's time from short runs' summary.json (their commands say
    the workers and whether the trials were batched), extrapolated to k Ray workers."""
    from replan_torch.tasks import experiments
    from replan_torch.trainers.configs import configurations

    exp = experiments()["table_tennis_thesis"]
    # The thesis's pair and their ablations, which the stored short runs timed; the stricter robot's
    # pair, the stationary policy and the gated uncertainty features are later configurations.
    configs = [
        c
        for c in configurations("table_tennis_thesis")
        if c.limits == "default" and not c.stationary and c.uncertainty == "logtrace"
    ]
    shape = (len(configs), exp.n_trials, configs[0].n_iterations)
    protocol = math.prod(shape)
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
        w = workers(s)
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
            f"{exp.n_trials * len(configs)} tasks (trials) side by side:",
            "",
            "| Ray workers | protocol wall time |",
            "|---|---|",
        ]
        for k in (4, 8, 16, exp.n_trials * len(configs)):
            out.append(f"| {k} | {protocol * one_core / k / 3600:.1f} h |")
    if (TT_RUN / "summary.json").exists():
        note = TT_RUN / NOTE
        note = " ".join(note.read_text().split()) if note.exists() else None
        out += _table_tennis_run_section(json.loads((TT_RUN / "summary.json").read_text()), note, configs)
    return out


def _table_tennis_run_section(summary: dict, note: str | None, configs: list) -> list[str]:
    """The table tennis protocol as it was run: each thesis configuration's loop time
    (:func:`~replan_torch.trainers.summary.loop_seconds`) and the protocol's time on two workers, the sum
    halved (both cores busy throughout)."""
    ran = summary["configs"]
    missing = [c.name for c in configs if c.name not in ran]
    if missing:
        return ["", f"The protocol's stored run (`{TT_RUN.relative_to(ROOT)}`) lacks {', '.join(missing)}."]
    out = [
        "",
        f"### The protocol as run (`{TT_RUN.relative_to(ROOT)}`)",
        "",
        f"`{summary.get('command', '?')}`" + (f". The run's note: {note}" if note else ""),
        "",
        "| configuration | trials x iterations | loop time, one worker (h) | s / trial-iteration |",
        "|---|---|---|---|",
    ]
    hours, slowest = 0.0, 0.0
    for c in configs:
        s = ran[c.name]
        loop = loop_seconds(s)
        its = s["trial_wall_seconds"]["n"] * s["config"]["n_iterations"]
        hours += loop / 3600
        slowest = max(slowest, loop / its)
        out.append(f"| {c.name} | {s['trial_wall_seconds']['n']} x {s['config']['n_iterations']} | "
                   f"{loop / 3600:.2f} | {loop / its:.2f} |")  # fmt: skip
    verdict = timing_target(hours / 2, TT_TARGET_H, " h", digits=2)
    out += [
        "",
        f"The {len(configs)} configurations' loops: {hours:.2f} h of one worker, {hours / 2:.2f} h on this machine's "
        f"two workers kept busy (set-up and evaluations left out), against the {TT_TARGET_H:g} h target: "
        f"**{verdict.word}** ({verdict.test}). "
        + hypothesis("a configuration that ran beside more workers than cores shows a longer loop than its own."),
        "",
        f"The slowest configuration's loop against the bound of {TT_ITERATION_TARGET_S:g} s per trial-iteration set "
        "for the protocol on its measured contacts and lab camera (the speed the new physics was to keep): "
        f"**{(v := timing_target(slowest, TT_ITERATION_TARGET_S, ' s', digits=2)).word}** ({v.test}).",
    ]
    return out


def _table_tennis_physics_section(m: dict) -> list[str]:
    from benchmarks import table_tennis_speed as tts

    doc = tts.__doc__.split("\n\n")
    return [
        "",
        "## Table tennis simulation: the multi-rate scheme against the scene stepped whole at 0.5 ms",
        "",
        f"`{m.get('command', 'python -m benchmarks.table_tennis_speed --reference ...')}` (the reference: "
        f"`{m.get('reference_commit', Path(m['reference']).name)}`, a checkout of the code before the scheme; "
        "load average "
        f"{m.get('load', [float('nan')])[0]:.1f} at its end). The env (`envs/table_tennis/physics.py`) flies the "
        "ball alone between its contacts (RK4 at 40 ms, converged) with its table and net contacts "
        "at the scene's 0.5 ms, runs the arm alone at the servo's 2 ms and the full scene at 0.5 ms only while "
        "the ball is near the racket.",
        "",
        hypothesis(_lower_first(" ".join(line.strip() for line in doc[-2].splitlines()))),
        "",
        " ".join(line.strip() for line in doc[-1].splitlines()),
        "",
        tts.table(m),
        "",
        *tts.verdicts(m),
    ]


def _controller_section(c: dict) -> list[str]:
    from benchmarks.controller_latency import PLAN_TIMES, table

    step_us, replan_us = ({r["call"]: r["target_us"] for r in c["rows"]}[k] for k in ("control step", "replan"))
    missed = [r for r in c["rows"] if not timing_target(r["p99"], r["target_us"]).passed]

    return [
        "",
        "## Real-time controller: a control step, a replan and the ball filter",
        "",
        f"`{c['command']}`: {c['setting']}. The setting is ball catching's (the goal as the action, "
        f"{len(PLAN_TIMES) - 1} planning steps, the context from the ball filter at the camera's rate); the targets "
        f"are a control step's {step_us} us and a replan's {replan_us} us at p99; the filter's budget is the "
        "camera's period on a core of its own, what a replan leaves of a 2 ms cycle in the control loop. "
        "Allocations: those torch's CPU allocator makes in one "
        "episode after the first (torch's profiler); NumPy's and the interpreter's are checked by the tests "
        "(`tracemalloc`).",
        "",
        table(c["rows"]),
        "",
        "Met on this machine (p99 within the target, a single timing each): "
        + ("; ".join(r["call"] for r in c["rows"] if r not in missed) or "none")
        + ". Misses: "
        + ("; ".join(f"{r['call']} ({r['p99'] / r['target_us']:.1f}x)" for r in missed) or "none")
        + ". A plain DMP's control steps and replans run on memory allocated when the controller is built; a "
        "safe DMP's replan integrates its whole segment at once (`SafeDMP.segment`, a loop of torch operations). "
        "One ball's filter runs in NumPy on arrays of 3 and 6 numbers, which it allocates (NumPy's allocations "
        "are not in the torch column): a host with a hard real-time loop runs it beside the loop and hands the "
        "context over.",
    ]


def _chunk_actor_section(c: dict) -> list[str]:
    """The chunk actor's cost per env step (``python -m benchmarks.chunk_actor --json ...``)."""
    ov = c["overhead"]
    cols = list(dict.fromkeys(k for row in ov.values() for k in row))
    lines = [
        "",
        "## The replanning chunk actor on step-based TorchRL envs: cost per env step",
        "",
        f"`{c['command']}` at commit `{c['commit']}` ({c['machine']}). Microseconds per control step of one "
        f"episode ({c['settings']['overhead_envs']} episodes at once, the best of 5 runs; one episode = 50 control "
        "steps). *Simulator step*: the env's own `step` without TorchRL; *constant action*: the TorchRL env (a "
        "`SerialEnv` of the episodes, or one `GymWrapper` over gymnasium's `SyncVectorEnv`) under a policy that "
        "writes a constant action; *ReplanningActor*: the same env under the chunk actor, whose cost is the "
        "difference; `GymReplanningEnv`: the same episodes in the project's wrapper env, one TorchRL step per "
        "planning segment.",
        "",
        "| env | " + " | ".join(cols) + " | actor's cost |",
        "|---" * (len(cols) + 2) + "|",
    ]
    for name, row in ov.items():
        cost = row["TorchRL env step, ReplanningActor"] - row["TorchRL env step, constant action"]
        cells = [f"{row[col]:.1f}" if col in row else "-" for col in cols]
        lines.append(f"| {name} | " + " | ".join(cells) + f" | {cost:.1f} |")
    gym = ov.get("Reacher-v5 (gymnasium)", {})
    if "GymReplanningEnv (one step per segment)" in gym:
        wrapper = gym["GymReplanningEnv (one step per segment)"]
        ratio = gym["TorchRL env step, ReplanningActor"] / wrapper
        lines += [
            "",
            f"`GymReplanningEnv` runs the same Reacher episodes at {wrapper:.0f} us per env step, simulator included: "
            f"the chunk actor on a `SerialEnv` takes {ratio:.1f} times as long (one timing each). "
            + hypothesis("the difference is mostly TorchRL's own per-step cost.")
            + " The project trains gymnasium arms in the wrapper and puts the chunk actor on the envs it has no "
            "wrapper for (dm_control's reacher: `--task dm_control`).",
        ]
    return lines


def _lower_first(text: str) -> str:
    return text[:1].lower() + text[1:]


def _round2(x: float) -> float:
    return float(f"{x:.2g}")


def _agreement_text(drift_value: dict, features: dict) -> str:
    """What the agreement table shows, computed from it; why, as a hypothesis."""
    spread = max(
        max(drift_value[(rho, r)] for r in REFIT_EVERY) / min(drift_value[(rho, r)] for r in REFIT_EVERY)
        for rho in DRIFT_PLANS
    )
    few, many = DRIFT_PLANS[0], DRIFT_PLANS[-1]
    growth = [drift_value[(many, r)] / drift_value[(few, r)] for r in REFIT_EVERY]
    more_than = "more than" if features.get(many, 0) > BUFFER else "no more than"
    return (
        f"Across the rebuild periods the largest difference stays within a factor {spread:.1f} at each number of "
        f"planning steps; from {few} to {many} planning steps it grows by a factor {_round2(min(growth)):,.0f} to "
        f"{_round2(max(growth)):,.0f}. "
        + hypothesis(
            f"at {many} planning steps the model's {features.get(many, '?')} features are {more_than} the buffer's "
            f"{BUFFER} episodes, and the conditioning the ridge leaves, not the rebuild period, bounds the agreement."
        )
    )


def _batching_text(rows: list) -> str:
    """Where batching the trials paid, from the trainer table (one timing each, no spread)."""
    gain = {label: alone / batched for label, _, batched, alone in rows}
    best, worst = max(gain, key=gain.get), min(gain, key=gain.get)
    slower = [label for label, g in gain.items() if g < 1]
    return (
        "Batched, the env, the collector and the sampling run once for all the trials, and their duals are "
        "solved together (`MORE.step_many`); each trial's model fit is still its own dense solve. In these timings "
        f"(one each, no spread) batching gains most for {best} ({gain[best]:.2f}x) and least for {worst} "
        f"({gain[worst]:.2f}x)"
        + (f"; {', '.join(slower)} {'is' if len(slower) == 1 else 'are'} slower batched than alone" if slower else "")
        + ". "
        + hypothesis(
            "the gain is largest where the env's Python dominates and small where the model fit or the physics "
            "does: stacking the trials does not change a fit's flops, and table tennis's MuJoCo steps are the same "
            "work batched or not."
        )
    )


def _more_step_section(d: dict) -> list[str]:
    """``MORE.step`` of the landed code and of this version side by side (``more_step.json``)."""
    before, after = d["load_average"]["before"], d["load_average"]["after"]
    out = [
        "",
        "## MORE.step against the landed code, side by side",
        "",
        "`python -m benchmarks.more_step --reference CHECKOUT --returns --json results/speed/more_step.json`: "
        "the landed code (a checkout of its commit) and this version in child processes that take their timed "
        f"steps in turns, one thread, buffer {d['buffer']}, {d['episodes_per_step']} new episodes per step, the "
        "same batches. Load average "
        + " / ".join(f"{x:.1f}" for x in before)
        + " before the run and "
        + " / ".join(f"{x:.1f}" for x in after)
        + " after it: the machine was shared, so the means carry the other jobs' noise, the ratios less.",
        "",
        "| n_plans | features | landed ms, mean (median, fastest) | this version ms, mean (median, fastest) "
        "| ratio of the means | of the CPU times | peak memory MB, landed / this | target |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in d["timing"]:
        a, b = r["landed"], r["current"]
        out.append(
            f"| {r['n_plans']} | {r['n_features']} | {a['mean_ms']:.1f} ({a['median_ms']:.1f}, {a['min_ms']:.1f}) "
            f"| {b['mean_ms']:.1f} ({b['median_ms']:.1f}, {b['min_ms']:.1f}) | {r['ratio']:.2f}x "
            f"| {r['cpu_ratio']:.2f}x | {a['peak_rss_mb']:.0f} / {b['peak_rss_mb']:.0f} | {r['verdict']} |"
        )
    out += [
        "",
        "Exactness: the largest `max |coef - ref| / max |ref|` over every update of a run, `ref` an exact dense "
        "float64 solve of the same system (target 1e-8), and the final returns of the two versions from the same "
        "seeds (target: within 2 standard errors of the difference):",
        "",
        "| n_plans | updates | this version | landed | landed full refit | fallbacks | final returns, "
        "this minus landed (s.e.) | within 2 s.e. |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for q in d["quality"]:
        a, b, ret = q["landed"], q["current"], q["returns"]
        out.append(
            f"| {q['n_plans']} | {q['updates']} | {b['worst']:.1e} | {a['worst']:.1e} | {a['worst_full_refit']:.1e} "
            f"| {b['fallbacks']} | {ret['difference']:+.1e} ({ret['se_of_difference']:.3f}; {ret['seeds']} seeds x "
            f"{ret['iterations']} iterations) | {'yes' if ret['within_2se'] else 'no'} |"
        )
    return out


def page(m: dict) -> str:
    """The page from the stored measurements (``m``: ``measured.json``; the rest read from the store)."""
    load = m["load"]
    core_rows, drift_value = m["core_rows"], {(r["n_plans"], r["rebuild"]): r["drift"] for r in m["drift"]}
    out = [
        "# Speed",
        "",
        "Written by `python -m benchmarks.speed` from the measurements stored in `results/speed/` (each section "
        f"names the command that made its numbers). `{m['command']}`: torch {m['torch']}, one thread, "
        f"{m['cpus']} cores (load average {load[0]:.1f} / {load[1]:.1f} / {load[2]:.1f} at the end of the run, "
        "this script included). "
        + hypothesis(
            "on a shared machine the absolute times inflate, the before/after ratios much less, since the two "
            "were measured interleaved."
        ),
        "",
        f"## MORE.step, buffer {BUFFER}, 50 new episodes",
        "",
        "Before: the full refit (torch features and Gram matrix, MKL) and SciPy's L-BFGS-B on the dual "
        '(`MORE(fit="full", dual_solver="lbfgsb")`). After: the incremental Gram matrix in anchor coordinates, '
        "single-thread OpenBLAS Cholesky, Newton on the dual (the defaults).",
        "",
        f"Fastest of {m['repeats']} calls each (the call least slowed by anything else on the machine).",
        "",
        "| n_plans | features | before ms | after ms | of which one Cholesky ms | speed-up | target ms | target met |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in core_rows:
        rho, before, after, p, chol = r["n_plans"], r["before_ms"], r["after_ms"], r["features"], r["cholesky_ms"]
        target = TARGETS.get(rho)
        met = "" if target is None else timing_cell(after, target)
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
        f"updates after {m['drift_updates']} (every phase of the Gram matrix's rebuild cycle), by rebuild period:",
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
        _agreement_text(drift_value, {r["n_plans"]: r["features"] for r in core_rows}),
    ]
    if (STORE / "more_step.json").exists():
        out += _more_step_section(json.loads((STORE / "more_step.json").read_text()))
    out += [
        "",
        f"## Trainer: ms per trial-iteration, a configuration's trials batched vs one trial alone "
        f"({m['trainer_iterations']} iterations; table tennis {m['tt_iterations']})",
        "",
        "| configuration | trials | batched | one trial alone | speed-up |",
        "|---|---|---|---|---|",
    ]
    for label, n_trials, batched, alone in m["trainer_rows"]:
        out.append(f"| {label} | {n_trials} | {batched:.0f} | {alone:.0f} | {alone / batched:.2f}x |")
    out += ["", _batching_text(m["trainer_rows"])]
    out += _thesis_section()
    if (STORE / "collectors.json").exists():
        c = json.loads((STORE / "collectors.json").read_text())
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
    timing = sorted((STORE / "table_tennis_timing").glob("*.json"))
    if timing:
        out += _table_tennis_section([json.loads(p.read_text()) for p in timing])
    if (STORE / "table_tennis_physics.json").exists():
        out += _table_tennis_physics_section(json.loads((STORE / "table_tennis_physics.json").read_text()))
    if (STORE / "chunk_actor.json").exists():
        out += _chunk_actor_section(json.loads((STORE / "chunk_actor.json").read_text()))
    if (STORE / "controller_latency.json").exists():
        out += _controller_section(json.loads((STORE / "controller_latency.json").read_text()))
    return "\n".join(out) + "\n"


def measure(args, argv) -> dict:
    """Measure here what ``measured.json`` holds."""
    core_rows = []
    for rho in (1, 4, 9):
        before, after, p = more_step_times(rho, args.repeats)
        row = {"n_plans": rho, "features": p, "before_ms": before, "after_ms": after}
        core_rows.append(row | {"cholesky_ms": cholesky_ms(p, args.repeats)})
    drifts = [
        {"n_plans": rho, "rebuild": r, "drift": drift(rho, args.drift_updates, r, DRIFT_WINDOW)}
        for rho in DRIFT_PLANS
        for r in REFIT_EVERY
    ]
    trainer_rows = trainer_times(args.trainer_iterations, args.tt_iterations)
    return {
        "command": " ".join(["python -m benchmarks.speed", *argv]),
        "torch": torch.__version__,
        "cpus": os.cpu_count(),
        "load": list(os.getloadavg()),
        "repeats": args.repeats,
        "drift_updates": args.drift_updates,
        "trainer_iterations": args.trainer_iterations,
        "tt_iterations": args.tt_iterations,
        "core_rows": core_rows,
        "drift": drifts,
        "trainer_rows": [list(r) for r in trainer_rows],
    }


def main(argv=None) -> None:
    argv = sys.argv[1:] if argv is None else list(argv)
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--measure", action="store_true", help="measure MORE.step and the trainer here and store them")
    p.add_argument(
        "--store-timing", nargs="+", default=None, metavar="RUN",
        help="copy these short table tennis runs' summary.json into the store (and write the page)",
    )  # fmt: skip
    p.add_argument("--repeats", type=int, default=15)
    p.add_argument("--drift-updates", type=int, default=100)
    p.add_argument("--trainer-iterations", type=int, default=20)
    p.add_argument("--tt-iterations", type=int, default=3, help="table tennis iterations of the trainer timing")
    p.add_argument("--out", type=output_file, default=ROOT / "docs" / "results" / "speed.md")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    logging.getLogger("torchrl").setLevel(logging.WARNING)
    STORE.mkdir(parents=True, exist_ok=True)
    if args.measure:
        measured = measure(args, argv)
        (STORE / "measured.json").write_text(json.dumps(measured, indent=1) + "\n")
    if args.store_timing:
        (STORE / "table_tennis_timing").mkdir(exist_ok=True)
        for run in args.store_timing:
            summary = Path(run) / "summary.json"
            if not summary.is_file():
                p.error(f"--store-timing: {summary} is not a file")
            shutil.copyfile(summary, STORE / "table_tennis_timing" / f"{Path(run).name}.json")
    if not (STORE / "measured.json").is_file():
        p.error(f"{STORE / 'measured.json'} is missing: run python -m benchmarks.speed --measure")
    text = page(json.loads((STORE / "measured.json").read_text()))
    args.out.write_text(text)
    print(text)


if __name__ == "__main__":
    main()
