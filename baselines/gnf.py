"""Guided mesh normal filtering, local iterative scheme (method ``gnf``).

Zhang, Deng, Zhang, Bouaziz & Liu, *Guided Mesh Normal Filtering*, Computer Graphics
Forum 34(7), 2015 (Pacific Graphics).  Each of ``normal_iterations`` rounds

1. computes, for every face ``j``, the consistency ``H_j = D_j R_j`` of its patch (``j``
   and the faces sharing a vertex with it): ``D_j`` the largest normal difference in the
   patch, ``R_j = max_e phi(e) / (eps + sum_e phi(e))`` over its inner edges, ``phi`` the
   normal difference across an edge;
2. gives face ``i`` the guidance normal ``g_i``: the area-weighted mean normal of the
   most consistent patch among those that contain ``i``;
3. filters the face normals with the joint bilateral filter
   ``n_i <- normalize(sum_j a_j K_s(||c_i - c_j||) K_r(||g_i - g_j||) n_j)`` over the
   faces ``j`` of ``i``'s neighbourhood, Gaussian kernels of widths ``sigma_s``
   (``sigma_s`` times the mean distance between the centroids of edge-adjacent faces,
   recomputed every round) and ``sigma_r``;
4. moves the vertices ``vertex_iterations`` times towards the filtered normals
   (Sun et al. 2007).

Vertices move after every round, and the next round's guidance, centroids, areas and
spatial width come from the moved mesh: the structure of the authors' local scheme
(filtering the normals all rounds on the fixed input and moving the vertices once was
measured worse on CAD parts; docs/baselines-feature.md).

Defaults are those of the authors' implementation (``bldeng/GuidedDenoising``, local
scheme): geometric neighbourhood of radius 2 (times the mean adjacent-centroid distance
of the input), ``sigma_s = 1``, ``sigma_r = 0.35``, 20 normal and 10 vertex iterations.

Everything that depends on the connectivity only (patches, their inner edges, the
blocks of pairwise comparisons) is built once per :class:`~carpal_denoise.mesh.topology.Topology`
and cached; the radius neighbourhood depends on the input coordinates and is built once
per run, as in the reference.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from carpal_denoise.baselines._common import unit_rows
from carpal_denoise.baselines._guided import (
    FacePairs,
    VertexUpdate,
    centroids,
    chunk_rows,
    face_geometry,
    gather,
    mean_edge_centroid_distance,
    mean_edge_length,
    patch_consistency,
    patch_structure,
    radius_neighbourhood,
    row_chunks,
    rowdot,
    vertex_ring,
)
from carpal_denoise.registry import Method, Param, Progress

__all__ = ["guidance_normals", "iterate", "joint_bilateral"]


def guidance_normals(N: np.ndarray, areas: np.ndarray, topology) -> np.ndarray:
    """Guidance normal of every face: mean normal of its most consistent patch.

    Parameters
    ----------
    N : numpy.ndarray, shape (m, 3)
        Current unit face normals (zero rows for degenerate faces).
    areas : numpy.ndarray, shape (m,)
        Face areas (the weights of the patch means).
    topology : carpal_denoise.mesh.topology.Topology

    Returns
    -------
    numpy.ndarray, shape (m, 3)
        Unit guidance normals.  Ties in consistency go to the lowest face index.
    """
    ps = patch_structure(topology)
    H = patch_consistency(N, ps)
    means = unit_rows(ps.ones @ (areas[:, None] * N))
    h = H.take(ps.cols)
    rows = ps.rows
    lowest = np.minimum.reduceat(h, ps.indptr[:-1])
    at = np.flatnonzero(h == lowest[rows])
    first = np.ones(len(at), bool)
    first[1:] = rows[at[1:]] != rows[at[:-1]]
    best = ps.cols[at[first]]
    return gather(means, best)


def joint_bilateral(N, areas, C, G, nb, s_abs: float, sigma_r: float) -> np.ndarray:
    """One pass of the joint bilateral filter of the face normals (step 3 above).

    ``n_i <- normalize(sum_j a_j K_s(||c_i - c_j||) K_r(||g_i - g_j||) n_j)`` over the
    faces ``j`` of row ``i`` of ``nb``, Gaussian kernels of widths ``s_abs`` (absolute)
    and ``sigma_r``.  The weights are computed in single precision (smooth kernels; the
    sums stay double), by chunks of rows, so that no per-pair array spans the whole
    neighbourhood.

    Parameters
    ----------
    N : numpy.ndarray, shape (m, 3)
        Face normals to filter.
    areas : numpy.ndarray, shape (m,)
    C : numpy.ndarray, shape (m, 3)
        Face centroids.
    G : numpy.ndarray, shape (m, 3)
        Guidance normals.
    nb : carpal_denoise.baselines._guided.FacePairs
        The filter neighbourhood of every face.
    s_abs, sigma_r : float

    Returns
    -------
    numpy.ndarray, shape (m, 3)
        Unit filtered normals.
    """
    cols, indptr = nb.cols, nb.indptr
    m = len(N)
    inv_r = 1.0 / (2.0 * sigma_r**2)
    # centroids in units of s_abs, centred: float32 neither underflows nor loses digits
    if s_abs > 0:
        C32 = ((C - C.mean(axis=0)) / s_abs).astype(np.float32)
    else:  # every centroid in one point: the spatial weights are all 1
        C32 = np.zeros(C.shape, np.float32)
    G32 = G.astype(np.float32)
    inv_s = np.float32(-0.5)
    filtered = np.empty_like(N)
    for lo, hi in row_chunks(indptr):
        a, b = indptr[lo], indptr[hi]
        r, c = chunk_rows(indptr, lo, hi), cols[a:b]
        dc = gather(C32, r) - gather(C32, c)
        dg = gather(G32, r) - gather(G32, c)
        expo = rowdot(dc, dc) * inv_s - rowdot(dg, dg) * np.float32(inv_r)
        del dc, dg
        w = areas.take(c) * np.exp(expo.astype(np.float64))
        W = sp.csr_matrix((w, c, indptr[lo : hi + 1] - a), shape=(hi - lo, m))
        filtered[lo:hi] = W @ N
    return unit_rows(filtered)


def iterate(
    V,
    F,
    *,
    topology,
    neighbourhood,
    radius,
    sigma_s,
    sigma_r,
    normal_iterations,
    vertex_iterations,
):
    """Guided normal filtering as a registry generator (see the module docstring).

    Parameters
    ----------
    V : numpy.ndarray, shape (n, 3)
    F : numpy.ndarray, shape (m, 3)
    topology : carpal_denoise.mesh.topology.Topology
    neighbourhood : {'geometric', 'topological'}
        Filter over the faces within ``radius`` (grown through shared vertices), or over
        the faces sharing a vertex.
    radius : float
        Radius of the geometric neighbourhood, in mean adjacent-centroid distances of
        the input mesh.
    sigma_s : float
        Spatial kernel width, in mean adjacent-centroid distances (per round).
    sigma_r : float
        Range kernel width on guidance-normal differences.
    normal_iterations, vertex_iterations : int

    Yields
    ------
    Progress
        After every round.

    Returns
    -------
    U : numpy.ndarray, shape (n, 3)
        New vertex positions.
    info : dict
        ``iterations``, ``radius`` (absolute), ``neighbours`` (mean neighbourhood size),
        ``sigma_s`` (absolute, last round).
    """
    U = np.array(V, dtype=np.float64, copy=True)
    ps = patch_structure(topology)
    yield Progress(0.0, "guided filtering: patches ready", 0)
    C = centroids(U, F)
    base = mean_edge_centroid_distance(C, ps.pairs, lambda: mean_edge_length(U, topology))
    if neighbourhood == "geometric":
        nb = radius_neighbourhood(C, topology, radius * base)
    else:
        indptr, ring, _ = vertex_ring(topology)
        nb = FacePairs(ring, indptr, topology.n_faces)
    del C
    yield Progress(0.0, "guided filtering: neighbourhoods ready", 0)
    total = int(normal_iterations)
    s_abs = base * sigma_s
    for k in range(total):
        N, areas, C = face_geometry(U, F)
        s_abs = sigma_s * mean_edge_centroid_distance(
            C, ps.pairs, lambda U=U: mean_edge_length(U, topology)
        )
        G = guidance_normals(N, areas, topology)
        filtered = joint_bilateral(N, areas, C, G, nb, s_abs, sigma_r)
        del G
        U = VertexUpdate(F, filtered, topology=topology).run(U, vertex_iterations)
        yield Progress((k + 1) / total, f"guided filtering {k + 1}/{total}", k + 1)
    info = {
        "iterations": total,
        "radius": float(radius * base) if neighbourhood == "geometric" else None,
        "neighbours": float(len(nb.cols) / max(1, topology.n_faces)),
        "sigma_s": float(s_abs),
    }
    return U, info


GNF = Method(
    name="gnf",
    label="Guided normal filtering (Zhang et al. 2015)",
    summary=(
        "Joint bilateral filtering of face normals guided by the most consistent "
        "neighbouring patch, then vertex update; local iterative scheme."
    ),
    iterate=iterate,
    params=(
        Param(
            "neighbourhood", "geometric", kind="choice",
            choices=("geometric", "topological"),
            help="filter over faces within the radius, or over faces sharing a vertex",
        ),
        Param(
            "radius", 2.0, 0.1, 10.0,
            help="geometric neighbourhood radius, x mean adjacent-centroid distance",
        ),
        Param(
            "sigma_s", 1.0, 0.05, 10.0, scale="log",
            help="spatial kernel width, x mean adjacent-centroid distance",
        ),
        Param(
            "sigma_r", 0.35, 0.01, 10.0, scale="log",
            help="range kernel width on guidance-normal differences",
        ),
        Param(
            "normal_iterations", 20, 1, 500, kind="int",
            help="rounds of guidance + joint bilateral filtering (+ vertex update)",
        ),
        Param(
            "vertex_iterations", 10, 1, 500, kind="int",
            help="vertex-update steps after each filtering round",
        ),
    ),
    presets={
        "default": {},
        "topological": {"neighbourhood": "topological"},
        # CAD parts with sharp edges: tuned on block, fandisk and partLp at 0.5
        # normal noise, seed 100 (docs/baselines-feature.md); worse on the CT bones
        "sharp": {"normal_iterations": 60, "sigma_r": 0.3},
    },
    reference=(
        "W. Zhang, B. Deng, J. Zhang, S. Bouaziz, L. Liu. Guided mesh normal "
        "filtering. Computer Graphics Forum 34(7):23-34, 2015."
    ),
)
