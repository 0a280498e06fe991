"""Private helpers of the feature-preserving baselines ``gnf``, ``rmd`` and ``msal``.

Vectorised numpy/scipy; arrays in, new arrays out.  The structures that depend only on
the connectivity (patches, inner edges, chunking of the pairwise comparisons, edge
opposite corners) are cached per :class:`denoise.geometry.Topology` object, weakly, so
they are built once per mesh and reused by every run, noise draw and slider change.
"""

from __future__ import annotations

import weakref
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from baselines._common import face_neighbourhood, unit_rows
from denoise.geometry import Topology

__all__ = [
    "FacePairs",
    "PatchStructure",
    "cotangent_weights",
    "edge_face_pairs",
    "patch_consistency",
    "patch_structure",
    "radius_neighbourhood",
    "tukey",
]

_CACHE: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()

# Entries (faces x K x K) of one block of pairwise normal comparisons: ~16 MB of float64.
_BLOCK = 1 << 21


def _cached(topology: Topology, key, build):
    store = _CACHE.setdefault(topology, {})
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
@dataclass(frozen=True)
class PatchStructure:
    """Connectivity behind the guidance patches of guided normal filtering.

    The patch of face ``j`` is ``j`` and every face sharing a vertex with it (Zhang et
    al. 2015, Sec. 4).  Attributes are read-only.

    Attributes
    ----------
    indptr, cols, rows : numpy.ndarray
        CSR of the patches: patch ``j`` is ``cols[indptr[j]:indptr[j + 1]]`` (sorted);
        ``rows`` repeats ``j`` along it.  The relation is symmetric, so row ``i`` also
        lists the patches containing face ``i``, the candidates for its guidance.
    ones : scipy.sparse.csr_matrix
        The same pattern as an ``(m, m)`` matrix of ones (patch sums).
    blocks : tuple of (faces, members, pair_ids)
        The patches grouped by size for the pairwise comparisons.  ``members`` is
        ``(len(faces), K)``, padded with the patch's own face (a repeat does not change a
        maximum over pairs).  ``pair_ids`` is ``(len(faces), K(K-1)/2)``: the index in
        ``face_pairs`` of every pair of members (``len(face_pairs)`` for a pad pair), or
        ``None`` for large patches, which are compared on the fly.
    face_pairs : numpy.ndarray, shape (Q, 2)
        Every pair of distinct faces that share a patch, once.
    pairs : numpy.ndarray, shape (P, 2)
        Faces sharing an edge (the "edges" of the normal field).
    inner_indptr, inner_pairs : numpy.ndarray
        CSR ``(m, P)``: the pairs lying inside each patch (both faces in the patch).
    """

    indptr: np.ndarray
    cols: np.ndarray
    rows: np.ndarray
    ones: sp.csr_matrix
    blocks: tuple
    face_pairs: np.ndarray
    pairs: np.ndarray
    inner_indptr: np.ndarray
    inner_pairs: np.ndarray


# Patches larger than this are compared with a Gram matrix on the fly instead of
# through cached pair lists (whose size grows with the square of the patch).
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


