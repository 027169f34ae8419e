"""One readable line from the diagnostics :meth:`MORE.step <replan_torch.MORE.step>` returns.

``MORE.step`` returns a TensorDict, and printing a TensorDict shows its fields' types and
shapes, not their values. :func:`describe` turns it into the line a training loop prints:

    return -52.31 | kl 0.500 (bound 0.5) | entropy -3.21 (bound -3.10) | eta 1.23 omega 0.31 | model r2 0.95

* ``return``: the mean return of the batch's episodes (it should rise);
* ``kl``: the expected KL divergence of the new policy from the old one, against its bound
  ``epsilon`` (with split bounds, the mean and the covariance part against theirs);
* ``entropy``: the new policy's entropy against this update's bound ``beta`` (with
  ``entropy_control="cas"`` there is no bound: the evolution path sets the entropy);
* ``eta``, ``omega``: the Lagrange multipliers of the KL and the entropy bound (0: that
  bound is not active);
* ``model r2``: how well the quadratic reward model fits the buffer's returns;
* an update that failed says so, with its reason, and the policy was kept.

The bounds on the KL are MORE's settings, not in ``info``: pass the :class:`~replan_torch.MORE`
to see them.
"""

from __future__ import annotations

from collections.abc import Mapping

from tensordict import TensorDictBase


def _num(info: Mapping, key: str) -> float | None:
    value = info.get(key, None)
    return None if value is None else float(value)


def describe(info: TensorDictBase | Mapping, more=None) -> str:
    """One line of an update's diagnostics: return, KL and entropy against their bounds, the
    dual's multipliers and the model's fit.

    Args:
        info: what :meth:`MORE.step <replan_torch.MORE.step>` (or :meth:`~replan_torch.MORE.update`)
            returned, for one MORE (a TensorDict or a dict of scalars).
        more: the :class:`~replan_torch.MORE` that made the update, for its KL bounds and to tell
            an entropy bound from CAS-MORE's step-size control; ``None``: the KL without a bound
            and ``beta`` read as the entropy bound (as it is unless ``entropy_control="cas"``).

    Examples:
        >>> import torch
        >>> from replan_torch import MORE, ReplanningPolicy
        >>> policy = ReplanningPolicy(context_dim=0, param_dim=2, init_mean=torch.ones(2))
        >>> more = MORE(policy, epsilon=0.5, buffer_size=200)
        >>> info = dict(mean_return=-52.314, kl=0.5, entropy=-3.21, beta=-3.1, eta=1.23, omega=0.31,
        ...             r2=0.95, solved=True, message="converged")
        >>> describe(info, more)
        'return -52.31 | kl 0.500 (bound 0.5) | entropy -3.21 (bound -3.10) | eta 1.23 omega 0.31 | model r2 0.95'
        >>> print(describe(dict(info, kl=0.0, solved=False, message="dual not solved; kept the old policy")))
        return -52.31 | kl 0.000 | entropy -3.21 (bound -3.10) | eta 1.23 omega 0.31 | model r2 0.95 | not updated: ...
    """
    parts = []
    mean_return = _num(info, "mean_return")
    if mean_return is not None:
        parts.append(f"return {mean_return:.2f}")

    kl = _num(info, "kl")
    split = more is not None and getattr(more, "split", False)
    if split and "kl_mean" in info:
        parts.append(
            f"kl {kl:.3f} (mean {float(info['kl_mean']):.3f}, bound {more.epsilon_mean:g};"
            f" covariance {float(info['kl_cov']):.3f}, bound {more.epsilon_cov:g})"
        )
    elif kl is not None:
        parts.append(f"kl {kl:.3f}" + ("" if more is None else f" (bound {more.epsilon:g})"))

    entropy, beta = _num(info, "entropy"), _num(info, "beta")
    if entropy is not None:
        if more is not None and getattr(more.entropy_control, "name", more.entropy_control) == "cas":
            parts.append(f"entropy {entropy:.2f} (no bound: set by the step-size path)")
        elif beta is not None:
            parts.append(f"entropy {entropy:.2f} (bound {beta:.2f})")
        else:
            parts.append(f"entropy {entropy:.2f}")

    eta, omega = _num(info, "eta"), _num(info, "omega")
    if eta is not None:
        parts.append(f"eta {eta:.3g}" + ("" if omega is None else f" omega {omega:.3g}"))
    r2 = _num(info, "r2")
    if r2 is not None:
        parts.append(f"model r2 {r2:.2f}")

    solved = info.get("solved", None)
    if solved is not None and not bool(solved):
        parts.append(f"not updated: {info['message'] if 'message' in info else 'no reason given'}")
    return " | ".join(parts)
