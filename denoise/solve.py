"""Conjugate gradients for several right-hand sides at once (paper Eq. 16).

:func:`cg` runs one independent CG per column of ``B`` in lock-step, so the three
coordinates of a mesh share every sparse product (``A @ P`` with ``P`` of shape
``(n, 3)``) instead of three separate passes over the matrix.  The interface follows
:func:`scipy.sparse.linalg.cg`: keyword-only tolerances, a per-iteration callback and
``(x, info)`` returned.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

__all__ = ["CGInfo", "cg"]


@dataclass(frozen=True)
class CGInfo:
    """What a CG run did.

    Attributes
    ----------
    iterations : int
        CG iterations (products with ``A``, not counting the initial and final
        residual products).
    residual : numpy.ndarray, shape (k,)
        Final *true* relative residual ``|b_j - A x_j| / |b_j|`` of every column
        (``|b_j - A x_j|`` where ``b_j = 0``), recomputed from ``x`` at the end.
    converged : bool
        Every column met its bound (``residual_j <= rtol`` or the absolute bound).
    """

    iterations: int
    residual: np.ndarray
    converged: bool

    @property
    def max_residual(self) -> float:
        return float(self.residual.max()) if self.residual.size else 0.0


def _coldot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.einsum("ij,ij->j", a, b)


def cg(
    A,
    B: np.ndarray,
    x0: np.ndarray | None = None,
    *,
    rtol: float = 1e-10,
    atol: float = 0.0,
    maxiter: int | None = None,
    callback: Callable[[np.ndarray], object] | None = None,
) -> tuple[np.ndarray, CGInfo]:
    """Solve ``A X = B`` for symmetric positive-definite ``A``, column by column.

    Parameters
    ----------
    A : sparse matrix, ndarray or LinearOperator, shape (n, n)
        Symmetric positive definite; only ``A @ P`` with ``P`` of shape ``(n, k)`` is used.
    B : numpy.ndarray, shape (n,) or (n, k)
        Right-hand sides.
    x0 : numpy.ndarray, optional
        Initial guess, same shape as ``B`` (default zeros).  Not modified.
    rtol, atol : float
        Column ``j`` has converged when ``|r_j| <= max(rtol * |b_j|, atol)`` with
        ``r_j`` the CG residual of that column (keyword only).  A converged column is
        frozen; the run stops when all have converged or after ``maxiter`` iterations.
    maxiter : int, optional
        Default ``10 * n``.
    callback : callable, optional
        ``callback(X)`` after every iteration, with the current iterate (do not keep it).

    Returns
    -------
    X : numpy.ndarray
        Same shape as ``B``; a new array.
    info : CGInfo
        Iterations and the recomputed true residuals.

    Notes
    -----
    The recursively updated residual drives the iteration, as in scipy; the true
    residual reported in ``info`` is computed once at the end and may differ from it
    by rounding (of order machine epsilon times the condition number).
    """
    B = np.asarray(B, dtype=np.float64)
    vector = B.ndim == 1
    B2 = B[:, None] if vector else B
    n, k = B2.shape
    if A.shape != (n, n):
        raise ValueError(f"A has shape {A.shape}, B has {n} rows")
    if x0 is None:
        X = np.zeros_like(B2)
        R = B2.copy()
    else:
        X = np.array(x0, dtype=np.float64).reshape(B2.shape)
        R = B2 - A @ X
    if maxiter is None:
        maxiter = 10 * n
    bnorm = np.sqrt(_coldot(B2, B2))
    bound = np.maximum(rtol * bnorm, atol)
    rr = _coldot(R, R)
    active = np.sqrt(rr) > bound
    P = R.copy()
    it = 0
    while active.any() and it < maxiter:
        it += 1
        Q = A @ P
        pq = _coldot(P, Q)
        alpha = np.divide(rr, pq, out=np.zeros(k), where=active & (pq > 0))
        X += alpha * P
        R -= alpha * Q
        rr_new = _coldot(R, R)
        beta = np.divide(rr_new, rr, out=np.zeros(k), where=active & (rr > 0))
        rr = np.where(active, rr_new, rr)
        P *= beta
        P += R
        active &= np.sqrt(rr) > bound
        active &= pq > 0  # breakdown: A not positive definite on this column
        if callback is not None:
            callback(X[:, 0] if vector else X)
    Rtrue = B2 - A @ X
    rnorm = np.sqrt(_coldot(Rtrue, Rtrue))
    rel = np.divide(rnorm, bnorm, out=rnorm.copy(), where=bnorm > 0)
    converged = bool(np.all(np.sqrt(rr) <= bound))
    out = X[:, 0] if vector else X
    return out, CGInfo(it, rel, converged)
