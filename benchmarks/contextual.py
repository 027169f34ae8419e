"""Contextual MORE with and without the 2024 options: a contextual quadratic and a contextual Rastrigin.

    python -m benchmarks.contextual --out docs/results      # writes contextual.md and contextual.png

The optimum moves with the context, ``theta*(c) = A c + a0``; the policy must learn
``K = A`` and ``b = a0``. Rewards (maximised): ``-(theta - theta*)' Q (theta - theta*)``
with ``Q`` of condition 100 in a random rotation (quadratic), and
``-(10 d + sum_i y_i^2 - 10 cos(2 pi y_i))``, ``y = theta - theta*(c)`` (Rastrigin). The
measure is the regret of the mean policy, ``E_c[R(theta*(c), c) - R(K c + b, c)]``, on 500
fixed evaluation contexts.
"""

from __future__ import annotations

import argparse
import logging
import math
import sys
import time
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict
from torch import Tensor

from benchmarks._more_sets import ALL_OPTIONS, ALL_OPTIONS_CAS, CAS, PATH, THESIS
from replan_torch import MORE, ReplanningPolicy

ROOT = Path(__file__).resolve().parents[1]
F64 = torch.float64
SETS = {
    "thesis": THESIS,
    "split": dict(epsilon_mean=0.5, epsilon_cov=0.1, gamma=0.99, h0=-300.0),
    "path": PATH,
    "all options": ALL_OPTIONS,
    "cas": CAS,
    "all options, cas": ALL_OPTIONS_CAS,
}
TARGETS = {"quadratic": 1e-6, "rastrigin": 0.1}  # Rastrigin: below 0.1, the global basin


class Task:
    def __init__(self, name: str, dt: int, dc: int, seed: int) -> None:
        g = torch.Generator().manual_seed(seed)
        self.name, self.dt, self.dc = name, dt, dc
        self.A = torch.randn(dt, dc, generator=g, dtype=F64)
        self.a0 = 2.0 * torch.randn(dt, generator=g, dtype=F64)
        rot = torch.linalg.qr(torch.randn(dt, dt, generator=g, dtype=F64))[0]
        self.Q = rot @ torch.diag(torch.logspace(0, 2, dt, dtype=F64)) @ rot.T
        self.eval_context = torch.randn(500, dc, generator=g, dtype=F64)

    def regret(self, theta: Tensor, c: Tensor) -> Tensor:
        y = theta - c @ self.A.T - self.a0
        if self.name == "quadratic":
            return torch.einsum("ni,ij,nj->n", y, self.Q, y)
        return 10.0 * self.dt + (y**2 - 10.0 * torch.cos(2 * math.pi * y)).sum(-1)


def run(task: Task, options: dict, n_iter: int, n_samples: int, buffer_size: int, seed: int) -> list[float]:
    policy = ReplanningPolicy(task.dc, task.dt, init_mean=torch.zeros(task.dt), init_std=2.0)
    policy.generator = torch.Generator().manual_seed(seed)
    more = MORE(policy, buffer_size=buffer_size, **options)
    g = torch.Generator().manual_seed(seed + 1)
    curve = []
    for _ in range(n_iter):
        c = torch.randn(n_samples, 1, task.dc, generator=g, dtype=F64)
        batch = policy(TensorDict(context=c, plan_step=torch.zeros(n_samples, 1, dtype=torch.long),
                                  batch_size=[n_samples, 1]))  # fmt: skip
        batch["next", "reward"] = -task.regret(batch["action"][:, 0], c[:, 0]).reshape(-1, 1, 1)
        more.step(batch)
        mean = task.eval_context @ policy.gain[0].T + policy.bias[0]
        curve.append(float(task.regret(mean, task.eval_context).mean()))
    return curve


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seeds", type=int, default=5)
    p.add_argument("--iterations", type=int, default=200)
    p.add_argument("--param-dim", type=int, default=5)
    p.add_argument("--context-dim", type=int, default=2)
    p.add_argument("--n-samples", type=int, default=30)
    p.add_argument("--buffer-size", type=int, default=150)
    p.add_argument("--out", type=Path, default=ROOT / "docs" / "results")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    logging.getLogger("torchrl").setLevel(logging.WARNING)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    curves, cpu = {}, {}
    for name in TARGETS:
        for label, options in SETS.items():
            t0 = time.process_time()
            curves[name, label] = np.array(
                [
                    run(
                        Task(name, args.param_dim, args.context_dim, seed),
                        options,
                        args.iterations,
                        args.n_samples,
                        args.buffer_size,
                        seed,
                    )  # fmt: skip
                    for seed in range(args.seeds)
                ]
            )
            cpu[name, label] = time.process_time() - t0
            print(name, label, np.median(curves[name, label][:, -1]), flush=True)

    fig, axes = plt.subplots(1, len(TARGETS), figsize=(11, 4))
    for ax, name in zip(axes, TARGETS, strict=True):
        for label in SETS:
            ax.plot(np.arange(1, args.iterations + 1), np.median(curves[name, label], 0), label=label)
        ax.axhline(TARGETS[name], color="k", lw=0.5, ls="--")
        ax.set(yscale="log", xlabel="iteration", ylabel="regret of the mean policy (median over seeds)", title=name)
        ax.grid(alpha=0.3)
    axes[0].legend()
    fig.tight_layout()
    args.out.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out / "contextual.png", dpi=110)
    plt.close(fig)

    command = "python -m benchmarks.contextual " + " ".join(argv if argv is not None else sys.argv[1:])
    lines = [
        "# Contextual MORE: thesis vs the 2024 options",
        "",
        "Generated by `benchmarks/contextual.py` from the run",
        "",
        f"    {command.strip()}",
        "",
        f"A context `c ~ N(0, I_{args.context_dim})` moves the optimum `theta*(c) = A c + a0` of a "
        f"{args.param_dim}-dimensional objective (A, a0 random per seed, a0 ~ N(0, 4 I)); the policy "
        f"`N(K c + b, Sigma)` starts at `K = 0, b = 0, Sigma = 4 I`. {args.n_samples} new episodes per "
        f"iteration, the last {args.buffer_size} kept, {args.iterations} iterations, {args.seeds} seeds. "
        "Quadratic: `R = -(theta - theta*)' Q (theta - theta*)`, Q of condition 100 in a random rotation. "
        "Rastrigin: `R = -(10 d + sum y_i^2 - 10 cos(2 pi y_i))`, `y = theta - theta*(c)`. Measured: the "
        "regret of the mean policy `K c + b` on 500 fixed contexts.",
        "",
        *[f"- {label}: `{options}`" for label, options in SETS.items()],
        "",
        "![regret curves](contextual.png)",
        "",
        "| task | option set | final regret (median, [min, max] over seeds) | iterations to the target "
        "(median; seeds that reached it) | CPU s |",
        "|---|---|---|---|---|",
    ]
    for name, target in TARGETS.items():
        for label in SETS:
            c = curves[name, label]
            final = c[:, -1]
            hits = [int(np.argmax(row <= target)) + 1 for row in c if (row <= target).any()]
            med = f"{np.median(hits + [math.inf] * (len(c) - len(hits))):.0f}" if hits else "∞"
            med = "∞" if med == "inf" else med
            lines.append(
                f"| {name} (target {target:g}) | {label} | {np.median(final):.2e} [{final.min():.1e}, "
                f"{final.max():.1e}] | {med} ({len(hits)}/{len(c)}) | {cpu[name, label]:.0f} |"
            )
    (args.out / "contextual.md").write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
