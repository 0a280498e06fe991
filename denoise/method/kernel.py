"""Kernel similarity on the mesh graph (paper Eqs. 10, 11 and 17).

:class:`KernelGraph` is the precomputation of method ``ours``: it is built once per
face array (from a :class:`~carpal_denoise.mesh.topology.Topology`) and holds

* the *active* vertices (those with at least one edge; isolated vertices are left
  where they are and excluded from the system, METHOD.md),
* the undirected edges in active numbering,
* one CSR sparsity pattern **with the diagonal** (``indptr``, ``indices``) and, per
  stored entry, where its value comes from (an edge id, or the diagonal), so a new
  kernel fills the pattern with one gather and no sparse construction,
* the 1-ring of every vertex grouped by valence, one neighbour per row of a dense
  ``(valence, vertices)`` block, so per-vertex medians are computed by a sorting
  network of elementwise minima and maxima over whole rows instead of a loop over
  vertices (or a sort of many short rows).

With ``reorder=True`` the system rows are the active vertices in reverse
Cuthill--McKee order (:attr:`KernelGraph.active` then gives the mesh vertex of every
row) and the edges are sorted by row.  Nothing changes but the numbering, up to the
rounding of sums; the gathers of the kernel and the sparse products then touch memory
nearly in order, which matters on large meshes whose vertex order is poor (a
subdivided mesh appends new vertices far from their neighbours).  Method ``ours``
solves on such a graph and keeps the mesh order for its public
:meth:`~carpal_denoise.method.algorithm.OursSolver.operators`.

Coordinates are passed per call, so a slider change re-runs without rebuilding it.
"""

from __future__ import annotations

import functools
from functools import cached_property

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import reverse_cuthill_mckee

from carpal_denoise.mesh.topology import Topology
from carpal_denoise.method.solve import add_product
from carpal_denoise.registry import drain

__all__ = [
    "BANDWIDTH_RULES",
    "KERNELS",
    "MAD_SCALE",
    "KernelGraph",
    "bandwidth",
    "edge_similarity",
]

#: Consistency constant of the MAD for a normal distribution (Eq. 17).
MAD_SCALE = 1.4826

BANDWIDTH_RULES = {
    "paper-sum": "1.4826 * sum of the per-vertex MADs (Eq. 17 as printed)",
    "mean": "1.4826 * mean of the per-vertex MADs",
    "median": "1.4826 * median of the per-vertex MADs",
    "mean-edge": "mean edge length of the current estimate",
}

KERNELS = {
    "position": "exp(-|u_i - u_j|^2 / 2h^2) (Eq. 10)",
    "position-normal": "Eq. 10 times exp(-|n_i - n_j|^2 / 2 sigma_n^2), n the vertex normals",
    "normal": "exp(-|n_i - n_j|^2 / 2 sigma_n^2) alone (position-normal with h = inf)",
}


def _index_dtype(n: int):
    return np.int32 if n < np.iinfo(np.int32).max else np.int64


