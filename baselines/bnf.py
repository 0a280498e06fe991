"""Bilateral normal filtering of Zheng, Fu, Au & Tai (2011), local scheme, method ``bnf``.

Two stages, both local and iterative:

1. *Normal filtering.*  Every face normal becomes the normalised bilateral mean of its
   neighbours' normals, ``normal_iterations`` times (all faces at once)::

       n_i <- normalise( sum_{j in N(i)} A_j W_c(||c_i - c_j||) W_s(||n_i - n_j||) n_j )

   with Gaussians ``W_c(x) = exp(-x^2 / (2 sigma_c^2))`` on the distance between face
   centroids ``c`` and ``W_s(x) = exp(-x^2 / (2 sigma_s^2))`` on the difference of the
   unit normals, ``A_j`` the face areas and ``N(i)`` the faces sharing a vertex with
   ``f_i`` (or sharing an edge: ``neighbours='edge'``), ``f_i`` itself not included.
   Centroids and areas are those of the noisy input; ``sigma_c`` is a multiple of the
   mean distance between centroids of edge-adjacent faces.
2. *Vertex update.*  ``vertex_iterations`` gradient steps that move the vertices so that
   the faces take the filtered normals (Zheng et al. Eq. 10; Sun et al. 2007), see
   :class:`carpal_denoise.baselines._common.NormalMatcher`.

Defaults: ``sigma_c`` = 1 (the mean adjacent-centroid distance), ``sigma_s`` = 0.35,
20 normal and 10 vertex iterations, vertex-sharing neighbourhoods -- the values of the
authors' setting as distributed with the public implementation by Zhang et al.
(``bldeng/GuidedDenoising``, ``BilateralNormalFilteringForMeshDenoising.cpp``), whose
vertex update also keeps boundary vertices fixed (``fixed_boundary``).
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from carpal_denoise.mesh.topology import face_areas, face_normals
from carpal_denoise.registry import Method, Param, Progress

from ._common import (
    NormalMatcher,
    face_centroids,
    face_neighbourhood,
    mean_adjacent_centroid_distance,
    unit_rows,
)

__all__ = ["bilateral_normal_filtering", "filter_face_normals"]


def filter_face_normals(
    V, F, *, topology, sigma_c=1.0, sigma_s=0.35, iterations=20, neighbours="vertex"
):
    """Generator of the bilaterally filtered face normals (stage 1 of ``bnf``).

    Parameters
    ----------
    V : numpy.ndarray, shape (n, 3)
    F : numpy.ndarray, shape (m, 3)
    topology : carpal_denoise.mesh.topology.Topology
    sigma_c : float
        Spatial standard deviation as a multiple of the mean distance between the
        centroids of edge-adjacent faces.
    sigma_s : float
        Range standard deviation on ``||n_i - n_j||`` (unit normals, so in [0, 2]).
    iterations : int
    neighbours : {'vertex', 'edge'}

    Yields
    ------
    int
        The number of finished iterations, after each one.

    Returns
    -------
    numpy.ndarray, shape (m, 3)
        Unit normals; a face whose weights all vanish (degenerate neighbourhood) keeps
        its current normal, and a degenerate face with no usable neighbour keeps zero.
    """
    nb = face_neighbourhood(topology, neighbours, include_self=False)
    rows, cols, indptr = nb.upper
    m = topology.n_faces
    N64 = face_normals(V, F)
    area = face_areas(V, F)
    if area.size and area.mean() > 0:  # relative weights: float32 must not underflow
        area = area / area.mean()
    C = face_centroids(V, F)
    sc = float(sigma_c) * mean_adjacent_centroid_distance(V, F, topology)
    r32, c32 = rows.astype(np.int32), cols.astype(np.int32)
    # symmetric spatial weight per unordered pair, from the (fixed) noisy centroids
    dc2 = np.zeros(len(cols))
    for k in range(3):
        ck = np.ascontiguousarray(C[:, k])
        d = np.take(ck, cols)
        d -= np.take(ck, rows)
        dc2 += d * d
    spatial = np.exp(-0.5 * dc2 / (sc * sc)).astype(np.float32)
    # The loop runs in float32: weights need ~1e-6 relative accuracy, and the normals
    # differ from a float64 run by ~1e-2 degrees at most after 20 passes.
    S = sp.csr_matrix((spatial.copy(), c32, indptr.astype(np.int32)), shape=(m, m))
    g = -0.5 / float(sigma_s) ** 2
    a2, b2 = np.float32(-2.0 * g), np.float32(2.0 * g)  # exponent g*(2 - 2 dot) = a2*dot + b2
    w, tmp, tmp2 = (np.empty(len(cols), np.float32) for _ in range(3))
    X = np.empty((m, 4), np.float32)
    X[:, 3] = area
    a32 = area.astype(np.float32)[:, None]
    N = N64.astype(np.float32)
    # Zero normals (degenerate faces) can only become non-zero, never appear: one test
    # picks the form of ||n_i - n_j||^2 for the whole run.
    q0 = np.einsum("ij,ij->i", N, N)
    all_unit = bool(np.all(q0 > 0.5))
    for it in range(int(iterations)):
        Nt = np.ascontiguousarray(N.T)
        np.take(Nt[0], c32, out=w)
        np.take(Nt[0], r32, out=tmp)
        w *= tmp
        for k in (1, 2):
            np.take(Nt[k], c32, out=tmp)
            np.take(Nt[k], r32, out=tmp2)
            tmp *= tmp2
            w += tmp
        if all_unit:  # the usual case: ||n_i - n_j||^2 = 2 - 2 n_i.n_j
            w *= a2
            w += b2
        else:  # |n_i|^2 + |n_j|^2 - 2 n_i.n_j
            q = np.einsum("ij,ij->i", N, N)
            w *= np.float32(-2.0)
            w += np.take(q, r32)
            w += np.take(q, c32)
            np.maximum(w, 0.0, out=w)
            w *= np.float32(g)
        np.exp(w, out=w)
        w *= spatial
        S.data = w
        np.multiply(N, a32, out=X[:, :3])
        Y = S @ X
        Y += S.T @ X  # sum_j s_ij A_j [n_j, 1] over the symmetric pattern
        Y3 = Y[:, :3]
        norm = np.sqrt(np.einsum("ij,ij->i", Y3, Y3))
        ok = norm > 0
        # a face whose weights all vanish keeps its current normal
        N = np.where(ok[:, None], Y3 / np.where(ok, norm, 1.0)[:, None], N)
        yield it + 1
    return unit_rows(N.astype(np.float64))


def bilateral_normal_filtering(
    V,
    F,
    *,
    topology,
    sigma_c,
    sigma_s,
    normal_iterations,
    vertex_iterations,
    neighbours,
    fixed_boundary,
):
    """Zheng et al. (2011) bilateral normal filtering, local scheme (registry generator).

    Parameters
    ----------
    V : numpy.ndarray, shape (n, 3)
        Noisy vertices (not modified).
    F : numpy.ndarray, shape (m, 3)
        Faces.
    topology : carpal_denoise.mesh.topology.Topology
    sigma_c : float
        Spatial std, multiple of the mean adjacent-centroid distance.
    sigma_s : float
        Normal-range std.
    normal_iterations, vertex_iterations : int
        Iterations of the two stages.
    neighbours : {'vertex', 'edge'}
        Face neighbourhood: faces sharing a vertex, or an edge.
    fixed_boundary : bool
        Keep vertices on boundary (and non-manifold) edges in place.

    Yields
    ------
    Progress

    Returns
    -------
    U : numpy.ndarray, shape (n, 3)
    info : dict
        ``iterations`` (normal plus vertex iterations), ``normal_iterations``,
        ``vertex_iterations``.
    """
    total = int(normal_iterations) + int(vertex_iterations)
    gen = filter_face_normals(
        V, F, topology=topology, sigma_c=sigma_c, sigma_s=sigma_s,
        iterations=normal_iterations, neighbours=neighbours,
    )
    while True:
        try:
            done = next(gen)
        except StopIteration as stop:
            N = stop.value
            break
        yield Progress(done / total, f"normal filtering {done}/{normal_iterations}", done)
    fixed = topology.boundary_vertices if fixed_boundary else None
    matcher = NormalMatcher(F, N, topology=topology, fixed=fixed)
    U = np.array(V, dtype=np.float64, copy=True)
    for it in range(int(vertex_iterations)):
        U = matcher.step(U)
        k = int(normal_iterations) + it + 1
        yield Progress(k / total, f"vertex update {it + 1}/{vertex_iterations}", k)
    return U, {
        "iterations": total,
        "normal_iterations": int(normal_iterations),
        "vertex_iterations": int(vertex_iterations),
    }


BNF = Method(
    name="bnf",
    label="Bilateral normal filtering (Zheng 2011)",
    summary="Bilateral filtering of face normals (spatial and normal-range Gaussians), "
    "then vertices updated to match them; keeps sharp edges.",
    iterate=bilateral_normal_filtering,
    params=(
        Param(
            "sigma_c", 1.0, 0.1, 5.0, scale="log",
            help="spatial std, multiple of the mean adjacent face-centroid distance",
        ),
        Param("sigma_s", 0.35, 0.05, 2.0, scale="log", help="std on |n_i - n_j|"),
        Param("normal_iterations", 20, 1, 200, kind="int", scale="log",
              help="face-normal filtering passes"),
        Param("vertex_iterations", 10, 1, 200, kind="int", scale="log",
              help="vertex update steps towards the filtered normals"),
        Param("neighbours", "vertex", kind="choice", choices=("vertex", "edge"),
              help="face neighbourhood: faces sharing a vertex or an edge"),
        Param("fixed_boundary", True, kind="bool",
              help="keep vertices of boundary edges in place during the vertex update"),
    ),
    presets={
        "default": {},
        # measured on CT bones: sigma_s = 0.35 leaves 0.7-level noise in place (25 deg);
        # 0.45 handles both levels (4-6 deg) but rounds CAD edges more (docs/carpal_denoise.baselines.md)
        "high-noise": {"sigma_s": 0.45},
    },
    reference="Zheng, Fu, Au, Tai. Bilateral normal filtering for mesh denoising. "
    "IEEE TVCG 17(10), 2011.",
)
