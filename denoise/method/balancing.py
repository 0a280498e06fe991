"""Symmetric matrix balancing (paper Eq. 12): find ``x > 0`` with ``x_i (K x)_i = 1``.

Then ``W = X K X`` (``X = diag(x)``, i.e. ``C^{-1/2} = X`` in the paper's notation) is
symmetric and doubly stochastic.  Two solvers share one stopping rule and one info
record, in the style of :mod:`scipy.sparse.linalg`:

* :func:`knight_ruiz` -- the Newton/CG method of Knight & Ruiz (2013), the paper's
  reference [22]; converges in a few dozen matrix-vector products;
* :func:`sinkhorn_knopp` -- the symmetric fixed-point iteration
  ``x <- x * (x * Kx)^(-1/2)``, simple and linearly convergent.

Stopping rule (both): ``max_i |x_i (K x)_i - 1| <= tol`` over the rows with a
nonzero sum.  A zero row (a vertex with no weight at all) gets ``x_i = 0``, is left
out of the residual and is counted in ``info.zero_rows``; the caller decides what such
a vertex does (method ``ours`` leaves it in place).
"""

from __future__ import annotations

from collections.abc import Callable, Generator
from dataclasses import dataclass

import numpy as np
from scipy.linalg.blas import daxpy

from carpal_denoise.method.solve import Workspace, _buffer, add_product
from carpal_denoise.registry import drain

__all__ = ["BalanceInfo", "balance", "balance_steps", "knight_ruiz", "sinkhorn_knopp", "BALANCERS"]


@dataclass(frozen=True)
class BalanceInfo:
    """What a balancing run did.

    Attributes
    ----------
    iterations : int
        Outer iterations (Newton steps for Knight--Ruiz, sweeps for Sinkhorn).
    matvecs : int
        Products with ``K``: the cost.
    residual : float
        Final ``max_i |x_i (K x)_i - 1|`` over nonzero rows.
    converged : bool
        ``residual <= tol``.
    zero_rows : int
        Rows of ``K`` that sum to zero (``x_i = 0`` there).
    """

    iterations: int
    matvecs: int
    residual: float
    converged: bool
    zero_rows: int = 0


def _dot(a: np.ndarray, b: np.ndarray) -> float:
    # einsum, not BLAS ddot: a threaded BLAS call per inner iteration costs more than
    # the product itself on a busy 2-core machine (measured: 4x on the first iteration)
    return float(np.einsum("i,i->", a, b))


def _setup(K, x0, rowsum=None, work=None):
    n = K.shape[0]
    if K.shape != (n, n):
        raise ValueError(f"K should be square, shape is {K.shape}")
    if rowsum is None:
        rowsum = np.asarray(K @ np.ones(n)).reshape(-1)
    else:
        rowsum = np.asarray(rowsum, dtype=np.float64).reshape(-1)
        if rowsum.shape != (n,):
            raise ValueError(f"rowsum should have shape ({n},), shape is {rowsum.shape}")
    if not (rowsum.min(initial=0.0) >= 0 and np.isfinite(rowsum.max(initial=0.0))):
        raise ValueError("K should be nonnegative and finite")  # also catches NaN
    live = np.greater(rowsum, 0, out=_buffer(work, "kr_live", n, bool))
    x = _buffer(work, "kr_x", n)
    if x0 is None:
        # exact for a regular graph, a good start for a mesh
        x.fill(0.0)
        np.sqrt(rowsum, out=x, where=live)
        np.divide(1.0, x, out=x, where=live)
    else:
        x0 = np.asarray(x0, dtype=np.float64).reshape(-1)
        if x0.shape != (n,):
            raise ValueError(f"x0 should have shape ({n},), shape is {x0.shape}")
        if np.any(x0[live] <= 0) or not np.all(np.isfinite(x0)):
            raise ValueError("x0 should be positive and finite")
        np.copyto(x, x0)
        np.copyto(x, 0.0, where=~live)
    return x, live, n - int(np.count_nonzero(live))


def _resid(x, Kx, live):
    v = x * Kx
    r = np.where(live, 1.0 - v, 0.0)
    return v, r, float(np.abs(r).max()) if len(r) else 0.0