class KernelGraph:
    """Connectivity cached for the kernel, the balancing and the solve.

    Parameters
    ----------
    topology : Topology
        Connectivity of the mesh (edges, adjacency).  Use :meth:`for_topology` to get
        the cached instance belonging to a topology.
    reorder : bool
        Number the rows in reverse Cuthill--McKee order (see the module docstring)
        instead of ascending mesh order.

    Attributes
    ----------
    n_vertices : int
        Vertices of the mesh.
    active : numpy.ndarray of int64
        Mesh vertex of every row of the system: the vertices with at least one edge,
        ascending unless ``reorder``.
    n : int
        ``len(active)``, the size of the system.
    identity : bool
        The rows are the mesh vertices in mesh order (no isolated vertex, no reorder).
    edges : numpy.ndarray, shape (E, 2)
        Undirected edges in row numbering (``edges[:, 0] < edges[:, 1]``); in topology
        edge order, or sorted by rows if ``reorder``.
    e0, e1 : numpy.ndarray of intp
        The two columns of ``edges``, contiguous.
    indptr, indices : numpy.ndarray
        CSR pattern of ``K`` on the active vertices, diagonal included, sorted columns.
    source : numpy.ndarray
        For every stored entry, the edge id whose value it holds, or ``E`` for the
        diagonal: ``numpy.append(edge_values, diag)[source]`` is the CSR ``data``.
    diagonal : numpy.ndarray
        Positions of the diagonal entries in the pattern, row order.
    rows : numpy.ndarray
        Row of every stored entry.
    valence : numpy.ndarray
        Number of neighbours of every active vertex.
    """

    def __init__(self, topology: Topology, reorder: bool = False):
        for _ in self._build(topology, reorder):
            pass

    def _build(self, topology: Topology, reorder: bool):
        """Construct in phases; a generator that yields (``None``) between them."""
        self.topology = topology
        self.reorder = bool(reorder)
        self.n_vertices = topology.n_vertices
        yield
        _ = topology.edges  # lazily built by the topology: one phase each
        yield
        valence_all = topology.valence
        yield
        active = np.flatnonzero(valence_all > 0).astype(np.int64)
        n = len(active)
        self.n = n
        self.all_active = n == self.n_vertices
        if self.reorder and n > 2 and len(topology.edges):
            adj = topology.adjacency
            if not self.all_active:
                adj = adj[active][:, active]
            adj = sp.csr_matrix(adj)
            adj.data = np.ones_like(adj.data, dtype=np.int8)  # data holds edge ids, one is 0
            active = active[reverse_cuthill_mckee(adj, symmetric_mode=True)]
            yield
        self.active = active
        self.identity = self.all_active and bool(np.array_equal(active, np.arange(n)))
        local = np.full(self.n_vertices, -1, dtype=np.int64)
        local[self.active] = np.arange(n)
        E = local[topology.edges] if len(topology.edges) else np.zeros((0, 2), np.int64)
        if self.reorder and len(E):
            # sorted by (smaller end, larger end): one sort of the int64 keys
            lo, hi = np.minimum(E[:, 0], E[:, 1]), np.maximum(E[:, 0], E[:, 1])
            keys = lo * n + hi
            keys.sort()
            E = np.stack(np.divmod(keys, n), axis=1)
        self.edges = E
        n_edges = len(E)
        self.n_edges = n_edges
        yield

        # CSR pattern with the diagonal: entries (i, j) for every edge in both
        # directions plus (i, i); "source" says which value each entry holds.
        rows = np.concatenate([E[:, 0], E[:, 1], np.arange(n)])
        cols = np.concatenate([E[:, 1], E[:, 0], np.arange(n)])
        src = np.concatenate([np.arange(n_edges), np.arange(n_edges), np.full(n, n_edges)])
        idt = _index_dtype(max(len(rows), n) + 1)
        # scipy's COO -> CSR is a counting sort by row, then a sort within each row:
        # much faster than a global sort of the entries (there are no duplicates)
        P = sp.coo_matrix((src + 1, (rows.astype(idt), cols.astype(idt))), shape=(n, n))
        del rows, cols, src
        yield
        P = P.tocsr()
        yield
        P.sort_indices()
        yield
        self.indices = P.indices.astype(idt, copy=False)
        self.indptr = P.indptr.astype(idt, copy=False)
        # gather indices are kept as intp: numpy converts any other index dtype to intp
        # on every gather, which costs more than the gather itself
        self.source = (P.data - 1).astype(np.intp)
        del P
        counts = np.diff(self.indptr)
        self.rows = np.repeat(np.arange(n, dtype=idt), counts)
        self.diagonal = np.flatnonzero(self.rows == self.indices)
        self.valence = counts - 1
        self.e0 = np.ascontiguousarray(E[:, 0], dtype=np.intp)
        self.e1 = np.ascontiguousarray(E[:, 1], dtype=np.intp)
        yield

    @cached_property
    def inverse(self) -> np.ndarray:
        """For a graph with every vertex active: the row of each mesh vertex, so that
        ``U_rows.take(inverse, axis=0)`` is in mesh order (``None`` otherwise)."""
        if not self.all_active:
            return None
        inv = np.empty(self.n, dtype=np.intp)
        inv[self.active] = np.arange(self.n)
        return inv

    @cached_property
    def _rings(self) -> list[tuple[np.ndarray, np.ndarray]]:
        """1-ring edge ids grouped by valence, for the per-vertex median (Eq. 17), built
        on first use: block ``(k, m)``, row ``r`` holds the ``r``-th neighbour's edge of
        each of the ``m`` vertices of valence ``k``."""
        off = self.source != self.n_edges
        ring_src = self.source[off]
        ring_ptr = self.indptr[:-1].astype(np.int64) - np.arange(self.n)  # diagonal removed
        rings = []
        for k in np.unique(self.valence):
            verts = np.flatnonzero(self.valence == k)
            pos = np.arange(k)[:, None] + ring_ptr[verts]
            rings.append((verts, ring_src[pos]))
        return rings

    # ------------------------------------------------------------ construction
    @classmethod
    def for_topology(cls, topology: Topology, reorder: bool = False) -> KernelGraph:
        """The graph of ``topology``, built on first use and cached with it.

        Parameters
        ----------
        topology : Topology
        reorder : bool
            The reverse Cuthill--McKee numbered graph instead of the mesh-ordered one
            (the two are cached separately).

        Returns
        -------
        KernelGraph
        """
        return drain(cls.for_topology_steps(topology, reorder))

    @classmethod
    def for_topology_steps(cls, topology: Topology, reorder: bool = False):
        """Generator form of :meth:`for_topology`: yields ``None`` between the phases of
        a construction (so that a long one can be stopped) and returns the graph."""
        graphs = topology.derived.setdefault("kernel_graphs", {})
        key = bool(reorder)
        if key not in graphs:
            graph = cls.__new__(cls)
            yield from graph._build(topology, key)
            graphs[key] = graph
        return graphs[key]

    # ----------------------------------------------------------------- values
    def restrict(self, U: np.ndarray) -> np.ndarray:
        """Rows of the system, ``U[active]`` (``U`` itself when :attr:`identity`)."""
        return U if self.identity else U[self.active]

    def restrict_t(self, U: np.ndarray) -> np.ndarray:
        """The rows of :meth:`restrict` as a new coordinate-major array, shape ``(3, n)``."""
        U = np.asarray(U, dtype=np.float64)
        Ut = np.ascontiguousarray(U.T)
        if self.identity:
            return Ut
        out = np.empty((3, self.n))
        for c in range(3):
            np.take(Ut[c], self.active, out=out[c])
        return out

    def edge_lengths(self, U: np.ndarray) -> np.ndarray:
        """Edge lengths ``(E,)`` of the coordinates ``U`` of the rows, shape ``(n, 3)``."""
        return self.edge_lengths_t(np.ascontiguousarray(np.asarray(U, dtype=np.float64).T))

    def edge_lengths_t(self, Ut: np.ndarray, out: np.ndarray | None = None,
                       work: tuple[np.ndarray, np.ndarray] | None = None, *,
                       squared: bool = False) -> np.ndarray:
        """Edge lengths ``(E,)`` from coordinate-major coordinates ``Ut``, shape ``(3, n)``.

        One 1-D gather per coordinate and edge end (faster than gathering rows of an
        ``(n, 3)`` array), into two buffers reused for the three coordinates.

        Parameters
        ----------
        Ut : numpy.ndarray, shape (3, n)
        out : numpy.ndarray, shape (E,), optional
            Float64 array that receives the lengths (returned).
        work : tuple of two numpy.ndarray, shape (E,), optional
            Float64 scratch arrays for the gathers (overwritten).
        squared : bool
            Return the squared lengths (no square root).
        """
        if len(Ut) == 0:
            return np.zeros(0)
        acc = np.empty(self.n_edges) if out is None else out
        a, b = (np.empty(self.n_edges), np.empty(self.n_edges)) if work is None else work
        for c, row in enumerate(Ut):
            np.take(row, self.e0, out=a, mode="clip")
            np.take(row, self.e1, out=b, mode="clip")
            a -= b
            if c == 0:
                np.multiply(a, a, out=acc)
            else:
                a *= a
                acc += a
        return acc if squared else np.sqrt(acc, out=acc)

    def vertex_mad(self, lengths: np.ndarray, work=None) -> np.ndarray:
        """Per-vertex MAD of the 1-ring edge lengths ``(n,)`` (Eq. 17, METHOD.md).

        ``MAD_i = median_j |x_j - median(x)|`` with ``x_j = |u_i - u_j|`` over the
        neighbours of ``i``; an even count takes the mean of the two middle values.
        With a :class:`~carpal_denoise.method.solve.Workspace` ``work`` every array is one of its
        buffers (the result too: copy it to keep it past the next call); same values.
        """
        out = np.empty(self.n) if work is None else work.get("mad", self.n)
        for verts, ids in self._rings:
            k, m = ids.shape
            block = np.empty((k + 4, m)) if work is None else work.get(f"mad_{k}", (k + 4, m))
            np.take(lengths, ids, out=block[:k], mode="clip")
            out[verts] = _mad_in_place(block, k)
        return out

    def fill(self, edge_values: np.ndarray, diag) -> np.ndarray:
        """CSR ``data`` for the pattern: ``edge_values`` off the diagonal, ``diag`` on it."""
        data = np.empty(len(edge_values) + 1)
        data[:-1] = edge_values
        if np.ndim(diag) == 0:
            data[-1] = diag
            return data[self.source]
        out = data[self.source]
        out[self.diagonal] = diag
        return out

    def fill_into(self, ext: np.ndarray, diag, out: np.ndarray) -> np.ndarray:
        """:meth:`fill` without new arrays: the edge values are ``ext[:E]``.

        Parameters
        ----------
        ext : numpy.ndarray, shape (E + 1,)
            Edge values in the first ``E`` entries; the last one is overwritten.
        diag : float or numpy.ndarray, shape (n,)
            The diagonal.
        out : numpy.ndarray, shape (nnz,)
            Receives the CSR ``data`` (returned).
        """
        ext[-1] = diag if np.ndim(diag) == 0 else 0.0
        np.take(ext, self.source, out=out, mode="clip")  # valid indices; "raise" would buffer
        if np.ndim(diag) != 0:
            out[self.diagonal] = diag
        return out

    def matrix(self, data: np.ndarray) -> sp.csr_matrix:
        """A CSR matrix on the cached pattern (no copy of the pattern, no checks)."""
        return sp.csr_matrix((data, self.indices, self.indptr), shape=(self.n, self.n))

    def vertex_normals(self, U: np.ndarray) -> np.ndarray:
        """Unit area-weighted vertex normals ``(n, 3)`` of the row coordinates ``U``."""
        Ut = np.ascontiguousarray(np.asarray(U, dtype=np.float64).T)
        return np.ascontiguousarray(self.vertex_normals_t(Ut).T)

    def vertex_normals_t(self, Ut: np.ndarray) -> np.ndarray:
        """Unit area-weighted vertex normals, coordinate-major ``(3, n)``, from ``Ut``.

        The sum over the faces at each vertex of the face's cross product (twice its
        area times its normal), normalised; 0 where that sum vanishes.  Faces are kept
        in row numbering with a vertex-face incidence matrix (built on first use), so
        every step is a 1-D gather, a 1-D product or a sparse product.
        """
        return drain(self.vertex_normals_t_steps(Ut))

    def vertex_normals_t_steps(self, Ut: np.ndarray):
        """:meth:`vertex_normals_t` as a generator that yields a label between its phases
        (gathers of each coordinate, cross products, sums at the corners) and returns
        the normals."""
        f0, f1, f2, incidence = self._faces
        m = len(f0)
        a, b, t = np.empty((3, m)), np.empty((3, m)), np.empty(m)
        for c, row in enumerate(Ut):  # edge vectors of every face, coordinate-major
            np.take(row, f0, out=t, mode="clip")
            np.subtract(np.take(row, f1, out=a[c], mode="clip"), t, out=a[c])
            np.subtract(np.take(row, f2, out=b[c], mode="clip"), t, out=b[c])
            yield "normals: gathers"
        # coordinate-major cross products; every coordinate is summed at the corners by
        # its own 1-D product (the same sums in the same order as one 3-column product)
        cross = np.empty((3, m))
        for c in range(3):
            i, j = (c + 1) % 3, (c + 2) % 3
            np.multiply(a[i], b[j], out=cross[c])
            cross[c] -= np.multiply(a[j], b[i], out=t)
        del a, b
        yield "normals: cross products"
        N = np.zeros((3, self.n))
        for c in range(3):
            add_product(incidence, cross[c], N[c])
        del cross
        yield "normals: corner sums"
        norm = np.sqrt(np.einsum("ij,ij->j", N, N))
        np.divide(N, norm, out=N, where=norm > 0)
        N[:, norm == 0] = 0.0
        return N

    def prepare_normals(self):
        """Build the face arrays of :meth:`vertex_normals_t` (cached); a generator that
        yields ``None`` between the phases of a first build."""
        if self.__dict__.get("_face_arrays") is not None:
            return
        F = self.topology.F
        local = np.full(self.n_vertices, -1, dtype=np.int64)
        local[self.active] = np.arange(self.n)
        FL = local[F] if len(F) else np.zeros((0, 3), np.int64)
        # a face with a vertex outside the system lists one vertex three times: its
        # cross product is 0, so leaving it out changes nothing
        FL = FL[(FL >= 0).all(axis=1)]
        yield
        FL = FL[np.argsort(FL.min(axis=1), kind="stable")] if len(FL) else FL
        yield
        m = len(FL)
        # face -> corner rows have exactly 3 entries each: that CSR needs no sorting,
        # and its transpose (vertex x face, as CSR for products with (m, 3) blocks) is
        # the incidence matrix
        faces = sp.csr_matrix((np.ones(3 * m), FL.ravel(), np.arange(0, 3 * m + 1, 3)),
                              shape=(m, self.n))
        incidence = faces.T.tocsr()
        yield
        cols = [np.ascontiguousarray(FL[:, k], dtype=np.intp) for k in range(3)]
        self._face_arrays = (cols[0], cols[1], cols[2], incidence)

    @property
    def _faces(self):
        if self.__dict__.get("_face_arrays") is None:
            for _ in self.prepare_normals():
                pass
        return self._face_arrays


