"""Private helpers of the feature-preserving baselines ``gnf``, ``rmd`` and ``msal``.

Vectorised numpy/scipy; arrays in, new arrays out.  The structures that depend only on
the connectivity (patches, inner edges, chunking of the pairwise comparisons, edge
opposite corners) are cached per :class:`carpal_denoise.mesh.topology.Topology` object, weakly, so
they are built once per mesh and reused by every run, noise draw and slider change.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from carpal_denoise.baselines._common import unit_rows
from carpal_denoise.mesh.topology import Topology

__all__ = [
    "FacePairs",
    "chunk_rows",
    "row_chunks",
    "vertex_ring",
    "PatchStructure",
    "cotangent_weights",
    "edge_face_pairs",
    "patch_consistency",
    "patch_structure",
    "radius_neighbourhood",
    "tukey",
]


# Entries (faces x K x K) of one block of pairwise normal comparisons: ~16 MB of float64.
_BLOCK = 1 << 21


def _cached(topology: Topology, key, build):
    store = topology.derived.setdefault("baselines._guided", {})
    if key not in store:
        store[key] = build()
    return store[key]


def rowdot(X: np.ndarray, Y: np.ndarray) -> np.ndarray:
    """Row-wise dot products of two ``(k, 3)`` arrays."""
    return np.einsum("ij,ij->i", X, Y)


def gather(X: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """``X[idx]`` along the first axis (``take`` is several times faster than fancy
    indexing for row gathers of ``(k, 3)`` arrays)."""
    return X.take(idx, axis=0)


def tukey(x: np.ndarray, sigma: float) -> np.ndarray:
    """Tukey's bi-weight ``(1 - (x / sigma)^2)^2`` for ``|x| < sigma``, else 0.

    This is the weight function ``psi(x) / x`` of Tukey's robust estimator (up to the
    constant factor 1/2, which cancels in a normalised average).  Note the bracket:
    ``(x / sigma)^2``, not ``x^2 / sigma * sigma``.
    """
    r = np.asarray(x, dtype=np.float64) / float(sigma)
    return np.where(np.abs(r) < 1.0, (1.0 - r * r) ** 2, 0.0)


# ----------------------------------------------------------------------------- patches
# Pairs of faces per chunk of the per-pair computations (weights, gathers): bounds
# their float temporaries to a few tens of MB whatever the size of the mesh.
_CHUNK = 1 << 20


def row_chunks(indptr: np.ndarray, target: int | None = None):
    """Consecutive row ranges ``(lo, hi)`` of a CSR holding about ``target`` entries each
    (at least one row per range)."""
    target = int(_CHUNK if target is None else target)
    m = len(indptr) - 1
    lo = 0
    while lo < m:
        hi = int(np.searchsorted(indptr, indptr[lo] + target, side="right")) - 1
        hi = max(lo + 1, min(m, hi))
        yield lo, hi
        lo = hi


def chunk_rows(indptr: np.ndarray, lo: int, hi: int) -> np.ndarray:
    """Row index of every entry of rows ``lo..hi-1`` of a CSR (int32)."""
    return np.repeat(np.arange(lo, hi, dtype=np.int32), np.diff(indptr[lo : hi + 1]))


def vertex_ring(topology: Topology) -> tuple[np.ndarray, np.ndarray, sp.csr_matrix]:
    """Faces sharing a vertex with each face, itself included: ``(indptr, cols, B)``.

    ``B`` is ``topology.face_adjacency_vertex`` (ones, sorted indices, diagonal
    included), and ``indptr`` (int64) / ``cols`` (int32) are its pattern, so no second
    copy of the largest connectivity is made.
    """
    B = topology.face_adjacency_vertex
    if not B.has_sorted_indices:  # pragma: no cover - Topology sorts it
        B = B.sorted_indices()
    return B.indptr.astype(np.int64), B.indices.astype(np.int32, copy=False), B


@dataclass(frozen=True)
class PatchStructure:
    """Connectivity behind the guidance patches of guided normal filtering.

    The patch of face ``j`` is ``j`` and every face sharing a vertex with it (Zhang et
    al. 2015, Sec. 4).  Attributes are read-only.

    Attributes
    ----------
    indptr, cols, rows : numpy.ndarray
        CSR of the patches: patch ``j`` is ``cols[indptr[j]:indptr[j + 1]]`` (sorted);
        ``rows`` repeats ``j`` along it (int32).  The relation is symmetric, so row ``i``
        also lists the patches containing face ``i``, the candidates for its guidance.
    ones : scipy.sparse.csr_matrix
        The same pattern as an ``(m, m)`` matrix of ones (patch sums); this is
        ``topology.face_adjacency_vertex`` itself.
    blocks : tuple of (faces, members, pairs)
        The patches grouped by size for the pairwise comparisons.  ``members`` is
        ``(len(faces), K)`` (int32), padded with the patch's own face (a repeat does not
        change a maximum over pairs).  ``pairs`` is the ``(iu, ju)`` of
        ``numpy.triu_indices(K, 1)``, the pairs of members compared for every patch of
        the block (on the fly, member by member against the later members), or ``None``
        for large patches, which are compared with a Gram matrix.
    pairs : numpy.ndarray, shape (P, 2)
        Faces sharing an edge (the "edges" of the normal field).
    inner_indptr, inner_pairs : numpy.ndarray
        CSR ``(m, P)``: the pairs lying inside each patch (both faces in the patch),
        sorted within a patch; ``inner_pairs`` is int32.
    """

    indptr: np.ndarray
    cols: np.ndarray
    rows: np.ndarray
    ones: sp.csr_matrix
    blocks: tuple
    pairs: np.ndarray
    inner_indptr: np.ndarray
    inner_pairs: np.ndarray


# Patches larger than this are compared with a Gram matrix (all K x K entries) instead
# of member pair by member pair.
_LARGE_PATCH = 40


def _blocks(size: np.ndarray) -> list[np.ndarray]:
    """Split the faces, sorted by patch size, into blocks of at most ``_BLOCK`` pairs."""
    order = np.argsort(size, kind="stable")
    out = []
    start, m = 0, len(size)
    while start < m:
        k = int(size[order[start]])
        stop = min(m, start + max(1, _BLOCK // max(1, k * k)))
        while stop - start > 1 and int(size[order[stop - 1]]) ** 2 * (stop - start) > _BLOCK:
            stop = start + max(1, (stop - start) // 2)
        out.append(order[start:stop])
        start = stop
    return out


def _inner_pairs(B: sp.csr_matrix, pairs: np.ndarray, m: int) -> tuple[np.ndarray, np.ndarray]:
    """CSR ``(m, P)`` of the edge pairs inside each patch, built by blocks of pairs."""
    if not len(pairs):
        return np.zeros(m + 1, np.int64), np.zeros(0, np.int32)
    patch, pair = [], []
    for lo in range(0, len(pairs), _ROWS):
        hi = min(len(pairs), lo + _ROWS)
        M = B[pairs[lo:hi, 0]].multiply(B[pairs[lo:hi, 1]]).tocsr()  # (k, m)
        M.eliminate_zeros()
        M.sort_indices()
        patch.append(M.indices.astype(np.int32))
        pair.append(np.repeat(np.arange(lo, hi, dtype=np.int32), np.diff(M.indptr)))
        del M
    patch = np.concatenate(patch)
    pair = np.concatenate(pair)  # ascending
    order = np.argsort(patch, kind="stable")  # keeps the pairs ascending in a patch
    inner_pairs = pair.take(order)
    del order, pair
    inner_indptr = np.zeros(m + 1, np.int64)
    np.cumsum(np.bincount(patch, minlength=m), out=inner_indptr[1:])
    return inner_indptr, inner_pairs


def patch_structure(topology: Topology) -> PatchStructure:
    """The :class:`PatchStructure` of a mesh (built once per topology)."""

    def build() -> PatchStructure:
        m = topology.n_faces
        indptr, cols, B = vertex_ring(topology)
        size = np.diff(indptr)
        blocks = []
        for faces in _blocks(size):
            kmax = int(size[faces].max())
            slot = np.arange(kmax)[None, :] < size[faces][:, None]
            idx = np.minimum(indptr[faces][:, None] + np.arange(kmax)[None, :], len(cols) - 1)
            members = np.where(slot, cols[idx], faces[:, None]).astype(np.int32)
            del slot, idx
            tri = None
            if kmax <= _LARGE_PATCH:
                tri = tuple(np.triu_indices(kmax, 1))
                for arr in tri:
                    arr.setflags(write=False)
            members.setflags(write=False)
            blocks.append((faces, members, tri))
        pairs = topology.face_adjacency_edge
        inner_indptr, inner_pairs = _inner_pairs(B, pairs, m)
        for arr in (cols, indptr, inner_indptr, inner_pairs):
            arr.setflags(write=False)
        rows = chunk_rows(indptr, 0, m)
        rows.setflags(write=False)
        return PatchStructure(indptr, cols, rows, B, tuple(blocks), pairs, inner_indptr, inner_pairs)

    return _cached(topology, "patches", build)


def _segment_max(values: np.ndarray, indptr: np.ndarray, empty: float = 0.0) -> np.ndarray:
    """Maximum of ``values[indptr[i]:indptr[i+1]]`` per row; ``empty`` for empty rows."""
    n = len(indptr) - 1
    out = np.full(n, empty, dtype=np.float64)
    full = np.diff(indptr) > 0
    if len(values) and full.any():
        out[full] = np.maximum.reduceat(values, indptr[:-1][full])
    return out


def _segment_sum(values: np.ndarray, indptr: np.ndarray) -> np.ndarray:
    """Sum of ``values[indptr[i]:indptr[i+1]]`` per row (0 for empty rows)."""
    out = np.zeros(len(indptr) - 1)
    full = np.diff(indptr) > 0
    if len(values) and full.any():
        out[full] = np.add.reduceat(values, indptr[:-1][full])
    return out


def patch_consistency(N: np.ndarray, ps: PatchStructure, eps: float = 1e-9) -> np.ndarray:
    """Consistency ``H = D * R`` of every patch (Zhang et al. 2015, Eqs. 3-5).

    ``D`` is the largest normal difference ``||n_a - n_b||`` between two faces of the
    patch; ``R = max_e phi(e) / (eps + sum_e phi(e))`` over the edges inside the patch,
    with ``phi(e) = ||n_f - n_g||`` across the edge.  Lower is more consistent.  A patch
    with no inner edge gets ``R = 0``.

    Computed by blocks of patches: no array over all the pairs of a patch is kept.

    Parameters
    ----------
    N : numpy.ndarray, shape (m, 3)
        Face normals (unit, or zero for degenerate faces).
    ps : PatchStructure

    Returns
    -------
    numpy.ndarray, shape (m,)
    """
    m = len(N)
    # single precision for the pairwise part: it only ranks patches, and halves the
    # memory traffic of the largest gathers
    N32 = N.astype(np.float32)
    sq = rowdot(N32, N32)
    X, Y, Z = (np.ascontiguousarray(N32[:, k]) for k in range(3))
    D2 = np.zeros(m)
    for faces, members, tri in ps.blocks:
        if tri is not None:
            K = members.shape[1]
            if K < 2:
                continue
            # member by member against the later members, vectorised over the faces of
            # the block (members gathered once, as (K, faces) component arrays); the
            # same float32 operations, in the same order, as a row-wise dot product
            mT = np.ascontiguousarray(members.T)
            Px, Py, Pz, S = X.take(mT), Y.take(mT), Z.take(mT), sq.take(mT)
            best = np.full(len(faces), -np.inf, dtype=np.float32)
            # pads (repeats of the patch's own face) sit in the slots past the
            # smallest patch of the block: only those slots need the pad test
            kmin = int(np.diff(ps.indptr)[faces].min())
            for i in range(K - 1):
                dot = Px[i] * Px[i + 1 :]
                dot += Py[i] * Py[i + 1 :]
                dot += Pz[i] * Pz[i + 1 :]
                d2 = (S[i] + S[i + 1 :]) - 2.0 * dot
                j = max(i + 1, kmin)
                if j < K:  # pad pairs compare a face with itself
                    d2[j - i - 1 :][mT[i] == mT[j:]] = 0.0
                np.maximum(best, d2.max(axis=0), out=best)
            D2[faces] = best
        else:
            P = N32.take(members, axis=0)
            s = sq.take(members)
            G = s[:, :, None] + s[:, None, :] - 2.0 * np.matmul(P, P.transpose(0, 2, 1))
            D2[faces] = G.reshape(len(faces), -1).max(axis=1)
    D = np.sqrt(np.maximum(D2, 0.0))
    D[D2 < 1e-12] = 0.0  # identical normals: exactly consistent
    total = np.zeros(m)
    peak = np.zeros(m)
    if len(ps.pairs):
        diff = N.take(ps.pairs[:, 0], axis=0) - N.take(ps.pairs[:, 1], axis=0)
        tv = np.sqrt(rowdot(diff, diff))
        del diff
        ip = ps.inner_indptr
        for lo, hi in row_chunks(ip):
            vals = tv.take(ps.inner_pairs[ip[lo] : ip[hi]])
            seg = ip[lo : hi + 1] - ip[lo]
            total[lo:hi] = _segment_sum(vals, seg)
            peak[lo:hi] = _segment_max(vals, seg)
    return D * peak / (total + eps)


# ------------------------------------------------------------- radius neighbourhood
@dataclass(frozen=True)
class FacePairs:
    """CSR face pairs: row ``i`` is ``cols[indptr[i]:indptr[i + 1]]`` (``cols`` int32)."""

    cols: np.ndarray
    indptr: np.ndarray
    n_faces: int

    @property
    def rows(self) -> np.ndarray:
        """Row of every pair (built on demand, not stored)."""
        return chunk_rows(self.indptr, 0, self.n_faces)

    def matrix(self, weights: np.ndarray) -> sp.csr_matrix:
        """The ``(m, m)`` CSR matrix holding ``weights`` on the pairs."""
        return sp.csr_matrix((weights, self.cols, self.indptr), shape=(self.n_faces,) * 2)


def radius_neighbourhood(C: np.ndarray, topology: Topology, radius: float) -> FacePairs:
    """Faces whose centroid lies within ``radius`` of face ``i``'s, reached from ``i``.

    The set grown from face ``i`` by repeatedly adding faces that share a vertex with a
    face already in the set and whose centroid lies within ``radius`` of ``c_i`` (the
    breadth-first search of the reference implementation of Zhang et al. 2015), face
    ``i`` itself included.  Vectorised over the faces: each round is one sparse product
    of the new frontier with the vertex adjacency of the faces, done for blocks of
    ``_ROWS`` faces at a time to bound the memory on large meshes.

    Parameters
    ----------
    C : numpy.ndarray, shape (m, 3)
        Face centroids.
    topology : carpal_denoise.mesh.topology.Topology
    radius : float

    Returns
    -------
    FacePairs
        Rows sorted, columns sorted within a row.
    """
    m = topology.n_faces
    indptr, cols, B = vertex_ring(topology)
    r2 = float(radius) ** 2
    parts = []
    counts = np.zeros(m, np.int64)
    for lo in range(0, m, _ROWS):
        hi = min(m, lo + _ROWS)
        keys = _radius_rows(C, B, indptr, cols, r2, lo, hi)
        r = keys // m
        parts.append((keys - r * m).astype(np.int32))
        counts[lo:hi] = np.bincount(r - lo, minlength=hi - lo)
        del keys, r
    out_cols = np.concatenate(parts) if parts else np.zeros(0, np.int32)
    out_indptr = np.zeros(m + 1, np.int64)
    np.cumsum(counts, out=out_indptr[1:])
    return FacePairs(out_cols, out_indptr, m)


# Seed faces per block of the radius search (bounds its temporaries to ~100 MB).
_ROWS = 1 << 16


def _radius_rows(C, B, indptr, ring, r2, lo, hi) -> np.ndarray:
    """Sorted keys ``i * m + j`` of the radius neighbourhoods of the faces ``lo..hi-1``.

    ``B`` is the vertex adjacency of the faces (diagonal included), ``indptr`` and
    ``ring`` its pattern."""
    m = B.shape[0]
    ids = np.arange(lo, hi, dtype=np.int64)
    a, b = indptr[lo], indptr[hi]
    rows = chunk_rows(indptr, lo, hi).astype(np.int64)
    cols = ring[a:b].astype(np.int64)
    off = rows != cols
    rows, cols = rows[off], cols[off]
    diff = gather(C, rows) - gather(C, cols)
    keep = rowdot(diff, diff) <= r2
    rows, cols = rows[keep], cols[keep]
    reached = np.sort(np.concatenate([ids * m + ids, rows * m + cols]))
    while len(rows):
        frontier = sp.csr_matrix((np.ones(len(rows)), (rows - lo, cols)), shape=(hi - lo, m))
        cand = (frontier @ B).tocoo()
        r = cand.row.astype(np.int64) + lo
        c = cand.col.astype(np.int64)
        del cand, frontier
        key = r * m + c
        pos = np.minimum(np.searchsorted(reached, key), len(reached) - 1)
        new = reached[pos] != key
        r, c, key = r[new], c[new], key[new]
        diff = gather(C, r) - gather(C, c)
        keep = rowdot(diff, diff) <= r2
        rows, cols = r[keep], c[keep]
        if len(rows):
            reached = np.sort(np.concatenate([reached, key[keep]]))
    return reached


# -------------------------------------------------------------------------- edges
def edge_face_pairs(topology: Topology) -> np.ndarray:
    """For every undirected edge, two faces using it ``(E, 2)``; ``-1`` where missing.

    Boundary edges have one face (second entry ``-1``); on a non-manifold edge the two
    lowest-numbered faces are listed.
    """

    def build() -> np.ndarray:
        fe = topology.face_edges.ravel()
        faces = np.repeat(np.arange(topology.n_faces, dtype=np.int64), 3)
        ok = fe >= 0
        fe, faces = fe[ok], faces[ok]
        order = np.lexsort((faces, fe))
        fe, faces = fe[order], faces[order]
        E = len(topology.edges)
        out = np.full((E, 2), -1, dtype=np.int64)
        first = np.ones(len(fe), bool)
        first[1:] = fe[1:] != fe[:-1]
        out[fe[first], 0] = faces[first]
        second = np.zeros(len(fe), bool)
        second[1:] = (~first[1:]) & first[:-1]
        out[fe[second], 1] = faces[second]
        out.setflags(write=False)
        return out

    return _cached(topology, "edge_faces", build)


def cotangent_weights(V: np.ndarray, F: np.ndarray, topology: Topology) -> np.ndarray:
    """Cotangent weight ``(cot a + cot b) / 2`` of every edge ``(E,)``, clamped at 0.

    Each face adds half the cotangent of its angle opposite the edge; degenerate
    corners contribute nothing.
    """
    E = len(topology.edges)
    w = np.zeros(E)
    fe = topology.face_edges  # sides (0,1), (1,2), (2,0) -> opposite corners 2, 0, 1
    for side, opp in ((0, 2), (1, 0), (2, 1)):
        a = F[:, opp]
        b = F[:, (opp + 1) % 3]
        c = F[:, (opp + 2) % 3]
        u = V[b] - V[a]
        v = V[c] - V[a]
        dot = np.einsum("ij,ij->i", u, v)
        cross = np.linalg.norm(np.cross(u, v), axis=1)
        cot = np.divide(dot, cross, out=np.zeros_like(dot), where=cross > 1e-300)
        ok = fe[:, side] >= 0
        np.add.at(w, fe[ok, side], 0.5 * cot[ok])
    return np.maximum(w, 0.0)


def corners(V: np.ndarray, F: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The three corner arrays ``V[F[:, k]]``."""
    return gather(V, F[:, 0]), gather(V, F[:, 1]), gather(V, F[:, 2])


