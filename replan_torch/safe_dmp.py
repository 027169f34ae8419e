"""A DMP that stays in a band, however it is replanned (thesis §6).

Thesis §6 proposes "a forcing term in the differential equation of the DMP that attracts
the output values towards a range that is deemed safe", either a constant range or "a band
around the trajectory of the same DMP without any adaptation", so that the DMP "can be
smoothly replanned while guaranteeing that the resulting trajectory remains close to the
initial trajectory". :class:`SafeDMP` does both parts:

* an inner DMP ``z`` (the ordinary one, replanned as today) whose transformation system
  gains the attracting term ``- kappa C (e - clip(e, -delta, delta))``, ``e = z - c``: outside
  the band it pulls ``z`` back towards it;
* optionally (``goal_reach = r``) the goal the inner DMP sees bounded to the band widened by
  ``r`` half-widths, ``g~ = clip(g, c - (1 + r) delta, c + (1 + r) delta)`` (for a band around
  the first plan at every step, with ``c`` the centre at the step's start), so that the inner
  transformation system is ``tau dv/dt = C (g~ - z) - D v - C (g~ - x0) s + C f(s)`` plus the
  attraction. Without it a goal ``G`` half-widths from the centre winds ``z`` up to rest at
  ``(G + kappa) / (1 + kappa)`` half-widths (``kappa`` alone only halves the wind-up at ``kappa
  = 1``), pinning the output at the saturation's edge, and a replan to the other side sends ``z``
  back across the band at a speed proportional to ``G``; with it ``z`` rests at ``1 + r / (1 +
  kappa)`` half-widths at most, and its speed is that of a DMP whose input stays within
  ``A = (1 + r) delta`` of a fixed centre: for the critically damped spring (``omega = sqrt(C) /
  tau``) ``|dz/dt| <= (2 omega / exp(1)) A``, the L1 norm of its velocity impulse response
  times ``A`` (without the attraction and the forcing term, which measured below it), and the
  output moves no faster. In the ball catching task's DMP (2 ms steps, goals 6 half-widths out,
  replanned every 2 to 25 steps) the largest step of the output is 8.5 % of the band without the
  bound and 2.5 % with ``r = 1`` (its bound 3.1 %). The goal enters the acceleration only, so
  bounding it keeps every guarantee below;
* the output ``x = c + sigma(z - c)`` through a smooth saturation ``sigma`` of the band's
  half-width ``delta`` and soft margin ``m``: the identity on ``|e| <= delta - m`` and
  ``sign(e) (delta - m + m tanh((|e| - delta + m) / m))`` beyond; ``sigma`` is twice
  continuously differentiable, ``0 < sigma' <= 1`` and ``|sigma| < delta``.

The band's centre ``c(t)`` is either constant (``low``/``high``: the centre of the range)
or the trajectory of the same DMP with the parameters of the first plan and no replanning.

**Guarantee** (by construction, for any goals and weights at any replans):
``|x_t - c_t| <= delta`` at every step (strictly less in exact arithmetic; in floating point
the saturation can round onto the edge); ``|dx/dt - dc/dt| <= |dz/dt - dc/dt|`` (the band never
speeds the output up); position and velocity are continuous at every replan (``z``'s are,
``c``'s are, and ``x`` is a smooth function of both), the acceleration jumps only as the
plain DMP's does (the bounded goal ``g~`` moves with ``c`` continuously between replans).
Where ``z`` stays within ``delta - m`` of the centre and the goal within ``(1 + r) delta``
of it the output *is* the plain DMP's, bit for bit, so an infinitely wide band (whatever
``r``) gives today's :class:`~replan_torch.DMP`.
"""

from __future__ import annotations

import math
import operator
from typing import NamedTuple

import torch
from torch import Tensor

from replan_torch.checks import as_number
from replan_torch.dmp import DMP, DMPState, DMPTrajectory


def _as_float64(name: str, value, expected: str) -> Tensor:
    try:
        return torch.as_tensor(value, dtype=torch.float64)
    except (TypeError, ValueError, RuntimeError):
        raise TypeError(f"{name} must be {expected}, got {value!r}") from None


def _check_steps(n_steps) -> None:
    """``ValueError`` unless ``n_steps`` is a whole number >= 1 (an int, a NumPy or a 0-dim tensor integer)."""
    try:
        ok = not isinstance(n_steps, bool) and operator.index(n_steps) >= 1
    except TypeError:
        ok = False
    if not ok:
        raise ValueError(f"n_steps must be a positive integer, got {n_steps!r}")


