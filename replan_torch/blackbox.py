"""MORE as a plain black-box minimiser with an ask/tell interface (no context, no replanning).

A thin layer over :class:`~replan_torch.MORE`: a :class:`~replan_torch.ReplanningPolicy`
with ``context_dim = 0`` and ``n_plans = 1`` is the search distribution, and each
:meth:`MOREOptimizer.tell` is one MORE update on the negated objective values (MORE
maximises). This is the route the BBOB benchmark (``benchmarks/bbob.py``) takes.
"""

from __future__ import annotations

import math
import numbers

import torch
from tensordict import TensorDict
from torch import Tensor

from replan_torch.checks import as_vector, positive_int, positive_number
from replan_torch.more import MORE
from replan_torch.policy import ReplanningPolicy


class MOREOptimizer:
    """Minimise ``f(x)``, ``x`` in ``R^dim``, with MORE: ``ask`` a population, ``tell`` its values.

    Args:
        x0: initial mean ``[dim]``.
        sigma0: initial standard deviation (``Sigma = sigma0^2 I``).
        popsize: samples per update; ``None``: ``4 + floor(3 ln dim)``, CMA-ES's default.
        buffer_size: most recent samples the model is fitted on; ``None``: 1.5 times the
            number of features of the full quadratic model, ``1.5 (1 + dim (dim + 3) / 2)``.
        seed: seed of the sampling generator.
        **more_options: passed to :class:`MORE` (``epsilon``, ``gamma``, ``h0``,
            ``epsilon_mean``, ``epsilon_cov``, ``entropy_control``, ...).

    Examples:
        >>> opt = MOREOptimizer(torch.ones(3), sigma0=1.0, seed=0, epsilon=0.5, gamma=0.99)
        >>> for _ in range(60):
        ...     x = opt.ask()
        ...     info = opt.tell(x, (x**2).sum(-1))
        >>> bool((opt.mean**2).sum() < 1e-3)
        True
    """

    def __init__(
        self,
        x0: Tensor,
        sigma0: float,
        popsize: int | None = None,
        buffer_size: int | None = None,
        seed: int = 0,
        **more_options,
    ) -> None:
        x0 = as_vector("x0", x0, torch.float64, "dim")
        if not bool(torch.isfinite(x0).all()):
            raise ValueError(f"x0 has non-finite values at {(~torch.isfinite(x0)).nonzero().flatten().tolist()[:10]}")
        positive_number("sigma0", sigma0)
        if isinstance(seed, bool) or not isinstance(seed, numbers.Integral):
            raise TypeError(f"seed must be an integer, got {seed!r}")
        dim = x0.numel()
        self.dim = dim
        self.popsize = positive_int("popsize", 4 + int(3 * math.log(dim)) if popsize is None else popsize)
        n_features = 1 + dim * (dim + 3) // 2
        buffer_size = max(int(math.ceil(1.5 * n_features)), self.popsize) if buffer_size is None else buffer_size
        self.policy = ReplanningPolicy(context_dim=0, param_dim=dim, init_mean=x0, init_std=sigma0)
        self.policy.generator = torch.Generator().manual_seed(seed)
        self.more = MORE(self.policy, buffer_size=buffer_size, **more_options)
        self.n_evaluations = 0
        self._batch: TensorDict | None = None

    @property
    def mean(self) -> Tensor:
        """The search distribution's mean ``[dim]`` (the recommendation)."""
        return self.policy.module.bias[0].clone()

    @property
    def covariance(self) -> Tensor:
        return self.policy.module.covariance[0].clone()

    def ask(self) -> Tensor:
        """``popsize`` samples ``[popsize, dim]`` (float64) of the search distribution."""
        n = self.popsize
        batch = TensorDict(
            context=torch.zeros(n, 1, 0, dtype=torch.float64),
            plan_step=torch.zeros(n, 1, dtype=torch.long),
            batch_size=[n, 1],
        )
        self._batch = self.policy(batch)
        return self._batch["action"][:, 0].clone()

    def tell(self, x: Tensor, values: Tensor) -> TensorDict:
        """Update from the objective ``values [popsize]`` of the last :meth:`ask`'s ``x``.

        ``x`` must be that population unchanged and ``values`` finite (give a failed evaluation a
        penalised value); otherwise ``ValueError``, and nothing is stored: tell again.

        Returns MORE's diagnostics of the update.
        """
        if self._batch is None:
            raise RuntimeError("tell() needs a preceding ask()")
        try:
            x = torch.as_tensor(x, dtype=torch.float64)
            values = torch.as_tensor(values, dtype=torch.float64)
        except (TypeError, ValueError, RuntimeError):
            raise TypeError(
                f"x and values must be tensors [{self.popsize}, {self.dim}] and [{self.popsize}] of numbers, "
                f"got {type(x).__name__} and {type(values).__name__}"
            ) from None
        # values: [popsize], or with extra dims of size 1 ([popsize, 1], [1, popsize])
        if (
            x.shape != (self.popsize, self.dim)
            or values.numel() != self.popsize
            or sum(n != 1 for n in values.shape) > 1
        ):
            raise ValueError(
                f"x and values must have shapes [{self.popsize}, {self.dim}] and [{self.popsize}], "
                f"got {tuple(x.shape)} and {tuple(values.shape)}"
            )
        values = values.reshape(-1)
        bad = ~torch.isfinite(values)
        if bool(bad.any()):
            raise ValueError(
                f"values has non-finite entries for samples {bad.nonzero().flatten().tolist()[:10]}: give a failed "
                "evaluation a finite (penalised) value; nothing was stored, tell() again with the same x"
            )
        # x as ask() returned it (up to float32 rounding): MORE fits its model on the samples it drew
        if not torch.allclose(x, self._batch["action"][:, 0], rtol=1e-6, atol=1e-12):
            raise ValueError(
                "x must be the population of the last ask(), unchanged (ask() again replaces it); nothing was stored"
            )
        batch, self._batch = self._batch, None
        batch["action"] = x.unsqueeze(1)
        batch["next", "reward"] = -values.reshape(-1, 1, 1)
        self.n_evaluations += self.popsize
        return self.more.step(batch)
