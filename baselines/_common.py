"""Building blocks shared by the baselines (private module: the registry skips it).

Everything here is vectorised numpy/scipy, takes plain arrays and returns new arrays;
inputs are never modified.  The structures that depend only on the connectivity are
cached per :class:`carpal_denoise.mesh.topology.Topology` object (weakly: they go away with it), so a
slider change in the GUI does not rebuild them.

Stable API (other baselines import it):

- :func:`face_centroids` -- ``(m, 3)`` triangle centroids.
- :class:`FaceNeighbourhood` and :func:`face_neighbourhood` -- the faces around each face
  (sharing a vertex or an edge) as flat, row-sorted ``rows``/``cols`` pair arrays plus a
  CSR ``indptr``: per-pair weights ``w`` turn into ``sum_j w_ij x_j`` with
  :meth:`FaceNeighbourhood.weighted_sum`.
- :func:`edge_adjacent_face_pairs` -- faces sharing an edge, fast on manifold meshes.
- :func:`mean_adjacent_centroid_distance` -- the usual spatial scale of face filters.
- :func:`vertex_rings` -- the k-ring pattern of the vertex graph; :func:`vertex_ring_pairs`
  the same as unordered pairs ``i < j``.
- :class:`NormalMatcher`, :func:`match_normals` -- move vertices so that the faces take
  prescribed normals (the vertex update of Sun et al. 2007 / Zheng et al. 2011).
- :func:`unit_rows` -- rows scaled to unit length, zero rows kept zero.
- :func:`cg_columns` -- Jacobi-preconditioned CG on all columns of ``B`` at once.
- :func:`vertex_normals_fast` -- area-weighted unit vertex normals through the cached
  incidence matrix (same result as :func:`carpal_denoise.mesh.topology.vertex_normals` for faces with
  distinct corners).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np
import scipy.sparse as sp

from carpal_denoise.mesh.topology import Topology

__all__ = [
    "FaceNeighbourhood",
    "cg_columns",
    "NormalMatcher",
    "edge_adjacent_face_pairs",
    "face_area_vectors",
    "face_centroids",
    "face_neighbourhood",
    "match_normals",
    "mean_adjacent_centroid_distance",
    "unit_rows",
    "vertex_normals_fast",
    "vertex_ring_pairs",
    "vertex_rings",
]



def _cached(topology: Topology, key, build):
    """``build()`` once per ``(topology, key)``; later calls return the same object."""
    store = topology.derived.setdefault("baselines._common", {})
    if key not in store:
        store[key] = build()
    return store[key]


def unit_rows(X: np.ndarray) -> np.ndarray:
    """Rows of ``X`` scaled to unit length; zero (and non-finite-norm) rows become zero.

    Parameters
    ----------
    X : numpy.ndarray, shape (k, 3)

    Returns
    -------
    numpy.ndarray, shape (k, 3)
        A new array.
    """
    norm = np.sqrt(np.einsum("ij,ij->i", X, X))[:, None]
    ok = np.isfinite(norm) & (norm > 0)
    return np.divide(X, norm, out=np.zeros_like(X, dtype=np.float64), where=ok)


def face_area_vectors(V: np.ndarray, F: np.ndarray) -> np.ndarray:
    """``(v1 - v0) x (v2 - v0)`` per face, shape ``(m, 3)``: twice the area times the normal."""
    a = np.take(V, F[:, 0], axis=0)
    return np.cross(np.take(V, F[:, 1], axis=0) - a, np.take(V, F[:, 2], axis=0) - a)


def vertex_normals_fast(V: np.ndarray, F: np.ndarray, topology: Topology) -> np.ndarray:
    """Unit area-weighted vertex normals ``(n, 3)``; zero for vertices without faces.

    A face that lists a vertex twice has zero area and contributes nothing, so the result
    equals :func:`carpal_denoise.mesh.topology.vertex_normals`; this version sums through the
    topology's sparse incidence matrix, several times faster than ``np.add.at``.
    """
    return unit_rows(topology.vertex_faces @ face_area_vectors(V, F))


def face_centroids(V: np.ndarray, F: np.ndarray) -> np.ndarray:
    """Triangle centroids ``(V[a] + V[b] + V[c]) / 3``, shape ``(m, 3)``."""
    return (np.take(V, F[:, 0], axis=0) + np.take(V, F[:, 1], axis=0)
            + np.take(V, F[:, 2], axis=0)) / 3.0


@dataclass(frozen=True)
class FaceNeighbourhood:
    """The neighbour faces of every face, as flat pair arrays in CSR order.

    Attributes
    ----------
    rows, cols : numpy.ndarray, shape (P,), int64
        Pair ``k`` says face ``cols[k]`` is a neighbour of face ``rows[k]``.  ``rows`` is
        sorted; within a row ``cols`` is sorted.  Symmetric: ``(j, i)`` is stored with
        ``(i, j)``.
    indptr : numpy.ndarray, shape (m + 1,), int64
        Row ``i`` occupies ``rows[indptr[i]:indptr[i + 1]]``.
    n_faces : int
    include_self : bool
        Whether every face lists itself (pair ``(i, i)``).
    kind : {'vertex', 'edge'}
        Faces sharing at least a vertex, or sharing an edge.
    """

    rows: np.ndarray
    cols: np.ndarray
    indptr: np.ndarray
    n_faces: int
    include_self: bool
    kind: str

    @cached_property
    def upper(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The pairs with ``rows < cols`` as ``(rows, cols, indptr)``, CSR order.

        With a symmetric weight ``s_ij`` stored once per unordered pair in a CSR matrix
        ``S_up`` over this pattern, ``S @ X = S_up @ X + S_up.T @ X``: half the pairwise
        work of the full pattern.
        """
        keep = self.cols > self.rows
        rows, cols = self.rows[keep], self.cols[keep]
        indptr = np.zeros(self.n_faces + 1, dtype=np.int64)
        np.cumsum(np.bincount(rows, minlength=self.n_faces), out=indptr[1:])
        for arr in (rows, cols, indptr):
            arr.setflags(write=False)
        return rows, cols, indptr

    def weighted_sum(self, weights: np.ndarray, X: np.ndarray) -> np.ndarray:
        """``out[i] = sum_k weights[k] * X[cols[k]]`` over the pairs of row ``i``.

        Parameters
        ----------
        weights : numpy.ndarray, shape (P,)
        X : numpy.ndarray, shape (m,) or (m, d)

        Returns
        -------
        numpy.ndarray, shape (m,) or (m, d)
        """
        W = sp.csr_matrix(
            (weights, self.cols, self.indptr), shape=(self.n_faces, self.n_faces)
        )
        return W @ X


