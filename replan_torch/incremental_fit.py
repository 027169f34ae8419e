"""The MORE model fit over a FIFO buffer without rebuilding the Gram matrix every update.

:meth:`QuadraticRewardModel.fit` builds the quadratic features of all ``N`` buffered
episodes in coordinates whitened by the current policy and forms ``Phi' Phi`` anew:
``N p^2`` flops (``p = 1217`` features at 9 planning steps), most of an update's time.
Here the Gram matrix is kept in fixed *anchor* coordinates (the whitening of the policy
at some recent update) and changed by the rows that enter and leave the buffer only.

The fit must still be the one in the *current* whitened coordinates, since the ridge
penalty is defined there. Those coordinates are an affine map ``x' = A x + a`` of the
anchor's, per block (``u' = L'^-1 L u + ...``, ``z' = z s / s' + ...``), and the
quadratic features of ``A x + a`` are a linear map of those of ``x`` (the constant
included): ``phi' = M phi`` with ``M`` block diagonal over the planning steps besides its
first column (:func:`feature_transform`). The ridge problem
``min_w |y - Phi M' w|^2 / N + lam |w_1:|^2`` is, with ``v = M' w``,
``(Phi' Phi / N + P) v = Phi' y / N`` with ``P = lam M^-1 D M^-T`` block diagonal
(``D = diag(0, 1, ..., 1)``), so only ``p``-sized blocks of ``M`` are ever formed. The
eigenvalue projection of ``Rtt`` and the refit of the other coefficients transform the
same way, because the non-``theta theta`` features of ``x'`` depend on the non-``theta
theta`` features of ``x`` only (``z'`` does not depend on ``u``). The result equals the
full refit up to rounding (tests/test_incremental_fit.py); the Gram matrix is rebuilt
from scratch every ``refit_every`` updates, which bounds both the rounding that the
additions and subtractions accumulate and how far the anchor drifts from the current
coordinates.
"""

from __future__ import annotations

import numpy as np
import torch
from scipy.linalg import solve_triangular
from scipy.linalg.blas import dsymv, dsyrk
from scipy.linalg.lapack import dpotrf
from threadpoolctl import ThreadpoolController
from torch import Tensor

from replan_torch.reward_model import QuadraticRewardModel, project_negative_definite

# NumPy's BLAS (OpenBLAS) ignores torch.set_num_threads: with its default threads and the
# cores busy (trials side by side) each small product costs thread hand-offs. One thread,
# as for torch (and on AMD CPUs it beats torch's MKL by about 2x for these products). Two
# threads made MORE.step slower even on an idle 2-core machine (31 -> 48 ms at 1216
# features: the factorisation is too small to amortise the hand-offs).
_BLAS = ThreadpoolController()


class Coordinates:
    """A whitening of the policy space: ``u = L^-1 (theta - K c - b)``, ``z = (c - m) / s``,
    per block; ``gain [nb, dt, dc]``, ``bias [nb, dt]``, ``tril [nb, dt, dt]``,
    ``c_mean, c_std [nb, dc]``."""

    def __init__(self, gain: Tensor, bias: Tensor, tril: Tensor, c_mean: Tensor, c_std: Tensor) -> None:
        self.gain, self.bias, self.tril = gain.clone(), bias.clone(), tril.clone()
        self.c_mean, self.c_std = c_mean.clone(), c_std.clone()
        eye = torch.eye(tril.shape[-1], dtype=torch.float64).expand_as(tril)
        # L^-1 once per block: a triangular solve broadcast over [N, rho] copies L N rho times.
        self.tril_inv = torch.linalg.solve_triangular(tril, eye, upper=False)

    def affine_from(self, ref: Coordinates) -> tuple[Tensor, Tensor]:
        """``(A [nb, d, d], a [nb, d])`` with ``x_self = A x_ref + a``, ``x = (u, z)``."""
        dt, dc = self.gain.shape[-2:]
        nb = self.gain.shape[0]
        l_inv = self.tril_inv
        dk = ref.gain - self.gain
        A = torch.zeros(nb, dt + dc, dt + dc, dtype=torch.float64)
        A[:, :dt, :dt] = l_inv @ ref.tril
        A[:, :dt, dt:] = l_inv @ dk * ref.c_std.unsqueeze(-2)
        A[:, dt:, dt:] = torch.diag_embed(ref.c_std / self.c_std)
        shift = (dk @ ref.c_mean.unsqueeze(-1)).squeeze(-1) + ref.bias - self.bias
        a = torch.cat([(l_inv @ shift.unsqueeze(-1)).squeeze(-1), (ref.c_mean - self.c_mean) / self.c_std], -1)
        return A, a

    def whiten(self, theta: Tensor, context: Tensor, idx: Tensor) -> tuple[Tensor, Tensor]:
        """``(u, z)`` of episodes ``theta [N, rho, dt]``, ``context [N, rho, dc]``; ``idx``: block of each step."""
        mean = torch.einsum("kij,nkj->nki", self.gain[idx], context) + self.bias[idx]
        u = torch.einsum("kij,nkj->nki", self.tril_inv[idx], theta - mean)
        return u, (context - self.c_mean[idx]) / self.c_std[idx]


