"""Bilateral mesh denoising of Fleishman, Drori & Cohen-Or (2003), method ``bilateral``.

Every vertex ``v`` with unit normal ``n`` moves along ``n`` by a bilaterally weighted
mean of the heights ``h_q = n . (q - v)`` of its neighbours ``q``::

    w_q = exp(-||q - v||^2 / (2 sigma_c^2)) * exp(-h_q^2 / (2 sigma_s^2))
    v  <- v + n * sum_q w_q h_q / sum_q w_q

over the neighbourhood ``||q - v|| < rho = 2 sigma_c``, the vertex itself included
(``h = 0``, weight 1), all vertices updated at once (Jacobi), ``iterations`` times.  As
in the paper ``sigma_s`` defaults to the standard deviation of the heights in each
vertex's neighbourhood, recomputed every iteration.

Departures, each for a stated reason:

- ``sigma_c`` (and an explicit ``sigma_s``) are given in units of the input's mean edge
  length rather than in model units, so one default serves meshes in mm and in m.
- The neighbourhood is the ball of radius ``2 sigma_c`` *restricted to the k-ring* of
  the vertex (parameter ``rings``) instead of a Euclidean ball: it never reaches across a
  thin gap to another bone or component, and the candidate pairs are computed once per
  topology.  The reference C++ implementation also grows its neighbourhood along mesh
  edges (breadth first within the radius).  With the default ``sigma_c`` the 2-ring
  holds almost the whole ball on a regular mesh; more rings are slower and, at these
  scales, barely change the result (see ``docs/carpal_denoise.baselines.md``).
- The normal is the area-weighted vertex normal of the current mesh (the paper uses the
  1-ring's area-weighted face normals as well).
"""

from __future__ import annotations

import numpy as np

from carpal_denoise.registry import Method, Param, Progress

from ._common import vertex_normals_fast, vertex_ring_pairs

__all__ = ["bilateral_mesh_denoising"]


def bilateral_mesh_denoising(V, F, *, topology, sigma_c, sigma_s, iterations, rings):
    """Fleishman et al. (2003) bilateral mesh denoising, as a registry generator.

    Parameters
    ----------
    V : numpy.ndarray, shape (n, 3)
        Noisy vertices (not modified).
    F : numpy.ndarray, shape (m, 3)
        Faces.
    topology : carpal_denoise.mesh.topology.Topology
        Connectivity of ``F``.
    sigma_c : float
        Spatial (closeness) standard deviation, in mean edge lengths of ``V``; the
        neighbourhood radius is ``2 * sigma_c``.
    sigma_s : float or None
        Height (similarity) standard deviation in mean edge lengths; ``None``: the
        paper's choice, the standard deviation of the heights in each neighbourhood.
    iterations : int
        Number of passes.
    rings : int
        Candidates are the vertices at most ``rings`` edges away.

    Yields
    ------
    Progress
        After every pass.

    Returns
    -------
    U : numpy.ndarray, shape (n, 3)
    info : dict
        ``iterations``; ``mean_neighbours``: neighbours per vertex inside the radius in
        the last pass (the vertex itself not counted).

    Notes
    -----
    Vertices without faces do not move (their normal is zero).  A vertex whose
    neighbourhood heights are all equal gets ``sigma_s`` = ``1e-12`` edge lengths, the
    guard of the reference implementation.
    """
    U = np.array(V, dtype=np.float64, copy=True)
    n = topology.n_vertices
    edge = topology.mean_edge_length(V)
    if edge <= 0 or n == 0:
        yield Progress(1.0, "no edges: nothing to smooth")
        return U, {"iterations": 0, "mean_neighbours": 0.0}
    # Pairwise work is in float32 on coordinates centred at the mesh centroid and in
    # units of the mean edge length (errors ~1e-6 edge lengths, and no overflow of the
    # kernel factors whatever the mesh's scale); sums and the update in float64.
    sc = float(sigma_c)
    radius2 = np.float32((2.0 * sc) ** 2)
    gc = np.float32(-0.5 / (sc * sc))
    fixed_g = None if sigma_s is None else np.float32(-0.5 / float(sigma_s) ** 2)
    # Unordered pairs (i < j): t2 is symmetric, and the heights of both directions are
    # h_ij = n_i . (u_j - u_i) and h_ji = -n_j . (u_j - u_i).
    r, c = vertex_ring_pairs(topology, int(rings))
    P = len(r)
    d, t2, hij, hji, tmp = (np.empty(P, np.float32) for _ in range(5))

    def both(a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """Per-vertex sum of ``a`` over pairs by ``i`` plus ``b`` over pairs by ``j``."""
        return np.bincount(r, a, minlength=n) + np.bincount(c, b, minlength=n)

    neighbours = 0.0
    for it in range(int(iterations)):
        N = vertex_normals_fast(U, F, topology)
        Ut = np.ascontiguousarray(((U - U.mean(axis=0)) / edge).T, dtype=np.float32)
        Nt = np.ascontiguousarray(N.T, dtype=np.float32)
        t2[:] = 0.0
        hij[:] = 0.0
        hji[:] = 0.0
        for k in range(3):
            np.take(Ut[k], c, out=d)
            np.take(Ut[k], r, out=tmp)
            d -= tmp
            np.multiply(d, d, out=tmp)
            t2 += tmp
            np.take(Nt[k], r, out=tmp)
            tmp *= d
            hij += tmp
            np.take(Nt[k], c, out=tmp)
            tmp *= d
            hji -= tmp
        inside = t2 < radius2
        hij *= inside
        hji *= inside
        # the vertex itself counts: one more sample with h = 0 and weight 1
        ins = inside.astype(np.float64)
        count = both(ins, ins) + 1.0
        if fixed_g is None:
            mean = both(hij, hji) / count
            var = both(hij * hij, hji * hji) / count - mean * mean
            ss = np.maximum(np.sqrt(np.maximum(var, 0.0)), 1e-12)
            g = (-0.5 / (ss * ss)).astype(np.float32)
            gi, gj = np.take(g, r), np.take(g, c)
        else:
            gi = gj = fixed_g
        base = gc * t2
        wij = np.exp(base + gi * hij * hij)
        wij *= inside
        wji = np.exp(base + gj * hji * hji)
        wji *= inside
        num = both(wij * hij, wji * hji)
        den = both(wij, wji) + 1.0
        U = U + N * (edge * num / den)[:, None]
        neighbours = float(count.mean() - 1.0)
        yield Progress((it + 1) / iterations, f"bilateral pass {it + 1}/{iterations}", it + 1)
    return U, {"iterations": int(iterations), "mean_neighbours": neighbours}


BILATERAL = Method(
    name="bilateral",
    label="Bilateral (Fleishman 2003)",
    summary="Bilateral mesh denoising: vertices move along the normal by a bilateral "
    "mean of their neighbours' heights.",
    iterate=bilateral_mesh_denoising,
    params=(
        Param(
            "sigma_c", 1.2, 0.25, 3.0, scale="log",
            help="spatial std in mean edge lengths; neighbourhood radius 2*sigma_c",
        ),
        Param(
            "sigma_s", None, 0.01, 5.0, scale="log", optional=True,
            help="height std in mean edge lengths; auto = std of heights per neighbourhood",
        ),
        Param("iterations", 6, 1, 100, kind="int", scale="log", help="number of passes"),
        Param("rings", 2, 1, 4, kind="int", help="search the ball within this many mesh rings"),
    ),
    reference="Fleishman, Drori, Cohen-Or. Bilateral mesh denoising. SIGGRAPH 2003.",
)
