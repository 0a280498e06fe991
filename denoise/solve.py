"""Conjugate gradients for several right-hand sides at once (paper Eq. 16).

:func:`cg` runs one independent CG per column of ``B`` in lock-step (the three
coordinates of a mesh); a column is frozen, and costs nothing more, once it has
converged.  The interface follows
:func:`scipy.sparse.linalg.cg`: keyword-only tolerances, a per-iteration callback and
``(x, info)`` returned.  :func:`cg_steps` is the same iteration as a generator on
coordinate-major ``(k, n)`` arrays, for callers that must be able to stop a long solve.
"""

from __future__ import annotations

from collections.abc import Callable, Generator
from dataclasses import dataclass

import numpy as np

__all__ = ["CGInfo", "cg", "cg_steps"]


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
        Symmetric positive definite; only ``A @ p`` with ``p`` of shape ``(n,)`` is used.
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
        ``callback(X)`` after every iteration, with the current iterate (a new array).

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
    by rounding (of order machine epsilon times the condition number).  The work is
    done by :func:`cg_steps` on coordinate-major ``(k, n)`` arrays.
    """
    B = np.asarray(B, dtype=np.float64)
    vector = B.ndim == 1
    Bt = B[None, :] if vector else B.T
    X0t = None
    if x0 is not None:
        X0t = np.asarray(x0, dtype=np.float64).reshape(B.shape)
        X0t = X0t[None, :] if vector else X0t.T
    cb = None
    if callback is not None:
        def cb(Xt):
            callback(Xt[0].copy() if vector else Xt.T.copy())
    gen = cg_steps(A, Bt, X0t, rtol=rtol, atol=atol, maxiter=maxiter, callback=cb)
    while True:
        try:
            next(gen)
        except StopIteration as stop:
            Xt, info = stop.value
            break
    return (Xt[0] if vector else np.ascontiguousarray(Xt.T)), info


def cg_steps(
    A,
    Bt: np.ndarray,
    X0t: np.ndarray | None = None,
    *,
    r0t: np.ndarray | None = None,
    rtol: float = 1e-10,
    atol: float = 0.0,
    maxiter: int | None = None,
    callback: Callable[[np.ndarray], object] | None = None,
    yield_every: int = 0,
) -> Generator[int, None, tuple[np.ndarray, CGInfo]]:
    """Generator form of :func:`cg` on coordinate-major arrays; returns ``(Xt, info)``.

    Parameters
    ----------
    A : sparse matrix, ndarray or LinearOperator, shape (n, n)
        Symmetric positive definite.
    Bt : numpy.ndarray, shape (k, n)
        One right-hand side per row.
    X0t : numpy.ndarray, shape (k, n), optional
        Initial guess (default zeros); not modified.
    r0t : numpy.ndarray, shape (k, n), optional
        ``Bt - A X0t`` if the caller already has it (saves one product per column);
        not modified.  Ignored without ``X0t``.
    rtol, atol, maxiter, callback
        As in :func:`cg`; ``callback`` gets the ``(k, n)`` iterate itself (do not keep
        or modify it).
    yield_every : int
        Yield the iteration count after every ``yield_every`` iterations (0: never),
        so that a caller can stop a long solve between two of them.

    Yields
    ------
    int
        Iterations done so far.

    Returns
    -------
    Xt : numpy.ndarray, shape (k, n)
    info : CGInfo

    Notes
    -----
    Every column is a separate 1-D CG sharing the loop; each product ``A @ p`` is a
    1-D sparse product, and a converged column is frozen and costs nothing more.  On
    ``(k, n)`` rows the vector updates run over contiguous memory, which is several
    times faster than per-column scalars broadcast over an ``(n, k)`` array.
    """
    Bt = np.asarray(Bt, dtype=np.float64)
    k, n = Bt.shape
    if A.shape != (n, n):
        raise ValueError(f"A has shape {A.shape}, B has {n} rows")
    if X0t is None:
        Xt = np.zeros((k, n))
        Rt = Bt.copy()
    else:
        Xt = np.array(X0t, dtype=np.float64).reshape(k, n)
        if r0t is not None:
            Rt = np.array(r0t, dtype=np.float64).reshape(k, n)
        else:
            Rt = np.empty((k, n))
            for j in range(k):
                np.subtract(Bt[j], A @ Xt[j], out=Rt[j])
    if maxiter is None:
        maxiter = 10 * n
    bnorm = np.sqrt(_rowdot(Bt, Bt))
    bound = np.maximum(rtol * bnorm, atol)
    rr = _rowdot(Rt, Rt)
    active = np.sqrt(rr) > bound
    Pt = Rt.copy()
    scratch = np.empty(n)
    it = 0
    while active.any() and it < maxiter:
        it += 1
        for j in np.flatnonzero(active):
            p, r = Pt[j], Rt[j]
            q = A @ p
            pq = _dot(p, q)
            if not pq > 0:  # breakdown: A not positive definite on this column
                active[j] = False
                continue
            a = rr[j] / pq
            Xt[j] += np.multiply(p, a, out=scratch)
            q *= a
            r -= q
            rr_new = _dot(r, r)
            b = rr_new / rr[j] if rr[j] > 0 else 0.0
            rr[j] = rr_new
            p *= b
            p += r
            if not np.sqrt(rr_new) > bound[j]:
                active[j] = False
        if callback is not None:
            callback(Xt)
        if yield_every and it % yield_every == 0 and active.any():
            yield it
    rnorm = np.empty(k)
    for j in range(k):
        res = A @ Xt[j]
        res -= Bt[j]
        rnorm[j] = np.sqrt(_dot(res, res))
    rel = np.divide(rnorm, bnorm, out=rnorm.copy(), where=bnorm > 0)
    converged = bool(np.all(np.sqrt(rr) <= bound))
    return Xt, CGInfo(it, rel, converged)


def _dot(a: np.ndarray, b: np.ndarray) -> float:
    # einsum, not BLAS ddot: a threaded BLAS call costs more than the product itself
    # on a busy 2-core machine
    return float(np.einsum("i,i->", a, b))


def _rowdot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.einsum("ij,ij->i", a, b)