class SafeDMPState(NamedTuple):
    """Integration state of a batch of safe DMPs; every field has leading dims ``[*B]``.

    ``x, v, s, x0`` are the *output*'s, as in :class:`~replan_torch.dmp.DMPState`; ``z``/``zv``
    the inner DMP's position and scaled velocity, ``c``/``cv`` the band centre's, and
    ``ref_goal``/``ref_weights`` the first plan's parameters (NaN until it is made)."""

    x: Tensor
    v: Tensor
    s: Tensor
    x0: Tensor
    z: Tensor
    zv: Tensor
    c: Tensor
    cv: Tensor
    ref_goal: Tensor
    ref_weights: Tensor


class SafeDMP(DMP):
    """:class:`~replan_torch.DMP` whose output stays within ``delta`` of a band centre.

    Args:
        n_dofs, n_basis, dt, tau, alpha_s, damping, basis_times: as :class:`~replan_torch.DMP`.
        half_width: ``delta`` of a band around the trajectory of the first plan without any
            replanning (scalar or ``[n_dofs]``; ``inf`` for no band).
        low, high: a constant range ``[n_dofs]`` instead (centre ``(low + high) / 2``, ``delta``
            its half-width); the start must lie strictly inside it.
        margin: the soft margin ``m`` as a share of ``delta`` (``0 < margin <= 1``): the output
            equals the plain DMP's within ``delta (1 - margin)`` of the centre.
        attraction: ``kappa``, the attracting term's stiffness as a multiple of the DMP's spring
            ``C`` (``0``: none; the output still stays inside, but ``z`` may wind up).
        goal_reach: ``r >= 0``: the goal the inner DMP sees is bounded to the band widened by
            ``r`` half-widths on either side (``inf``, the default: the goal as given), so that
            far-out goals do not wind ``z`` up and the output moves continuously (module docstring).
        cut: instead of the saturation, *cut* the output at the band (``x = clip(z, c - delta,
            c + delta)``, moving with the band's edge where cut): the thesis's joint box,
            transplanted onto the band for comparison. Its velocity jumps where the cut
            begins and ends; the accelerations reported there are the jumps over one step.

    Examples:
        >>> dmp = SafeDMP(n_dofs=1, n_basis=3, dt=0.01, tau=1.0, low=torch.tensor([-0.5]),
        ...               high=torch.tensor([0.5]))
        >>> traj = dmp.rollout(torch.zeros(4, 1), goal=torch.full((4, 1), 3.0),
        ...                    weights=torch.zeros(4, 1, 3), n_steps=200)
        >>> bool(traj.x.abs().max() <= 0.5), bool(traj.x[:, -1].min() > 0.45)
        (True, True)
    """

    def __init__(
        self,
        n_dofs: int,
        n_basis: int,
        dt: float,
        tau: float = 1.0,
        alpha_s: float = 4.0,
        damping: float = 20.0,
        basis_times: Tensor | None = None,
        *,
        half_width: float | Tensor | None = None,
        low: Tensor | None = None,
        high: Tensor | None = None,
        margin: float = 0.25,
        attraction: float = 1.0,
        cut: bool = False,
        goal_reach: float = math.inf,
    ) -> None:
        super().__init__(n_dofs, n_basis, dt, tau, alpha_s, damping, basis_times)
        if (half_width is None) == (low is None or high is None):
            raise ValueError("give either half_width (a band around the first plan) or both low and high")
        if not 0.0 < as_number(margin) <= 1.0:
            raise ValueError(f"margin must be in (0, 1], got {margin!r}")
        if not (math.isfinite(as_number(attraction)) and as_number(attraction) >= 0.0):
            raise ValueError(f"attraction must be a finite number >= 0, got {attraction!r}")
        if not as_number(goal_reach) >= 0.0:
            raise ValueError(f"goal_reach must be a number >= 0 (inf: the goal as given), got {goal_reach!r}")
        self.tracks_plan = half_width is not None
        if self.tracks_plan:
            hw = _as_float64("half_width", half_width, f"a number or a tensor [n_dofs={n_dofs}]")
            if hw.shape not in ((), (1,), (n_dofs,)):
                raise ValueError(f"half_width must be a number or have shape ({n_dofs},), got {tuple(hw.shape)}")
            delta = hw.expand(n_dofs).clone()
            if not bool((delta > 0).all()):
                raise ValueError(f"half_width: the band's half-width must be > 0 (inf: no band), got {delta.tolist()}")
            self.centre = None
        else:
            low, high = (_as_float64(n, b, f"a tensor [n_dofs={n_dofs}]") for n, b in (("low", low), ("high", high)))
            if low.shape != (n_dofs,) or high.shape != (n_dofs,):
                raise ValueError(
                    f"low and high must have shape ({n_dofs},), got {tuple(low.shape)}, {tuple(high.shape)}"
                )
            if not bool((torch.isfinite(low) & torch.isfinite(high)).all()):
                raise ValueError(f"low and high must be finite, got {low.tolist()}, {high.tolist()}")
            delta, self.centre = (high - low) / 2, (high + low) / 2
            if not bool((delta > 0).all()):
                raise ValueError(
                    f"low must be < high in every entry (the band's half-width must be > 0), "
                    f"got {low.tolist()}, {high.tolist()}"
                )
        self.delta, self.margin, self.attraction, self.cut = delta, float(margin), float(attraction), bool(cut)
        self.goal_reach = float(goal_reach)

    # --- the saturation -------------------------------------------------------------
    def _sigma(self, e: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """``sigma(e) - e``, ``sigma'(e)`` and ``sigma''(e)`` (the differences keep the
        identity region exact: ``z + (sigma(e) - e)`` is ``z`` itself there)."""
        delta = self.delta.to(e)
        m = delta * self.margin
        inner = delta - m
        over = (e.abs() - inner).clamp_min(0.0)
        u = over / m
        th = torch.tanh(u)
        sech2 = 1.0 - th * th
        sign = torch.sign(e)
        outside = over > 0
        gap = torch.where(outside, sign * (m * th - over), torch.zeros_like(e))  # sigma(e) - e
        d1 = torch.where(outside, sech2, torch.ones_like(e))
        d2 = torch.where(outside, -2.0 * sign * sech2 * th / m, torch.zeros_like(e))
        return gap, d1, d2

    def _sigma_inverse(self, y: Tensor) -> Tensor:
        delta = self.delta.to(y)
        m = delta * self.margin
        inner = delta - m
        over = (y.abs() - inner).clamp_min(0.0)
        return torch.where(over > 0, torch.sign(y) * (inner + m * torch.atanh(over / m)), y)

    # --- integration ----------------------------------------------------------------
    def reset(self, x0: Tensor, v0: Tensor | None = None) -> SafeDMPState:  # type: ignore[override]
        """Start at ``x0 [*B, n_dofs]`` (at rest, or with the output's scaled velocity ``v0``)."""
        plain = super().reset(x0, v0)
        for name, value in (("x0", plain.x), ("v0", plain.v)):
            if not bool(torch.isfinite(value).all()):
                raise ValueError(f"{name} has non-finite values")
        nan = torch.full_like(x0, float("nan"))
        weights = torch.full((*x0.shape, self.n_basis), float("nan"), dtype=x0.dtype, device=x0.device)
        if self.tracks_plan:
            c, z = x0.clone(), x0.clone()
        else:
            c = self.centre.to(x0).expand_as(x0).clone()
            y = x0 - c
            if not bool((y.abs() < self.delta.to(x0)).all()):
                raise ValueError("x0 must lie strictly inside the range (low, high)")
            z = c + self._sigma_inverse(y)
        _, d1, _ = self._sigma(z - c)
        zv = plain.v / d1  # the inner velocity that gives the output v0
        cv = plain.v.clone() if self.tracks_plan else torch.zeros_like(c)  # the first plan starts as the output
        return SafeDMPState(plain.x, plain.v, plain.s, plain.x0, z, zv, c, cv, nan, weights)

    def segment(self, state: SafeDMPState, goal: Tensor, weights: Tensor, n_steps: int) -> DMPTrajectory:  # type: ignore[override]
        """Integrate ``n_steps`` with fixed goal and weights; the first call (per batch entry)
        fixes the plan whose unreplanned trajectory is the band's centre. A non-finite goal or
        weights is refused (``ValueError``), an integration that diverges (``dt`` too large for
        the spring and the attraction) is reported (``FloatingPointError``)."""
        if not isinstance(state, SafeDMPState):
            raise TypeError(f"state must be a SafeDMPState (from SafeDMP.reset), got {type(state).__name__}")
        _check_steps(n_steps)
        self.check_plan(goal, weights)
        try:
            goal, weights = goal.expand_as(state.x), weights.expand_as(state.ref_weights)
        except RuntimeError:
            raise ValueError(
                f"goal {tuple(goal.shape)} and weights {tuple(weights.shape)} must broadcast to the state's batch "
                f"{tuple(state.x.shape[:-1])}"
            ) from None
        for name, value in (("goal", goal), ("weights", weights)):
            if not bool(torch.isfinite(value).all()):
                raise ValueError(f"{name} has non-finite values")
        fresh = torch.isnan(state.ref_goal)
        ref_goal = torch.where(fresh, goal, state.ref_goal)
        ref_weights = torch.where(fresh.unsqueeze(-1), weights, state.ref_weights)
        # The band's centre: the first plan's trajectory (its own DMP), or the fixed range's.
        if self.tracks_plan:
            ref = super().segment(DMPState(state.c, state.cv, state.s, state.x0), ref_goal, ref_weights, n_steps)
            c, cd, cdd = ref.x, ref.xd, ref.xdd
            c_end, cv_end = ref.final.x, ref.final.v
        else:
            c = state.c.unsqueeze(-2).expand(*state.c.shape[:-1], n_steps, self.n_dofs)
            cd = cdd = torch.zeros_like(c)
            c_end, cv_end = state.c, state.cv
        # The inner DMP with the attracting term (thesis §6) as its coupling term.
        delta = self.delta.to(state.z)
        pull = self.attraction * self.spring
        c_before = torch.cat([state.c.unsqueeze(-2), c[..., :-1, :]], -2)  # the centre at each step's start

        def attract(t: int, z: Tensor) -> Tensor:
            e = z - c_before[..., t, :]
            return -(pull * (e - e.clamp(-delta, delta)))

        coupling = attract if pull else None
        seen = goal  # the goal the inner DMP sees: within the reach of the band (goal_reach)
        reach = delta * (1.0 + self.goal_reach)  # the seen goal's largest distance from the centre
        if bool(torch.isfinite(reach).any()):
            if self.tracks_plan:  # around the moving centre: g~ - g enters as C (g~ - g)(1 - s)
                g = goal.unsqueeze(-2)
                bounded = torch.minimum(torch.maximum(g, c_before - reach), c_before + reach)
                s = self.phases(state.s, n_steps).unsqueeze(-1)
                shift = self.spring * (bounded - g) * (1.0 - s)

                def shifted(t: int, z: Tensor) -> Tensor:
                    return shift[..., t, :] + attract(t, z) if pull else shift[..., t, :]

                coupling = shifted
            else:
                seen = torch.minimum(torch.maximum(goal, state.c - reach), state.c + reach)
        inner = super().segment(DMPState(state.z, state.zv, state.s, state.x0), seen, weights, n_steps, coupling)
        zx, zd, zdd = inner.x, inner.xd, inner.xdd
        z, zv = inner.final.x, inner.final.v
        e = zx - c
        if self.cut:  # clip, and follow the band's edge where clipped
            outside = e.abs() > delta
            x = torch.where(outside, c + delta * torch.sign(e), zx)
            xd = torch.where(outside, cd, zd)
            previous = torch.cat([(state.v / self.tau).unsqueeze(-2), xd[..., :-1, :]], -2)
            before = ((state.z - state.c).abs() > delta).unsqueeze(-2)  # cut at the end of the last segment
            was_out = torch.cat([before, outside[..., :-1, :]], -2)
            edge = outside | was_out
            xdd = torch.where(edge, (xd - previous) / self.dt, zdd)
        else:  # the output through the saturation, with its exact first and second derivatives
            gap, d1, d2 = self._sigma(e)
            x = zx + gap
            xd = zd + (d1 - 1.0) * (zd - cd)
            xdd = zdd + (d1 - 1.0) * (zdd - cdd) + d2 * (zd - cd) ** 2
        if not all(bool(torch.isfinite(t).all()) for t in (x, xd, xdd, z, zv)):
            raise FloatingPointError(
                f"SafeDMP integration diverged in a segment of {n_steps} steps (non-finite state): dt={self.dt} "
                f"may be too large for tau={self.tau}, damping={self.damping}, attraction={self.attraction}"
            )
        final = SafeDMPState(
            x[..., -1, :],
            xd[..., -1, :] * self.tau,
            state.s * self.phase_decay**n_steps,
            state.x0,
            z,
            zv,
            c_end,
            cv_end,
            ref_goal,
            ref_weights,
        )
        return DMPTrajectory(x, xd, xdd, final)