#: Largest block height sorted by a network (:func:`sorting_network`); taller blocks
#: (rare valences) use ``numpy.sort``.
NETWORK_MAX = 16


@functools.cache
def sorting_network(k: int) -> tuple[tuple[int, int], ...]:
    """Comparators ``(i, j)``, ``i < j``, of Batcher's odd-even merge sort of ``k`` items.

    Applying ``(x_i, x_j) <- (min, max)`` in order sorts any ``k`` values.  Built for the
    next power of two; comparators that touch a position ``>= k`` are dropped (as if
    the missing items were ``+inf``).  ``k = 6`` gives 12 comparators, the optimum.
    """
    m = 1
    while m < k:
        m *= 2
    pairs = []
    p = 1
    while p < m:
        step = p
        while step >= 1:
            for j in range(step % p, m - step, 2 * step):
                for i in range(min(step, m - j - step)):
                    if (i + j) // (2 * p) == (i + j + step) // (2 * p):
                        pairs.append((i + j, i + j + step))
            step //= 2
        p *= 2
    return tuple((a, b) for a, b in pairs if b < k)


def _mad_in_place(B: np.ndarray, k: int) -> np.ndarray:
    """Columnwise ``median |x - median(x)|`` of the rows ``B[:k]``, without new arrays.

    ``B`` has ``k + 4`` rows; all are overwritten and the result is one of them.  The
    rows are sorted columnwise by a sorting network (``numpy.sort`` above
    ``NETWORK_MAX``).  The deviations below the median, ``med - x`` from the middle
    outwards, and those above, ``x - med``, are then two ascending lists, so the median
    of their union is one or two order statistics of a merge (:func:`_order_stat_into`),
    with no second sort.  The values are those of sorting ``|x - med|``:
    ``|x - med| = med - x`` exactly when ``x <= med``, and an even count takes the mean
    of the two middle values.
    """
    rows = list(B[:k])
    spare = list(B[k:])
    if k > NETWORK_MAX:
        B[:k].sort(axis=0)
    else:
        t = spare.pop()
        for i, j in sorting_network(k):
            a, b = rows[i], rows[j]
            np.minimum(a, b, out=t)
            np.maximum(a, b, out=b)
            rows[i], t = t, a
        spare.append(t)
    h = k // 2
    if k % 2:
        med = rows[h]
        if h == 0:
            spare[0].fill(0.0)
            return spare[0]
        for i in range(h):  # deviations, ascending away from the median
            np.subtract(med, rows[h - 1 - i], out=rows[h - 1 - i])
            np.subtract(rows[h + 1 + i], med, out=rows[h + 1 + i])
        left, right = rows[h - 1::-1], rows[h + 1:]
        return _order_stat_into(left, right, h, spare[0], spare[1])
    med = np.add(rows[h - 1], rows[h], out=spare[0])
    med *= 0.5
    for i in range(h):
        np.subtract(med, rows[h - 1 - i], out=rows[h - 1 - i])
        np.subtract(rows[h + i], med, out=rows[h + i])
    left, right = rows[h - 1::-1], rows[h:]
    lo = _order_stat_into(left, right, h, spare[1], spare[2])
    hi = _order_stat_into(left, right, h + 1, spare[3], spare[2])
    lo += hi
    lo *= 0.5
    return lo


