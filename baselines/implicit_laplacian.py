"""Implicit (backward Euler) Laplacian fairing, method ``implicit-laplacian``.

Each step solves ``(I + lam L) u = v`` for the three coordinates at once, with the
umbrella operator ``L = I - D^-1 A`` of the mesh graph (``A`` the vertex adjacency,
``D`` the valences): one backward Euler step of length ``lam`` of the diffusion
``du/dt = -L u`` (Desbrun, Meyer, Schroeder & Barr 1999, with uniform weights).  The
system is solved in its symmetric form ``(D + lam (D - A)) u = D v``, which is
symmetric positive definite, by Jacobi-preconditioned conjugate gradients
(``scipy.sparse.linalg.cg``, warm-started at the current coordinates, relative residual
``rtol``).  The preconditioned matrix has its spectrum in ``[1, 1 + 2 lam]``, so CG
converges in a few tens of iterations; on a 20k-vertex bone this is several times faster
than a sparse LU factorisation (``splu``/``spsolve``), which gives the same result to
``~1e-9`` relative.

Vertices without an edge have ``D = 0``; their row is replaced by ``u_i = v_i``, so they
stay where they are.  The simplest global baseline: no feature preservation, shrinks.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from denoise.mesh import MeshError
from denoise.registry import Method, Param, Progress, register

__all__ = ["implicit_laplacian", "fairing_matrix"]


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
    topology : denoise.geometry.Topology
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
        ``iterations`` (implicit steps); ``cg_iterations`` (total over steps and
        coordinates); ``residual`` (largest relative residual of the last step);
        ``converged``.

    Raises
    ------
    MeshError
        If CG does not converge within ``10 n`` iterations (cannot happen for an SPD
        matrix in exact arithmetic; reported rather than hidden).
    """
    M, d = fairing_matrix(topology, float(lam))
    diag = M.diagonal()
    precond = spla.LinearOperator(M.shape, matvec=lambda x: x / diag, dtype=np.float64)
    n = M.shape[0]
    U = np.array(V, dtype=np.float64, copy=True)
    residual, total = 0.0, 0
    for it in range(int(iterations)):
        B = d[:, None] * U
        out = np.empty_like(U)
        residual = 0.0
        for k in range(3):
            count = [0]

            def tick(_x, count=count):
                count[0] += 1

            x, info = spla.cg(
                M, B[:, k], x0=U[:, k], rtol=rtol, atol=0.0, maxiter=10 * n,
                M=precond, callback=tick,
            )
            if info != 0:
                raise MeshError(f"implicit-laplacian: CG did not converge (info={info})")
            total += count[0]
            scale = np.linalg.norm(B[:, k])
            if scale > 0:
                residual = max(residual, float(np.linalg.norm(M @ x - B[:, k]) / scale))
            out[:, k] = x
        U = out
        yield Progress((it + 1) / iterations, f"implicit step {it + 1}/{iterations}", it + 1)
    return U, {
        "iterations": int(iterations),
        "cg_iterations": total,
        "residual": residual,
        "converged": True,
    }


register(
    Method(
        name="implicit-laplacian",
        label="Implicit Laplacian fairing",
        summary="Backward Euler steps (I + lam L) u = v of the umbrella Laplacian, "
        "solved by sparse CG.",
        iterate=implicit_laplacian,
        params=(
            Param("lam", 3.0, 0.01, 1000.0, scale="log", help="time step of each implicit step"),
            Param("iterations", 3, 1, 50, kind="int", scale="log", help="number of implicit steps"),
        ),
        reference="Desbrun, Meyer, Schroeder, Barr. Implicit fairing of irregular meshes "
        "using diffusion and curvature flow. SIGGRAPH 1999.",
    )
)
