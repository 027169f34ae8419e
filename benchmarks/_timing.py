"""Shared timing helper of the benchmarks: median wall time of repeated calls."""

from __future__ import annotations

import argparse
import logging
import statistics
import time

import torch


def setup(doc: str, argv=None) -> argparse.Namespace:
    """Common command line of the benchmarks: ``--threads``; quiets torchrl's logging."""
    p = argparse.ArgumentParser(description=doc.split("\n\n")[0])
    p.add_argument("--threads", type=int, default=1, help="torch threads (the trainer uses 1 per trial)")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    logging.getLogger("torchrl").setLevel(logging.WARNING)
    return args


def median_time(fn, repeats: int = 10, warmup: int = 2) -> float:
    """Median seconds of ``fn()`` over ``repeats`` calls after ``warmup`` calls."""
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)
