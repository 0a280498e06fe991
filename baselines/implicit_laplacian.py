"""Implicit (backward Euler) Laplacian fairing, method ``implicit-laplacian``.

Each step solves ``(I + lam L) u = v`` for the three coordinates at once, with the
umbrella operator ``L = I - D^-1 A`` of the mesh graph (``A`` the vertex adjacency,
``D`` the valences): one backward Euler step of length ``lam`` of the diffusion
``du/dt = -L u`` (Desbrun, Meyer, Schroeder & Barr 1999, with uniform weights).  The
system is solved in its symmetric form ``(D + lam (D - A)) u = D v``, which is
symmetric positive definite, by Jacobi-preconditioned conjugate gradients on the three
coordinates at once (warm-started at the current coordinates; each coordinate stops at
relative residual ``rtol``).  The preconditioned matrix has its spectrum in
``[1, 1 + 2 lam]``, so CG converges in a few tens of iterations.

Why not ``scipy.sparse.linalg.cg`` or ``spsolve``: both give the same result (to ~1e-9
relative; ``spsolve`` is tested against), but ``cg`` takes its inner products through
OpenBLAS, which starts threads for long vectors; on a shared two-core machine that turned
a 0.06 s CPU job into 5-13 s of wall time on the 19k-vertex ulna.  This solver uses
sparse products and ``einsum`` only (no BLAS), and a sparse LU (``splu``) is about five
times slower than it on a 20k-vertex bone.

Vertices without an edge have ``D = 0``; their row is replaced by ``u_i = v_i``, so they
stay where they are.  The simplest global baseline: no feature preservation, shrinks.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from carpal_denoise.baselines._common import cg_columns
from carpal_denoise.mesh.validate import MeshError
from carpal_denoise.registry import Method, Param, Progress

__all__ = ["block_pcg", "fairing_matrix", "implicit_laplacian"]


def fairing_matrix(topology, lam: float) -> tuple[sp.csc_matrix, np.ndarray]:
    """The SPD matrix ``D + lam (D - A)`` (CSR) and the right-hand-side weights ``D``.

    Isolated vertices get ``D = 1`` (and no off-diagonal entry), i.e. ``u_i = v_i``.
    """
    A = topology.adjacency.copy()
    A.data = np.ones_like(A.data, dtype=np.float64)
    deg = np.asarray(A.sum(axis=1)).ravel()
    d = np.where(deg > 0, deg, 1.0)
    M = sp.diags(d + lam * deg) - lam * A
    return sp.csr_matrix(M), d


def implicit_laplacian(V, F, *, topology, lam, iterations, rtol=1e-10):
    """Backward Euler Laplacian fairing (registry generator).

    Parameters
    ----------
    V : numpy.ndarray, shape (n, 3)
        Noisy vertices (not modified).
    F : numpy.ndarray, shape (m, 3)
        Faces (only their edges matter).
    topology : carpal_denoise.mesh.topology.Topology
    lam : float
        Time step ``lambda`` of each implicit step (dimensionless: ``L`` is normalised).
    iterations : int
        Number of implicit steps, each solving with the previous result as ``v``.
    rtol : float
        CG stops when ``||M u - D v|| <= rtol * ||D v||`` for each coordinate.

    Yields
    ------
    Progress
        After every step.

    Returns
    -------
    U : numpy.ndarray, shape (n, 3)
    info : dict
        ``iterations`` (implicit steps); ``cg_iterations`` (total over the steps);
        ``residual`` (largest true relative residual of the last step); ``converged``.

    Raises
    ------
    MeshError
        If CG does not converge within ``10 n`` iterations (cannot happen for an SPD
        matrix in exact arithmetic; reported rather than hidden).
    """
    M, d = fairing_matrix(topology, float(lam))
    n = M.shape[0]
    U = np.array(V, dtype=np.float64, copy=True)
    residual, total = 0.0, 0
    for it in range(int(iterations)):
        B = d[:, None] * U
        U, used, residual = block_pcg(M, B, U, rtol=rtol, maxiter=10 * n + 10)
        total += used
        yield Progress((it + 1) / iterations, f"implicit step {it + 1}/{iterations}", it + 1)
    return U, {
        "iterations": int(iterations),
        "cg_iterations": total,
        "residual": residual,
        "converged": True,
    }


def block_pcg(M, B, X0, *, rtol=1e-10, maxiter=1000):
    """:func:`carpal_denoise.baselines._common.cg_columns` that raises if it stalls and reports the
    true residual.

    Parameters
    ----------
    M : scipy.sparse.csr_matrix, shape (n, n)
        Symmetric positive definite.
    B, X0 : numpy.ndarray, shape (n, k)
        Right-hand sides and initial guesses.
    rtol : float
        Column ``j`` stops (its iterate is frozen) once ``||B_j - M X_j|| <= rtol ||B_j||``
        (the recursively updated residual, as in ``scipy.sparse.linalg.cg``).
    maxiter : int

    Returns
    -------
    X : numpy.ndarray, shape (n, k)
    iterations : int
        Iterations until the last column stopped.
    residual : float
        Largest true relative residual ``||B_j - M X_j|| / ||B_j||`` at the end.

    Raises
    ------
    MeshError
        If some column has not converged after ``maxiter`` iterations.
    """
    X, k, converged = cg_columns(M, B, X0, rtol=rtol, maxiter=maxiter)
    if not converged:
        raise MeshError(f"implicit-laplacian: CG did not converge in {maxiter} iterations")
    bnorm = np.sqrt(np.einsum("ij,ij->j", B, B))
    R = B - M @ X
    true = np.sqrt(np.einsum("ij,ij->j", R, R))
    rel = np.divide(true, bnorm, out=np.zeros_like(true), where=bnorm > 0)
    return X, k, float(rel.max()) if len(rel) else 0.0


IMPLICIT_LAPLACIAN = Method(
    name="implicit-laplacian",
    label="Implicit Laplacian fairing",
    summary="Backward Euler steps (I + lam L) u = v of the umbrella Laplacian, "
    "solved by sparse preconditioned CG.",
    iterate=implicit_laplacian,
    params=(
        Param("lam", 3.0, 0.01, 1000.0, scale="log", help="time step of each implicit step"),
        Param("iterations", 3, 1, 50, kind="int", scale="log", help="number of implicit steps"),
    ),
    reference="Desbrun, Meyer, Schroeder, Barr. Implicit fairing of irregular meshes "
    "using diffusion and curvature flow. SIGGRAPH 1999.",
)