def face_neighbourhood(
    topology: Topology, kind: str = "vertex", *, include_self: bool = True
) -> FaceNeighbourhood:
    """Faces around each face (cached per topology).

    Parameters
    ----------
    topology : carpal_denoise.mesh.topology.Topology
    kind : {'vertex', 'edge'}
        ``'vertex'``: faces sharing at least one vertex (the 1-ring of the face, used by
        Zheng et al.'s local scheme); ``'edge'``: faces sharing an edge (at most three on a
        manifold).
    include_self : bool
        List each face as its own neighbour.

    Returns
    -------
    FaceNeighbourhood
        Duplicate faces are distinct faces and neighbour each other; a face whose three
        indices coincide has no edge and only vertex neighbours.
    """
    if kind not in ("vertex", "edge"):
        raise ValueError(f"kind must be 'vertex' or 'edge', got {kind!r}")

    def build() -> FaceNeighbourhood:
        m = topology.n_faces
        if kind == "vertex":
            B = topology.face_adjacency_vertex  # CSR, sorted, diagonal included
            if B.has_sorted_indices and B.nnz and m:
                rows = np.repeat(np.arange(m, dtype=np.int64), np.diff(B.indptr))
                cols = B.indices.astype(np.int64)
                if not include_self:
                    keep = cols != rows
                    rows, cols = rows[keep], cols[keep]
                indptr = np.zeros(m + 1, dtype=np.int64)
                np.cumsum(np.bincount(rows, minlength=m), out=indptr[1:])
                for arr in (rows, cols, indptr):
                    arr.setflags(write=False)
                return FaceNeighbourhood(rows, cols, indptr, m, include_self, kind)
            C = B.tocoo()
            r, c = C.row.astype(np.int64), C.col.astype(np.int64)
        else:
            p = topology.face_adjacency_edge
            r, c = np.concatenate([p[:, 0], p[:, 1]]), np.concatenate([p[:, 1], p[:, 0]])
        off = r != c
        r, c = r[off], c[off]
        if include_self:
            ids = np.arange(m, dtype=np.int64)
            r, c = np.concatenate([r, ids]), np.concatenate([c, ids])
        A = sp.csr_matrix((np.ones(len(r)), (r, c)), shape=(m, m))
        A.sum_duplicates()
        A.sort_indices()
        indptr = A.indptr.astype(np.int64)
        cols = A.indices.astype(np.int64)
        rows = np.repeat(np.arange(m, dtype=np.int64), np.diff(indptr))
        for arr in (rows, cols, indptr):
            arr.setflags(write=False)
        return FaceNeighbourhood(rows, cols, indptr, m, include_self, kind)

    return _cached(topology, ("faces", kind, include_self), build)


