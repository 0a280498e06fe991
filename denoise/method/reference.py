"""Algorithm 1 of Salim & Ben Hamza, written plainly to be read beside the paper.

This is the reference that the fast path (:mod:`carpal_denoise.method.algorithm`,
method ``ours``) is tested against.  Every step is one short function with the
paper's equation number; nothing is cached, reordered or done in place, and
``scipy.sparse`` is used only to hold the matrices.  ``docs/method.md`` maps every
equation to its function here and in the fast path, and repeats the readings that fix
the paper's ambiguities (the project's METHOD.md); the defaults of :func:`denoise` are
the ``paper`` preset.

Notation (paper, Section 3): ``v`` the noisy vertices, ``u`` the estimate, ``i ~ j``
the mesh edges, ``S = (s_ij)`` the kernel similarities, ``K`` the kernel matrix,
``C^{-1/2} = X = diag(x)`` the balancing scaling, ``W = X K X`` the doubly stochastic
filter, ``L = I - W`` the normalized Laplacian.

Vertices without an edge are left where they are and take no part in the system.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from carpal_denoise.mesh.validate import as_mesh

__all__ = [
    "MAD_SCALE",
    "edges_of",
    "neighbours_of",
    "bandwidth",
    "similarity",
    "kernel_matrix",
    "weighted_degree",
    "balance",
    "laplacian",
    "data_and_smoothness_weights",
    "conjugate_gradient",
    "solve_step",
    "denoise",
]

#: Consistency constant of the MAD for normally distributed data (Eq. 17).
MAD_SCALE = 1.4826


def edges_of(F: np.ndarray) -> np.ndarray:
    """The graph of the mesh: its undirected edges ``(i, j)``, ``i < j``, each once.

    Parameters
    ----------
    F : numpy.ndarray, shape (m, 3)
        Triangles.

    Returns
    -------
    numpy.ndarray, shape (E, 2)
    """
    pairs = np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]])
    pairs = np.sort(pairs, axis=1)
    pairs = pairs[pairs[:, 0] != pairs[:, 1]]  # a degenerate triangle's repeated corner
    return np.unique(pairs, axis=0)


def neighbours_of(E: np.ndarray, n: int) -> list[np.ndarray]:
    """The 1-ring ``{j : j ~ i}`` of every vertex ``i``."""
    ring: list[list[int]] = [[] for _ in range(n)]
    for i, j in E:
        ring[i].append(j)
        ring[j].append(i)
    return [np.array(r, dtype=np.int64) for r in ring]


def bandwidth(U: np.ndarray, ring: list[np.ndarray], E: np.ndarray, rule: str = "paper-sum") -> float:
    """Kernel bandwidth ``h`` of Eq. 17 from the current estimate ``U``.

    ``MAD_i = median_j | x_j - median(x) |`` with ``x_j = ||u_i - u_j||`` over the
    1-ring of ``i`` (an even count takes the mean of the two middle values).

    Parameters
    ----------
    U : numpy.ndarray, shape (n, 3)
    ring : list of numpy.ndarray
        :func:`neighbours_of`.
    E : numpy.ndarray, shape (E, 2)
        The edges (for ``rule='mean-edge'``).
    rule : {'paper-sum', 'mean', 'median', 'mean-edge'}
        ``paper-sum`` is Eq. 17 as printed, ``h = 1.4826 * sum_i MAD_i``; ``mean`` and
        ``median`` replace the sum by the mean or median of the ``MAD_i``;
        ``mean-edge`` is the mean edge length.
    """
    if rule == "mean-edge":
        return float(np.linalg.norm(U[E[:, 0]] - U[E[:, 1]], axis=1).mean())
    mad = []
    for i, js in enumerate(ring):
        if len(js) == 0:
            continue  # an isolated vertex has no 1-ring
        x = np.linalg.norm(U[js] - U[i], axis=1)
        mad.append(np.median(np.abs(x - np.median(x))))
    mad = np.array(mad)
    if rule == "paper-sum":
        return MAD_SCALE * float(mad.sum())  # Eq. (17)
    if rule == "mean":
        return MAD_SCALE * float(mad.mean())
    if rule == "median":
        return MAD_SCALE * float(np.median(mad))
    raise ValueError(f"unknown bandwidth rule {rule!r}")


def similarity(U: np.ndarray, E: np.ndarray, h: float) -> np.ndarray:
    """``s_ij = exp(-||u_i - u_j||^2 / (2 h^2))`` on every edge, Eq. (10).

    ``h = 0`` is the limit ``h -> 0``: 1 for an edge of length 0, else 0.
    """
    d2 = np.sum((U[E[:, 0]] - U[E[:, 1]]) ** 2, axis=1)
    if h == 0:
        return (d2 == 0).astype(float)
    return np.exp(-d2 / (2.0 * h * h))


def kernel_matrix(s: np.ndarray, E: np.ndarray, n: int, *, self_loops: bool = True) -> sp.csr_matrix:
    """``K = (S + S^T) / 2``, Eq. (11), with ``K_ii = 1`` when ``self_loops`` (Eq. 1's ``w_ii``).

    ``S`` holds ``s_ij`` at ``(i, j)`` for every edge ``i < j`` and ``s_ji = s_ij`` at
    ``(j, i)`` (Eq. 10 is symmetric), so ``K = S`` off the diagonal.
    """
    i, j = E[:, 0], E[:, 1]
    S = sp.coo_matrix((np.concatenate([s, s]), (np.concatenate([i, j]), np.concatenate([j, i]))),
                      shape=(n, n)).tocsr()
    K = (S + S.T) / 2.0  # Eq. (11)
    if self_loops:
        K = K + sp.identity(n, format="csr")
    return sp.csr_matrix(K)


def weighted_degree(s: np.ndarray, E: np.ndarray, n: int) -> np.ndarray:
    """``d_i = sum_{j ~ i} s_ij``: the degree of ``K`` without its diagonal."""
    d = np.zeros(n)
    np.add.at(d, E[:, 0], s)
    np.add.at(d, E[:, 1], s)
    return d


def balance(K: sp.csr_matrix, *, tol: float = 1e-10, maxiter: int = 100000) -> np.ndarray:
    """Symmetric Sinkhorn--Knopp balancing of ``K``, Eq. (12).

    Finds ``x > 0`` with ``x_i (K x)_i = 1`` for every row, so that ``W = X K X`` is
    doubly stochastic (``C^{-1/2} = X``).  Each sweep replaces ``x`` by the geometric
    mean of ``x`` and ``1 / (K x)``, ``x <- sqrt(x / (K x))``; it stops when
    ``max_i |x_i (K x)_i - 1| <= tol``.  A row of ``K`` that sums to zero gets
    ``x_i = 0`` and is left out.

    Returns
    -------
    numpy.ndarray, shape (n,)

    Raises
    ------
    RuntimeError
        Not balanced within ``maxiter`` sweeps.
    """
    live = np.asarray(K.sum(axis=1)).ravel() > 0
    x = np.where(live, 1.0, 0.0)
    for _ in range(maxiter):
        Kx = K @ x
        if np.abs(x[live] * Kx[live] - 1.0).max(initial=0.0) <= tol:
            return x
        x = np.where(live, np.sqrt(np.divide(x, Kx, out=np.zeros_like(x), where=live)), 0.0)
    raise RuntimeError(f"Sinkhorn balancing did not reach {tol:g} in {maxiter} sweeps")


def laplacian(K: sp.csr_matrix, x: np.ndarray) -> sp.csr_matrix:
    """``L = I - W``, ``W = C^{-1/2} K C^{-1/2} = X K X``, Eqs. (12)-(13).

    A vertex whose row of ``K`` is zero (``x_i = 0``) gets a zero row of ``L``, so the
    solve leaves it where the right-hand side puts it.
    """
    n = K.shape[0]
    X = sp.diags(x)
    W = X @ K @ X  # Eq. (12)
    dead = (x == 0).astype(float)
    return sp.csr_matrix(sp.identity(n) - W - sp.diags(dead))  # Eq. (13)


def data_and_smoothness_weights(d: np.ndarray) -> tuple[float, float]:
    """``alpha = 1 / d_min`` and ``beta = 1 / d_max`` (Section 4, implementation details).

    Over the vertices with a positive weighted degree ``d`` (:func:`weighted_degree`);
    ``(0, 0)`` when there is none.
    """
    pos = d[d > 0]
    if len(pos) == 0:
        return 0.0, 0.0
    return 1.0 / float(pos.min()), 1.0 / float(pos.max())


def conjugate_gradient(A: sp.csr_matrix, b: np.ndarray, x0: np.ndarray, *, rtol: float = 1e-10,
                       maxiter: int = 1000) -> np.ndarray:
    """The textbook conjugate-gradient method for one symmetric positive-definite system.

    Starts at ``x0`` and stops at the relative residual ``||b - A x|| <= rtol ||b||``.

    Raises
    ------
    RuntimeError
        Not converged within ``maxiter`` iterations.
    """
    x = x0.copy()
    r = b - A @ x
    p = r.copy()
    rr = r @ r
    target = (rtol * np.linalg.norm(b)) ** 2
    for _ in range(maxiter + 1):
        if rr <= target:
            return x
        Ap = A @ p
        step = rr / (p @ Ap)
        x = x + step * p
        r = r - step * Ap
        rr, rr_old = r @ r, rr
        p = r + (rr / rr_old) * p
    raise RuntimeError(f"CG did not reach {rtol:g} in {maxiter} iterations")


def solve_step(L: sp.csr_matrix, alpha: float, beta: float, v: np.ndarray, u0: np.ndarray, *,
               rtol: float = 1e-10, maxiter: int = 1000) -> np.ndarray:
    """One inner solve: ``(I + (alpha + beta) L) u = (I + alpha L) v``, Eq. (16).

    The minimizer of ``||v - u||^2_{I + alpha L} + beta ||u||^2_L`` (Eqs. 14-15), by CG
    from ``u0`` for the x, y and z coordinates one after the other.
    """
    n = L.shape[0]
    I = sp.identity(n, format="csr")
    A = I + (alpha + beta) * L
    b = (I + alpha * L) @ v
    columns = [conjugate_gradient(A, b[:, c], u0[:, c], rtol=rtol, maxiter=maxiter) for c in range(3)]
    return np.stack(columns, axis=1)


def denoise(
    V,
    F,
    *,
    outer_iterations: int = 5,
    self_loops: bool = True,
    bandwidth_rule: str = "paper-sum",
    h: float | None = None,
    rhs: str = "input",
    alpha: float | None = None,
    beta: float | None = None,
    sinkhorn_tol: float = 1e-10,
    cg_tol: float = 1e-10,
    cg_maxiter: int = 1000,
) -> np.ndarray:
    """Algorithm 1, *Feature-Preserving Mesh Denoising*; the defaults are the ``paper`` preset.

    Parameters
    ----------
    V : array_like, shape (n, 3)
        The noisy graph signal ``v`` (not modified).
    F : array_like, shape (m, 3)
        Triangles: the graph is their edges.
    outer_iterations : int
        Passes of the loop (lines 3-10); the paper's "not converged" is read as 5 passes.
    self_loops : bool
        ``K_ii = 1`` (METHOD.md); ``False`` drops the diagonal.
    bandwidth_rule : str
        How ``h`` follows from ``u^(k)`` (:func:`bandwidth`; Eq. 17 as printed by default).
    h : float, optional
        A fixed bandwidth instead of the rule.
    rhs : {'input', 'previous'}
        The signal on the right of Eq. 16: the noisy input ``v`` in every pass (as
        printed) or the previous estimate ``u^(k)``.
    alpha, beta : float, optional
        Fixed weights instead of ``1/d_min`` and ``1/d_max`` of every pass.
    sinkhorn_tol, cg_tol, cg_maxiter
        Stopping rules of the balancing (:func:`balance`) and of CG (:func:`conjugate_gradient`).

    Returns
    -------
    numpy.ndarray, shape (n, 3)
        The estimate ``u*``, a new array.
    """
    V, F = as_mesh(V, F)
    E_all = edges_of(F)
    # the system: vertices with at least one edge, renumbered 0..n_active-1
    active = np.unique(E_all)
    local = np.full(len(V), -1)
    local[active] = np.arange(len(active))
    E = local[E_all]
    n = len(active)
    ring = neighbours_of(E, n)
    v = V[active]
    u = v.copy()  # line 1: u^(0) = v
    for _k in range(outer_iterations):  # lines 2-3, 9-10
        # line 4: the kernel from u^(k), Eqs. (10)-(11) with h from Eq. (17)
        h_k = bandwidth(u, ring, E, bandwidth_rule) if h is None else float(h)
        s = similarity(u, E, h_k)
        K = kernel_matrix(s, E, n, self_loops=self_loops)
        # line 5: Sinkhorn balancing, Eq. (12)
        x = balance(K, tol=sinkhorn_tol)
        # line 6: L = I - C^{-1/2} K C^{-1/2}, Eq. (13)
        L = laplacian(K, x)
        a, b = data_and_smoothness_weights(weighted_degree(s, E, n))
        a = a if alpha is None else float(alpha)
        b = b if beta is None else float(beta)
        # line 7: solve Eq. (16) by CG from u^(k); line 8: u* = u^(k+1)
        signal = v if rhs == "input" else u
        u = solve_step(L, a, b, signal, u, rtol=cg_tol, maxiter=cg_maxiter)
    U = V.copy()
    U[active] = u
    return U
