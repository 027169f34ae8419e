"""Speed of the core library: DMP rollout, policy sampling, model fit and MORE.step.

    python -m benchmarks.core [--threads 1]

Prints a markdown table (median wall time of repeated calls) to compare run to run.
Targets on a 2-core machine: DMP rollout of 1000 x 200 steps x 3 DoF in 50 ms; a
MORE.step in 30 ms at n_plans = 4 and 200 ms at n_plans = 9.
"""

from __future__ import annotations

import torch
from tensordict import TensorDict

from benchmarks._timing import median_time, setup
from replan_torch import DMP, MORE, QuadraticRewardModel, ReplanningPolicy


def batch_for(policy: ReplanningPolicy, n: int) -> TensorDict:
    rho, dc = policy.n_plans, policy.context_dim
    td = TensorDict(context=torch.rand(n, rho, dc), plan_step=torch.arange(rho).expand(n, rho), batch_size=[n, rho])
    td = policy(td)
    td["next", "reward"] = -(td["action"] - 0.3 * td["context"].sum(-1, keepdim=True)).pow(2).sum(-1, keepdim=True)
    return td


def main(argv=None) -> None:
    args = setup(__doc__, argv)
    rows = []
    dmp = DMP(n_dofs=3, n_basis=3, dt=0.01, tau=2.0)
    x0, goal, w = torch.zeros(1000, 3), torch.ones(1000, 3), torch.randn(1000, 3, 3)
    rows.append(("DMP rollout 1000 x 200 steps x 3 DoF", "", median_time(lambda: dmp.rollout(x0, goal, w, 200)), 50))
    for rho in (1, 4, 9):
        policy = ReplanningPolicy(3, 12, rho, init_mean=torch.zeros(12), init_std=0.3)
        td = TensorDict(
            context=torch.rand(50, rho, 3), plan_step=torch.arange(rho).expand(50, rho), batch_size=[50, rho]
        )
        rows.append(("policy sampling 50 episodes", rho, median_time(lambda p=policy, t=td: p(t.clone())), None))
        more = MORE(policy, QuadraticRewardModel(3, 12, rho), epsilon=0.5, gamma=0.999, buffer_size=1000)
        for _ in range(20):  # fill the buffer with 1000 episodes
            more.step(batch_for(policy, 50))
        data = more.buffer[:]
        model = more.model
        u, z = data["action"], data["context"]
        y = data["returns"]
        rows.append(
            (
                f"model fit, 1000 episodes, {model.n_features} features",
                rho,
                median_time(lambda m=model, u=u, z=z, y=y: m.fit(u, z, y)),
                None,
            )
        )
        batch = batch_for(policy, 50)

        def step(m=more, b=batch):
            m.step(b)

        target = {1: None, 4: 30, 9: 200}[rho]
        rows.append(("MORE.step, buffer 1000", rho, median_time(step), target))
    print(f"torch {torch.__version__}, {args.threads} thread(s)\n")
    print("| benchmark | n_plans | median ms | target ms |")
    print("|---|---|---|---|")
    for name, rho, sec, target in rows:
        print(f"| {name} | {rho} | {sec * 1e3:.1f} | {target or ''} |")


if __name__ == "__main__":
    main()