def edge_adjacent_face_pairs(topology: Topology) -> np.ndarray:
    """Pairs of distinct faces sharing an edge, ``(P, 2)`` (cached).

    The same set as :attr:`carpal_denoise.mesh.topology.Topology.face_adjacency_edge` (possibly in
    another order); on meshes whose edges have at most two faces it is read off the
    sorted face-edge table instead of a sparse product, several times faster.
    """

    def build() -> np.ndarray:
        fe = topology.face_edges
        counts = topology.edge_face_count
        ok = fe >= 0
        own = np.sort(np.where(ok, fe, -1 - np.arange(3)), axis=1)
        twice = (own[:, 1:] == own[:, :-1]).any()  # a face using one edge twice
        if len(counts) and (counts.max() > 2 or twice):
            return topology.face_adjacency_edge
        e = fe[ok]
        f = np.broadcast_to(np.arange(topology.n_faces)[:, None], fe.shape)[ok]
        order = np.argsort(e, kind="stable")
        e, f = e[order], f[order]
        same = e[1:] == e[:-1]
        pairs = np.stack([f[:-1][same], f[1:][same]], axis=1)
        return pairs[pairs[:, 0] != pairs[:, 1]]

    return _cached(topology, ("edge-pairs",), build)


def mean_adjacent_centroid_distance(V: np.ndarray, F: np.ndarray, topology: Topology) -> float:
    """Mean distance between the centroids of edge-adjacent faces.

    This is the spatial scale ``sigma_c`` of Zheng et al. (2011) for multiplier 1.  Falls
    back to the mean edge length when no two faces share an edge, and to 1 for a mesh
    with no edge at all.
    """
    p = edge_adjacent_face_pairs(topology)
    if len(p):
        C = face_centroids(V, F)
        d = np.linalg.norm(C[p[:, 0]] - C[p[:, 1]], axis=1)
        value = float(d.mean())
        if value > 0:
            return value
    value = topology.mean_edge_length(V)
    return value if value > 0 else 1.0


def vertex_rings(topology: Topology, rings: int) -> sp.csr_matrix:
    """Vertices within ``rings`` edges of each vertex, CSR ``(n, n)``, no diagonal.

    The pattern is symmetric with sorted indices and ``data`` all ones (cached per
    topology and ``rings``).  Isolated vertices have empty rows.
    """
    rings = int(rings)
    if rings < 1:
        raise ValueError(f"rings must be >= 1, got {rings}")

    def build() -> sp.csr_matrix:
        A = topology.adjacency.copy()
        A.data = np.ones_like(A.data, dtype=np.float64)
        R = A.copy()
        for _ in range(rings - 1):
            R = R + R @ A
            R.data[:] = 1.0
        C = R.tocoo()
        off = C.row != C.col
        n = topology.n_vertices
        R = sp.csr_matrix((np.ones(int(off.sum())), (C.row[off], C.col[off])), shape=(n, n))
        R.sort_indices()
        return R

    return _cached(topology, ("rings", rings), build)


def vertex_ring_pairs(topology: Topology, rings: int) -> tuple[np.ndarray, np.ndarray]:
    """Unordered pairs ``(i, j)``, ``i < j``, of vertices within ``rings`` edges (cached).

    Returns two read-only int32 arrays (``int32`` halves the memory traffic of the
    gathers they drive; meshes have far fewer than 2**31 vertices), sorted by ``i``.
    """

    def build():
        R = vertex_rings(topology, rings)
        rows = np.repeat(np.arange(topology.n_vertices), np.diff(R.indptr))
        keep = R.indices > rows
        i, j = rows[keep].astype(np.int32), R.indices[keep].astype(np.int32)
        i.setflags(write=False)
        j.setflags(write=False)
        return i, j

    return _cached(topology, ("ring-pairs", int(rings)), build)