def knight_ruiz(
    K,
    *,
    x0: np.ndarray | None = None,
    tol: float = 1e-10,
    maxiter: int = 100,
    callback: Callable[[np.ndarray, float], object] | None = None,
    delta: float = 0.1,
    Delta: float = 3.0,
    rowsum: np.ndarray | None = None,
) -> tuple[np.ndarray, BalanceInfo]:
    """Balance a symmetric nonnegative matrix by the Knight--Ruiz Newton method.

    Parameters
    ----------
    K : sparse matrix, ndarray or LinearOperator, shape (n, n)
        Symmetric, nonnegative; only ``K @ x`` is used.
    x0 : numpy.ndarray, shape (n,), optional
        Positive initial scaling (a previous solution warm-starts well).  Default
        ``1 / sqrt(K 1)``.
    tol : float
        Stop when ``max_i |x_i (K x)_i - 1| <= tol`` (keyword only).
    maxiter : int
        Newton steps at most; each runs an inner CG on ``(X K X + diag(x K x)) y``.
    callback : callable, optional
        ``callback(x, residual)`` after every Newton step.
    delta, Delta : float
        Bounds on the Newton update factor ``y`` (the inner CG stops at the boundary of
        ``delta <= y <= Delta``), as in Knight & Ruiz (2013), Algorithm 3.
    rowsum : numpy.ndarray, shape (n,), optional
        ``K @ 1`` if the caller already has it (saves one product; not counted in
        ``matvecs`` then).

    Returns
    -------
    x : numpy.ndarray, shape (n,)
        The scaling; ``W = diag(x) K diag(x)``.
    info : BalanceInfo

    Notes
    -----
    Written from the description in P. A. Knight and D. Ruiz, "A fast algorithm for
    matrix balancing", IMA J. Numer. Anal. 33 (2013): Newton's method on
    ``x * (K x) = 1`` with an inexact inner CG whose tolerance follows the outer
    residual (forcing terms ``eta``), which keeps the total number of products low.
    The new ``x (K x)`` after a Newton step follows from the inner CG's residual without
    a product (see the body); a true product repeats the stopping test, so the returned
    residual is that of a product.  ``callback`` gets the derived residual.
    """
    return drain(_knight_ruiz_steps(K, x0, tol, maxiter, callback, delta, Delta, rowsum))


