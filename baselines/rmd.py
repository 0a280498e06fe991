"""Robust and high-fidelity mesh denoising (method ``rmd``).

Yadav, Reitebuch & Polthier, *Robust and High Fidelity Mesh Denoising*, IEEE TVCG
25(6), 2019 (online 2018, doi:10.1109/TVCG.2018.2828818).  Two stages, repeated
``iterations`` times:

1. **Face normals**: bilateral normal filtering in the robust-statistics framework,
   ``normal_iterations`` passes of

   ``n_i <- normalize(sum_j a_j W_c(||c_i - c_j||) W_T(||n_i - n_j||) n_j)``

   over the faces ``j`` sharing a vertex with face ``i`` (``i`` included), ``a_j`` the
   areas, ``W_c`` a Gaussian of width the mean distance between the centroids of
   edge-adjacent faces, and ``W_T`` **Tukey's bi-weight**
   ``W_T(x) = (1 - (x / sigma_s)^2)^2`` for ``|x| < sigma_s``, 0 beyond.  (The
   published Java code writes ``1-(d*d/sigma*sigma)``, which parses as ``1 - d^2``;
   this is the paper's function.)

2. **Vertices**: ``vertex_iterations`` steps of

   ``x_i <- x_i + 1/|F_i| sum_{f in F_i} n_f n_f^T (c_f - x_i) + lambda_i d_i``

   -- the edge/face-normal orthogonality update (a gradient step on
   ``sum_f sum_{e in f} (n_f . e)^2``) plus the differential coordinate ``d_i`` of an
   edge-weighted Laplacian, ``d_i = sum_j w_ij (x_j - x_i) / sum_j w_ij`` with
   ``w_ij = W_T(||n_f - n_g||)`` from the filtered normals of the two faces of edge
   ``ij`` (1 on a boundary edge), so that it does not pull across features.  With
   ``tangential`` (default) ``d_i`` is projected on the tangent plane of the filtered
   vertex normal: it regularises the triangles (what keeps faces from flipping under
   strong noise) without shrinking the shape.  Boundary vertices get no differential
   coordinate (an open surface would shrink from its rim).

What is the paper's and what is ours: the Tukey weight, the two stages, the
orthogonality update and an edge-weighted differential coordinate with an isotropic
factor ``lambda_i`` are the paper's (its three user parameters are ``sigma_s``,
``lambda_i`` and the number of iterations).  We could not consult the paper's exact
edge weight and neighbourhood; the ones above (Tukey weight of the dihedral normal
difference, vertex 1-ring of faces, tangential projection) are our reading, and the
defaults were chosen by measurement at 0.5 mean-edge-length normal noise on the CT
bones and fandisk (``docs/baselines-feature.md``).
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from carpal_denoise.baselines._common import unit_rows
from carpal_denoise.baselines._guided import (
    VertexUpdate,
    chunk_rows,
    edge_face_pairs,
    face_geometry,
    gather,
    mean_edge_centroid_distance,
    mean_edge_length,
    row_chunks,
    rowdot,
    tukey,
    vertex_ring,
)
from carpal_denoise.registry import Method, Param, Progress

__all__ = ["filter_normals", "iterate"]


def filter_normals(U, F, *, topology, sigma_s, passes):
    """Stage 1: robust bilateral filtering of the face normals of ``(U, F)``.

    Parameters
    ----------
    U : numpy.ndarray, shape (n, 3)
    F : numpy.ndarray, shape (m, 3)
    topology : carpal_denoise.mesh.topology.Topology
    sigma_s : float
        Tukey cut-off on ``||n_i - n_j||`` (which lies in ``[0, 2]``).
    passes : int

    Returns
    -------
    normals : numpy.ndarray, shape (m, 3)
        Filtered unit normals (zero only where every weight vanished on a degenerate
        face).
    areas : numpy.ndarray, shape (m,)
    """
    m = topology.n_faces
    indptr, cols, _ = vertex_ring(topology)
    N, areas, C = face_geometry(U, F)
    sc = mean_edge_centroid_distance(
        C, topology.face_adjacency_edge, lambda: mean_edge_length(U, topology)
    )
    # per-pair work by chunks of rows: no float temporary spans all the pairs
    chunks = list(row_chunks(indptr))
    base = np.empty(len(cols))
    for lo, hi in chunks:
        a, b = indptr[lo], indptr[hi]
        dc = gather(C, chunk_rows(indptr, lo, hi)) - gather(C, cols[a:b])
        base[a:b] = areas.take(cols[a:b]) * np.exp(rowdot(dc, dc) * (-0.5 / sc**2))
    del C, dc
    for _ in range(int(passes)):
        out = np.empty_like(N)
        for lo, hi in chunks:
            a, b = indptr[lo], indptr[hi]
            c = cols[a:b]
            dn = gather(N, chunk_rows(indptr, lo, hi)) - gather(N, c)
            w = base[a:b] * tukey(np.sqrt(rowdot(dn, dn)), sigma_s)
            W = sp.csr_matrix((w, c, indptr[lo : hi + 1] - a), shape=(hi - lo, m))
            out[lo:hi] = W @ N
        N = unit_rows(out)
    return N, areas


def _edge_laplacian(normals, areas, topology, sigma_s):
    """The edge-weighted umbrella operator and the filtered vertex normals."""
    ef = edge_face_pairs(topology)
    w = np.ones(len(topology.edges))
    two = (ef[:, 1] >= 0) & (ef[:, 0] >= 0)
    d = gather(normals, ef[two, 0]) - gather(normals, ef[two, 1])
    w[two] = tukey(np.sqrt(rowdot(d, d)), sigma_s)
    A = topology.adjacency
    W = sp.csr_matrix((w.take(A.data), A.indices, A.indptr), shape=A.shape)
    deg = np.asarray(W.sum(axis=1)).ravel()
    inv = np.divide(1.0, deg, out=np.zeros_like(deg), where=deg > 0)
    inv[topology.boundary_vertices] = 0.0  # no differential coordinate on the rim
    vn = unit_rows(topology.vertex_faces @ (normals * areas[:, None]))
    return W, inv, vn


def iterate(
    V,
    F,
    *,
    topology,
    sigma_s,
    lambda_i,
    iterations,
    normal_iterations,
    vertex_iterations,
    tangential,
):
    """RMD as a registry generator (see the module docstring).

    Parameters
    ----------
    V : numpy.ndarray, shape (n, 3)
    F : numpy.ndarray, shape (m, 3)
    topology : carpal_denoise.mesh.topology.Topology
    sigma_s : float
        Tukey cut-off on face-normal differences (stage 1 and the edge weights).
    lambda_i : float
        Isotropic factor: weight of the differential coordinate in stage 2.
    iterations : int
        Rounds of (normal filtering, vertex update).
    normal_iterations, vertex_iterations : int
        Passes of each stage per round.
    tangential : bool
        Project the differential coordinate on the tangent plane.

    Yields
    ------
    Progress
        After every round.

    Returns
    -------
    U : numpy.ndarray, shape (n, 3)
    info : dict
        ``iterations``.
    """
    U = np.array(V, dtype=np.float64, copy=True)
    total = int(iterations)
    for k in range(total):
        normals, areas = filter_normals(
            U, F, topology=topology, sigma_s=sigma_s, passes=normal_iterations
        )
        W, inv, vn = _edge_laplacian(normals, areas, topology, sigma_s)
        update = VertexUpdate(F, normals, topology=topology)
        for _ in range(int(vertex_iterations)):
            d = (W @ U) * inv[:, None] - np.where(inv[:, None] > 0, U, 0.0)
            if tangential:
                d -= vn * rowdot(d, vn)[:, None]
            U = update.step(U) + lambda_i * d
        yield Progress((k + 1) / total, f"robust filtering {k + 1}/{total}", k + 1)
    return U, {"iterations": total}


RMD = Method(
    name="rmd",
    label="Robust high-fidelity denoising (Yadav et al. 2018)",
    summary=(
        "Bilateral face-normal filtering with Tukey's bi-weight, then vertex update "
        "by edge/face-normal orthogonality plus an edge-weighted differential coordinate."
    ),
    iterate=iterate,
    params=(
        Param(
            "sigma_s", 1.0, 0.05, 2.0,
            help="Tukey cut-off on face-normal differences ||n_i - n_j|| (0..2)",
        ),
        Param(
            "lambda_i", 0.1, 0.0, 1.0,
            help="isotropic factor: weight of the edge-weighted differential coordinate",
        ),
        Param("iterations", 10, 1, 200, kind="int", help="rounds of normal filtering + vertex update"),
        Param("normal_iterations", 5, 1, 100, kind="int", help="normal-filter passes per round"),
        Param("vertex_iterations", 5, 1, 100, kind="int", help="vertex-update steps per round"),
        Param(
            "tangential", True, kind="bool",
            help="project the differential coordinate on the tangent plane (no shrinkage)",
        ),
    ),
    presets={
        "default": {},
        "full-laplacian": {"tangential": False},
    },
    reference=(
        "S. K. Yadav, U. Reitebuch, K. Polthier. Robust and high fidelity mesh "
        "denoising. IEEE TVCG 25(6):2304-2310, 2019. doi:10.1109/TVCG.2018.2828818"
    ),
)