def _order_stat_into(left, right, t: int, best: np.ndarray, tmp: np.ndarray) -> np.ndarray:
    """Elementwise ``t``-th smallest (from 1) of the union of two ascending lists of rows,
    written into ``best`` (``tmp`` is scratch).

    ``min`` over the ways to take ``i`` items from ``left`` and ``t - i`` from ``right``
    of the larger of the two last items taken: every such max is at least the t-th
    smallest, and the split of the merged order attains it.  Exact (no arithmetic).
    """
    a, b = len(left), len(right)
    first = True
    for i in range(max(0, t - b), min(t, a) + 1):
        j = t - i
        if i == 0:
            c = right[j - 1]
        elif j == 0:
            c = left[i - 1]
        else:
            c = np.maximum(left[i - 1], right[j - 1], out=tmp)
        if first:
            np.copyto(best, c)
            first = False
        else:
            np.minimum(best, c, out=best)
    return best


def bandwidth(graph: KernelGraph, lengths: np.ndarray, rule: str = "paper-sum",
              work=None) -> float:
    """Kernel bandwidth ``h`` from the current edge lengths.

    Parameters
    ----------
    graph : KernelGraph
    lengths : numpy.ndarray, shape (E,)
        Edge lengths of the current estimate (:meth:`KernelGraph.edge_lengths`).
    rule : {'paper-sum', 'mean', 'median', 'mean-edge'}
        See :data:`BANDWIDTH_RULES`.  ``paper-sum`` is Eq. 17 as printed.
    work : Workspace, optional
        Buffers for :meth:`KernelGraph.vertex_mad`.

    Returns
    -------
    float
        ``h >= 0``; 0 when there is no edge.
    """
    if rule not in BANDWIDTH_RULES:
        raise ValueError(f"bandwidth rule must be one of {', '.join(BANDWIDTH_RULES)}, got {rule!r}")
    if graph.n_edges == 0:
        return 0.0
    if rule == "mean-edge":
        return float(lengths.mean())
    mad = graph.vertex_mad(lengths, work)
    if rule == "paper-sum":
        return MAD_SCALE * float(mad.sum())
    if rule == "mean":
        return MAD_SCALE * float(mad.mean())
    return MAD_SCALE * float(np.median(mad))


