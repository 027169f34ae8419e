"""Newton's method on the 2-unknown MORE dual, vectorised over a leading batch (trials).

The dual of :class:`replan_torch.dual.WhitenedDual` in diagonal form (``d_j = eta - 2 lam_j``,
``s = eta + omega``, ``var_j = s / d_j``) is convex with the analytic derivatives

    dg/deta   = epsilon - KL,            dg/domega = H - beta,
    g_ee = 1/2 sum_j [(s - d_j)^2 / (d_j^2 s) + 2 q_j / d_j^3],
    g_eo = 1/2 sum_j (1/s - 1/d_j),       g_oo = n / (2 s),

so a damped Newton iteration with the bounds ``eta >= eta_min``, ``omega >= 0`` as an
active set converges in a handful of steps, for every row of a batch at once: no SciPy
call and no Python loop over trials.
"""

from __future__ import annotations

import math

import numpy as np

_LOG_2PI = math.log(2.0 * math.pi)
ETA_MIN = 1e-10  # the L-BFGS-B solve's bounds
BOUND_MAX = 1e12


def upper_bound(lam: np.ndarray) -> np.ndarray:
    """The multipliers' upper bound per row, ``BOUND_MAX`` times the model's largest curvature
    (at least 1): the dual depends on ``eta`` through ``eta - 2 lam``, so a fixed bound stops
    short of the optimum when the whitened curvature is huge (a collapsed search distribution:
    curvatures of 1e11 were seen), and the update is then refused although it is feasible."""
    return BOUND_MAX * np.maximum(1.0, np.abs(lam).max(-1))


def dual_parts(eta, omega, lam, q, epsilon, beta):
    """Value, gradient ``(g_e, g_o)``, Hessian ``(h_ee, h_eo, h_oo)``, KL and entropy, per row."""
    n = lam.shape[-1]
    d = eta[..., None] - 2.0 * lam
    s = (eta + omega)[..., None]
    log_var = np.log(s) - np.log(d)
    kl = 0.5 * np.sum(s / d + q / d**2 - 1.0 - log_var, -1)
    ent = 0.5 * n * (_LOG_2PI + 1.0) + 0.5 * np.sum(log_var, -1)
    value = (
        eta * epsilon
        - omega * beta
        + 0.5 * np.sum(q / d, -1)
        + 0.5 * s[..., 0] * np.sum(_LOG_2PI + log_var, -1)
        - 0.5 * eta * n * _LOG_2PI
    )
    h_ee = 0.5 * np.sum((s - d) ** 2 / (d**2 * s) + 2.0 * q / d**3, -1)
    h_eo = 0.5 * np.sum(1.0 / s - 1.0 / d, -1)
    h_oo = 0.5 * n / s[..., 0]
    return value, (epsilon - kl, ent - beta), (h_ee, h_eo, h_oo), kl, ent


def newton_dual(lam, q, epsilon, beta, x0, max_iter: int = 100, rtol: float = 1e-6):
    """Minimise the dual of every row: ``lam, q [B, n]``, ``epsilon, beta [B]``, ``x0 [B, 2]``.

    Returns ``eta, omega, kl, entropy`` ``[B]`` and ``converged [B]`` (a relative Newton step
    below ``rtol``, taken whole: the error after it is of the order of its square; or no
    further decrease possible in float64).

    Examples:
        >>> lam, q = -np.array([[1.0, 2.0, 3.0]]), np.array([[1.0, 0.5, 0.2]])
        >>> eta, omega, kl, ent, ok = newton_dual(lam, q, np.array([0.1]), np.array([-5.0]), np.array([[1.0, 0.0]]))
        >>> bool(ok[0]) and bool(abs(kl[0] - 0.1) < 1e-9)
        True
    """
    eta = np.maximum(np.asarray(x0, dtype=np.float64)[:, 0], 1e-6)
    omega = np.maximum(np.asarray(x0, dtype=np.float64)[:, 1], 0.0)
    upper = upper_bound(lam)
    done = np.zeros(eta.shape, dtype=bool)
    for _ in range(max_iter):
        value, (g_e, g_o), (h_ee, h_eo, h_oo), _, _ = dual_parts(eta, omega, lam, q, epsilon, beta)
        det = h_ee * h_oo - h_eo**2
        step_e = -(h_oo * g_e - h_eo * g_o) / det
        step_o = -(h_ee * g_o - h_eo * g_e) / det
        # Active bounds: where the Newton step crosses a bound that the gradient pushes
        # against, go to the bound and take the Newton step in the other variable alone.
        pin_e = (eta + step_e <= ETA_MIN) & (g_e > 0.0)
        pin_o = (omega + step_o <= 0.0) & (g_o > 0.0)
        step_e = np.where(pin_e, ETA_MIN - eta, np.where(pin_o, -g_e / h_ee, step_e))
        step_o = np.where(pin_o, -omega, np.where(pin_e, -g_o / h_oo, step_o))
        slope = g_e * step_e + g_o * step_o
        # Close to the optimum Newton's step is exact to its square: take it whole and stop
        # (a line search there only sees the dual's rounding).
        small = ~done & (np.abs(step_e) <= rtol * eta) & (np.abs(step_o) <= rtol * np.maximum(omega, 1.0))
        eta = np.where(small, np.clip(eta + step_e, ETA_MIN, upper), eta)
        omega = np.where(small, np.clip(omega + step_o, 0.0, upper), omega)
        done |= small
        if done.all():
            break
        t = np.where(done, 0.0, 1.0)
        accepted = done.copy()
        new_e, new_o = eta, omega
        for _ in range(40):  # backtracking (Armijo), per row
            cand_e = np.clip(eta + t * step_e, ETA_MIN, upper)
            cand_o = np.clip(omega + t * step_o, 0.0, upper)
            with np.errstate(invalid="ignore", divide="ignore"):
                cand_v = dual_parts(cand_e, cand_o, lam, q, epsilon, beta)[0]
            ok = ~accepted & np.isfinite(cand_v) & (cand_v <= value + 1e-4 * t * slope) & (cand_v < value)
            new_e, new_o = np.where(ok, cand_e, new_e), np.where(ok, cand_o, new_o)
            accepted |= ok
            if accepted.all():
                break
            t = np.where(accepted, t, 0.5 * t)
        # A row without any decrease sits at the optimum to float64 precision.
        done |= ~accepted
        eta, omega = new_e, new_o
    _, _, _, kl, ent = dual_parts(eta, omega, lam, q, epsilon, beta)
    return eta, omega, kl, ent, done
