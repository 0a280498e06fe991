"""Feature-preserving scheme of method ``ours``: the balanced filter on face normals.

An extension (not in the paper; off in preset ``paper``), selected by
``scheme='face-normals'`` (preset ``feature``), or by ``scheme='auto'`` (preset
``default``) on a noisy mesh with creases (:func:`use_face_scheme`, :func:`auto_steps`;
the detector of ``default`` is :func:`crease_score`).
It keeps the three parts of Algorithm 1 -- a data-adaptive Gaussian kernel, symmetric
balancing to a doubly stochastic ``W``, an implicit solve -- but applies them to the unit
face normals on the face graph, as the two-stage feature-preserving filters do (filter
the normals, then fit the vertices to them).
Each of ``rounds`` rounds:

1. face normals ``n0``, centroids ``c`` of the current mesh;
2. ``normal_iterations`` times, from the guidance ``g`` (``g = n0`` at the start of a
   round): kernel on face pairs ``(i, j)`` sharing a vertex (``face_graph='vertex'``)
   or an edge (``'edge'``)::

       s_ij = exp(-|c_i - c_j|^2 / 2 sigma_s^2) * rho(|g_i - g_j|)

   with ``sigma_s = face_sigma_s`` times the mean centroid distance of edge-adjacent
   faces, ``rho`` Gaussian of width ``face_sigma_r`` (``face_range='gaussian'``) or
   Tukey's bi-weight (``'tukey'``, exactly 0 past the width: edge stopping);
   ``K = S + I``, balanced to ``W = X K X`` (``x_i (K x)_i = 1``), ``L = I - W``, and
   ``(I + face_beta L) g' = n0`` solved by CG (the right-hand side is the round's
   normals, as ``rhs='input'`` in Eq. 16 with ``alpha = 0``); ``g = g' / |g'|``.
   Each pass re-reads the kernel on the previous pass's result: a rolling guidance;
3. ``vertex_iterations`` steps moving the vertices towards ``g`` (Sun et al. 2007):
   ``x_i += 1/|F_i| sum_f g_f (g_f . (c_f - x_i))``.

Since ``W`` is symmetric with unit row sums, the filter ``(I + beta L)^{-1}`` is a
symmetric, doubly stochastic averaging of the normals (every face gives as much weight
as it receives), computed without forming the inverse.

The face graph depends only on the connectivity and is cached per topology.
"""

from __future__ import annotations

import hashlib
import time
from collections.abc import Generator

import numpy as np
import scipy.sparse as sp

from carpal_denoise.mesh.topology import Topology, _cross, for_blocks
from carpal_denoise.method.balancing import knight_ruiz
from carpal_denoise.method.solve import add_product, cg
from carpal_denoise.registry import Progress, drain
from carpal_denoise.runtime import release_freed_memory

__all__ = ["FACE_GRAPHS", "FACE_RANGES", "FaceGraph", "auto_choice", "auto_steps", "crease_score",
           "face_filter_steps", "facing_share", "feature_share", "filter_face_normals",
           "guidance_normals", "residual_correlation", "use_face_scheme", "use_face_scheme_steps",
           "vertex_update"]

FACE_GRAPHS = {
    "vertex": "faces sharing a vertex (the vertex ring of a face)",
    "edge": "faces sharing an edge (three neighbours)",
}
FACE_RANGES = {
    "gaussian": "exp(-|g_i - g_j|^2 / 2 sigma_r^2)",
    "tukey": "(1 - (|g_i - g_j| / sigma_r)^2)^2 below sigma_r, 0 above (edge stopping)",
}



def _unit(X: np.ndarray) -> np.ndarray:
    """Rows scaled to unit length (zero rows stay zero), in row blocks over threads."""
    out = np.zeros_like(X)

    def block(lo: int, hi: int) -> None:
        x = X[lo:hi]
        n = np.sqrt(np.einsum("ij,ij->i", x, x))
        np.divide(x, n[:, None], out=out[lo:hi], where=n[:, None] > 0)

    for_blocks(len(X), block)
    return out