def feature_transform(A: Tensor, a: Tensor, rows: Tensor, cols: Tensor) -> tuple[Tensor, Tensor]:
    """The block features ``phi(x) = (x, vech(x x'))`` of ``A x + a`` as ``c + B phi(x)``.

    Returns ``B [nb, f, f]`` and ``c [nb, f]``; ``rows, cols`` index ``vech`` (upper triangle).

    Examples:
        >>> d = 3
        >>> rows, cols = torch.triu_indices(d, d)
        >>> A, a = torch.randn(1, d, d, dtype=torch.float64), torch.randn(1, d, dtype=torch.float64)
        >>> x = torch.randn(d, dtype=torch.float64)
        >>> phi = lambda x: torch.cat([x, x[rows] * x[cols]])
        >>> B, c = feature_transform(A, a, rows, cols)
        >>> torch.allclose(phi(A[0] @ x + a[0]), c[0] + B[0] @ phi(x))
        True
    """
    nb, d = a.shape
    nq = rows.numel()
    B = torch.zeros(nb, d + nq, d + nq, dtype=torch.float64)
    B[:, :d, :d] = A
    Ai, Aj = A.index_select(1, rows), A.index_select(1, cols)  # [nb, nq, d]: rows i and j of A per pair (i, j)
    ai, aj = a.index_select(1, rows), a.index_select(1, cols)
    B[:, d:, :d] = ai.unsqueeze(-1) * Aj + aj.unsqueeze(-1) * Ai
    # x_i' x_j' = sum_kl A_ik A_jl x_k x_l: the pair k < l collects (k, l) and (l, k), the
    # symmetrised outer product of the two rows read at vech's positions.
    outer = Ai.unsqueeze(-1) * Aj.unsqueeze(-2)  # [nb, nq, d, d]
    outer = (outer + outer.transpose(-1, -2)).reshape(nb, nq, d * d)
    quad = outer.index_select(2, rows * d + cols)
    B[:, d:, d:] = torch.where(rows == cols, 0.5, 1.0).to(torch.float64) * quad
    return B, torch.cat([a, ai * aj], -1)


class _Transform:
    """``M`` of the full feature vector ``(1, phi_1, ..., phi_nb)``: ``M = [[1, 0], [c, B]]``
    with ``B`` block diagonal; ``mult`` scales ``c`` (a stationary model sums its steps)."""

    def __init__(self, B: Tensor, c: Tensor, mult: int) -> None:
        self.B, self.c = B.numpy(), (mult * c).numpy()

    def transpose_times(self, w: np.ndarray) -> np.ndarray:
        """``M' w``."""
        nb, f = self.c.shape
        blocks = w[1:].reshape(nb, f)
        out = np.empty_like(w)
        out[0] = w[0] + float(np.sum(self.c * blocks))
        out[1:] = np.matmul(self.B.transpose(0, 2, 1), blocks[..., None]).reshape(-1)
        return out


def _tri(c: np.ndarray, b: np.ndarray, trans: int = 0) -> np.ndarray:
    return solve_triangular(c, b, lower=True, trans=trans, check_finite=False)