class NormalMatcher:
    """Iterative vertex update towards prescribed face normals.

    One step moves every free vertex by

    ``x_i <- x_i + 1/|F_i| * sum_{f in F_i} n_f (n_f . (c_f - x_i))``

    where ``F_i`` are the faces around ``x_i`` whose target normal ``n_f`` is non-zero
    and ``c_f`` the current centroids: a gradient step on ``sum_f sum_{(i,j) in f}
    (n_f . (x_j - x_i))^2`` (Sun et al. 2007, Eq. 11; Zheng et al. 2011, Eq. 10).

    Parameters
    ----------
    F : numpy.ndarray, shape (m, 3)
        Faces.
    normals : numpy.ndarray, shape (m, 3)
        Target unit normals; zero rows mark faces that must not pull (degenerate).
    topology : carpal_denoise.mesh.topology.Topology
    fixed : numpy.ndarray of bool, shape (n,), optional
        Vertices that stay where they are.

    Notes
    -----
    Because the normals are fixed, ``sum_f n_f n_f^T`` per vertex is precomputed and a
    step costs two sparse products.  Vertices with no pulling face do not move.
    """

    def __init__(self, F: np.ndarray, normals: np.ndarray, *, topology: Topology, fixed=None):
        N = np.asarray(normals, dtype=np.float64)
        if N.shape != (topology.n_faces, 3):
            raise ValueError(f"normals should have shape ({topology.n_faces}, 3), shape is {N.shape}")
        self.F = F
        self.N = N
        inc = topology.vertex_faces  # (n, m), 1 per distinct corner
        pulls = (np.einsum("ij,ij->i", N, N) > 0).astype(np.float64)
        count = inc @ pulls
        outer = (N[:, :, None] * N[:, None, :]).reshape(-1, 9)
        self._inc = inc
        self._M = (inc @ outer).reshape(-1, 3, 3)
        scale = np.divide(1.0, count, out=np.zeros_like(count), where=count > 0)
        if fixed is not None:
            scale = np.where(np.asarray(fixed, bool), 0.0, scale)
        self._scale = scale[:, None]

    def step(self, U: np.ndarray) -> np.ndarray:
        """One update of the vertices ``U`` (shape ``(n, 3)``); returns a new array."""
        d = np.einsum("ij,ij->i", self.N, face_centroids(U, self.F))  # n_f . c_f
        b = self._inc @ (self.N * d[:, None])
        Mx = np.einsum("ijk,ik->ij", self._M, U)
        return U + self._scale * (b - Mx)


def match_normals(
    V: np.ndarray,
    F: np.ndarray,
    normals: np.ndarray,
    *,
    topology: Topology,
    iterations: int = 10,
    fixed=None,
) -> np.ndarray:
    """Run :class:`NormalMatcher` ``iterations`` times from ``V``; returns new vertices."""
    matcher = NormalMatcher(F, normals, topology=topology, fixed=fixed)
    U = np.array(V, dtype=np.float64, copy=True)
    for _ in range(int(iterations)):
        U = matcher.step(U)
    return U


def cg_columns(A: sp.csr_matrix, B: np.ndarray, X0: np.ndarray, *, rtol: float = 1e-8,
               maxiter: int = 5000) -> tuple[np.ndarray, int, bool]:
    """Solve the SPD system ``A X = B`` for all columns at once by Jacobi-preconditioned CG.

    The columns are independent conjugate-gradient runs advanced together; a column is
    frozen once its recursively updated residual has ``||b - A x|| <= rtol ||b||`` (as in
    ``scipy.sparse.linalg.cg``).  Written with element-wise numpy operations and sparse
    products only (no BLAS level-1 calls, whose thread pools behave badly on a shared
    machine).

    Parameters
    ----------
    A : scipy.sparse.csr_matrix, shape (n, n)
        Symmetric positive definite (rows with a non-positive diagonal are not scaled).
    B, X0 : numpy.ndarray, shape (n, k)
        Right-hand sides and initial guesses.
    rtol : float
    maxiter : int

    Returns
    -------
    X : numpy.ndarray, shape (n, k)
    iterations : int
        Iterations of the slowest column.
    converged : bool
        Every column met its bound within ``maxiter`` iterations.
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
    while True:
        active = np.sqrt(colsum(R, R)) > target
        if not active.any() or it >= maxiter:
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
    return X, it, not active.any()