def _knight_ruiz_steps(K, x0, tol, maxiter, callback, delta, Delta, rowsum, work=None):
    """The body of :func:`knight_ruiz`; yields ``None`` after every product with ``K``.

    With ``work`` every ``n``-vector is a buffer of it and the returned ``x`` is its
    buffer ``kr_x`` (overwritten by the next balancing with the same workspace).
    """
    x, live, zero_rows = _setup(K, x0, rowsum, work)
    n = len(x)
    dead = np.flatnonzero(~live) if zero_rows else np.zeros(0, np.intp)
    mask = _buffer(work, "kr_mask", n, bool)
    Kx, v, rk, r0 = (_buffer(work, f"kr_{name}", n) for name in ("kx", "v", "rk", "r0"))
    inv_v, v_x = _buffer(work, "kr_inv_v", n), _buffer(work, "kr_v_x", n)
    # work buffers of the inner CG, reused across its iterations (no allocations there;
    # daxpy updates its float64 contiguous second argument in place and returns it)
    y, Z, p, tmp, w = (_buffer(work, f"kr_{name}", n) for name in ("y", "z", "p", "tmp", "w"))

    def true_residual():
        return _balance_residual(K, x, Kx, v, rk, dead)

    res = true_residual()
    matvecs = 1 if rowsum is not None else 2
    g, etamax = 0.9, 0.1
    eta = etamax
    rout = _dot(rk, rk)
    rold = rout
    it = 0
    # y stays strictly inside (delta, Delta) while max |y - 1| < margin (a little less
    # than the distance from 1 to the nearer bound, for rounding)
    margin = 0.999 * min(1.0 - delta, Delta - 1.0)
    while res > tol and it < maxiter:
        it += 1
        y.fill(1.0)
        spread = 0.0  # an upper bound on max |y - 1|
        # Jacobi preconditioner of the inner system, 1/v (1 where v = 0 or dead)
        inv_v.fill(1.0)
        np.greater(v, 0, out=mask)
        mask &= live
        np.copyto(inv_v, v, where=mask)
        np.divide(1.0, inv_v, out=inv_v)
        v_x.fill(0.0)
        np.divide(v, x, out=v_x, where=np.greater(x, 0, out=mask))  # v = x K x: 0 where x = 0
        np.copyto(r0, rk)
        innertol = max(eta**2 * rout, (0.5 * tol) ** 2)
        rho = rout
        k = 0
        rho_old = 1.0
        while rho > innertol:
            k += 1
            if k == 1:
                np.multiply(rk, inv_v, out=Z)
                np.copyto(p, Z)
                rho = _dot(rk, Z)
            else:
                # p <- Z + (rho / rho_old) p, written over Z (one BLAS pass); swap names
                Z = daxpy(p, Z, a=rho / rho_old)
                p, Z = Z, p
            # w = (X K X + diag(v)) p = x (K (x p) + (v / x) p), the product added to
            # (v / x) p in the buffer w
            np.multiply(x, p, out=tmp)
            np.multiply(v_x, p, out=w)
            add_product(K, tmp, w)
            w *= x
            matvecs += 1
            pw = _dot(p, w)
            if not pw > 0:
                break
            a = rho / pw
            # the step y + a p cannot leave (delta, Delta) if spread + |a p|_inf < margin;
            # otherwise it is checked entry by entry
            step = abs(a) * max(float(p.max()), -float(p.min()))
            if spread + step < margin:
                y = daxpy(p, y, a=a)
                spread += step
            else:
                ap = p * a
                ynew = y + ap
                if ynew.min() <= delta or ynew.max() >= Delta:
                    # the largest fraction t of the step that stays in the box; rk
                    # follows y, as the derivation of v below needs
                    low, high = ap < 0, ynew >= Delta
                    if ynew.min() <= delta:
                        t = min(1.0, float(((delta - y[low]) / ap[low]).min()))
                    else:
                        t = min(1.0, float(((Delta - y[high]) / ap[high]).min()))
                    y += t * ap
                    rk = daxpy(w, rk, a=-t * a)
                    break
                np.copyto(y, ynew)
                spread = float(np.abs(y - 1.0).max())
            rk = daxpy(w, rk, a=-a)
            rho_old = rho
            np.multiply(rk, inv_v, out=Z)
            rho = _dot(rk, Z)
            if k >= 10 * n + 10:  # cannot happen in exact arithmetic
                break
            yield
        # The inner CG keeps rk = r0 - (X K X + diag(v)) (y - 1) (up to rounding), so the
        # new x' = x y has x' (K x') = y (v + X K X (y - 1)) = y (v (2 - y) + r0 - rk):
        # no product with K.  The stopping test is repeated on a true product.
        x *= y
        np.subtract(2.0, y, out=tmp)
        tmp *= v
        tmp += r0
        tmp -= rk
        np.multiply(y, tmp, out=v)
        res = _residual_of(v, rk, dead)
        if res <= tol or it >= maxiter:
            res = true_residual()
            matvecs += 1
        rout = _dot(rk, rk)
        rat = rout / rold if rold > 0 else 0.0
        rold = rout
        eta_o = eta
        eta = g * rat
        if g * eta_o**2 > 0.1:
            eta = max(eta, g * eta_o**2)
        eta = max(min(eta, etamax), 0.5 * tol / max(np.sqrt(rout), 1e-300))
        if callback is not None:
            callback(x, res)
        if not np.isfinite(x, out=mask).all():
            raise FloatingPointError("Knight-Ruiz balancing produced non-finite scalings")
        yield
    return x, BalanceInfo(it, matvecs, res, res <= tol, zero_rows)


def _balance_residual(K, x, Kx, v, r, dead) -> float:
    """One product with ``K``: ``Kx = K x``, ``v = x (K x)`` and ``r = 1 - v`` on the live
    rows (in the given buffers); returns ``max |r|``."""
    Kx.fill(0.0)
    add_product(K, x, Kx)
    np.multiply(x, Kx, out=v)
    return _residual_of(v, r, dead)


def _residual_of(v, r, dead):
    """``r = 1 - v`` with 0 on the rows ``dead`` (in place); returns ``max |r|``."""
    np.subtract(1.0, v, out=r)
    r[dead] = 0.0
    return max(float(r.max()), -float(r.min())) if len(r) else 0.0


