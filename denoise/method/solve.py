"""Conjugate gradients for several right-hand sides at once (paper Eq. 16).

:func:`cg` solves ``A X = B`` for all columns of ``B`` together (the three
coordinates of a mesh).  The interface follows :func:`scipy.sparse.linalg.cg`:
keyword-only tolerances, a per-iteration callback and ``(x, info)`` returned.
:func:`cg_block_steps` is the same iteration as a generator on ``(n, k)`` arrays, for
callers that must be able to stop a long solve.

The iteration is CG on the block-diagonal system ``diag(A, ..., A) vec(X) = vec(B)``
with column ``j`` weighted by ``1 / |b_j|^2`` in the inner product (so that every
column counts relative to its own bound): one step length and one direction update
for all columns.  Each iteration is then one product ``A @ P`` with the ``(n, k)``
block of directions (a sparse matrix is read once, not ``k`` times; each column's
values are exactly those of a product with that column alone) and three BLAS
``axpy`` updates of whole blocks.  The stopping rule is per column, on the
unpreconditioned residual: the run stops when *every* column has
``|r_j| <= max(rtol |b_j|, atol)``.  Since ``A`` is the same for every column, the
shared Krylov polynomial needs as many iterations as the slowest column alone (the
same counts on the CT bones and the 618k mesh); columns that met their bound earlier
keep improving rather than being frozen.
"""

from __future__ import annotations

import threading
import weakref
from collections.abc import Callable, Generator
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np
from scipy.linalg.blas import daxpy, ddot, dscal

try:  # the kernels behind scipy's CSR products (Y += A X), for products into a buffer
    from scipy.sparse._sparsetools import csr_matvec as _csr_matvec
    from scipy.sparse._sparsetools import csr_matvecs as _csr_matvecs
except ImportError:  # pragma: no cover - another scipy layout: add_product uses A @ X
    _csr_matvec = _csr_matvecs = None

__all__ = ["CGInfo", "Workspace", "add_product", "cg", "cg_block_steps"]

from carpal_denoise.runtime import product_threads

#: Rows per block of the views of :class:`_Columns`.
_BLOCK_ROWS = 128

#: Stored entries from which :func:`add_product` splits a CSR product over threads
#: (below it the hand-off costs more than it saves).
SPLIT_MIN_NNZ = 1_000_000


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


class _Columns:
    """Column sums of products of C-contiguous ``(n, k)`` arrays.

    The first ``n - n % 128`` rows are viewed as ``(n // 128, 128 k)`` rows and the
    last rows as they are: ``einsum`` over ``(n, k)`` itself would run its inner loop
    ``n`` times over ``k`` numbers, several times slower.
    """

    def __init__(self, n: int, k: int):
        self.k = k
        self.m = n - n % _BLOCK_ROWS

    def dots(self, X: np.ndarray, Y: np.ndarray) -> np.ndarray:
        """``(X * Y).sum(axis=0)``, shape ``(k,)``."""
        m, k = self.m, self.k
        d = np.einsum("ij,ij->j", X[:m].reshape(-1, k * _BLOCK_ROWS),
                      Y[:m].reshape(-1, k * _BLOCK_ROWS)).reshape(_BLOCK_ROWS, k).sum(axis=0)
        d += np.einsum("ij,ij->j", X[m:], Y[m:])
        return d


class Workspace:
    """Named float64 work buffers that live across calls (owned by one solver).

    :meth:`get` returns the buffer of a name, allocated once and the same array on
    every later call with the same shape; with ``prefault`` a new buffer is written
    at once (so that its pages are faulted in then, not in a timed run).  Callers
    write every entry they read: a buffer carries no state from one use to the next.
    Not thread safe: one user at a time.

    Parameters
    ----------
    prefault : bool
        Write new buffers when they are allocated (``np.empty`` and ``np.zeros`` map
        pages lazily); off, the pages are faulted where first written.
    """

    def __init__(self, prefault: bool = True):
        self._buffers: dict[str, np.ndarray] = {}
        self.prefault = prefault

    def get(self, name: str, shape, dtype=np.float64) -> np.ndarray:
        """The buffer ``name`` with this shape and dtype (C-contiguous, contents arbitrary)."""
        shape = (shape,) if np.ndim(shape) == 0 else tuple(shape)
        buf = self._buffers.get(name)
        if buf is None or buf.shape != shape or buf.dtype != dtype:
            buf = np.empty(shape, dtype=dtype)
            if self.prefault:
                buf.fill(0)  # np.zeros would map lazily; this faults the pages now
            self._buffers[name] = buf
        return buf

    @property
    def nbytes(self) -> int:
        """Bytes held by all buffers."""
        return sum(b.nbytes for b in self._buffers.values())