def face_geometry(U: np.ndarray, F: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Unit normals (zero rows for degenerate faces), areas and centroids of the faces."""
    a, b, c = U.take(F[:, 0], axis=0), U.take(F[:, 1], axis=0), U.take(F[:, 2], axis=0)
    X = np.cross(b - a, c - a)
    return _unit(X), 0.5 * np.sqrt(np.einsum("ij,ij->i", X, X)), (a + b + c) / 3.0


def _normals_areas(U: np.ndarray, F: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The normals and areas of :func:`face_geometry`, without the centroids."""
    X = _cross(U, F)  # the same products, in blocks over threads
    return _unit(X), 0.5 * np.sqrt(np.einsum("ij,ij->i", X, X))


def _patch_sums(B: sp.csr_matrix, X: np.ndarray) -> np.ndarray:
    """``B @ X`` (the same sums, row by row in the same order), split over threads."""
    X = np.ascontiguousarray(X, dtype=np.float64)
    return add_product(B, X, np.zeros((B.shape[0],) + X.shape[1:]))


class FaceGraph:
    """Face pairs of one mesh, as the upper triangle of a symmetric CSR pattern.

    Parameters
    ----------
    topology : Topology
    kind : {'vertex', 'edge'}
        See :data:`FACE_GRAPHS`.

    Attributes
    ----------
    pairs : numpy.ndarray, shape (P, 2)
        Face pairs ``i < j``.
    edge_pairs : numpy.ndarray, shape (Pe, 2)
        Faces sharing an edge (for the mean centroid distance).
    """

    def __init__(self, topology: Topology, kind: str):
        if kind not in FACE_GRAPHS:
            raise ValueError(f"face graph must be one of {', '.join(FACE_GRAPHS)}, got {kind!r}")
        self.m = topology.n_faces
        self.edge_pairs = topology.face_adjacency_edge
        if kind == "edge":
            pairs = self.edge_pairs
        else:
            B = sp.triu(topology.face_adjacency_vertex, k=1).tocoo()
            pairs = np.stack([B.row, B.col], axis=1).astype(np.int64)
        self.pairs = pairs
        m, P = self.m, len(pairs)
        # symmetric pattern with the diagonal: slot k of the data holds pair k (upper),
        # P + k its mirror, 2P + i the diagonal entry i
        rows = np.concatenate([pairs[:, 0], pairs[:, 1], np.arange(m)])
        cols = np.concatenate([pairs[:, 1], pairs[:, 0], np.arange(m)])
        order = np.lexsort((cols, rows))
        self._slot = np.argsort(order)  # slot -> position in the CSR data
        self._order = order
        self.indices = cols[order].astype(np.int32)
        self.indptr = np.zeros(m + 1, np.int64)
        np.cumsum(np.bincount(rows, minlength=m), out=self.indptr[1:])
        self.P = P

    @classmethod
    def for_topology(cls, topology: Topology, kind: str) -> FaceGraph:
        """The graph of ``topology`` (built once, kept in ``topology.derived``)."""
        store = topology.derived.setdefault("method.normals", {})
        key = ("face-graph", kind)
        if key not in store:
            store[key] = cls(topology, kind)
        return store[key]

    def matrix(self, pair_values: np.ndarray, diag) -> sp.csr_matrix:
        """Symmetric ``(m, m)`` CSR with ``pair_values`` off the diagonal and ``diag`` on it."""
        ext = np.concatenate([pair_values, pair_values, np.broadcast_to(diag, (self.m,))])
        return sp.csr_matrix((ext[self._order], self.indices, self.indptr), shape=(self.m, self.m))


def _range_weight(d2: np.ndarray, sigma: float, kind: str) -> np.ndarray:
    if kind == "gaussian":
        return np.exp(d2 * (-0.5 / sigma**2))
    if kind == "tukey":
        r = np.minimum(d2 / sigma**2, 1.0)
        return (1.0 - r) ** 2
    raise ValueError(f"face range kernel must be one of {', '.join(FACE_RANGES)}, got {kind!r}")


def filter_face_normals(graph: FaceGraph, N0: np.ndarray, C: np.ndarray, *, iterations: int,
                        beta: float, sigma_s: float, sigma_r: float, range_kernel: str = "gaussian",
                        guidance: np.ndarray | None = None, tol: float = 1e-6,
                        records: list | None = None) -> np.ndarray:
    """Balanced implicit filter of the face normals ``N0`` (step 2 of the module docstring).

    Parameters
    ----------
    graph : FaceGraph
    N0 : numpy.ndarray, shape (m, 3)
        Unit face normals (the right-hand side of every solve).
    C : numpy.ndarray, shape (m, 3)
        Face centroids.
    iterations : int
        Passes of (kernel, balancing, solve); each reads the kernel on the last result.
    beta : float
        Smoothing weight of ``(I + beta L) g = N0``.
    sigma_s : float
        Absolute width of the spatial term.
    sigma_r : float
        Width of the range term on guidance differences.
    range_kernel : {'gaussian', 'tukey'}
    guidance : numpy.ndarray, shape (m, 3), optional
        Guidance of the first pass (default ``N0``); later passes use the last result.
    tol : float
        Tolerance of the balancing (``max |x (Kx) - 1|``) and relative CG residual
        (keyword only).
    records : list, optional
        Receives a dict per pass (balancing and CG iterations).

    Returns
    -------
    numpy.ndarray, shape (m, 3)
        Unit filtered normals (a new array).
    """
    pairs = graph.pairs
    dc = C.take(pairs[:, 0], axis=0) - C.take(pairs[:, 1], axis=0)
    ws = np.exp(np.einsum("ij,ij->i", dc, dc) * (-0.5 / sigma_s**2)) if sigma_s > 0 else np.ones(len(dc))
    g = np.array(N0 if guidance is None else guidance, dtype=np.float64)
    x = None
    b = float(beta)
    for _ in range(int(iterations)):
        dg = g.take(pairs[:, 0], axis=0) - g.take(pairs[:, 1], axis=0)
        s = ws * _range_weight(np.einsum("ij,ij->i", dg, dg), sigma_r, range_kernel)
        K = graph.matrix(s, 1.0)
        x, binfo = knight_ruiz(K, x0=x, tol=tol, maxiter=200)
        w = s * x.take(pairs[:, 0]) * x.take(pairs[:, 1])
        # A = I + b (I - X K X)
        A = graph.matrix(-b * w, 1.0 + b - b * x * x)
        g_new, cinfo = cg(A, N0, g, rtol=tol, maxiter=1000)
        g = _unit(g_new)
        if records is not None:
            records.append({"balance_iterations": binfo.iterations, "balance_residual": binfo.residual,
                            "cg_iterations": cinfo.iterations})
    return g


def _patch_argmin(values: np.ndarray, topology: Topology) -> tuple[np.ndarray, np.ndarray]:
    """Least ``values`` over the patch of every face and the lowest face index holding it.

    The patch of face ``j`` (row ``j`` of ``topology.face_adjacency_vertex``) is the union
    of the face rings of its corners, so its least value is the least of its corners'
    ring minima, and the lowest face index holding it the lowest among those of the
    corners whose ring minimum it is: exact, over the ``3 m`` corner entries instead of
    the ``(m, m)`` patch pattern.
    """
    ring = topology.vertex_faces  # sorted rows: the faces around each vertex
    counts = np.diff(ring.indptr)
    used = np.flatnonzero(counts)
    starts = ring.indptr[used]
    vals = values.take(ring.indices)
    ring_min = np.full(topology.n_vertices, np.inf)
    ring_min[used] = np.minimum.reduceat(vals, starts)
    none = np.iinfo(ring.indices.dtype).max
    ring_arg = np.full(topology.n_vertices, none, dtype=ring.indices.dtype)
    ring_arg[used] = np.minimum.reduceat(
        np.where(vals == np.repeat(ring_min, counts), ring.indices, none), starts)
    F = topology.F
    c0, c1, c2 = (ring_min.take(F[:, k]) for k in range(3))
    lowest = np.minimum(np.minimum(c0, c1), c2)
    best = np.full(len(F), none, dtype=ring.indices.dtype)
    for k, ck in enumerate((c0, c1, c2)):
        np.minimum(best, np.where(ck == lowest, ring_arg.take(F[:, k]), none), out=best)
    return lowest, best.astype(np.int64)


def guidance_normals(N: np.ndarray, areas: np.ndarray, topology: Topology, *,
                     ratio: float | None = None) -> np.ndarray:
    """Guidance normal of every face: the mean normal of the flattest patch that holds it.

    The patch of face ``j`` is ``j`` with the faces sharing a vertex with it; its spread
    is ``1 - |sum a_k n_k| / sum a_k`` (0 when all its normals agree).  Face ``i`` takes the
    area-weighted mean normal of the patch of least spread among the patches containing
    ``i`` (ties: lowest face index), so a face next to a crease is guided by a patch on
    its own side.  The idea is that of guided normal filtering (Zhang et al. 2015); the
    spread measure is ours, simpler than their ``D * R``.

    With ``ratio`` (keyword only) a face keeps its own patch unless that patch's spread
    exceeds ``ratio`` times the least one: on a smooth curved surface every patch has
    about the same spread, and the own patch, centred on the face, has no offset (the
    flattest one lies to one side and makes the filtered normals step); next to a
    crease the own patch straddles it and spreads much more.
    """
    return drain(guidance_normals_steps(N, areas, topology, ratio=ratio))


def guidance_normals_steps(N: np.ndarray, areas: np.ndarray, topology: Topology, *,
                           ratio: float | None = None) -> Generator:
    """:func:`guidance_normals` as a generator that yields ``None`` between its phases."""
    B = yield from topology.face_adjacency_vertex_steps()
    # one product for the patch sums of a n and of a (column by column the same sums)
    ST = _patch_sums(B, np.column_stack([areas[:, None] * N, areas]))
    S, total = ST[:, :3], ST[:, 3]
    spread = 1.0 - np.divide(np.sqrt(np.einsum("ij,ij->i", S, S)), total, out=np.zeros_like(total),
                             where=total > 0)
    del ST, total
    yield
    # the patches containing face i are the patches of the faces in i's own patch
    # (sharing a vertex is symmetric), so the least spread among them is a patch minimum
    lowest, best = _patch_argmin(spread, topology)
    yield
    if ratio is not None:
        own = spread <= float(ratio) * lowest + 1e-12
        best = np.where(own, np.arange(len(best)), best)
    return _unit(S).take(best, axis=0)


def vertex_update(U: np.ndarray, F: np.ndarray, normals: np.ndarray, topology: Topology,
                  iterations: int, tangential: float = 0.0) -> np.ndarray:
    """Move the vertices towards the target face normals (Sun et al. 2007).

    ``x_i <- x_i + 1/|F_i| sum_{f in F_i} n_f (n_f . (c_f - x_i))`` over the faces around
    vertex ``i`` with a non-zero target, ``iterations`` times; returns a new array.
    With ``tangential = t > 0`` each step also moves ``x_i`` by ``t`` times the part of
    ``(mean of its neighbours) - x_i`` that lies in the plane normal to the area-weighted
    mean target normal of its faces: this evens out the triangles (tangential noise) and
    does not change the fitted shape to first order.  The move is scaled by the 8th power
    of the length of the mean target normal around the vertex (1 where its faces agree),
    so vertices on a crease hardly slide.
    """
    inc = topology.vertex_faces
    N = normals
    pulls = (np.einsum("ij,ij->i", N, N) > 0).astype(np.float64)
    count = inc @ pulls
    scale = np.divide(1.0, count, out=np.zeros_like(count), where=count > 0)[:, None]
    M = (inc @ (N[:, :, None] * N[:, None, :]).reshape(-1, 9)).reshape(-1, 3, 3)
    U = np.array(U, dtype=np.float64, copy=True)
    t = float(tangential)
    if t > 0:
        pattern = topology.adjacency  # its data are edge ids: use the pattern only
        adj = sp.csr_matrix((np.ones(pattern.nnz), pattern.indices, pattern.indptr), shape=pattern.shape)
        deg = np.diff(adj.indptr).astype(np.float64)
        inv_deg = np.divide(1.0, deg, out=np.zeros_like(deg), where=deg > 0)[:, None]
        Sv = inc @ N
        # flatness |mean target normal| of the faces around a vertex: 1 on a plane,
        # cos 45 deg on a right-angled crease; its 8th power keeps creases in place
        flat = np.divide(np.sqrt(np.einsum("ij,ij->i", Sv, Sv)), count, out=np.zeros_like(count),
                         where=count > 0)
        weight = (t * flat**8)[:, None]
        Nv = _unit(Sv)
    for _ in range(int(iterations)):
        c = (U.take(F[:, 0], axis=0) + U.take(F[:, 1], axis=0) + U.take(F[:, 2], axis=0)) / 3.0
        b = inc @ (N * np.einsum("ij,ij->i", N, c)[:, None])
        step = scale * (b - np.einsum("ijk,ik->ij", M, U))
        if t > 0:
            d = inv_deg * (adj @ U) - U
            d -= np.einsum("ij,ij->i", d, Nv)[:, None] * Nv
            step += weight * d
        U = U + step
    return U


def mean_adjacent_distance(C: np.ndarray, edge_pairs: np.ndarray) -> float:
    """Mean distance between the centroids of edge-adjacent faces (1 if there are none)."""
    if len(edge_pairs) == 0:
        return 1.0
    d = C.take(edge_pairs[:, 0], axis=0) - C.take(edge_pairs[:, 1], axis=0)
    value = float(np.sqrt(np.einsum("ij,ij->i", d, d)).mean())
    return value if value > 0 else 1.0


def _labelled(gen: Generator, label: str) -> Generator:
    """Run ``gen``, yielding ``label`` for each of its items and once at its end; returns
    its return value."""
    while True:
        try:
            next(gen)
        except StopIteration as stop:
            yield label
            return stop.value
        yield label


def _guidance_jumps(V: np.ndarray, F: np.ndarray, topology: Topology, smoothing: int) -> np.ndarray:
    """Angle in degrees between the guidance normals of every edge-adjacent face pair."""
    return drain(_guidance_jumps_steps(V, F, topology, smoothing))


def _smoothed_normals_steps(V, F, topology: Topology, smoothing: int) -> Generator:
    """Unit face normals of ``V`` averaged ``smoothing`` times over the vertex ring of each
    face (area-weighted, no range term), and the face areas; a generator that yields a
    label between its phases and returns ``(N, area)``."""
    N, area = _normals_areas(np.asarray(V, dtype=np.float64), F)
    yield "face normals"
    B = yield from _labelled(topology.face_adjacency_vertex_steps(), "face rings")
    for _ in range(int(smoothing)):
        N = _unit(_patch_sums(B, area[:, None] * N))
        yield "smoothing"
    return N, area


def _guidance_jumps_steps(V, F, topology: Topology, smoothing: int) -> Generator:
    """:func:`_guidance_jumps` as a generator that yields a label between its phases."""
    N, area = yield from _smoothed_normals_steps(V, F, topology, smoothing)
    P = topology.face_adjacency_edge
    if len(P) == 0:
        return np.zeros(0)
    yield "face pairs"
    G = yield from _labelled(guidance_normals_steps(N, area, topology), "guidance normals")
    cosang = np.einsum("ij,ij->i", G.take(P[:, 0], axis=0), G.take(P[:, 1], axis=0))
    del G
    yield "jumps"
    return np.degrees(np.arccos(np.clip(cosang, -1.0, 1.0)))


def feature_share(V: np.ndarray, F: np.ndarray, topology: Topology, *, angle: float = 30.0,
                  smoothing: int = 2) -> float:
    """Share of edge-adjacent face pairs whose guidance normals differ by more than ``angle``.

    The face normals of ``V`` are averaged ``smoothing`` times over the vertex ring
    (area-weighted, no range term), then :func:`guidance_normals` picks for every face
    the flattest patch that holds it.  Across a crease the two faces take patches on
    their own sides, so their guidance normals differ by about the dihedral angle;
    on a smooth surface, even a noisy one, neighbouring guidance normals stay close.
    Read on the noisy mesh alone: 0.04-0.10 on the CAD parts of the project's data,
    0.003-0.015 on the CT bones at 0.3-0.7 noise (docs/ours-default.md), but also
    0.04-0.06 on coarse smooth meshes (the decimated frog bone): see :func:`crease_score`.
    """
    return _share_above(_guidance_jumps(V, F, topology, smoothing), angle)


def _share_above(jumps: np.ndarray, angle: float) -> float:
    """Share of the jumps above ``angle`` (0 without any)."""
    return float(np.mean(jumps > angle)) if len(jumps) else 0.0


def crease_score(V: np.ndarray, F: np.ndarray, topology: Topology, *, angle: float = 30.0,
                 smoothing: int = 2) -> tuple[float, float]:
    """How much of the mesh's large normal jumps form a separate, sharp mode.

    With the guidance jumps of :func:`feature_share` over the ``P`` edge-adjacent face
    pairs, ``w`` of them above ``angle`` and ``s`` above ``2 angle``, returns
    ``(score, share)`` with ``score = s / (w + sqrt(P) / 2)`` and ``share = s / P``.
    A sharp crease makes a jump of about its dihedral angle across one edge, with flat
    sides, so its jumps gather far above ``angle`` (``s`` close to ``w``); noise and
    the coarse sampling of a curved surface make a tail that falls off from small jumps,
    with few past ``2 angle``.  The ratio does not scale with the resolution as a share
    does (the term ``sqrt(P) / 2``, about the edge count of one crease line across the
    mesh, keeps a handful of stray jumps from scoring).  Read on the noisy mesh alone:
    0.4-0.9 on the CAD parts of the project's data, the sharp block and a cube, at most
    0.2 on the bones, the frog bone, spheres and smooth scans (docs/ours-default.md).
    Creases sharper than about ``180 - 2 angle`` degrees of dihedral (those that turn
    the normal by less than about 60 degrees) count as smooth.
    """
    return drain(crease_score_steps(V, F, topology, angle=angle, smoothing=smoothing))


def crease_score_steps(V, F, topology: Topology, *, angle: float = 30.0,
                       smoothing: int = 2) -> Generator:
    """:func:`crease_score` as a generator that yields a label between its phases."""
    jumps = yield from _guidance_jumps_steps(V, F, topology, smoothing)
    if len(jumps) == 0:
        return 0.0, 0.0
    wide = int(np.count_nonzero(jumps > angle))
    sharp = int(np.count_nonzero(jumps > 2.0 * angle))
    return sharp / (wide + 0.5 * np.sqrt(len(jumps))), sharp / len(jumps)


def facing_share(V: np.ndarray, F: np.ndarray, topology: Topology, *, smoothing: int = 2) -> float:
    """Area share of the faces whose normal is within 90 degrees of the mean normal.

    The face normals of ``V`` are averaged ``smoothing`` times over the vertex ring, as
    in :func:`feature_share`, against the noise.  A range image (a depth-camera scan from
    one viewpoint: a height field) has all its normals on the side of the camera, so it
    reads about 1; a closed surface has a zero mean normal and an open tube (a bone cut
    at the shaft) about 0.5; 0 for a mesh without a boundary edge (closed: not a scan).
    """
    return drain(facing_share_steps(V, F, topology, smoothing=smoothing))


def facing_share_steps(V, F, topology: Topology, *, smoothing: int = 2) -> Generator:
    """:func:`facing_share` as a generator that yields a label between its phases."""
    if topology.n_faces == 0 or not np.any(topology.edge_face_count == 1):
        return 0.0
    N, area = yield from _smoothed_normals_steps(V, F, topology, smoothing)
    m = (area[:, None] * N).sum(axis=0)
    if not np.any(m):
        return 0.0
    total = float(area.sum())
    return float(area[N @ m > 0].sum()) / total if total > 0 else 0.0


#: Topology attributes that only the detector and the face scheme read.
_DETECTOR_ARRAYS = ("face_adjacency_vertex", "face_adjacency_edge", "face_edge_incidence", "face_edges",
                    "vertex_faces")


def auto_choice(V: np.ndarray, topology: Topology, p: dict) -> str:
    """What ``scheme='auto'`` runs on ``V``: ``'vertices'``, ``'face-normals'`` or ``'both'``.

    ``'both'`` (kept by :func:`auto_steps`) where the detector ``feature_detector`` reads
    creases; otherwise, with ``feature_detector='score'``, ``'face-normals'`` on a range
    scan (:func:`facing_share` at least ``scan_facing``), else ``'vertices'``.
    """
    return drain(auto_choice_steps(V, topology, p))


def auto_choice_steps(V: np.ndarray, topology: Topology, p: dict) -> Generator:
    """:func:`auto_choice` as a generator that yields a label between the phases of the
    crease detector (none when the decision is remembered); returns the choice."""
    if topology.n_faces == 0:
        return "vertices"
    V = np.ascontiguousarray(V, dtype=np.float64)
    # the last decision of this topology, for the same input and detector parameters (a
    # slider change of another parameter, or the second call of one run, reads it)
    key = (hashlib.blake2b(V.data, digest_size=16).digest(),
           *(p.get(name) for name in ("feature_detector", "feature_score", "scan_facing",
                                      "feature_threshold")))
    last = topology.derived.get("method.normals.choice")
    if last is not None and last[0] == key:
        return last[1]
    before = set(topology.__dict__)
    if p.get("feature_detector", "share") == "score":
        if (yield from crease_score_steps(V, topology.F, topology))[0] >= float(p["feature_score"]):
            choice = "both"
        elif (yield from facing_share_steps(V, topology.F, topology)) >= float(p["scan_facing"]):
            choice = "face-normals"
        else:
            choice = "vertices"
    else:
        share = _share_above((yield from _guidance_jumps_steps(V, topology.F, topology, 2)), 30.0)
        choice = "both" if share >= float(p["feature_threshold"]) else "vertices"
    topology.derived["method.normals.choice"] = (key, choice)
    if choice == "vertices":
        # the vertex scheme needs none of the face arrays the detector built (about 320 MB
        # at 1.2M faces): free them before its solver allocates; they are rebuilt on demand
        for name in _DETECTOR_ARRAYS:
            if name not in before:
                topology.__dict__.pop(name, None)
        release_freed_memory()
    return choice


def use_face_scheme(V: np.ndarray, topology: Topology, p: dict) -> bool:
    """Whether method ``ours`` runs the face-normal scheme (alone or beside the vertex
    scheme) for these parameters and mesh: ``scheme='face-normals'``, or ``'auto'`` and
    :func:`auto_choice` is not ``'vertices'``."""
    return drain(use_face_scheme_steps(V, topology, p))


def use_face_scheme_steps(V: np.ndarray, topology: Topology, p: dict) -> Generator:
    """:func:`use_face_scheme` as a generator that yields a label between the phases of
    the crease detector; returns the answer."""
    if p["scheme"] == "auto":
        return (yield from auto_choice_steps(V, topology, p)) != "vertices"
    return bool(p["scheme"] == "face-normals")


def residual_correlation(V: np.ndarray, U: np.ndarray, topology: Topology) -> float:
    """Correlation of the normal residual between the two ends of the mesh edges.

    ``r_i = (v_i - u_i) . n_i`` with ``n`` the area-weighted vertex normals of ``U``;
    returns ``mean_edges(r_i r_j) / mean_vertices(r_i^2)``.  Noise drawn independently per
    vertex gives about 0; shape that a filter took away with the noise (a rounded crease,
    a flattened bump) is smooth along the surface and makes it positive.  Needs no clean
    mesh.
    """
    F = topology.F
    E = topology.edges
    if len(E) == 0:
        return 0.0
    a, b, c = U.take(F[:, 0], axis=0), U.take(F[:, 1], axis=0), U.take(F[:, 2], axis=0)
    X = np.cross(b - a, c - a)  # area-weighted face normals
    Nv = _unit(topology.vertex_faces @ X)
    r = np.einsum("ij,ij->i", np.asarray(V, dtype=np.float64) - U, Nv)
    den = float(np.mean(r * r))
    if den <= 0:
        return 0.0
    return float(np.mean(r.take(E[:, 0]) * r.take(E[:, 1]))) / den


def _scaled(gen, lo: float, hi: float):
    """Run the generator ``gen``, passing on its progress with fractions mapped into
    ``[lo, hi]`` and no iteration numbers; returns its value."""
    while True:
        try:
            prog = next(gen)
        except StopIteration as stop:
            return stop.value
        yield Progress(lo + (hi - lo) * prog.fraction, prog.message, None,
                       estimate=getattr(prog, "estimate", None))


def auto_steps(solver, V: np.ndarray, params: dict, *, choice: str | None = None) -> Generator:
    """``scheme='auto'`` where :func:`auto_choice` is not ``'vertices'``; returns ``(U, info)``.

    On a range scan without creases the face scheme alone; on a creased mesh both
    schemes, keeping the face scheme if its :func:`residual_correlation` is lower than
    the vertex scheme's by at least ``feature_margin``, else the vertex scheme.

    ``solver`` is the calling :class:`~carpal_denoise.method.algorithm.OursSolver`, ``params``
    its parameters as given, ``choice`` the :func:`auto_choice` of ``V`` if the caller has
    it.  ``info["scheme"]`` names the pick and ``info["residual_correlation"]`` holds both
    scores.
    """
    topology = solver.topology
    p = solver._params(params)
    if choice is None:
        choice = auto_choice(V, topology, p)
    if choice == "face-normals":  # a range scan: the face scheme alone
        U, info = yield from face_filter_steps(topology, V, p)
        return U, {**info, "scheme": "face-normals"}
    U_v, info_v = yield from _scaled(solver.steps(V, **{**params, "scheme": "vertices"}), 0.0, 0.3)
    U_f, info_f = yield from _scaled(face_filter_steps(topology, V, p), 0.3, 1.0)
    scores = {"vertices": residual_correlation(V, U_v, topology),
              "face-normals": residual_correlation(V, U_f, topology)}
    # the face scheme must be whiter by a margin: on finely curved parts (rocker-arm)
    # the two scores are within 0.02 and the vertex scheme is better
    margin = float(p["feature_margin"])
    pick = "face-normals" if scores["face-normals"] + margin <= scores["vertices"] else "vertices"
    U, info = (U_f, info_f) if pick == "face-normals" else (U_v, info_v)
    info = {**info, "scheme": pick, "residual_correlation": scores}
    yield Progress(1.0, f"auto: {pick} (residual correlation {scores['vertices']:.3f} vertices, "
                   f"{scores['face-normals']:.3f} face normals)", info["iterations"])
    return U, info


def _guidance(N0: np.ndarray, A: np.ndarray, topology: Topology, p: dict) -> np.ndarray | None:
    kind = p["face_guidance"]
    if kind == "patch":
        return guidance_normals(N0, A, topology)
    if kind == "adaptive":
        return guidance_normals(N0, A, topology, ratio=float(p["face_guidance_ratio"]))
    return None


def face_filter_steps(topology: Topology, V: np.ndarray, p: dict, *,
                      estimate_seconds: float = 0.1) -> Generator:
    """The scheme of the module docstring as a generator; returns ``(U, info)``.

    ``p`` holds the ``face_*`` parameters of method ``ours``.  Yields a
    :class:`~carpal_denoise.registry.Progress` after every round; one that is not the
    last carries the current vertices as ``estimate`` when ``estimate_seconds`` passed
    since the last one (as the vertex scheme's do).
    """
    F = topology.F
    U = np.array(V, dtype=np.float64, copy=True)
    if topology.n_faces == 0:
        return U, {"iterations": 0, "records": [], "scheme": "face-normals"}
    graph = FaceGraph.for_topology(topology, p["face_graph"])
    rounds = int(p["face_rounds"])
    records: list = []
    shown = time.perf_counter()
    for r in range(rounds):
        N0, A, C = face_geometry(U, F)
        s_abs = float(p["face_sigma_s"]) * mean_adjacent_distance(C, graph.edge_pairs)
        g = filter_face_normals(graph, N0, C, iterations=int(p["face_normal_iterations"]),
                                beta=float(p["face_beta"]), sigma_s=s_abs,
                                sigma_r=float(p["face_sigma_r"]), range_kernel=p["face_range"],
                                guidance=_guidance(N0, A, topology, p), tol=float(p["face_tol"]),
                                records=records)
        U = vertex_update(U, F, g, topology, int(p["face_vertex_iterations"]),
                          tangential=float(p["face_tangential"]))
        estimate = None
        now = time.perf_counter()
        if r + 1 < rounds and now - shown >= estimate_seconds:
            shown, estimate = now, U.copy()
        yield Progress((r + 1) / rounds, f"face normals: round {r + 1}/{rounds}", r + 1,
                       estimate=estimate)
    return U, {"iterations": rounds, "records": records, "scheme": "face-normals"}