def edge_similarity(
    graph: KernelGraph,
    U: np.ndarray,
    h: float,
    *,
    lengths: np.ndarray | None = None,
    kernel: str = "position",
    normal_sigma: float = 0.5,
    out: np.ndarray | None = None,
    Ut: np.ndarray | None = None,
    work: tuple[np.ndarray, np.ndarray] | None = None,
    normals_t: np.ndarray | None = None,
) -> np.ndarray:
    """Gaussian similarity ``s_e`` of every edge (Eq. 10), symmetric by construction.

    Parameters
    ----------
    graph : KernelGraph
    U : numpy.ndarray, shape (n, 3)
        Current estimate on the active vertices.
    h : float
        Bandwidth.  ``h = 0`` is the limit ``h -> 0``: 1 for zero-length edges, 0 else.
    lengths : numpy.ndarray, optional
        Edge lengths of ``U`` if already computed.
    kernel : {'position', 'position-normal', 'normal'}
        ``position-normal`` multiplies by ``exp(-|n_i - n_j|^2 / (2 normal_sigma^2))``
        with ``n`` the unit vertex normals of ``U`` (an extension, not in the paper);
        ``normal`` is that factor alone (``h`` and ``lengths`` unused).
    normal_sigma : float
        Width of the normal term.
    out : numpy.ndarray, shape (E,), optional
        Float64 array that receives the values (returned); may be ``lengths``.
    Ut : numpy.ndarray, shape (3, n), optional
        ``U`` coordinate-major (C-contiguous), if the caller has it.
    work : tuple of two numpy.ndarray, shape (E,), optional
        Float64 scratch arrays for the gathers of the normal term (overwritten; neither
        may be ``out`` or ``lengths``).
    normals_t : numpy.ndarray, shape (3, n), optional
        The vertex normals of ``U`` (:meth:`KernelGraph.vertex_normals_t`), if computed.

    Returns
    -------
    numpy.ndarray, shape (E,)
        Values in ``[0, 1]``.  Since ``s_ij = s_ji``, ``K = (S + S^T) / 2 = S`` (Eq. 11).
    """
    if kernel not in KERNELS:
        raise ValueError(f"kernel must be one of {', '.join(KERNELS)}, got {kernel!r}")
    if kernel != "normal":
        if lengths is None:
            lengths = graph.edge_lengths(U)
        s = np.empty(len(lengths)) if out is None else out
        if h > 0 and np.isfinite(h):
            # exp(-z^2 / 2), z = l / h; the factor -0.5 is exact, so this rounds as -0.5 z z
            np.divide(lengths, h, out=s)
            s *= s
            s *= -0.5
            np.exp(s, out=s)
        elif h > 0:  # infinite bandwidth
            s.fill(1.0)
        else:
            np.equal(lengths, 0, out=s, casting="unsafe")
        if kernel == "position":
            return s
    if normals_t is not None:
        Nt = normals_t
    else:
        if Ut is None:
            Ut = np.ascontiguousarray(np.asarray(U, dtype=np.float64).T)
        Nt = graph.vertex_normals_t(Ut)
    if kernel == "normal":
        q = np.empty(graph.n_edges) if out is None else out
    else:
        q = np.empty(graph.n_edges)
    graph.edge_lengths_t(Nt, out=q, work=work, squared=True)  # |n_i - n_j|^2 per edge
    q *= -0.5 / normal_sigma**2
    np.exp(q, out=q)
    if kernel == "normal":
        return q
    s *= q
    return s
