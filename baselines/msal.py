"""Multiscale anisotropic Laplacian smoothing (method ``msal``).

After Huang & Ascher, *Fast denoising of surface meshes with intrinsic texture*, Inverse
Problems 24 (2008) 034003: implicit steps of an anisotropic Laplacian flow of the vertex
positions, whose edge-stopping is decided on the surface seen at a coarser scale -- the
*roughness scale* -- so that noise does not stop the diffusion and features do.  Each of
``iterations`` rounds

1. builds the coarse surface ``X~`` by an implicit isotropic step
   ``(D + rho^2 L) X~ = D X`` (uniform graph Laplacian ``L = D - A``; a diffusion over
   about ``roughness_scale = rho`` rings);
2. gives every edge ``ij`` an edge-stopping weight ``g = 1 / (1 + (t_ij / K)^2)`` with
   ``t_ij^2 = max over its two ends v of  e^T T_v e / tr T_v``, ``e`` the unit edge
   direction on ``X~`` and ``T_v`` the area-weighted tensor of the coarse face normals
   around ``v``: ``t`` is ~0 for an edge lying in the coarse tangent planes (flat parts,
   and along a crease) and large for an edge leaving them (across a crease), so the flow
   diffuses within smooth parts and along creases but not across them;
3. takes one implicit step ``(I + tau L_g) X_new = X`` with the weighted Laplacian
   ``L_g`` (uniform weights times ``g``, or cotangent weights times ``g`` with a lumped
   mass matrix), solved by conjugate gradients.  Boundary (and non-manifold) vertices
   are held in place, so that an open surface does not shrink from its rim.

What is the paper's and what is ours: the implicit anisotropic Laplacian with a
roughness scale is Huang & Ascher's; we could not consult the paper's discretisation of
the anisotropy, and the coarse-normal-tensor edge weight above is our own reading of
"stop across features, detected at the roughness scale".  Defaults were chosen by
measurement at 0.5 mean-edge-length normal noise on the CT bones and fandisk
(``docs/baselines-feature.md``).
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from carpal_denoise.baselines._common import cg_columns, unit_rows
from carpal_denoise.baselines._guided import (
    cotangent_weights,
    face_normals_areas,
    gather,
    mean_edge_length,
)
from carpal_denoise.registry import Method, Param, Progress

__all__ = ["edge_stopping", "iterate"]

_PAIRS = ((0, 0), (1, 1), (2, 2), (0, 1), (0, 2), (1, 2))


def _laplacian(weights: np.ndarray, topology, fixed=None) -> sp.csr_matrix:
    """``D - W`` for per-edge weights (CSR, ``n x n``); rows of ``fixed`` vertices zero."""
    A = topology.adjacency
    W = sp.csr_matrix((weights.take(A.data), A.indices, A.indptr), shape=A.shape)
    L = (sp.diags(np.asarray(W.sum(axis=1)).ravel()) - W).tocsr()
    if fixed is not None and fixed.any():
        L = (sp.diags((~fixed).astype(np.float64)) @ L).tocsr()
    return L


def _tangency(T: np.ndarray, trace: np.ndarray, e: np.ndarray) -> np.ndarray:
    """``sqrt(e^T T e / tr T)`` per row, for symmetric ``T`` stored as six components."""
    q = (
        T[:, 0] * e[:, 0] ** 2
        + T[:, 1] * e[:, 1] ** 2
        + T[:, 2] * e[:, 2] ** 2
        + 2.0 * (T[:, 3] * e[:, 0] * e[:, 1] + T[:, 4] * e[:, 0] * e[:, 2] + T[:, 5] * e[:, 1] * e[:, 2])
    )
    r = np.divide(q, trace, out=np.zeros_like(q), where=trace > 0)
    return np.sqrt(np.clip(r, 0.0, 1.0))


def edge_stopping(Xc: np.ndarray, F: np.ndarray, topology, K: float) -> np.ndarray:
    """Edge-stopping weight ``g = 1 / (1 + (t / K)^2)`` of every edge from a coarse surface.

    Parameters
    ----------
    Xc : numpy.ndarray, shape (n, 3)
        Coarse-scale vertex positions.
    F : numpy.ndarray, shape (m, 3)
    topology : carpal_denoise.mesh.topology.Topology
    K : float
        Threshold on ``t`` (the sine of the angle between an edge and the coarse
        tangent planes at its ends).

    Returns
    -------
    numpy.ndarray, shape (E,)
        In ``(0, 1]``; 1 for an edge in the tangent planes of both its ends.
    """
    E = topology.edges
    N, areas = face_normals_areas(Xc, F)
    outer = np.stack([N[:, a] * N[:, b] for a, b in _PAIRS], axis=1) * areas[:, None]
    T = topology.vertex_faces @ outer
    trace = T[:, 0] + T[:, 1] + T[:, 2]
    e = unit_rows(gather(Xc, E[:, 1]) - gather(Xc, E[:, 0]))
    t = np.maximum(
        _tangency(gather(T, E[:, 0]), trace.take(E[:, 0]), e),
        _tangency(gather(T, E[:, 1]), trace.take(E[:, 1]), e),
    )
    return 1.0 / (1.0 + (t / K) ** 2)


def _solve(A, X, fixed, M=None):
    """One implicit step ``A X_new = M X`` with boundary vertices held in place.

    With the rows of the fixed vertices removed from ``L``, ``A`` is not symmetric; the
    fixed vertices are moved to the right-hand side so that CG sees the SPD system of
    the free vertices.
    """
    A = A.tocsr()
    B = X if M is None else M @ X
    if not fixed.any():
        return cg_columns(A, B, X)[:2]
    free = ~fixed
    Aff = A[free][:, free]
    Afx = A[free][:, fixed]
    out = X.copy()
    out[free], its, _ = cg_columns(Aff.tocsr(), B[free] - Afx @ X[fixed], X[free])
    return out, its


def iterate(V, F, *, topology, iterations, time_step, roughness_scale, edge_stop, weights):
    """MSAL as a registry generator (see the module docstring).

    Parameters
    ----------
    V : numpy.ndarray, shape (n, 3)
    F : numpy.ndarray, shape (m, 3)
    topology : carpal_denoise.mesh.topology.Topology
    iterations : int
        Implicit steps.
    time_step : float
        ``tau`` of each implicit step (uniform weights: in units of one ring; cotangent
        weights: in squared mean edge lengths).
    roughness_scale : float
        ``rho``: the coarse surface is smoothed over about ``rho`` rings (0: no coarse
        scale, the edge-stopping is read on the noisy surface itself).
    edge_stop : float
        ``K`` of the edge-stopping function.
    weights : {'uniform', 'cotangent'}

    Yields
    ------
    Progress
        After every implicit step.

    Returns
    -------
    U : numpy.ndarray, shape (n, 3)
    info : dict
        ``iterations``, ``cg_iterations`` (largest count of one solve).
    """
    X = np.array(V, dtype=np.float64, copy=True)
    n = len(X)
    E = topology.edges
    ell = mean_edge_length(X, topology) or 1.0
    ones = np.ones(len(E))
    Lu = _laplacian(ones, topology)
    Du = sp.diags(np.maximum(topology.valence.astype(np.float64), 1.0))
    coarse_matrix = (Du + roughness_scale**2 * Lu).tocsr()
    fixed = topology.boundary_vertices
    total = int(iterations)
    worst = 0
    for k in range(total):
        if roughness_scale > 0:
            Xc, its, _ = cg_columns(coarse_matrix, Du @ X, X)
            worst = max(worst, its)
        else:
            Xc = X
        g = edge_stopping(Xc, F, topology, edge_stop)
        if weights == "cotangent":
            L = _laplacian(cotangent_weights(X, F, topology) * g, topology, fixed)
            mass = topology.vertex_faces @ (face_normals_areas(X, F)[1] / 3.0)
            mass = np.where(mass > 0, mass, ell**2)
            M = sp.diags(mass)
            X, its = _solve(M + (time_step * ell**2) * L, X, fixed, M)
        else:
            L = _laplacian(g, topology, fixed)
            X, its = _solve(sp.identity(n, format="csr") + time_step * L, X, fixed)
        worst = max(worst, its)
        yield Progress((k + 1) / total, f"anisotropic Laplacian step {k + 1}/{total}", k + 1)
    return X, {"iterations": total, "cg_iterations": int(worst)}


MSAL = Method(
    name="msal",
    label="Multiscale anisotropic Laplacian (Huang & Ascher 2008)",
    summary=(
        "Implicit anisotropic Laplacian flow of the vertices; diffusion is stopped "
        "across features detected on the surface smoothed to the roughness scale."
    ),
    iterate=iterate,
    params=(
        Param("iterations", 5, 1, 100, kind="int", help="implicit anisotropic steps"),
        Param("time_step", 0.3, 0.01, 10.0, scale="log", help="tau of each implicit step"),
        Param(
            "roughness_scale", 3.0, 0.0, 10.0,
            help="rings over which the coarse surface for feature detection is smoothed",
        ),
        Param(
            "edge_stop", 0.1, 0.01, 1.0, scale="log",
            help="edge-stopping threshold on the sine between edge and coarse tangent plane",
        ),
        Param(
            "weights", "uniform", kind="choice", choices=("uniform", "cotangent"),
            help="edge weights of the Laplacian, times the edge-stopping",
        ),
    ),
    presets={"default": {}, "cotangent": {"weights": "cotangent"}},
    reference=(
        "H. Huang, U. Ascher. Fast denoising of surface meshes with intrinsic "
        "texture. Inverse Problems 24(3):034003, 2008."
    ),
)
