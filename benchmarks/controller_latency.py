"""Latency of the real-time controller: a control step and a replan, on one core.

    python -m benchmarks.controller_latency [--episodes 200]

The setting is ball catching's on the WAM: 7 joints at 500 Hz (``dt = 2 ms``), the task's
DMP (8 basis functions per joint, ``tau = 0.6 s``, ``alpha_s = 4``, ``D = 25``), the goal as
the action (the weights fixed), a 3-number context and 4 planning steps at the env's
planning times (control steps 0, 40, 75, 115 of the movement's 300). The process is pinned
to one CPU and torch to one thread. Every call of ``command(t)`` is timed with
``time.perf_counter_ns``; a call that replans is a replan, the others are control steps.

Allocation: torch's profiler (``profile_memory=True``) records every allocation of torch's
CPU allocator, so the table counts those made by the control steps and the replans of one
episode after the first. It does not see NumPy's (the control step runs on NumPy views of
the controller's tensors) nor the Python interpreter's own objects; tests/test_controller.py
checks those with ``tracemalloc``: over a segment's control steps the traced peak rises by
less than one array of 7 numbers would take (the interpreter's transient ints and floats).
A C++ host running the exported programs
(:meth:`ReplanningController.export <replan_torch.ReplanningController.export>`) has none
of the interpreter's.

A second controller adds ball catching's command stage (the WAM's velocity and
acceleration limits, a +-10 degree box), which the real task's setpoints pass through.

Targets: a control step <= 50 us and a replan <= 500 us at p99, no tensor allocated in a
control step. The ball filter at the camera's rate is not part of this benchmark.
"""

from __future__ import annotations

import argparse
import os
import time

import torch
from torch.profiler import ProfilerActivity, profile

from replan_torch import DMP, ReplanningController, SavedPolicy
from replan_torch.robots.wam import WAMParams
from replan_torch.saved_policy import dmp_to_dict

N_JOINTS, N_BASIS, DT, TAU = 7, 8, 0.002, 0.6
PLAN_TIMES = [0, 40, 75, 115, 300]


def make_controller(limits: bool = False) -> ReplanningController:
    """A controller with ball catching's DMP and a random policy near a resting pose; with
    ``limits`` also the task's command stage (the WAM's rate limits, a +-10 degree box)."""
    g = torch.Generator().manual_seed(0)
    dmp = DMP(N_JOINTS, N_BASIS, DT, TAU, alpha_s=4.0, damping=25.0)
    n_plans = len(PLAN_TIMES) - 1
    saved = SavedPolicy(
        gain=0.1 * torch.randn(n_plans, N_JOINTS, 3, generator=g, dtype=torch.float64),
        bias=torch.randn(n_plans, N_JOINTS, generator=g, dtype=torch.float64),
        scale_tril=0.05 * torch.eye(N_JOINTS, dtype=torch.float64).repeat(n_plans, 1, 1),
        n_plans=n_plans,
        stationary=False,
        replan_mode="replace",
        plan_times=PLAN_TIMES,
        dmp=dmp_to_dict(dmp),
        action="goal",
        weights=torch.randn(N_JOINTS, N_BASIS, generator=g, dtype=torch.float64),
        dtype="float64",
        context_dtype="float32",
        command_limits=None
        if not limits
        else {
            "velocity": torch.tensor(WAMParams().velocity_limit, dtype=torch.float64),
            "accel": torch.tensor(WAMParams().accel_limit, dtype=torch.float64),
            "catch_up": 10,
            "dt": DT,
            "brake": False,
            "box": [
                torch.full((N_JOINTS,), -0.17, dtype=torch.float64),
                torch.full((N_JOINTS,), 0.17, dtype=torch.float64),
            ],
        },
    )
    return ReplanningController(saved, sample=True, generator=torch.Generator().manual_seed(1))


def _walk(ctrl: ReplanningController, contexts: torch.Tensor, measure):
    """One movement: the contexts observed at the planning times, and every ``command`` run by
    ``measure(t)``; yields what each measured and whether that command replanned."""
    ctrl.reset(torch.zeros(N_JOINTS))
    k = 0
    for n in range(1, PLAN_TIMES[-1] + 1):
        if k < len(PLAN_TIMES) - 1 and n - 1 == PLAN_TIMES[k]:
            ctrl.observe((n - 1) * DT, contexts[k])
            k += 1
        before = ctrl.n_replans
        value = measure(n * DT)
        yield value, ctrl.n_replans != before


def episode(ctrl: ReplanningController, contexts: torch.Tensor, steps: list, replans: list) -> None:
    """One movement, every ``command`` timed (ns) into ``steps`` or ``replans``."""

    def timed(t: float) -> int:
        t0 = time.perf_counter_ns()
        ctrl.command(t)
        return time.perf_counter_ns() - t0

    for ns, replanned in _walk(ctrl, contexts, timed):
        (replans if replanned else steps).append(ns)


def allocations(ctrl: ReplanningController, contexts: torch.Tensor) -> tuple[int, int]:
    """Allocations of torch's CPU allocator in the control steps and in the replans of one episode."""

    def allocated(t: float) -> int:
        with profile(activities=[ProfilerActivity.CPU], profile_memory=True) as prof:
            ctrl.command(t)
        return sum(1 for e in prof.events() if e.name == "[memory]" and e.cpu_memory_usage > 0)

    counts = [0, 0]
    for made, replanned in _walk(ctrl, contexts, allocated):
        counts[replanned] += made
    return counts[0], counts[1]


def quantiles(ns: list[int]) -> tuple[float, float, float]:
    t = torch.tensor(ns, dtype=torch.float64) / 1e3
    return float(t.quantile(0.5)), float(t.quantile(0.99)), float(t.max())


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--episodes", type=int, default=200, help="movements timed (300 control steps, 4 replans each)")
    args = p.parse_args(argv)
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})
    torch.set_num_threads(1)
    contexts = torch.rand(args.episodes + 1, len(PLAN_TIMES) - 1, 3, generator=torch.Generator().manual_seed(2))
    rows = []
    for limits in (False, True):
        ctrl = make_controller(limits)
        episode(ctrl, contexts[0], [], [])  # warm-up
        steps, replans = [], []
        for i in range(args.episodes):
            episode(ctrl, contexts[i + 1], steps, replans)
        alloc_steps, alloc_replans = allocations(ctrl, contexts[0])
        if not limits:
            rows.append(("control step", steps, 50, alloc_steps))
            rows.append(("replan", replans, 500, alloc_replans))
        else:
            rows.append(("control step, with the WAM's limits and box", steps, 50, alloc_steps))
    setting = f"{N_JOINTS} joints at {1 / DT:.0f} Hz, one core, torch {torch.__version__}"
    print(f"WAM, {setting}, {args.episodes} movements\n")
    print("| call | n | p50 (us) | p99 (us) | max (us) | target p99 (us) | tensors allocated / episode |")
    print("|---|---:|---:|---:|---:|---:|---:|")
    for name, ns, target, alloc in rows:
        p50, p99, worst = quantiles(ns)
        print(f"| {name} | {len(ns)} | {p50:.1f} | {p99:.1f} | {worst:.1f} | {target} | {alloc} |")


if __name__ == "__main__":
    main()