def centroids(V: np.ndarray, F: np.ndarray) -> np.ndarray:
    """Face centroids ``(m, 3)`` (same values as ``_common.face_centroids``, faster)."""
    a, b, c = corners(V, F)
    return (a + b + c) / 3.0


def face_normals_areas(V: np.ndarray, F: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unit face normals (zero for degenerate faces) and areas, from one cross product."""
    a, b, c = corners(V, F)
    X = np.cross(b - a, c - a)
    return unit_rows(X), 0.5 * np.sqrt(rowdot(X, X))


def mean_edge_centroid_distance(C: np.ndarray, pairs: np.ndarray, fallback) -> float:
    """Mean centroid distance over edge-adjacent face pairs.

    ``fallback`` (a number, or a callable giving one, called only when needed) is used
    when no two faces share an edge or the mean is 0; 1 if that is not positive either.
    """
    if len(pairs):
        diff = gather(C, pairs[:, 0]) - gather(C, pairs[:, 1])
        d = np.sqrt(rowdot(diff, diff)).mean()
        if d > 0:
            return float(d)
    value = float(fallback() if callable(fallback) else fallback)
    return value if value > 0 else 1.0


def face_geometry(V: np.ndarray, F: np.ndarray):
    """Unit normals, areas and centroids of the faces, from one gather of the corners."""
    a, b, c = corners(V, F)
    X = np.cross(b - a, c - a)
    return unit_rows(X), 0.5 * np.sqrt(rowdot(X, X)), (a + b + c) / 3.0


def mean_edge_length(V: np.ndarray, topology: Topology) -> float:
    """Mean edge length (``Topology.mean_edge_length`` with a faster gather)."""
    E = topology.edges
    if len(E) == 0:
        return 0.0
    diff = gather(V, E[:, 0]) - gather(V, E[:, 1])
    return float(np.sqrt(rowdot(diff, diff)).mean())


class VertexUpdate:
    """Move vertices towards prescribed face normals (Sun et al. 2007).

    One step is ``x_i <- x_i + 1/|F_i| sum_{f in F_i} n_f (n_f . (c_f - x_i))`` over the
    faces around ``x_i`` whose target normal is non-zero -- the update of
    ``_common.NormalMatcher``, restated with faster gathers and the symmetric 3x3 sums
    kept as six components.

    Parameters
    ----------
    F : numpy.ndarray, shape (m, 3)
    normals : numpy.ndarray, shape (m, 3)
        Target normals; zero rows do not pull.
    topology : carpal_denoise.mesh.topology.Topology
    """

    _PAIRS = ((0, 0), (1, 1), (2, 2), (0, 1), (0, 2), (1, 2))

    def __init__(self, F: np.ndarray, normals: np.ndarray, *, topology: Topology):
        N = np.ascontiguousarray(normals, dtype=np.float64)
        self.F = F
        self.N = N
        inc = topology.vertex_faces
        pulls = (rowdot(N, N) > 0).astype(np.float64)
        count = inc @ pulls
        self._inc = inc
        outer = np.stack([N[:, a] * N[:, b] for a, b in self._PAIRS], axis=1)
        S = inc @ outer
        self._S = [np.ascontiguousarray(S[:, k]) for k in range(6)]
        self._scale = np.divide(1.0, count, out=np.zeros_like(count), where=count > 0)

    def step(self, U: np.ndarray) -> np.ndarray:
        """One update of ``U`` ``(n, 3)``; returns a new array."""
        d = rowdot(self.N, centroids(U, self.F))
        b = self._inc @ (self.N * d[:, None])
        xx, yy, zz, xy, xz, yz = self._S
        x, y, z = U[:, 0], U[:, 1], U[:, 2]
        b[:, 0] -= xx * x + xy * y + xz * z
        b[:, 1] -= xy * x + yy * y + yz * z
        b[:, 2] -= xz * x + yz * y + zz * z
        return U + self._scale[:, None] * b

    def run(self, U: np.ndarray, iterations: int) -> np.ndarray:
        """``iterations`` steps from ``U``; returns a new array."""
        for _ in range(int(iterations)):
            U = self.step(U)
        return U


__all__ += [
    "VertexUpdate",
    "centroids",
    "corners",
    "face_geometry",
    "face_normals_areas",
    "gather",
    "mean_edge_centroid_distance",
    "mean_edge_length",
    "rowdot",
]