def patch_structure(topology: Topology) -> PatchStructure:
    """The :class:`PatchStructure` of a mesh (built once per topology)."""

    def build() -> PatchStructure:
        m = topology.n_faces
        nb = face_neighbourhood(topology, "vertex", include_self=True)
        indptr, cols = nb.indptr, nb.cols
        size = np.diff(indptr)
        A = sp.csr_matrix((np.ones(len(cols)), cols, indptr), shape=(m, m))
        # every pair of faces that share a patch: the upper triangle of A @ A, by blocks
        # of rows to bound the memory on large meshes
        keys = []
        for lo in range(0, m, _ROWS):
            hi = min(m, lo + _ROWS)
            S = (A[lo:hi] @ A).tocsr()
            S.sort_indices()
            r = np.repeat(np.arange(lo, hi, dtype=np.int64), np.diff(S.indptr))
            c = S.indices.astype(np.int64)
            up = c > r
            keys.append(r[up] * m + c[up])
        keys = np.concatenate(keys) if keys else np.zeros(0, np.int64)  # sorted
        srow = keys // m
        scol = keys - srow * m
        blocks = []
        for faces in _blocks(size):
            kmax = int(size[faces].max())
            slot = np.arange(kmax)[None, :] < size[faces][:, None]
            idx = np.minimum(indptr[faces][:, None] + np.arange(kmax)[None, :], len(cols) - 1)
            members = np.where(slot, cols[idx], faces[:, None])
            pair_ids = None
            if kmax <= _LARGE_PATCH:
                iu, ju = np.triu_indices(kmax, 1)
                a, b = members[:, iu], members[:, ju]
                key = np.minimum(a, b) * m + np.maximum(a, b)
                pos = np.minimum(np.searchsorted(keys, key), max(0, len(keys) - 1))
                # int32 halves the largest cached array (pairs number far below 2**31)
                pair_ids = np.where(a != b, pos, len(keys)).astype(np.int32)
                pair_ids.setflags(write=False)
            members.setflags(write=False)
            blocks.append((faces, members, pair_ids))
        face_pairs = np.stack([srow, scol], axis=1).astype(np.int32)
        del srow, scol, keys
        pairs = topology.face_adjacency_edge
        if len(pairs):
            inner = A[pairs[:, 0]].multiply(A[pairs[:, 1]]).T.tocsr()  # (m, P)
            inner.sort_indices()
            inner_indptr = inner.indptr.astype(np.int64)
            inner_pairs = inner.indices.astype(np.int64)
        else:
            inner_indptr = np.zeros(m + 1, np.int64)
            inner_pairs = np.zeros(0, np.int64)
        for arr in (face_pairs, inner_indptr, inner_pairs):
            arr.setflags(write=False)
        rows = np.repeat(np.arange(m, dtype=np.int64), size)
        rows.setflags(write=False)
        return PatchStructure(
            indptr, cols, rows, A, tuple(blocks), face_pairs, pairs, inner_indptr, inner_pairs
        )

    return _cached(topology, "patches", build)


def _segment_max(values: np.ndarray, indptr: np.ndarray, empty: float = 0.0) -> np.ndarray:
    """Maximum of ``values[indptr[i]:indptr[i+1]]`` per row; ``empty`` for empty rows."""
    n = len(indptr) - 1
    out = np.full(n, empty, dtype=np.float64)
    full = np.diff(indptr) > 0
    if len(values) and full.any():
        out[full] = np.maximum.reduceat(values, indptr[:-1][full])
    return out


def patch_consistency(N: np.ndarray, ps: PatchStructure, eps: float = 1e-9) -> np.ndarray:
    """Consistency ``H = D * R`` of every patch (Zhang et al. 2015, Eqs. 3-5).

    ``D`` is the largest normal difference ``||n_a - n_b||`` between two faces of the
    patch; ``R = max_e phi(e) / (eps + sum_e phi(e))`` over the edges inside the patch,
    with ``phi(e) = ||n_f - n_g||`` across the edge.  Lower is more consistent.  A patch
    with no inner edge gets ``R = 0``.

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
    fa, fb = ps.face_pairs[:, 0], ps.face_pairs[:, 1]
    d2 = np.empty(len(fa) + 1, dtype=np.float32)
    d2[:-1] = sq.take(fa) + sq.take(fb) - 2.0 * rowdot(N32.take(fa, axis=0), N32.take(fb, axis=0))
    d2[-1] = 0.0
    D2 = np.zeros(m)
    for faces, members, pair_ids in ps.blocks:
        if pair_ids is not None:
            D2[faces] = d2.take(pair_ids).max(axis=1) if pair_ids.shape[1] else 0.0
        else:
            P = N32.take(members, axis=0)
            s = sq.take(members)
            G = s[:, :, None] + s[:, None, :] - 2.0 * np.matmul(P, P.transpose(0, 2, 1))
            D2[faces] = G.reshape(len(faces), -1).max(axis=1)
    D = np.sqrt(np.maximum(D2, 0.0))
    D[D2 < 1e-12] = 0.0  # identical normals: exactly consistent
    if len(ps.pairs):
        diff = N.take(ps.pairs[:, 0], axis=0) - N.take(ps.pairs[:, 1], axis=0)
        tv = np.sqrt(rowdot(diff, diff))
        vals = tv.take(ps.inner_pairs)
        full = np.diff(ps.inner_indptr) > 0
        total = np.zeros(m)
        if len(vals):
            total[full] = np.add.reduceat(vals, ps.inner_indptr[:-1][full])
        peak = _segment_max(vals, ps.inner_indptr)
    else:
        total = np.zeros(m)
        peak = np.zeros(m)
    return D * peak / (total + eps)


# ------------------------------------------------------------- radius neighbourhood
@dataclass(frozen=True)
class FacePairs:
    """Flat CSR-ordered face pairs ``(rows[k], cols[k])`` with ``indptr`` over rows."""

    rows: np.ndarray
    cols: np.ndarray
    indptr: np.ndarray
    n_faces: int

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
    topology : denoise.geometry.Topology
    radius : float

    Returns
    -------
    FacePairs
        Rows sorted, columns sorted within a row.
    """
    m = topology.n_faces
    nb = face_neighbourhood(topology, "vertex", include_self=False)
    A = sp.csr_matrix((np.ones(len(nb.cols)), nb.cols, nb.indptr), shape=(m, m))
    r2 = float(radius) ** 2
    parts = []
    for lo in range(0, m, _ROWS):
        hi = min(m, lo + _ROWS)
        parts.append(_radius_rows(C, A, nb, r2, lo, hi))
    reached = np.concatenate(parts) if parts else np.zeros(0, np.int64)
    rows = reached // m
    cols = reached - rows * m
    indptr = np.zeros(m + 1, np.int64)
    np.cumsum(np.bincount(rows, minlength=m), out=indptr[1:])
    return FacePairs(rows, cols, indptr, m)