def sinkhorn_knopp(
    K,
    *,
    x0: np.ndarray | None = None,
    tol: float = 1e-10,
    maxiter: int = 10000,
    callback: Callable[[np.ndarray, float], object] | None = None,
    rowsum: np.ndarray | None = None,
) -> tuple[np.ndarray, BalanceInfo]:
    """Balance a symmetric nonnegative matrix by the symmetric Sinkhorn--Knopp iteration.

    Each sweep sets ``x <- x / sqrt(x * (K x))`` (the geometric mean of ``x`` and
    ``1 / (K x)``), which keeps the iterate symmetric; it converges linearly with
    rate ``(1 - lambda_min(W)) / 2``.

    Parameters
    ----------
    K : sparse matrix, ndarray or LinearOperator, shape (n, n)
        Symmetric and nonnegative.
    x0 : numpy.ndarray, shape (n,), optional
        Positive initial scaling; default ``1 / sqrt(K 1)``.
    tol : float
        Stop when ``max_i |x_i (K x)_i - 1| <= tol`` (keyword only).
    maxiter : int
        Sweeps at most (one product with ``K`` each).
    callback : callable, optional
        ``callback(x, residual)`` after every sweep.
    rowsum : numpy.ndarray, shape (n,), optional
        ``K @ 1`` if the caller already has it (saves one product).

    Returns
    -------
    x : numpy.ndarray, shape (n,)
    info : BalanceInfo
    """
    return drain(_sinkhorn_steps(K, x0, tol, maxiter, callback, rowsum))


def _sinkhorn_steps(K, x0, tol, maxiter, callback, rowsum, work=None):
    """The body of :func:`sinkhorn_knopp`; yields ``None`` after every sweep.

    With ``work`` every ``n``-vector is a buffer of it and the returned ``x`` is its
    buffer ``kr_x`` (overwritten by the next balancing with the same workspace).
    """
    x, live, zero_rows = _setup(K, x0, rowsum, work)
    n = len(x)
    dead = np.flatnonzero(~live) if zero_rows else np.zeros(0, np.intp)
    Kx, v, r, root = (_buffer(work, f"kr_{name}", n) for name in ("kx", "v", "rk", "tmp"))
    flat = _buffer(work, "kr_mask", n, bool)  # rows with x (K x) = 0: x = 0 there

    def product():
        return _balance_residual(K, x, Kx, v, r, dead)

    res = product()
    matvecs = 2 if rowsum is None else 1
    it = 0
    while res > tol and it < maxiter:
        it += 1
        # x <- x / sqrt(x (K x)); 0 on the rows where that is 0 (dead rows have x = 0)
        np.less_equal(v, 0.0, out=flat)
        np.sqrt(v, out=root)
        np.copyto(root, 1.0, where=flat)
        np.divide(x, root, out=x)
        np.copyto(x, 0.0, where=flat)
        res = product()
        matvecs += 1
        if callback is not None:
            callback(x, res)
        yield
    return x, BalanceInfo(it, matvecs, res, res <= tol, zero_rows)


BALANCERS = {"knight-ruiz": knight_ruiz, "sinkhorn": sinkhorn_knopp}
_STEPS = {"knight-ruiz": _knight_ruiz_steps, "sinkhorn": _sinkhorn_steps}


def balance(K, *, method: str = "knight-ruiz", **kwargs) -> tuple[np.ndarray, BalanceInfo]:
    """Dispatch to :func:`knight_ruiz` or :func:`sinkhorn_knopp` by name."""
    if method not in BALANCERS:
        raise ValueError(f"balancing method must be one of {', '.join(BALANCERS)}, got {method!r}")
    return BALANCERS[method](K, **kwargs)


def balance_steps(
    K,
    *,
    method: str = "knight-ruiz",
    x0: np.ndarray | None = None,
    tol: float = 1e-10,
    maxiter: int = 1000,
    rowsum: np.ndarray | None = None,
    work: Workspace | None = None,
) -> Generator[None, None, tuple[np.ndarray, BalanceInfo]]:
    """Generator form of :func:`balance`: yields ``None`` between products with ``K``.

    Parameters
    ----------
    K : sparse matrix, ndarray or LinearOperator, shape (n, n)
    method : {'knight-ruiz', 'sinkhorn'}
    x0, tol, maxiter, rowsum
        As for :func:`knight_ruiz` and :func:`sinkhorn_knopp`.
    work : Workspace, optional
        Both solvers take their vectors from these buffers; the returned ``x`` is then a
        buffer of ``work`` (copy it to keep it past the next balancing).

    Returns
    -------
    x : numpy.ndarray
    info : BalanceInfo
        The same as :func:`balance` with the same arguments; a caller that stops
        iterating simply abandons the run.
    """
    if method not in BALANCERS:
        raise ValueError(f"balancing method must be one of {', '.join(BALANCERS)}, got {method!r}")
    if method == "knight-ruiz":
        return (yield from _knight_ruiz_steps(K, x0, tol, maxiter, None, 0.1, 3.0, rowsum, work))
    return (yield from _sinkhorn_steps(K, x0, tol, maxiter, None, rowsum, work))