def _buffer(work: Workspace | None, name: str, shape, dtype=np.float64) -> np.ndarray:
    """``work.get(name, shape, dtype)``, or a new uninitialised array without a workspace."""
    return np.empty(shape, dtype=dtype) if work is None else work.get(name, shape, dtype)


def add_product(A, X: np.ndarray, out: np.ndarray) -> np.ndarray:
    """``out += A @ X`` in place; returns ``out`` (float64, C-contiguous, like ``X``).

    For a float64 CSR matrix this is scipy's own CSR product kernel (the one behind
    ``A @ X``) writing into ``out``, so that a solver reuses one output buffer
    instead of a new (page-faulted) array per product; ``out`` zeroed first gives
    exactly ``A @ X``.  A matrix with at least :data:`SPLIT_MIN_NNZ` stored entries is
    split into row blocks of equal size run in :func:`carpal_denoise.runtime.product_threads`
    threads (bit-identical: each row is summed by one thread in the same order).  Any
    other ``A`` goes through ``A @ X``.
    """
    if (_csr_matvec is not None and getattr(A, "format", None) == "csr"
            and A.dtype == np.float64 and A.indptr.dtype == A.indices.dtype
            and X.dtype == np.float64 and X.flags.c_contiguous):
        threads = product_threads() if A.nnz >= SPLIT_MIN_NNZ else 1
        if threads == 1:
            _csr_rows(A.indptr, A.indices, A.data, A.shape[1], X, out)
            return out
        parts = [(ptr, A.indices[lo:hi], A.data[lo:hi], X, out[r0:r1])
                 for ptr, lo, hi, r0, r1 in _row_split(A.indptr, threads)]
        pool = _pool(threads - 1)
        pending = [pool.submit(_csr_rows, *part[:3], A.shape[1], *part[3:]) for part in parts[1:]]
        _csr_rows(*parts[0][:3], A.shape[1], *parts[0][3:])
        for job in pending:
            job.result()
        return out
    out += np.asarray(A @ X).reshape(out.shape)
    return out


def _csr_rows(indptr, indices, data, n_col, X, out):
    """``out += M X`` for the CSR rows ``(indptr, indices, data)``; scipy's kernel
    releases the GIL, so row blocks can run in threads."""
    n_row = len(indptr) - 1
    if X.ndim == 1:
        _csr_matvec(n_row, n_col, indptr, indices, data, X, out)
    else:
        _csr_matvecs(n_row, n_col, X.shape[1], indptr, indices, data, X.reshape(-1),
                     out.reshape(-1))


_SPLITS: dict[tuple[int, int], tuple] = {}
_POOL: dict[int, ThreadPoolExecutor] = {}
_POOL_LOCK = threading.Lock()