class IncrementalFit:
    """The full-structure ridge fit (no prior) of ``model`` over a FIFO buffer of ``size`` slots.

    Call :meth:`push` with the slots a buffer write used and the new episodes, then
    :meth:`fit` with the whole buffer in slot order; :meth:`reset` forgets the Gram matrix
    (it is rebuilt at the next fit).

    The features are kept in the order (the non-``theta theta`` features, then the
    ``theta theta`` ones), so that one Cholesky factor serves both the full solve and, by
    its leading block, the refit of the first group after the projection; only the lower
    triangle of the Gram matrix is kept (BLAS ``syrk``).
    """

    def __init__(self, model: QuadraticRewardModel, size: int, refit_every: int = 10) -> None:
        if refit_every < 1:
            raise ValueError(f"refit_every must be >= 1, got {refit_every}")
        self.model, self.size, self.refit_every = model, int(size), int(refit_every)
        tt = torch.cat([torch.zeros(1, dtype=torch.bool), model._tt_mask.repeat(model.n_blocks)]).numpy()
        self.tt = tt
        self.perm = np.concatenate([np.flatnonzero(~tt), np.flatnonzero(tt)])  # stored order -> model order
        self.n_rest = int((~tt).sum())
        f = model.block_features
        # Where each block's features sit in the stored order (for the penalty blocks).
        where = np.empty_like(self.perm)
        where[self.perm] = np.arange(self.perm.size)
        slots = np.stack([where[1 + k * f : 1 + (k + 1) * f] for k in range(model.n_blocks)])  # [nb, f]
        # Flat (column-major) positions of the penalty blocks in the system: the blocks are
        # disjoint, so one fancy-indexed addition places all of them.
        self.penalty_at = (slots[:, :, None] + slots[:, None, :] * self.perm.size).reshape(-1)
        self.anchor: Coordinates | None = None
        self.cache = np.zeros((0, 0))
        self.gram = np.zeros((0, 0), order="F")
        self.since = 0

    def reset(self) -> None:
        self.anchor = None

    def state_dict(self) -> dict | None:
        """The anchor, the Gram matrix and the features: a resumed fit continues bit for bit."""
        if self.anchor is None:
            return None
        a = self.anchor
        return {
            "anchor": (a.gain, a.bias, a.tril, a.c_mean, a.c_std),
            "gram": torch.from_numpy(np.tril(self.gram)),
            "cache": torch.from_numpy(self.cache.copy()),
            "since": self.since,
        }

    def load_state_dict(self, state: dict | None) -> None:
        if state is None:
            self.anchor = None
            return
        if tuple(state["cache"].shape) != (self.size, self.model.n_features):
            raise ValueError(
                f"checkpoint has an incremental fit of shape {tuple(state['cache'].shape)}, "
                f"this MORE needs {(self.size, self.model.n_features)}"
            )
        self.anchor = Coordinates(*state["anchor"])
        self.gram = np.asfortranarray(state["gram"].numpy())
        self.cache = state["cache"].numpy().copy()
        self.since = int(state["since"])

    def _features(self, coords: Coordinates, theta: Tensor, context: Tensor) -> np.ndarray:
        """Features with the bias column, in the stored order ``[N, p]``."""
        m = self.model
        idx = torch.zeros(m.n_plans, dtype=torch.long) if m.stationary else torch.arange(m.n_plans)
        u, z = coords.whiten(theta, context, idx)
        phi = m.features(u, z)
        return torch.cat([torch.ones(phi.shape[0], 1, dtype=torch.float64), phi], 1).numpy()[:, self.perm]

    def push(self, slots: Tensor, theta: Tensor, context: Tensor, filled: int) -> None:
        """Account for episodes written to ``slots``; ``filled``: slots in use before the write."""
        with _BLAS.limit(limits=1, user_api="blas"):
            self._push(slots, theta, context, filled)

    def _push(self, slots: Tensor, theta: Tensor, context: Tensor, filled: int) -> None:
        if self.anchor is None or self.since + 1 >= self.refit_every:
            self.anchor = None  # the next fit rebuilds everything
            return
        s = slots.numpy()
        new = self._features(self.anchor, theta, context)
        old = self.cache[s[s < filled]]
        self.gram = dsyrk(1.0, new.T, 1.0, self.gram, lower=1, overwrite_c=1)
        if old.shape[0]:
            self.gram = dsyrk(-1.0, np.ascontiguousarray(old).T, 1.0, self.gram, lower=1, overwrite_c=1)
        self.cache[s] = new
        self.since += 1

    def fit(
        self,
        coords: Coordinates,
        theta: Tensor,
        context: Tensor,
        y: Tensor,
        max_eigenvalue: float,
    ) -> Tensor:
        """Fit ``model`` to the buffer (``theta, context`` in slot order, targets ``y``) in the
        coordinates ``coords``, project ``Rtt`` to eigenvalues ``<= max_eigenvalue``; returns R^2."""
        with _BLAS.limit(limits=1, user_api="blas"):
            return self._fit(coords, theta, context, y, max_eigenvalue)

    def _fit(self, coords, theta, context, y, max_eigenvalue) -> Tensor:
        m, nr, perm = self.model, self.n_rest, self.perm
        n = theta.shape[0]
        if self.anchor is None:
            self.anchor, self.since = coords, 0
            self.cache = np.zeros((self.size, m.n_features))
            self.cache[:n] = self._features(coords, theta, context)
            self.gram = dsyrk(1.0, self.cache[:n].T, lower=1)
        feats = self.cache[:n]
        mult = m.n_plans if m.stationary else 1
        fwd = _Transform(*self._block_transform(self.anchor, coords), mult)
        inv = _Transform(*self._block_transform(coords, self.anchor), mult)
        y64 = y.to(torch.float64).numpy()
        rhs = feats.T @ y64 / n
        # One Cholesky factor of the system in the stored order: its leading block is the factor
        # of the non-theta-theta block, which the refit after the projection needs. It
        # factors the system in place (the system is a fresh array: one p x p copy fewer).
        factor, info = dpotrf(self._system(n, inv), lower=1, clean=1, overwrite_a=1)
        if info != 0:  # not positive definite (a degenerate buffer): least squares, as _solve_psd
            return self._fit_lstsq(self._system(n, inv), rhs, feats, y64, fwd, inv, max_eigenvalue)
        v = np.empty_like(rhs)
        v[perm] = _tri(factor, _tri(factor, rhs), trans=1)
        coef = self._project(inv.transpose_times(v), max_eigenvalue)  # in the current coordinates
        # The other coefficients with Rtt held: their features in the current coordinates are
        # a transform of theirs in the anchor's (M[rest, tt] = 0), so the refit is the rest block.
        held = fwd.transpose_times(coef)[perm]
        x = rhs[:nr] - dsymv(1.0 / n, self.gram, held, lower=1)[:nr]
        c_rest = factor[:nr, :nr]
        self._refit_rest(coef, _tri(c_rest, _tri(c_rest, x), trans=1), inv)
        return self._r2(coef, feats, y64, fwd)

    def _system(self, n: int, inv: _Transform) -> np.ndarray:
        """``Phi' Phi / n + P`` in the stored order, column-major; its lower triangle is valid."""
        system = np.divide(self.gram, n, order="F")
        # P = lam M^-1 D M^-T: lam B'_k B'_k' on the blocks (the bias is not penalised).
        penalty = self.model.ridge * np.matmul(inv.B, inv.B.transpose(0, 2, 1))
        flat = system.reshape(-1, order="F")  # a view, since system is column-major
        flat[self.penalty_at] += penalty.reshape(-1)
        return system

    def _project(self, coef: np.ndarray, max_eigenvalue: float) -> np.ndarray:
        """The coefficients with Rtt projected to eigenvalues <= max_eigenvalue, the others 0."""
        m = self.model
        m._set(torch.from_numpy(coef))
        Rtt = project_negative_definite(m.matrices().Rtt, max_eigenvalue)
        out = np.zeros_like(coef)
        out[self.tt] = m._vech_coefficients(Rtt).numpy()
        return out

    def _refit_rest(self, coef: np.ndarray, v_rest: np.ndarray, inv: _Transform) -> None:
        v = np.zeros_like(coef)
        v[self.perm[: self.n_rest]] = v_rest
        coef[~self.tt] = inv.transpose_times(v)[~self.tt]
        self.model._set(torch.from_numpy(coef))

    def _r2(self, coef: np.ndarray, feats: np.ndarray, y64: np.ndarray, fwd: _Transform) -> Tensor:
        resid = y64 - feats @ fwd.transpose_times(coef)[self.perm]
        ss_tot = max(float(np.sum((y64 - y64.mean()) ** 2)), 1e-300)
        return torch.tensor(1.0 - float(resid @ resid) / ss_tot, dtype=torch.float64)

    def _fit_lstsq(self, system, rhs, feats, y64, fwd, inv, max_eigenvalue) -> Tensor:
        nr, n = self.n_rest, feats.shape[0]
        full = np.tril(system) + np.tril(system, -1).T
        v = np.empty_like(rhs)
        v[self.perm] = np.linalg.lstsq(full, rhs, rcond=None)[0]
        coef = self._project(inv.transpose_times(v), max_eigenvalue)
        held = fwd.transpose_times(coef)[self.perm]
        x = rhs[:nr] - dsymv(1.0 / n, self.gram, held, lower=1)[:nr]
        self._refit_rest(coef, np.linalg.lstsq(full[:nr, :nr], x, rcond=None)[0], inv)
        return self._r2(coef, feats, y64, fwd)

    def _block_transform(self, src: Coordinates, dst: Coordinates) -> tuple[Tensor, Tensor]:
        A, a = dst.affine_from(src)
        return feature_transform(A, a, self.model._rows, self.model._cols)
