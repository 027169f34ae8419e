"""Contextual MORE for replanning policies (thesis §2.1.2, §3; SPEC §3-§4).

One :meth:`MORE.step` takes a collector batch of complete episodes, keeps the last
``buffer_size`` episodes in a TorchRL replay buffer (FIFO), fits the quadratic reward
model in coordinates whitened by the current policy, solves the dual in float64 and
writes ``K', b', Sigma'`` into the policy in place.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from torch import Tensor
from torchrl.data import LazyTensorStorage, ReplayBuffer

from replan_torch.dual import WhitenedDual
from replan_torch.policy import ReplanningPolicy
from replan_torch.reward_model import QuadraticRewardModel


class MORE:
    """Contextual model-based relative entropy stochastic search for replanning policies.

    maximise ``E_mu E_pi R`` subject to ``E_mu KL(pi || pi_old) <= epsilon`` and
    ``H(pi) >= beta``, with ``beta = gamma (H(pi_old) - h0) + h0``. For a non-stationary
    policy KL and entropy are those of the stacked policy (sums over the planning steps);
    for a stationary one those of the shared sub-policy, its contexts pooled over steps.

    Args:
        policy: the :class:`ReplanningPolicy` to update in place.
        model: a :class:`QuadraticRewardModel` with the policy's layout.
        epsilon: KL bound per update.
        gamma: entropy schedule factor (``gamma = 1`` keeps the entropy bound at the
            current entropy; smaller values let the entropy fall faster).
        h0: asymptotic entropy of the schedule.
        buffer_size: number of most recent episodes reused for the model fit.
        max_eigenvalue: the model's quadratic term is projected to eigenvalues at most
            this (negative) value, so the update is a proper Gaussian.

    Examples:
        >>> policy = ReplanningPolicy(context_dim=0, param_dim=2, init_mean=torch.ones(2))
        >>> more = MORE(policy, QuadraticRewardModel(0, 2), epsilon=0.5, buffer_size=200)
        >>> for _ in range(30):
        ...     batch = TensorDict(context=torch.zeros(50, 1, 0),
        ...                        plan_step=torch.zeros(50, 1, dtype=torch.long), batch_size=[50, 1])
        ...     batch = policy(batch)
        ...     batch["next", "reward"] = -(batch["action"] ** 2).sum(-1, keepdim=True)
        ...     info = more.step(batch)
        >>> bool(policy.bias.abs().max() < 0.05)
        True
    """

    @dataclass
    class _AcceptedKeys:
        """Keys of the collector batch that MORE reads; change them with :meth:`set_keys`.

        Attributes:
            context: context ``c_k`` of each planning step.
            plan_step: index ``k`` of the planning step.
            action: the sampled parameters ``theta_k``.
            reward: reward of the planning segment; the episode's return is its sum.
        """

        context: str | tuple = "context"
        plan_step: str | tuple = "plan_step"
        action: str | tuple = "action"
        reward: str | tuple = ("next", "reward")

    def __init__(
        self,
        policy: ReplanningPolicy,
        model: QuadraticRewardModel | None = None,
        epsilon: float = 0.5,
        gamma: float = 0.99,
        h0: float = -75.0,
        buffer_size: int = 1000,
        max_eigenvalue: float = -1e-8,
    ) -> None:
        g = policy.module
        if model is None:
            model = QuadraticRewardModel(g.context_dim, g.param_dim, g.n_plans, g.stationary)
        layout = (model.context_dim, model.param_dim, model.n_plans, model.stationary)
        if layout != (g.context_dim, g.param_dim, g.n_plans, g.stationary):
            raise ValueError(
                "model layout (context_dim, param_dim, n_plans, stationary) = "
                f"{layout} does not match the policy's "
                f"{(g.context_dim, g.param_dim, g.n_plans, g.stationary)}"
            )
        for name, value in (("epsilon", epsilon), ("gamma", gamma), ("h0", h0), ("max_eigenvalue", max_eigenvalue)):
            if not math.isfinite(float(value)):
                raise ValueError(f"{name} must be finite, got {value}")
        if epsilon <= 0:
            raise ValueError(f"epsilon must be positive, got {epsilon}")
        if not 0 < gamma <= 1:
            raise ValueError(f"gamma must lie in (0, 1], got {gamma}")
        if isinstance(buffer_size, bool) or int(buffer_size) != buffer_size or buffer_size < 2:
            raise ValueError(
                f"buffer_size must be an integer >= 2 (the model fit needs two episodes), got {buffer_size}"
            )
        if max_eigenvalue >= 0:
            raise ValueError(f"max_eigenvalue must be negative, got {max_eigenvalue}")
        self.policy, self.model = policy, model
        self.epsilon, self.gamma, self.h0 = float(epsilon), float(gamma), float(h0)
        self.buffer_size = int(buffer_size)
        self.max_eigenvalue = float(max_eigenvalue)
        self.buffer = ReplayBuffer(storage=LazyTensorStorage(self.buffer_size))
        self.tensor_keys = self._AcceptedKeys()
        self._warm = (1.0, 0.0)
        self.n_updates = 0

    def set_keys(self, **kwargs) -> MORE:
        """Rename the batch keys, e.g. ``more.set_keys(reward=("next", "task_reward"))``."""
        for key, value in kwargs.items():
            if key not in self._AcceptedKeys.__dataclass_fields__:
                raise ValueError(
                    f"{key!r} is not a MORE key; choose from {list(self._AcceptedKeys.__dataclass_fields__)}"
                )
            setattr(self.tensor_keys, key, value)
        return self

    # --- input -------------------------------------------------------------------------
    def _get(self, batch: TensorDictBase, name: str) -> Tensor:
        key = getattr(self.tensor_keys, name)
        value = batch.get(key, None)
        if value is None:
            raise KeyError(
                f"the batch has no {name} key {key!r} (its keys: {list(batch.keys(True, True))[:12]}); "
                f"rename it with more.set_keys({name}=...)"
            )
        return value

    def episodes(self, batch: TensorDictBase) -> TensorDict:
        """Check a collector batch ``[n_samples, n_plans]`` and reduce it to episodes."""
        g, keys = self.policy.module, self.tensor_keys
        if batch.batch_dims != 2 or batch.shape[1] != g.n_plans:
            raise ValueError(
                f"batch must have shape [n_samples, n_plans={g.n_plans}] (complete episodes), got {list(batch.shape)}"
            )
        context, action = self._get(batch, "context"), self._get(batch, "action")
        if context.shape[2:] != (g.context_dim,):
            raise ValueError(f"context must have last dim context_dim={g.context_dim}, got {tuple(context.shape)}")
        if action.shape[2:] != (g.param_dim,):
            raise ValueError(f"action must have last dim param_dim={g.param_dim}, got {tuple(action.shape)}")
        for name, value in (("context", context), ("action", action)):
            bad = ~torch.isfinite(value).reshape(batch.shape[0], -1).all(-1)
            if bad.any():  # checked before anything is stored: the FIFO would poison every fit
                raise ValueError(
                    f"non-finite {name} ({getattr(keys, name)!r}) for samples {bad.nonzero().flatten().tolist()[:10]}; "
                    "nothing was stored"
                )
        plan_step = self._get(batch, "plan_step").reshape(batch.shape)
        if not torch.equal(plan_step, torch.arange(g.n_plans).expand(batch.shape)):
            raise ValueError(
                f"plan_step must run 0..{g.n_plans - 1} along dim 1 of the batch (one episode per row); "
                "collect with frames_per_batch = n_envs * n_plans from a fresh reset"
            )
        reward = self._get(batch, "reward")
        if reward.shape not in (batch.shape, batch.shape + (1,)):
            raise ValueError(
                f"reward must have shape {list(batch.shape)} (or with a trailing 1), got {tuple(reward.shape)}"
            )
        returns = reward.reshape(batch.shape).to(torch.float64).sum(1)
        bad = ~torch.isfinite(returns)
        if bad.any():
            raise ValueError(
                f"non-finite returns for samples {bad.nonzero().flatten().tolist()[:10]}: "
                "an unstable or failed episode must be penalised by the env, not returned as NaN/inf"
            )
        return TensorDict(
            context=context.to(torch.float64),
            action=action.to(torch.float64),
            returns=returns,
            batch_size=batch.shape[:1],
        )

    # --- the update --------------------------------------------------------------------
    def step(self, batch: TensorDictBase) -> TensorDict:
        """Store a batch of complete episodes, update the policy, return diagnostics.

        The diagnostics: ``eta``, ``omega``, ``kl`` (expected KL of the update),
        ``entropy`` (after the update), ``beta`` (the entropy bound), ``r2`` (model fit),
        ``mean_return`` (of this batch), ``n_buffer`` and ``solved`` (False: the policy
        was kept, see ``message``).
        """
        episodes = self.episodes(batch)
        self.buffer.extend(episodes)
        data = self.buffer[:]
        info = self.update(data["context"], data["action"], data["returns"])
        info["mean_return"] = episodes["returns"].mean()
        info["n_buffer"] = torch.tensor(len(self.buffer))
        return info

    @torch.no_grad()
    def update(self, context: Tensor, theta: Tensor, returns: Tensor) -> TensorDict:
        """One MORE update from episodes ``context [N, rho, dc]``, ``theta [N, rho, dt]``, ``returns [N]``."""
        g = self.policy.module
        idx = g.block_index(torch.arange(g.n_plans))
        gain, bias, tril = g.gain.clone(), g.bias.clone(), g.scale_tril.clone()

        # Whiten the parameters by the current policy and standardise contexts and returns:
        # the fit is then well conditioned however small Sigma has become.
        mean = torch.einsum("kij,nkj->nki", gain[idx], context) + bias[idx]
        u = torch.linalg.solve_triangular(tril[idx], (theta - mean).unsqueeze(-1), upper=False).squeeze(-1)
        pool = (0, 1) if g.stationary else (0,)
        c_mean = context.mean(pool).reshape(g.n_blocks, g.context_dim)
        c_std = torch.ones_like(c_mean)
        if context.shape[0] > 1 and g.context_dim > 0:
            c_std = context.std(pool).reshape(g.n_blocks, g.context_dim)
        c_std = torch.where(c_std > 1e-12, c_std, torch.ones_like(c_std))
        z = (context - c_mean[idx]) / c_std[idx]
        r_std = returns.std() if returns.numel() > 1 else returns.new_tensor(1.0)
        y = (returns - returns.mean()) / (r_std if r_std > 0 else 1.0)

        r2 = self.model.fit(u, z, y, max_eigenvalue=self.max_eigenvalue)
        M = self.model.matrices()

        z_mean = z.mean(pool).reshape(g.n_blocks, g.context_dim)
        zz = z.unsqueeze(-1) * z.unsqueeze(-2)
        z_second = zz.mean(pool).reshape(g.n_blocks, g.context_dim, g.context_dim)
        log_det_l = torch.diagonal(tril, dim1=-2, dim2=-1).log().sum()
        h_old = float(g.entropy())
        beta = self.gamma * (h_old - self.h0) + self.h0
        dual = WhitenedDual(M.Rtt, M.Rtc, M.rt, z_mean, z_second, self.epsilon, beta - float(log_det_l))

        sol = dual.solve(self._warm)
        for start in ((1.0, 0.0), (1.0, 1.0), (100.0, 0.0), (1e-2, 0.0)):
            if sol.success:
                break
            sol = dual.solve(start)
        message = sol.message
        solved = sol.success
        if solved:
            gain_u, bias_u, tril_u = dual.policy(sol.eta, sol.omega)
            new_gain = gain + tril @ gain_u / c_std.unsqueeze(-2)
            new_bias = bias + (
                tril @ (bias_u - (gain_u @ (c_mean / c_std).unsqueeze(-1)).squeeze(-1)).unsqueeze(-1)
            ).squeeze(-1)
            # L' = L chol(Sigma_u) is already a valid lower-triangular factor of Sigma':
            # re-factoring L Sigma_u L' fails once Sigma is small.
            new_tril = tril @ tril_u
            diag = torch.diagonal(new_tril, dim1=-2, dim2=-1)
            finite = all(bool(torch.isfinite(t).all()) for t in (new_gain, new_bias, new_tril))
            if finite and bool((diag > 0).all()):
                g.gain.copy_(new_gain)
                g.bias.copy_(new_bias)
                g.scale_tril.copy_(new_tril)
                self._warm = (sol.eta, sol.omega)
                self.n_updates += 1
            else:
                solved, message = False, "new policy not finite or not positive definite; kept the old one"
        else:
            message = f"dual not solved ({message}); kept the old policy"
        return TensorDict(
            eta=torch.tensor(sol.eta, dtype=torch.float64),
            omega=torch.tensor(sol.omega, dtype=torch.float64),
            kl=torch.tensor(sol.kl if solved else 0.0, dtype=torch.float64),
            entropy=g.entropy().detach().clone(),
            beta=torch.tensor(beta, dtype=torch.float64),
            r2=r2.detach().clone(),
            solved=torch.tensor(solved),
            message=message,
        )

    # --- checkpointing ---------------------------------------------------------------------
    def state_dict(self) -> dict:
        """Everything needed to resume: the buffer, the warm start and the model."""
        return {
            "buffer": self.buffer.state_dict(),
            "warm": self._warm,
            "n_updates": self.n_updates,
            "model": self.model.state_dict(),
            "hyper": (self.epsilon, self.gamma, self.h0, self.buffer_size),
        }

    def load_state_dict(self, state: dict) -> None:
        if tuple(state["hyper"])[3] != self.buffer_size:
            raise ValueError(f"checkpoint has buffer_size {state['hyper'][3]}, this MORE has {self.buffer_size}")
        self.buffer.load_state_dict(state["buffer"])
        self._warm = tuple(state["warm"])
        self.n_updates = int(state["n_updates"])
        self.model.load_state_dict(state["model"])