def _row_split(indptr: np.ndarray, parts: int) -> list[tuple]:
    """Row blocks of about equal stored entries: ``(indptr, lo, hi, row0, row1)`` each,
    the block's ``indptr`` rebased to 0.  Cached per ``indptr`` array (the CSR
    patterns of a solver are built once and reused)."""
    key = (id(indptr), parts)
    hit = _SPLITS.get(key)
    if hit is not None and hit[0]() is indptr:
        return hit[1]
    nnz = int(indptr[-1])
    cuts = [0, *np.searchsorted(indptr, [nnz * k // parts for k in range(1, parts)]).tolist(),
            len(indptr) - 1]
    blocks = []
    for r0, r1 in zip(cuts[:-1], cuts[1:], strict=True):
        lo, hi = int(indptr[r0]), int(indptr[r1])
        blocks.append((indptr[r0:r1 + 1] - indptr.dtype.type(lo), lo, hi, r0, r1))
    _SPLITS[key] = (weakref.ref(indptr), blocks)
    if len(_SPLITS) > 64:  # patterns of meshes no longer in use
        for k in [k for k, (ref, _) in _SPLITS.items() if ref() is None]:
            del _SPLITS[k]
    return blocks


def _pool(workers: int) -> ThreadPoolExecutor:
    with _POOL_LOCK:
        pool = _POOL.get(workers)
        if pool is None:
            pool = _POOL[workers] = ThreadPoolExecutor(workers, thread_name_prefix="csr-product")
        return pool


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
        Symmetric positive definite; only ``A @ P`` with ``P`` of shape ``(n, k)`` is
        used.
    B : numpy.ndarray, shape (n,) or (n, k)
        Right-hand sides.
    x0 : numpy.ndarray, optional
        Initial guess, same shape as ``B`` (default zeros).  Not modified.
    rtol, atol : float
        Column ``j`` has converged when ``|r_j| <= max(rtol * |b_j|, atol)`` with
        ``r_j`` the CG residual of that column (keyword only); the run stops when all
        have converged (at the first such iterate) or after ``maxiter`` iterations.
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
    done by :func:`cg_block_steps`.
    """
    B = np.asarray(B, dtype=np.float64)
    vector = B.ndim == 1
    B2 = B[:, None] if vector else B
    X0 = None
    if x0 is not None:
        X0 = np.asarray(x0, dtype=np.float64).reshape(B2.shape)
    cb = None
    if callback is not None:
        def cb(X):
            callback(X[:, 0].copy() if vector else X.copy())
    gen = cg_block_steps(A, B2, X0, rtol=rtol, atol=atol, maxiter=maxiter, callback=cb)
    while True:
        try:
            next(gen)
        except StopIteration as stop:
            X, info = stop.value
            break
    return (X[:, 0].copy() if vector else X), info


def cg_block_steps(
    A,
    B: np.ndarray,
    X0: np.ndarray | None = None,
    *,
    R0: np.ndarray | None = None,
    overwrite_r0: bool = False,
    rtol: float = 1e-10,
    atol: float = 0.0,
    maxiter: int | None = None,
    callback: Callable[[np.ndarray], object] | None = None,
    yield_every: int = 0,
    work: Workspace | None = None,
    x_name: str = "cg_x",
    true_residual: bool = True,
    ftol: float | None = None,
) -> Generator[int, None, tuple[np.ndarray, CGInfo]]:
    """Generator form of :func:`cg` on ``(n, k)`` arrays; returns ``(X, info)``.

    Parameters
    ----------
    A : sparse matrix, ndarray or LinearOperator, shape (n, n)
        Symmetric positive definite; one product ``A @ P`` with the ``(n, k)`` block
        of directions per iteration.
    B : numpy.ndarray, shape (n, k)
        One right-hand side per column.
    X0 : numpy.ndarray, shape (n, k), optional
        Initial guess (default zeros); not modified.
    R0 : numpy.ndarray, shape (n, k), optional
        ``B - A X0`` if the caller already has it (saves one product); not modified
        unless ``overwrite_r0``.  Ignored without ``X0``.
    overwrite_r0 : bool
        ``R0`` (C-contiguous float64) may be used as the residual buffer, saving a copy.
    rtol, atol, maxiter
        As in :func:`cg`: the run stops at the first iterate where every column has
        ``|r_j| <= max(rtol |b_j|, atol)``.
    callback : callable, optional
        ``callback(X)`` after every iteration with the ``(n, k)`` iterate itself (do
        not keep or modify it).
    yield_every : int
        Yield 0 once set up, then the iteration count after every ``yield_every``
        iterations (0: never yield),
        so that a caller can stop a long solve between two of them.
    work : Workspace, optional
        Take the iterate, residual, direction and product blocks from these buffers
        instead of new arrays; ``X`` is then the buffer ``x_name`` (``X0`` and ``R0``
        must not be that buffer), overwritten by the next solve that uses the name.
    x_name : str
        Name of the iterate's buffer in ``work``.
    ftol : float, optional
        Also stop once the Frobenius norm of the whole residual block is ``<= ftol``
        and ``<= |R0| / 10`` (at least a tenth of the initial residual is removed).
        With it the inner product is the plain one (every column weighted 1), so the
        iterates are equivariant under rotations of the columns, as this bound is.
    true_residual : bool
        Recompute the residual ``B - A X`` at the end for ``info.residual`` (one more
        product); ``False`` reports the recursive residual the stopping rule used.

    Yields
    ------
    int
        Iterations done so far.

    Returns
    -------
    X : numpy.ndarray, shape (n, k)
    info : CGInfo

    Notes
    -----
    One CG on all columns together (module docstring): ``alpha = (r, r)_w / (p, A p)_w``
    and ``beta`` with the weighted inner product ``(u, v)_w = sum_j u_j . v_j /
    |b_j|^2`` (``|r0_j|`` where ``b_j = 0``, 1 where both vanish).  It stops at the
    first iterate at which every column's recursive residual meets its bound, or on
    a breakdown (``(p, A p)_w <= 0``: ``A`` not positive definite), or after
    ``maxiter`` iterations.  The updates are BLAS ``daxpy``/``dscal`` calls:
    elementwise, so their values do not depend on the number of BLAS threads.
    """
    B = np.ascontiguousarray(B, dtype=np.float64)
    if B.ndim != 2:
        raise ValueError(f"B should have shape (n, k), shape is {B.shape}")
    n, k = B.shape
    if A.shape != (n, n):
        raise ValueError(f"A has shape {A.shape}, B has {n} rows")
    if k == 0:
        return np.zeros((n, 0)), CGInfo(0, np.zeros(0), True)
    cols = _Columns(n, k)
    X = _buffer(work, x_name, (n, k))
    R = None
    if X0 is None:
        X.fill(0.0)
    else:
        np.copyto(X, np.asarray(X0, dtype=np.float64).reshape(n, k))
        if R0 is not None and overwrite_r0:
            R = np.array(R0, dtype=np.float64, order="C", copy=None).reshape(n, k)
    if R is None:
        R = _buffer(work, "cg_r", (n, k))
        if X0 is None:
            np.copyto(R, B)
        elif R0 is not None:
            np.copyto(R, np.asarray(R0, dtype=np.float64).reshape(n, k))
        else:
            R.fill(0.0)
            add_product(A, X, R)
            np.subtract(B, R, out=R)  # B - A X
    if maxiter is None:
        maxiter = 10 * n
    bnorm = np.sqrt(cols.dots(B, B))
    bound = np.maximum(rtol * bnorm, atol)
    rr_cols = cols.dots(R, R)
    size = np.where(bnorm > 0, bnorm, np.sqrt(rr_cols))
    weight = 1.0 / np.where(size > 0, size, 1.0) ** 2
    if ftol is not None:
        weight = np.ones(k)
    # the whole-block bound, never above a tenth of the initial residual: a solve whose
    # start already meets ftol still takes its step (no stall of many small steps)
    ftol2 = -1.0 if ftol is None else min(float(ftol) ** 2, 0.01 * float(rr_cols.sum()))
    rr = float(weight @ rr_cols)
    P = _buffer(work, "cg_p", (n, k))
    np.copyto(P, R)
    # flat views for the BLAS updates: daxpy and dscal update a C-contiguous float64
    # argument in place
    x, r, p = X.reshape(-1), R.reshape(-1), P.reshape(-1)
    Q = _buffer(work, "cg_q", (n, k))  # A P, one buffer for every iteration
    it = 0
    if yield_every:
        yield 0  # the set-up (a product and passes over the blocks) is done

    def unconverged(rr_cols):
        return bool(np.any(np.sqrt(rr_cols) > bound)) and not rr_cols.sum() <= ftol2

    if ftol is not None:
        # plain inner product: one BLAS dot per update on the flat blocks; the per-column
        # bounds are checked only once the whole residual could meet all of them
        q = Q.reshape(-1)
        bound2 = float((bound**2).sum())
        rr = float(rr_cols.sum())
        done = not unconverged(rr_cols)
        while not done and it < maxiter:
            it += 1
            Q.fill(0.0)
            add_product(A, P, Q)
            pq = ddot(p, q)
            if not pq > 0:
                break
            a = rr / pq
            daxpy(p, x, a=a)
            daxpy(q, r, a=-a)
            rr_new = ddot(r, r)
            dscal(rr_new / rr, p)
            daxpy(r, p)
            rr = rr_new
            done = rr <= ftol2 or (rr <= bound2 and not unconverged(cols.dots(R, R)))
            if callback is not None:
                callback(X)
            if yield_every and it % yield_every == 0 and not done:
                yield it
        rr_cols = cols.dots(R, R)
    else:
        while unconverged(rr_cols) and it < maxiter:
            it += 1
            Q.fill(0.0)
            add_product(A, P, Q)
            pq = float(weight @ cols.dots(P, Q))
            if not pq > 0:  # breakdown: A not positive definite on these directions
                break
            a = rr / pq
            daxpy(p, x, a=a)
            daxpy(Q.reshape(-1), r, a=-a)
            rr_cols = cols.dots(R, R)
            rr_new = float(weight @ rr_cols)
            dscal(rr_new / rr, p)
            daxpy(r, p)
            rr = rr_new
            if callback is not None:
                callback(X)
            if yield_every and it % yield_every == 0 and unconverged(rr_cols):
                yield it
        done = not unconverged(rr_cols)
    if true_residual:
        res = add_product(A, X, np.negative(B, out=Q))  # A X - B
        rnorm = np.sqrt(cols.dots(res, res))
    else:
        rnorm = np.sqrt(rr_cols)
    rel = np.divide(rnorm, bnorm, out=rnorm.copy(), where=bnorm > 0)
    return X, CGInfo(it, rel, done)