# Seed faces per block of the radius search (bounds its temporaries to ~100 MB).
_ROWS = 1 << 16


def _radius_rows(C, A, nb, r2, lo, hi) -> np.ndarray:
    """Sorted keys ``i * m + j`` of the radius neighbourhoods of the faces ``lo..hi-1``."""
    m = A.shape[0]
    ids = np.arange(lo, hi, dtype=np.int64)
    a, b = nb.indptr[lo], nb.indptr[hi]
    rows, cols = nb.rows[a:b], nb.cols[a:b]
    diff = gather(C, rows) - gather(C, cols)
    keep = rowdot(diff, diff) <= r2
    rows, cols = rows[keep], cols[keep]
    reached = np.sort(np.concatenate([ids * m + ids, rows * m + cols]))
    while len(rows):
        frontier = sp.csr_matrix((np.ones(len(rows)), (rows - lo, cols)), shape=(hi - lo, m))
        cand = (frontier @ A).tocoo()
        r = cand.row.astype(np.int64) + lo
        c = cand.col.astype(np.int64)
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
    topology : denoise.geometry.Topology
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


def cg_solve(A: sp.csr_matrix, B: np.ndarray, X0: np.ndarray, *, rtol: float = 1e-8,
             maxiter: int = 5000):
    """Solve the SPD system ``A X = B`` for all columns at once by Jacobi-preconditioned CG.

    The columns are independent conjugate-gradient runs advanced together; each stops
    when its residual ``||b - A x|| <= rtol ||b||``.  Written with element-wise numpy
    operations and sparse products only (no BLAS level-1 calls, whose thread pools
    behave badly on a shared machine).

    Parameters
    ----------
    A : scipy.sparse.csr_matrix, shape (n, n)
        Symmetric positive definite.
    B, X0 : numpy.ndarray, shape (n, k)
        Right-hand sides and initial guesses.
    rtol : float
    maxiter : int

    Returns
    -------
    X : numpy.ndarray, shape (n, k)
    iterations : int
        Iterations of the slowest column.
    """
    def colsum(P, Q):
        return np.einsum("ij,ij->j", P, Q)

    d = A.diagonal()
    inv = np.divide(1.0, d, out=np.ones_like(d), where=d > 0)[:, None]
    X = np.array(X0, dtype=np.float64, copy=True)
    R = B - A @ X
    Z = inv * R
    P = Z.copy()
    rz = colsum(R, Z)
    target = rtol * np.sqrt(colsum(B, B))
    it = 0
    while it < maxiter:
        active = np.sqrt(colsum(R, R)) > target
        if not active.any():
            break
        AP = A @ P
        pap = colsum(P, AP)
        alpha = np.divide(rz, pap, out=np.zeros_like(rz), where=active & (pap > 0))
        X += alpha * P
        R -= alpha * AP
        Z = inv * R
        rz_new = colsum(R, Z)
        beta = np.divide(rz_new, rz, out=np.zeros_like(rz), where=rz > 0)
        P = Z + beta * P
        rz = rz_new
        it += 1
    return X, it


__all__ += ["cg_solve"]
