"""Geometry on triangle meshes and the reusable connectivity object :class:`Topology`.

Connectivity depends only on the faces, so it is built once and shared by every
method, every noise draw and every slider change; coordinates are passed per call.
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from functools import cached_property

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components

from carpal_denoise.runtime import product_threads

__all__ = [
    "Topology",
    "face_areas",
    "face_normals",
    "vertex_normals",
    "triangle_quality",
]


#: Rows per block of the row-wise helpers below (their temporaries stay in the cache).
BLOCK_ROWS = 1 << 16


def for_blocks(count: int, block) -> None:
    """``block(lo, hi)`` for consecutive row ranges of :data:`BLOCK_ROWS` covering ``count``.

    The ranges run in up to :func:`~carpal_denoise.runtime.product_threads` threads
    (numpy releases the GIL in array operations); each call must write only its own rows,
    so the result does not depend on the order or the number of threads.
    """
    starts = range(0, count, BLOCK_ROWS)
    threads = min(product_threads(), len(starts))
    if threads <= 1:
        for lo in starts:
            block(lo, min(lo + BLOCK_ROWS, count))
        return
    with ThreadPoolExecutor(threads, thread_name_prefix="rows") as pool:
        for job in [pool.submit(block, lo, min(lo + BLOCK_ROWS, count)) for lo in starts]:
            job.result()


def _cross(V: np.ndarray, F: np.ndarray) -> np.ndarray:
    """Unnormalised face normals: ``(v1 - v0) x (v2 - v0)``, twice the area vector."""
    out = np.empty((len(F), 3))

    def block(lo: int, hi: int) -> None:
        f = F[lo:hi]
        v0 = np.take(V, f[:, 0], axis=0)
        out[lo:hi] = np.cross(np.take(V, f[:, 1], axis=0) - v0, np.take(V, f[:, 2], axis=0) - v0)

    for_blocks(len(F), block)
    return out


def _unit(X: np.ndarray) -> np.ndarray:
    """Rows scaled to unit length; zero rows stay zero."""
    norm = np.linalg.norm(X, axis=1, keepdims=True)
    return np.divide(X, norm, out=np.zeros_like(X), where=norm > 0)


def face_areas(V: np.ndarray, F: np.ndarray) -> np.ndarray:
    """Triangle areas, shape ``(m,)``."""
    return 0.5 * np.linalg.norm(_cross(V, F), axis=1)


def face_normals(V: np.ndarray, F: np.ndarray) -> np.ndarray:
    """Unit face normals by the right-hand rule, shape ``(m, 3)``; zero for degenerate faces."""
    return _unit(_cross(V, F))


def vertex_normals(V: np.ndarray, F: np.ndarray) -> np.ndarray:
    """Unit area-weighted vertex normals, shape ``(n, 3)``.

    Each vertex gets the normalised sum of the area vectors of its faces.  Unreferenced
    vertices (and vertices whose face normals cancel) get the zero vector.
    """
    C = _cross(V, F)
    corners = F.T.ravel()  # corner 0 of every face, then corner 1, then corner 2
    N = np.empty((len(V), 3))
    for d in range(3):
        # bincount adds in input order: the sums of ``np.add.at`` over the corners in turn
        N[:, d] = np.bincount(corners, weights=np.tile(C[:, d], 3), minlength=len(V))
    return _unit(N)


def triangle_quality(V: np.ndarray, F: np.ndarray, *, cross: np.ndarray | None = None) -> np.ndarray:
    """Circumradius over shortest edge per face (``1/sqrt(3)`` for an equilateral triangle).

    Faces with zero area or a zero-length edge get ``inf``.  ``cross``: the faces' area
    vectors ``(v1 - v0) x (v2 - v0)`` if already computed.
    """
    corners = [np.take(V, F[:, k], axis=0) for k in range(3)]
    return _corner_quality(*corners, _cross(V, F) if cross is None else cross)


def _corner_quality(p0: np.ndarray, p1: np.ndarray, p2: np.ndarray, cross: np.ndarray) -> np.ndarray:
    """:func:`triangle_quality` of the faces with corners ``p0, p1, p2`` and area vectors ``cross``."""
    a = np.linalg.norm(p1 - p2, axis=1)
    b = np.linalg.norm(p2 - p0, axis=1)
    c = np.linalg.norm(p0 - p1, axis=1)
    area4 = 2.0 * np.linalg.norm(cross, axis=1)  # 4 * area
    shortest = np.minimum(np.minimum(a, b), c)
    with np.errstate(divide="ignore", invalid="ignore"):
        q = (a * b * c) / area4 / shortest
    q[~np.isfinite(q)] = np.inf
    return q


class Topology:
    """Connectivity of a triangle mesh, computed lazily and cached.

    Parameters
    ----------
    F : numpy.ndarray, shape (m, 3), int64
        Triangles.  Duplicate and degenerate faces are allowed.
    n_vertices : int
        Number of vertices; indices in ``F`` must lie in ``0 .. n_vertices - 1``.

    Notes
    -----
    Build one per face array and pass it to every method (``topology=``) so that a
    parameter change does not rebuild the graph.  Attributes are read-only arrays.

    ``derived`` is a dict in which other layers keep what they build from this
    topology (kernel graphs, solvers, neighbourhoods), under keys of their own: it
    lives and dies with the topology (a cache keyed *by* the topology elsewhere would
    keep it alive through its values), and it is not pickled.
    """

    def __init__(self, F: np.ndarray, n_vertices: int):
        F = np.ascontiguousarray(F, dtype=np.int64)
        if F.ndim != 2 or F.shape[1] != 3:
            raise ValueError(f"F should have shape (m, 3), shape is {F.shape}")
        if F.size and (F.min() < 0 or F.max() >= n_vertices):
            raise ValueError(f"F has indices outside 0..{n_vertices - 1}")
        self.F = F
        self.F.setflags(write=False)
        self.n_vertices = int(n_vertices)
        self.n_faces = len(F)
        self.derived: dict = {}

    def __getstate__(self) -> dict:
        return {**self.__dict__, "derived": {}}

    # ----------------------------------------------------------------- edges
    @cached_property
    def _edge_table(self) -> tuple[np.ndarray, np.ndarray]:
        """Undirected edges (sorted pairs) and how many face sides use each."""
        F, n = self.F, self.n_vertices
        first = F.T.ravel()  # sides (0,1), (1,2), (2,0) of every face, side by side
        second = F[:, [1, 2, 0]].T.ravel()
        low, high = np.minimum(first, second), np.maximum(first, second)
        keep = low != high  # a repeated index is no edge
        keys = np.sort((low * n + high)[keep])
        del first, second, low, high, keep
        starts = np.flatnonzero(np.concatenate([[True], keys[1:] != keys[:-1]])) if len(keys) else keys
        uniq = keys[starts]
        counts = np.diff(np.append(starts, len(keys)))
        edges = np.stack([uniq // n, uniq % n], 1) if n else np.zeros((0, 2), np.int64)
        return edges.astype(np.int64, copy=False), counts.astype(np.int64, copy=False)

    @cached_property
    def edges(self) -> np.ndarray:
        """Undirected edges ``(E, 2)`` with ``edges[:, 0] < edges[:, 1]``, sorted."""
        return self._edge_table[0]

    @cached_property
    def face_edges(self) -> np.ndarray:
        """Edge index of each face side ``(m, 3)``: sides (0,1), (1,2), (2,0); -1 if degenerate."""
        F = self.F
        first, second = F.T.ravel(), F[:, [1, 2, 0]].T.ravel()
        keep = first != second
        side = np.full(len(first), -1, np.int64)
        if keep.any():
            # the adjacency stores each edge's index at both of its ends
            found = self.adjacency[first[keep], second[keep]]
            side[keep] = np.asarray(found, dtype=np.int64).ravel()
        return side.reshape(3, -1).T.copy()

    @cached_property
    def edge_face_count(self) -> np.ndarray:
        """Number of faces using each edge ``(E,)``: 1 boundary, 2 manifold, >2 non-manifold."""
        return self._edge_table[1]

    @cached_property
    def boundary_vertices(self) -> np.ndarray:
        """Boolean ``(n,)``: the vertex lies on a boundary or non-manifold edge."""
        out = np.zeros(self.n_vertices, bool)
        e = self.edges[self.edge_face_count != 2]
        out[e.ravel()] = True
        return out

    # --------------------------------------------------------- vertex graph
    @cached_property
    def adjacency(self) -> sp.csr_matrix:
        """Symmetric vertex adjacency pattern ``(n, n)``, CSR, no diagonal.

        ``adjacency.data`` holds, for every stored entry, the index of its edge in
        :attr:`edges`, so per-edge values map onto the CSR pattern with one gather:
        ``values[adjacency.data]``.  Edge 0 is stored as the value 0, so test the
        pattern through ``indptr``/``indices``, never with ``adjacency != 0``.
        """
        n, E = self.n_vertices, self.edges
        ids = np.arange(len(E), dtype=np.int64)
        rows = np.concatenate([E[:, 0], E[:, 1]])
        cols = np.concatenate([E[:, 1], E[:, 0]])
        A = sp.csr_matrix((np.concatenate([ids, ids]), (rows, cols)), shape=(n, n))
        A.sort_indices()
        return A

    @cached_property
    def valence(self) -> np.ndarray:
        """Number of distinct neighbours of each vertex ``(n,)``."""
        return np.diff(self.adjacency.indptr)

    @cached_property
    def referenced(self) -> np.ndarray:
        """Boolean ``(n,)``: the vertex belongs to at least one face."""
        out = np.zeros(self.n_vertices, bool)
        out[self.F.ravel()] = True
        return out

    @cached_property
    def _components(self) -> tuple[int, np.ndarray]:
        A = sp.csr_matrix(
            (np.ones(len(self.edges)), (self.edges[:, 0], self.edges[:, 1])),
            shape=(self.n_vertices, self.n_vertices),
        )
        return connected_components(A, directed=False)

    @property
    def n_components(self) -> int:
        """Connected components of the vertex graph (an isolated vertex is one)."""
        return int(self._components[0])

    @property
    def component_labels(self) -> np.ndarray:
        return self._components[1]

    def mean_edge_length(self, V: np.ndarray) -> float:
        """Mean length of the undirected edges (Eq. 18 of the paper)."""
        E = self.edges
        if len(E) == 0:
            return 0.0
        length = np.empty(len(E))

        def block(lo: int, hi: int) -> None:
            e = E[lo:hi]
            length[lo:hi] = np.linalg.norm(np.take(V, e[:, 0], axis=0) - np.take(V, e[:, 1], axis=0), axis=1)

        for_blocks(len(E), block)
        return float(length.mean())

    # ----------------------------------------------------------- face graph
    @cached_property
    def vertex_faces(self) -> sp.csr_matrix:
        """Incidence ``(n, m)`` CSR: entry (i, j) is 1 when vertex i is a corner of face j."""
        m = self.n_faces
        rows = self.F.ravel()
        cols = np.repeat(np.arange(m), 3)
        A = sp.csr_matrix((np.ones(3 * m), (rows, cols)), shape=(self.n_vertices, m))
        A.data[:] = 1.0  # a face listing one vertex twice still counts once
        return A

    @cached_property
    def face_edge_incidence(self) -> sp.csr_matrix:
        """Faces by edges ``(m, E)`` CSR, 1 where the face uses the edge."""
        fe = self.face_edges.ravel()
        faces = np.repeat(np.arange(self.n_faces), 3)
        keep = fe >= 0
        return sp.csr_matrix(
            (np.ones(int(keep.sum())), (faces[keep], fe[keep])),
            shape=(self.n_faces, len(self.edges)),
        )

    @cached_property
    def face_adjacency_edge(self) -> np.ndarray:
        """Pairs of faces sharing an edge ``(P, 2)`` with ``p[:, 0] < p[:, 1]``, sorted."""
        by_edge = self.face_edge_incidence.tocsc()  # the faces of each edge, ascending
        count = np.diff(by_edge.indptr)
        m = self.n_faces
        keys = [np.zeros(0, np.int64)]
        for size in np.unique(count[count >= 2]).tolist():
            start = by_edge.indptr[:-1][count == size]
            group = by_edge.indices[start[:, None] + np.arange(size)].astype(np.int64)
            a, b = np.triu_indices(size, 1)
            keys.append((group[:, a] * m + group[:, b]).ravel())
        keys = np.sort(np.concatenate(keys))
        keys = keys[np.concatenate([[True], keys[1:] != keys[:-1]])] if len(keys) else keys
        return np.stack([keys // m, keys % m], 1) if m else np.zeros((0, 2), np.int64)

    @cached_property
    def face_adjacency_vertex(self) -> sp.csr_matrix:
        """Faces sharing at least one vertex ``(m, m)`` CSR, diagonal included."""
        gen = self.face_adjacency_vertex_steps()
        while True:
            try:
                next(gen)
            except StopIteration as stop:
                return stop.value

    #: Faces per row block of :meth:`face_adjacency_vertex_steps`.
    FACE_BLOCK = 1 << 19

    def face_adjacency_vertex_steps(self):
        """Build :attr:`face_adjacency_vertex` in row blocks of :attr:`FACE_BLOCK` faces, a
        generator that yields ``None`` between them; returns the matrix (and caches it).

        Every row of the product is summed alone, so the blocks give the same matrix as
        one product.
        """
        if "face_adjacency_vertex" in self.__dict__:
            return self.__dict__["face_adjacency_vertex"]
        A = self.vertex_faces
        yield
        At = A.T.tocsr()
        yield
        blocks = []
        for lo in range(0, max(self.n_faces, 1), self.FACE_BLOCK):
            blocks.append(At[lo:lo + self.FACE_BLOCK] @ A)  # CSR times CSR
            yield
        if len(blocks) == 1:
            B = blocks[0]
        else:  # the blocks' rows one after the other (no format checks or conversions)
            starts = np.cumsum([0] + [b.nnz for b in blocks[:-1]])
            indptr = np.concatenate([blocks[0].indptr[:1]]
                                    + [b.indptr[1:] + start for b, start in zip(blocks, starts, strict=True)])
            B = sp.csr_matrix((np.concatenate([b.data for b in blocks]),
                               np.concatenate([b.indices for b in blocks]), indptr),
                              shape=(self.n_faces, self.n_faces))
        del blocks
        yield
        B.sort_indices()
        if "face_adjacency_edge" not in self.__dict__ and self.n_faces:
            # B counts the corners two faces share; two or three: they share an edge
            # (any two corners of a triangle bound one of its sides).  The pairs come
            # out sorted, as face_adjacency_edge builds them, for free
            shared = B.data >= 2
            rows = np.repeat(np.arange(self.n_faces, dtype=np.int64),
                             np.add.reduceat(shared, B.indptr[:-1], dtype=np.int64))
            cols = B.indices[shared].astype(np.int64)
            upper = cols > rows
            self.__dict__["face_adjacency_edge"] = np.stack([rows[upper], cols[upper]], 1)
        B.data[:] = 1.0
        self.__dict__["face_adjacency_vertex"] = B
        return B
