"""The paper's denoiser, Algorithm 1 of Salim & Ben Hamza, as method ``ours``.

Each outer iteration ``k`` (METHOD.md fixes every ambiguity for preset ``paper``):

1. kernel ``s_ij = exp(-|u_i - u_j|^2 / 2h^2)`` on the mesh edges from ``u^(k)``,
   ``K = S + diag(1)`` (Eqs. 10-11; ``self_loops=False`` drops the unit diagonal),
   ``h`` from the bandwidth rule (Eq. 17: ``1.4826 * sum_i MAD_i``);
2. symmetric balancing ``W = X K X`` with ``x_i (K x)_i = 1`` (Eq. 12);
3. ``L = I - W`` (Eq. 13), ``alpha = 1/d_min``, ``beta = 1/d_max`` with
   ``d_i = sum_{j~i} s_ij`` unless given;
4. solve ``(I + (alpha+beta) L) u = (I + alpha L) r`` for x, y, z together by CG from
   ``u^(k)`` (Eq. 16), ``r = v`` (the noisy input, ``rhs='input'``) or ``u^(k)``
   (``rhs='previous'``).

Extension (not in the paper, off in preset ``paper``): ``feedback_rounds = R`` repeats
the ``outer_iterations`` steps ``R`` more times on the data ``v_{r+1} = v_r + (v - u)``
(the residual added back: Bregman iteration of the Tikhonov problem Eq. 14, "twicing"
for R = 1).  It restores the low frequencies that Laplacian smoothing shrinks, so a
stronger smoothing can be used; within a round, ``rhs='previous'`` chains the steps
from ``v_r``.

Extension (off in preset ``paper``): ``scheme='face-normals'`` runs the same three parts
(kernel, balancing, implicit solve) on the face normals, then fits the vertices to them
(``method/normals.py``); ``scheme='auto'`` (preset ``default``) does so only on a noisy
mesh with creases, and there keeps whichever scheme leaves the whiter residual.

Vertices without an edge are left in place and excluded from the system.

Use :func:`denoise` for a one-shot call, :class:`OursSolver` to keep the
precomputation (graph, CSR pattern) across calls, or the registry::

    >>> from denoise import get_method
    >>> result = get_method("ours").run(V, F, preset="paper")   # doctest: +SKIP
"""

from __future__ import annotations

import functools
import hashlib
import threading
import time
from collections.abc import Generator
from dataclasses import dataclass
from functools import cached_property

import numpy as np
import scipy.sparse as sp

from carpal_denoise.mesh.topology import Topology
from carpal_denoise.mesh.validate import MeshError, as_mesh
from carpal_denoise.method.balancing import BALANCERS, BalanceInfo, balance_steps
from carpal_denoise.method.kernel import BANDWIDTH_RULES, KERNELS, KernelGraph, bandwidth, edge_similarity
from carpal_denoise.method.normals import (
    FACE_GRAPHS,
    FACE_RANGES,
    auto_choice_steps,
    auto_steps,
    face_filter_steps,
)
from carpal_denoise.method.solve import Workspace, add_product, cg_block_steps
from carpal_denoise.registry import Method, Param, Progress, drain, estimates_wanted

__all__ = ["OursSolver", "denoise", "OURS", "PARAMS", "PRESETS"]

PARAMS: tuple[Param, ...] = (
    Param("outer_iterations", 5, 1, 200, kind="int", scale="log",
          help="outer iterations of Algorithm 1 (kernel, balancing, solve)"),
    Param("self_loops", True, kind="bool",
          help="keep K_ii = 1 (Eq. 1 has w_ii); off drops the diagonal of K"),
    Param("bandwidth_rule", "paper-sum", kind="choice", choices=tuple(BANDWIDTH_RULES),
          help="how h is derived: paper-sum (Eq. 17 as printed), mean/median MAD, mean-edge"),
    Param("bandwidth", None, 1e-12, 1e12, scale="log", optional=True,
          help="explicit kernel bandwidth h (auto: from bandwidth_rule)"),
    Param("bandwidth_scale", 1.0, 1e-3, 1e3, scale="log",
          help="multiplier on h (the slider), applied to the rule or the explicit value"),
    Param("kernel", "position", kind="choice", choices=tuple(KERNELS),
          help="position: Eq. 10; position-normal also weighs vertex-normal differences; normal: "
          "the normal term alone (h = inf)"),
    Param("normal_sigma", 0.5, 0.01, 2.0, scale="log",
          help="width of the normal term of the position-normal kernel"),
    Param("rhs", "input", kind="choice", choices=("input", "previous"),
          help="right-hand side of Eq. 16: the noisy input v, or the previous estimate"),
    Param("feedback_rounds", 0, 0, 20, kind="int",
          help="extension: extra rounds on the data v + (v - u) (Bregman / twicing); 0 = off"),
    Param("alpha", None, 0.0, 1000.0, optional=True,
          help="data-term weight alpha (auto: 1/d_min of the weighted degree)"),
    Param("beta", None, 0.0, 1000.0, optional=True,
          help="smoothness weight beta (auto: 1/d_max of the weighted degree)"),
    Param("balancing", "knight-ruiz", kind="choice", choices=tuple(BALANCERS),
          help="symmetric balancing solver: Knight-Ruiz Newton or Sinkhorn-Knopp"),
    Param("sinkhorn_tol", 1e-10, 1e-14, 0.5, scale="log",
          help="stop balancing at max |x_i (Kx)_i - 1| <= tol"),
    Param("sinkhorn_maxiter", 1000, 1, 100000, kind="int", scale="log",
          help="balancing iterations at most (Newton steps or Sinkhorn sweeps)"),
    Param("cg_tol", 1e-10, 1e-14, 1e-1, scale="log",
          help="stop CG at relative residual |b - Au| / |b| <= tol (each coordinate)"),
    Param("cg_maxiter", 1000, 1, 100000, kind="int", scale="log",
          help="CG iterations at most per outer iteration"),
    Param("motion_tol", None, 1e-8, 1.0, scale="log", optional=True,
          help="also stop CG once the RMS vertex error is provably <= tol x mean edge (off: None)"),
    Param("center", False, kind="bool",
          help="work on coordinates relative to the input's centroid (exact translation equivariance)"),
    Param("warm_start", False, kind="bool",
          help="start the first balancing from the last run's scaling when V is the same input"),
    Param("kernel_tol", None, 1e-6, 10.0, scale="log", optional=True,
          help="rebuild kernel and balancing only after an RMS move of tol x mean edge (None: always)"),
    Param("kernel_rounds", None, 1, 21, kind="int", optional=True,
          help="rebuild the kernel only in the first N rounds (1 + feedback_rounds in all); later "
          "rounds keep the last one (None: every round)"),
    Param("exact_rows", False, kind="bool",
          help="W's diagonal = 1 - its off-diagonal row sum, so W 1 = 1 and L 1 = 0 exactly at any "
          "sinkhorn_tol (L: the graph Laplacian of the weights x_i s_ij x_j)"),
    # extension: the feature-preserving scheme on face normals (method/normals.py)
    Param("scheme", "vertices", kind="choice", choices=("vertices", "face-normals", "auto"),
          help="vertices: Algorithm 1; face-normals: the balanced filter on face normals + "
          "vertex update; auto: on a noisy mesh with creases both, the whiter residual kept"),
    Param("feature_threshold", 0.02, 0.0, 1.0,
          help="auto, detector share: share of face pairs with a guidance jump > 30 deg that selects "
          "face-normals"),
    Param("feature_detector", "share", kind="choice", choices=("share", "score"),
          help="auto: share (feature_threshold) or score (jumps > 60 deg / jumps > 30 deg, "
          "feature_score; resolution-free)"),
    Param("feature_score", 0.3, 0.0, 1.0,
          help="auto, detector score: crease score at or above which face-normals is tried"),
    Param("scan_facing", 0.95, 0.5, 1.01,
          help="auto, detector score, no creases: an open mesh with this area share of normals "
          "on one side is a range scan and takes face-normals (above 1: never)"),
    Param("feature_margin", 0.03, 0.0, 1.0,
          help="auto on a creased mesh: residual correlation the face scheme must be below the "
          "vertex scheme's by to be kept"),
    Param("face_rounds", 12, 1, 100, kind="int",
          help="face-normals: rounds of (normal filter, vertex update)"),
    Param("face_normal_iterations", 1, 1, 20, kind="int",
          help="face-normals: kernel/balance/solve passes per round"),
    Param("face_vertex_iterations", 2, 1, 200, kind="int",
          help="face-normals: vertex-update steps per round"),
    Param("face_beta", 10.0, 0.1, 1000.0, scale="log",
          help="face-normals: smoothing weight of (I + beta L) n = n0 on the face graph"),
    Param("face_sigma_s", 1.5, 0.05, 10.0, scale="log",
          help="face-normals: spatial width, x mean adjacent-centroid distance"),
    Param("face_sigma_r", 0.2, 0.01, 2.0, scale="log",
          help="face-normals: range width on guidance-normal differences"),
    Param("face_range", "gaussian", kind="choice", choices=tuple(FACE_RANGES),
          help="face-normals: range kernel (gaussian, or tukey edge stopping)"),
    Param("face_graph", "vertex", kind="choice", choices=tuple(FACE_GRAPHS),
          help="face-normals: face pairs sharing a vertex or an edge"),
    Param("face_guidance", "adaptive", kind="choice", choices=("patch", "adaptive", "normals"),
          help="face-normals: guidance of the first pass, flattest patch mean, the own patch "
          "unless it spreads face_guidance_ratio x more (adaptive), or the normals"),
    Param("face_guidance_ratio", 8.0, 1.0, 100.0, scale="log",
          help="face-normals, adaptive guidance: own-patch spread over the least one above which "
          "the flattest patch guides"),
    Param("face_tangential", 0.2, 0.0, 1.0,
          help="face-normals: tangential relaxation per vertex step, off at creases"),
    Param("face_tol", 1e-2, 1e-12, 1e-1, scale="log",
          help="face-normals: balancing and CG tolerance"),
)

#: The literal reading of the paper, every value spelled out (METHOD.md).
PAPER = {
    "outer_iterations": 5,
    "self_loops": True,
    "bandwidth_rule": "paper-sum",
    "bandwidth": None,
    "bandwidth_scale": 1.0,
    "kernel": "position",
    "rhs": "input",
    "feedback_rounds": 0,
    "alpha": None,
    "beta": None,
    "balancing": "knight-ruiz",
    "sinkhorn_tol": 1e-10,
    "sinkhorn_maxiter": 1000,
    "cg_tol": 1e-10,
    "cg_maxiter": 1000,
    "motion_tol": None,
    "kernel_tol": None,
    "kernel_rounds": None,
    "exact_rows": False,
    "warm_start": False,
    "center": False,
}

PRESETS: dict[str, dict] = {
    "paper": PAPER,
    # chosen by benchmarks/tune_ours.py on the CT bones (docs/ours-default.md)
    "default": {
        **PAPER,
        "outer_iterations": 6,
        "rhs": "previous",
        "alpha": 0.0,
        "beta": 4.0,
        "feedback_rounds": 3,
        "kernel": "normal",  # the position term of position-normal rounds to 1 with paper-sum h
        "normal_sigma": 0.35,
        # stopping rules tied to what can be seen (docs/ours-speed.md): CG stops once
        # the RMS vertex error is below 2 % of the mean edge; the kernel and its
        # balancing are rebuilt only after the estimate moved 0.3 mean edges (RMS),
        # and only in the first 3 of the 4 rounds; W's rows sum to 1 exactly
        # (exact_rows), so a balancing to 0.1 leaves no drift, only weights within
        # about 10 % of the balanced ones
        "motion_tol": 0.02,
        "kernel_tol": 0.3,
        "kernel_rounds": 3,
        "exact_rows": True,
        "sinkhorn_tol": 0.1,
        "balancing": "sinkhorn",  # to 0.1 from a warm start: 2-3 sweeps, fewer products than Knight-Ruiz
        "warm_start": True,
        "center": True,
        # meshes with creases (read on the noisy input): the face-normal scheme,
        # chosen on the CAD parts, seeds 100-101 (docs/ours-default.md)
        "scheme": "auto",
        "feature_threshold": 0.02,
        "feature_detector": "score",
        "feature_score": 0.3,
        "feature_margin": 0.03,
        "scan_facing": 0.95,
        "face_rounds": 12,
        "face_normal_iterations": 1,
        "face_vertex_iterations": 2,
        "face_beta": 10.0,
        "face_sigma_s": 1.5,
        "face_sigma_r": 0.2,
        "face_range": "gaussian",
        "face_graph": "vertex",
        "face_guidance": "adaptive",
        "face_guidance_ratio": 8.0,
        "face_tangential": 0.2,
        "face_tol": 1e-2,
    },
    # the face-normal scheme on every mesh, whatever the detector says
    "feature": {
        **PAPER,
        "scheme": "face-normals",
    },
}

_DEFAULTS = {p.name: p.default for p in PARAMS}

#: The parameters that, with the input, determine the first kernel of a run.
_FIRST_KERNEL = ("self_loops", "bandwidth_rule", "bandwidth", "bandwidth_scale", "kernel",
                 "normal_sigma", "balancing")


@dataclass
class Operators:
    """The matrices of one outer iteration (see :meth:`OursSolver.operators`).

    ``W`` is built only when asked for: the solve needs ``A`` alone.
    """

    graph: KernelGraph
    h: float
    s: np.ndarray
    K: sp.csr_matrix
    x: np.ndarray
    w_edges: np.ndarray
    w_diag: np.ndarray
    alpha: float
    beta: float
    A: sp.csr_matrix
    b: np.ndarray
    balance_info: BalanceInfo

    @cached_property
    def W(self) -> sp.csr_matrix:
        """``X K X`` (identity rows for vertices without weight)."""
        return self.graph.matrix(self.graph.fill(self.w_edges, self.w_diag))


class OursSolver:
    """Precomputed graph of one face array; runs method ``ours`` on any coordinates.

    Parameters
    ----------
    F : array_like, shape (m, 3), optional
        Triangles (give ``F`` and ``n_vertices``, or ``topology``).
    n_vertices : int, optional
    topology : Topology, optional
        Reused as is; the kernel graphs are cached with it, so every solver (and every
        registry call) built on the same topology shares one precomputation.

    Attributes
    ----------
    graph : KernelGraph
        The graph in mesh vertex order, used by :meth:`operators` (built on first use).
    system_graph : KernelGraph
        The reverse Cuthill--McKee numbered graph that :meth:`steps` solves on (built
        on first use, or by :meth:`prepare`).

    Notes
    -----
    A solver owns the work buffers of :meth:`steps` (see :meth:`prepare`), so it
    serves one run at a time and one thread at a time: give every worker its own
    solver.  Starting a new run while an older generator of the same solver is
    suspended is allowed (a cancelled run is simply abandoned); resuming the older one
    afterwards raises ``RuntimeError``.  Results are new arrays, never buffers, and a
    run reads no buffer it has not written, so it does not depend on earlier runs.

    Examples
    --------
    >>> solver = OursSolver(F, len(V))                      # doctest: +SKIP
    >>> U, info = solver.run(V, rhs="previous", beta=2.0)   # doctest: +SKIP
    >>> info["records"][-1]["cg_iterations"]                # doctest: +SKIP
    """

    #: Seconds of work after which :meth:`steps` yields inside an outer iteration
    #: (between the balancing and the solve, and between CG iterations).
    yield_seconds = 0.05

    #: Least seconds between two intermediate estimates (``Progress.estimate``, given at
    #: the first chance once due, never after the last outer iteration).  With the work
    #: between two chances (up to about 70 ms at 618k vertices) they come at most about
    #: 0.15 s apart.
    estimate_seconds = 0.08

    def __init__(self, F=None, n_vertices: int | None = None, *, topology: Topology | None = None):
        if topology is None:
            if F is None or n_vertices is None:
                raise ValueError("give F and n_vertices, or topology")
            topology = Topology(np.asarray(F, dtype=np.int64), int(n_vertices))
        self.topology = topology
        self._work: Workspace | None = None  # buffers of steps(), see prepare()
        self._work_graph: KernelGraph | None = None
        self._run: object | None = None  # token of the run that owns the buffers
        # (parameters, digest of the input, first scaling) of the last run, warm_start
        self._first: tuple | None = None

    @property
    def graph(self) -> KernelGraph:
        return KernelGraph.for_topology(self.topology)

    @property
    def system_graph(self) -> KernelGraph:
        return KernelGraph.for_topology(self.topology, reorder=True)

    def prepare(self) -> OursSolver:
        """Build the precomputation of :meth:`steps` now; returns ``self``.

        That is the graph (cached with the topology) and this solver's work buffers:
        every array of an outer iteration (edge lengths, CSR data of ``K`` and ``A``,
        balancing and CG vectors), allocated and written once here so that a run
        touches no fresh memory (first-touch page faults cost up to a few hundred ms
        on a large mesh).  They take about ``(6 E + 2 nnz + 49 n) * 8`` bytes (400 MB at
        618k vertices) and are reused by every later run.  Without this call
        :meth:`steps` allocates them itself on first use without writing them first
        (a one-shot run pays no extra pass).
        """
        self._workspace(self.system_graph, prefault=True)
        return self

    def steps(self, V, **params) -> Generator[Progress, None, tuple[np.ndarray, dict]]:
        """Generator over the outer iterations; returns ``(U, info)``.

        Parameters are those of :data:`PARAMS` (missing ones take their defaults).
        Besides one :class:`~carpal_denoise.registry.Progress` after every outer iteration
        (``iteration`` = iterations done), it yields with ``iteration=None`` inside long
        work -- the first construction of the graph, between the kernel and the
        balancing, between balancing products, between CG iterations -- whenever
        :attr:`yield_seconds` have passed since the last yield, so that a consumer can
        stop the run without waiting for a whole outer iteration.

        ``info["records"]`` has one dict per outer iteration: ``h``, ``alpha``,
        ``beta``, ``sinkhorn_iterations``, ``sinkhorn_matvecs``, ``sinkhorn_residual``,
        ``sinkhorn_converged``, ``cg_iterations``, ``cg_residual`` (max over x, y, z),
        ``cg_converged``, ``change`` (max vertex displacement), ``kernel_built`` (False
        where ``kernel_tol`` reused the last operators), ``seconds`` and
        ``cpu_seconds``.

        Stopping rules.  ``cg_tol`` stops CG at ``|r_j| <= cg_tol |b_j|`` for each
        coordinate ``j`` (relative to the coordinates themselves, hence to where the
        mesh sits).  ``motion_tol`` (``None``: off) adds the absolute bound ``|r_j| <=
        motion_tol * e * sqrt(n)`` on the whole ``(n, 3)`` residual (Frobenius norm),
        ``e`` the mean edge length of the input, together with ``|r| <= |r_0| / 10`` (so
        that many small steps cannot stall), and CG stops at whichever rule is met
        first: since ``A = I + c L`` with ``L`` positive semidefinite, ``|A^-1 r| <=
        |r|``, so the RMS vertex error of the solve is then at most ``motion_tol * e``
        (with it CG uses the plain inner product, so its iterates turn with the mesh).
        ``kernel_tol`` (``None``: rebuild every step) rebuilds the kernel, its balancing
        and ``A`` only once the RMS move of the estimate since the last build exceeds
        ``kernel_tol * e``; in between
        a step reuses them with a new right-hand side.  ``kernel_rounds = N`` (``None``:
        off) rebuilds only in the first ``N`` rounds; every later step reuses the last
        operators.  ``exact_rows`` sets the diagonal of ``W`` to one minus its
        off-diagonal row sum, so that ``W 1 = 1`` however loosely ``sinkhorn_tol`` was
        met (``L`` is then the graph Laplacian of the weights ``x_i s_ij x_j`` and
        ``L 1 = 0``: no drift).  ``warm_start`` starts the first
        balancing from the scaling of the last run of this solver when the input and
        the kernel's parameters (``_FIRST_KERNEL``) are the same: that scaling meets
        ``sinkhorn_tol`` on the same kernel, so one product confirms it and the run is
        bit-identical to a cold one.

        Intermediate estimates: at most every :attr:`estimate_seconds`, a Progress at
        the end of an outer iteration (not the last) or inside one (the estimate the
        kernel is being built from, or the CG iterate) carries ``estimate``, the
        current vertices as a new ``(n, 3)`` array in mesh order -- unless
        :func:`~carpal_denoise.registry.estimates_wanted` says no one can see it.
        """
        p = self._params(params)
        V = np.asarray(V, dtype=np.float64)
        if V.shape != (self.topology.n_vertices, 3):
            raise MeshError(f"V should have shape ({self.topology.n_vertices}, 3), shape is {V.shape}")
        # times of the last yield and of the last estimate yielded, shared with _throttle
        clock = [time.perf_counter()] * 2
        # this run owns the work buffers now; an older generator of this solver that is
        # resumed later stops with an error (_throttle) instead of sharing them
        run = self._run = object()
        if p["scheme"] == "face-normals":  # method/normals.py
            return (yield from face_filter_steps(self.topology, V, p))
        if p["scheme"] == "auto":
            choice = yield from self._throttle(auto_choice_steps(V, self.topology, p), clock, 0.0,
                                               "crease detector", run)
            if choice != "vertices":  # method/normals.py: the face scheme, or both and one kept
                return (yield from auto_steps(self, V, params, choice=choice))
        records: list[dict] = []
        if self.topology.n_vertices == 0 or len(self.topology.edges) == 0:
            yield Progress(1.0, "no edges: nothing to do", 0)
            return V.copy(), {"iterations": 0, "records": records}
        g = yield from self._throttle(
            KernelGraph.for_topology_steps(self.topology, reorder=True), clock, 0.0, "setup",
            run)
        # without prepare() (a one-shot run) the buffers fault where first written
        work = self._workspace(g, prefault=False)
        if g.identity:
            v = np.ascontiguousarray(V)  # (n, 3), rows in the graph's order; never written
        else:
            v = np.take(V, g.active, axis=0, out=work.get("v", (g.n, 3)), mode="clip")
        # center: coordinates relative to the centroid of the system's vertices, so that
        # a balancing met only to sinkhorn_tol (L 1 != 0) cannot depend on the position
        shift = v.mean(axis=0) if p["center"] else None
        if shift is not None:
            v = np.subtract(v, shift, out=work.get("v", (g.n, 3)))
        u = v  # CG writes u^(k+1) into the buffer that does not hold u^(k)

        def estimate_of(cur):
            # a new array in mesh order from the system's rows
            if g.identity:
                out = cur.copy()
            elif g.inverse is not None:  # every vertex in the system: one gather
                out = np.take(cur, g.inverse, axis=0)
            else:
                out = V.copy()
                out[g.active] = cur if shift is None else cur + shift
                return out
            if shift is not None:
                out += shift
            return out
        x_prev = None
        # warm start (warm_start=True): the first kernel depends only on the input and
        # these parameters; when both equal the last run's, its first scaling is valid
        # as the start of this run's first balancing (same answer to sinkhorn_tol)
        first_key = tuple(p[name] for name in _FIRST_KERNEL)
        last = self._first if p["warm_start"] else None
        digest = hashlib.blake2b(v.data, digest_size=16).digest() if p["warm_start"] else None
        if last is not None and last[0] == first_key and last[1] == digest:
            x_prev = last[2]
        yield from self._throttle(_pause(), clock, 0.0, "setup", run)
        steps_per_round = int(p["outer_iterations"])
        n_outer = steps_per_round * (1 + int(p["feedback_rounds"]))
        data = v
        ftol = None  # CG's bound on the whole residual, from motion_tol
        rebuild_at = None  # squared RMS move since the last kernel that triggers a new one
        if p["motion_tol"] is not None or p["kernel_tol"] is not None:
            # both rules are in units of the mean edge length of the input
            mean_edge = float(g.edge_lengths_t(
                np.ascontiguousarray(v.T), out=work.get("lengths", g.n_edges),
                work=(work.get("gather_a", g.n_edges), work.get("gather_b", g.n_edges))).mean())
            if p["motion_tol"] is not None:
                # A = I + c L with L positive semidefinite, so |e| <= |r| for the error e
                # of a solve: an RMS residual per vertex of tol * mean edge bounds the RMS
                # vertex error
                ftol = float(p["motion_tol"]) * mean_edge * np.sqrt(g.n)
            if p["kernel_tol"] is not None:
                rebuild_at = g.n * (float(p["kernel_tol"]) * mean_edge) ** 2
        yield from self._throttle(_pause(), clock, 0.0, "setup", run)
        u_built = None  # the estimate the last kernel was built from (kernel_tol)
        ops = None
        known_Au = None  # A u of the current operators, from the last solve's residual
        for k in range(n_outer):
            t0, c0 = time.perf_counter(), time.process_time()
            step = k % steps_per_round
            first = step == 0
            if first and k > 0:
                data = data + (v - u)  # residual feedback (extension)
            # rhs: the round's data in every step ('input') or only in its first step
            rhs_src = data if (p["rhs"] == "input" or first) else u
            where = f"outer {k + 1}/{n_outer}"
            # kernel_rounds: past them every step keeps the last operators
            reuse = p["kernel_rounds"] is not None and k >= steps_per_round * int(p["kernel_rounds"])
            if u_built is not None and not reuse:
                # RMS vertex move of u since the kernel was built from u_built
                dK = np.subtract(u, u_built, out=work.get("dU", (g.n, 3)))
                reuse = float(np.einsum("ij,ij->", dK, dK)) <= rebuild_at
            r0 = None
            if reuse:
                # the operators of the last rebuild: a new right-hand side only
                if known_Au is not None and ops.alpha == 0:
                    # b = rhs (alpha = 0) and A u known from the last solve: no product
                    b = rhs_src
                    r0 = np.subtract(b, known_Au, out=work.get("Av", (g.n, 3)))
                else:
                    b, Av = _right_hand_side(ops.A, rhs_src, ops.alpha, ops.beta, work)
                binfo = BalanceInfo(0, 0, ops.balance_info.residual, ops.balance_info.converged,
                                    ops.balance_info.zero_rows)
            else:
                ops, Av = yield from self._throttle(
                    self._assemble_steps(g, u, rhs_src, x_prev, p, work), clock, k / n_outer,
                    where, run, current=functools.partial(estimate_of, u))
                b = ops.b
                if p["kernel_tol"] is not None:
                    u_built = work.get("u_built", (g.n, 3))
                    np.copyto(u_built, u)
                # warm start of the next balancing (ops.x is a work buffer)
                x_prev = work.get("x_prev", g.n)
                np.copyto(x_prev, 1.0)
                np.copyto(x_prev, ops.x, where=ops.x > 0)
                if k == 0 and p["warm_start"]:
                    self._first = (first_key, digest, x_prev.copy())
                binfo = ops.balance_info
            # CG starts at u; when the right-hand side was made from u itself, the
            # initial residual b - A u is already known (written over A u)
            if r0 is None and rhs_src is u:
                r0 = np.subtract(b, Av, out=Av)
            solve = cg_block_steps(ops.A, b, u, R0=r0, overwrite_r0=True,
                                   rtol=float(p["cg_tol"]), ftol=ftol, maxiter=int(p["cg_maxiter"]),
                                   yield_every=1, work=work, x_name=f"u{k % 2}",
                                   true_residual=p["motion_tol"] is None)
            # the CG iterate in its buffer is the estimate inside the solve
            iterate = work.get(f"u{k % 2}", (g.n, 3))
            u_new, cinfo = yield from self._throttle(solve, clock, (k + 0.5) / n_outer,
                                                     f"{where}: CG it", run,
                                                     current=functools.partial(estimate_of, iterate))
            # motion_tol: CG left its recursive residual b - A u_new in r0, so A u_new is
            # known for the next step on the same operators (rounding aside)
            known_Au = None
            if r0 is not None and p["motion_tol"] is not None:
                known_Au = np.subtract(b, r0, out=work.get("Au", (g.n, 3)))
            dU = np.subtract(u_new, u, out=work.get("dU", (g.n, 3)))
            moved = np.einsum("ij,ij->i", dU, dU, out=work.get("moved", g.n))
            change = float(np.sqrt(moved.max()))
            u = u_new
            rec = {
                "iteration": k + 1,
                "h": ops.h,
                "alpha": ops.alpha,
                "beta": ops.beta,
                "sinkhorn_iterations": binfo.iterations,
                "sinkhorn_matvecs": binfo.matvecs,
                "sinkhorn_residual": binfo.residual,
                "sinkhorn_converged": binfo.converged,
                "zero_rows": binfo.zero_rows,
                "kernel_built": not reuse,
                "cg_iterations": cinfo.iterations,
                "cg_residual": cinfo.max_residual,
                "cg_converged": cinfo.converged,
                "change": change,
                "seconds": time.perf_counter() - t0,
            }
            rec["cpu_seconds"] = time.process_time() - c0
            records.append(rec)
            now = clock[0] = time.perf_counter()
            estimate = None
            if k + 1 < n_outer and now - clock[1] >= self.estimate_seconds and estimates_wanted():
                clock[1] = now
                estimate = estimate_of(u)
            yield Progress((k + 1) / n_outer,
                           f"outer {k + 1}/{n_outer}: balance {binfo.iterations} it, "
                           f"CG {cinfo.iterations} it, moved {change:.3g}", k + 1, estimate)
            self._check_owner(run)
        info = {
            "iterations": len(records),
            "records": records,
            "converged": all(r["sinkhorn_converged"] and r["cg_converged"] for r in records),
        }
        return estimate_of(u), info  # a new array: nothing returned is a work buffer

    def operators(self, U, V=None, *, x0=None, _checked=None, **params) -> Operators:
        """The matrices of one outer iteration at the estimate ``U`` (active vertices).

        Parameters
        ----------
        U : numpy.ndarray, shape (n_active, 3)
            Current estimate on :attr:`KernelGraph.active` of :attr:`graph` (all
            vertices for a mesh without isolated ones), in mesh order.
        V : numpy.ndarray, shape (n_active, 3), optional
            Signal of the right-hand side ``b = (I + alpha L) V`` (default ``U``); the
            caller picks it by ``rhs`` (:meth:`steps`), ``params['rhs']`` is not used here.
        x0 : numpy.ndarray, optional
            Warm start of the balancing.
        **params
            As for :meth:`steps`.

        Returns
        -------
        Operators
            ``h``, edge similarities ``s``, ``K``, scaling ``x``, ``W``, ``alpha``,
            ``beta``, the system matrix ``A = I + (alpha+beta) L`` and right-hand side
            ``b`` of Eq. 16 (shape ``(n_active, 3)``), all in the numbering of
            :attr:`graph`.
        """
        p = _checked if _checked is not None else self._params(params)
        U = np.ascontiguousarray(U, dtype=np.float64)
        V = U if V is None else np.ascontiguousarray(V, dtype=np.float64)
        ops, _ = drain(self._assemble_steps(self.graph, U, V, x0, p))
        return ops

    def _throttle(self, gen, clock, fraction, where, run=None, current=None):
        """Run the generator ``gen``; pass on a Progress only when :attr:`yield_seconds`
        have passed since the last yield (``clock[0]``).  Returns ``gen``'s value.

        ``run`` is the token of the calling run (:meth:`_check_owner` after each yield).
        ``current()`` gives the current estimate (a new array in mesh order): it goes
        with a Progress once :attr:`estimate_seconds` have passed since the last one
        (``clock[1]``), if :func:`~carpal_denoise.registry.estimates_wanted`.
        """
        while True:
            try:
                label = next(gen)
            except StopIteration as stop:
                return stop.value
            now = time.perf_counter()
            # an estimate that is due is given at once, whenever the last yield was
            due = (current is not None and now - clock[1] >= self.estimate_seconds
                   and estimates_wanted())
            if due or now - clock[0] >= self.yield_seconds:
                clock[0] = now
                msg = where if label is None else f"{where}: {label}"
                if isinstance(label, int):
                    msg = f"{where} {label}"
                estimate = None
                if due:
                    clock[1] = now
                    estimate = current()
                yield Progress(fraction, msg, None, estimate)
                self._check_owner(run)

    def _check_owner(self, run) -> None:
        """Raise if a newer run of this solver has started (it owns the buffers now)."""
        if run is not None and self._run is not run:
            raise RuntimeError("a newer run of this OursSolver has started; this one cannot "
                               "continue (its work buffers are in use)")

    def _workspace(self, g: KernelGraph, prefault: bool) -> Workspace:
        """The work buffers of :meth:`steps` for the graph ``g``, allocated on first use
        (and written, i.e. page-faulted, if ``prefault``)."""
        if self._work is not None and self._work_graph is g:
            if prefault and not self._work.prefault:
                self._work = None  # prepare() after a run: allocate and fault them now
            else:
                return self._work
        work = Workspace(prefault)
        n, E, nnz = g.n, g.n_edges, len(g.indices)
        for name, shape in [
            *((name, E) for name in ("lengths", "gather_a", "gather_b", "w_edges")),
            ("s_ext", E + 1), ("A_ext", E + 1), ("K_data", nnz), ("A_data", nnz),
            *((name, (n, 3)) for name in ("ut", "Av", "Au", "b", "u0", "u1", "cg_r", "cg_p",
                                          "cg_q", "dU")),
            *((name, n) for name in ("ones", "degree", "rowsum", "w_diag", "w_off", "A_diag",
                                     "x_prev", "moved")),
            *((f"kr_{name}", n) for name in ("x", "kx", "v", "rk", "r0", "inv_v", "v_x", "y",
                                             "z", "p", "tmp", "w")),
        ]:
            work.get(name, (3, n) if name == "ut" else shape)
        work.get("v", (n, 3))  # the input in the graph's order, or centered
        work.get("u_built", (n, 3))  # kernel_tol: the estimate of the last kernel
        self._work, self._work_graph = work, g
        return work

    @staticmethod
    def _assemble_steps(g: KernelGraph, U: np.ndarray, V: np.ndarray, x0, p,
                        work: Workspace | None = None):
        """Operators at ``U`` with ``b`` from ``V`` (both C-contiguous ``(n, 3)``); also ``A V``.

        A generator that yields a label between the phases and inside the balancing,
        and returns ``(Operators, A V)``.  With ``work`` the arrays (and the CSR data of
        ``K`` and ``A``) are its buffers, overwritten by the next call with it; ``U``,
        ``V`` and ``x0`` must not be among the buffers written here.
        """
        if work is None:
            work = Workspace(prefault=False)  # fresh arrays, owned by the returned Operators
        n, E, nnz = g.n, g.n_edges, len(g.indices)
        kd = 1.0 if p["self_loops"] else 0.0
        ut = work.get("ut", (3, n))  # (3, n): the kernel gathers along contiguous rows
        np.copyto(ut, U.T)
        if p["kernel"] == "normal":  # no position term: neither lengths nor bandwidth
            lengths, h = None, np.inf
        else:
            lengths = g.edge_lengths_t(ut, out=work.get("lengths", E),
                                       work=(work.get("gather_a", E), work.get("gather_b", E)))
            yield "edge lengths"
            if p["bandwidth"] is not None:
                h = float(p["bandwidth"])
            else:
                h = bandwidth(g, lengths, p["bandwidth_rule"], work)
            h *= float(p["bandwidth_scale"])
            yield "bandwidth"
        normals_t = None
        if p["kernel"] in ("position-normal", "normal"):
            for _ in g.prepare_normals():  # first use only
                yield "normals"
            normals_t = yield from g.vertex_normals_t_steps(ut)
            yield "normals"
        # s in the first E entries of the fill buffer of K
        s_ext = work.get("s_ext", E + 1)
        s = edge_similarity(g, U, h, lengths=lengths, kernel=p["kernel"],
                            normal_sigma=float(p["normal_sigma"]), out=s_ext[:E], Ut=ut,
                            work=(work.get("gather_a", E), work.get("gather_b", E)),
                            normals_t=normals_t)
        yield "similarity"
        # weighted degree without the diagonal, d_i = sum_{j~i} s_ij, as the product of
        # S (K with a zero diagonal) with ones; then the diagonal is set: K 1 = d + kd
        K = g.matrix(g.fill_into(s_ext, 0.0, work.get("K_data", nnz)))
        ones, d = work.get("ones", n), work.get("degree", n)
        ones.fill(1.0)
        d.fill(0.0)
        add_product(K, ones, d)
        K.data[g.diagonal] = kd
        rowsum = np.add(d, kd, out=work.get("rowsum", n))
        yield "kernel"
        x, binfo = yield from balance_steps(
            K, method=p["balancing"], x0=x0, tol=float(p["sinkhorn_tol"]),
            maxiter=int(p["sinkhorn_maxiter"]), rowsum=rowsum, work=work)
        yield "balanced"
        # rows of K without any weight: those vertices stay in place
        dead = np.less_equal(x, 0, out=work.get("dead", n, bool))
        alpha, beta = p["alpha"], p["beta"]
        if alpha is None or beta is None:  # from the weighted degree (paper)
            pos = np.greater(d, 0, out=work.get("pos", n, bool))
            any_pos = bool(pos.any())
            dmin = float(d.min(where=pos, initial=np.inf)) if any_pos else 0.0
            dmax = float(d.max(where=pos, initial=-np.inf)) if any_pos else 0.0
            if alpha is None:
                alpha = 1.0 / dmin if dmin > 0 else 0.0
            if beta is None:
                beta = 1.0 / dmax if dmax > 0 else 0.0
        alpha, beta = float(alpha), float(beta)
        # W = X K X on the cached pattern: per-edge values x_i s_ij x_j, two gathers
        # (gathers with mode="clip": the indices are valid, and "raise" buffers the output)
        xe = work.get("gather_a", E)
        w_edges = np.multiply(s, np.take(x, g.e0, out=xe, mode="clip"),
                              out=work.get("w_edges", E))
        w_edges *= np.take(x, g.e1, out=xe, mode="clip")
        w_diag = np.multiply(x, kd, out=work.get("w_diag", n))
        w_diag *= x
        if p["exact_rows"]:
            # W's diagonal is 1 minus its off-diagonal row sum: W 1 = 1 and L 1 = 0 exactly
            # whatever the balancing's tolerance (L is the graph Laplacian of x_i s_ij x_j)
            # (one product: the off-diagonal row sums of X K X are x (K x) - kd x^2)
            off = work.get("w_off", n)
            off.fill(0.0)
            add_product(K, x, off)
            off *= x
            off -= w_diag
            np.subtract(1.0, off, out=w_diag)
        np.copyto(w_diag, 1.0, where=dead)
        c = alpha + beta
        a_ext = work.get("A_ext", E + 1)
        np.multiply(w_edges, -c, out=a_ext[:E])
        a_diag = np.multiply(w_diag, c, out=work.get("A_diag", n))
        np.subtract(1.0 + c, a_diag, out=a_diag)
        A = g.matrix(g.fill_into(a_ext, a_diag, work.get("A_data", nnz)))
        yield "system matrix"
        b, Av = _right_hand_side(A, V, alpha, beta, work)
        return Operators(g, h, s, K, x, w_edges, w_diag, alpha, beta, A, b, binfo), Av

    def _params(self, params) -> dict:
        unknown = set(params) - set(_DEFAULTS)
        if unknown:
            raise MeshError(f"method ours has no parameter(s) {', '.join(sorted(unknown))}")
        return {**_DEFAULTS, **{k: OURS.param(k).validate(x) for k, x in params.items()}}

    def run(self, V, **params) -> tuple[np.ndarray, dict]:
        """Run all outer iterations; return ``(U, info)`` (see :meth:`steps`)."""
        return drain(self.steps(V, **params))


def _pause():
    """A generator that yields once: a point where :meth:`OursSolver._throttle` may yield."""
    yield None


def _right_hand_side(A, V, alpha: float, beta: float, work: Workspace):
    """``(b, A V)`` with ``b = (I + alpha L) V`` in the buffers ``b`` and ``Av`` of ``work``.

    ``L V = (A V - V) / c`` with ``c = alpha + beta``, so ``W`` itself is never formed:
    one product with the ``(n, 3)`` block.
    """
    n = V.shape[0]
    c = alpha + beta
    Av = work.get("Av", (n, 3))
    Av.fill(0.0)
    add_product(A, V, Av)
    b = work.get("b", (n, 3))
    if c > 0:
        np.subtract(Av, V, out=b)
        b *= alpha / c
        b += V
    else:
        np.copyto(b, V)
    return b, Av


def denoise(V, F, *, preset: str | None = "paper", topology: Topology | None = None, **params):
    """Denoise a mesh with method ``ours``; arrays in, a new array out.

    Parameters
    ----------
    V : array_like, shape (n, 3)
        Noisy vertices (not modified).
    F : array_like, shape (m, 3)
        Triangles.
    preset : str or None
        ``'paper'`` (the literal reading), ``'default'`` or another name in
        :data:`PRESETS`; ``None`` starts from the parameters' own defaults.
    topology : Topology, optional
        Reuse a precomputed topology (and its cached kernel graph).
    **params
        Overrides, validated against :data:`PARAMS`.

    Returns
    -------
    U : numpy.ndarray, shape (n, 3)
    info : dict
        ``iterations`` and ``records`` (one per outer iteration, see
        :meth:`OursSolver.steps`).
    """
    V, F = as_mesh(V, F)
    values = OURS.resolve(preset, params) if preset is not None else dict(params)
    if topology is None:
        topology = Topology(F, len(V))
    return OursSolver(topology=topology).run(V, **values)


#: Idle solvers of a topology (in ``topology.derived``), reused by the registry's runs
#: (:func:`_iterate`).
_POOL_KEY = "ours_idle_solvers"
_POOL_LOCK = threading.Lock()
#: Idle solvers kept per topology (each holds its work buffers: 385 MB at 618k vertices).
POOL_IDLE = 2


def _iterate(V, F, *, topology, **params):
    """The registry's run: a solver of this topology's pool, or a new one.

    A run takes an idle solver (its graph, CSR pattern and work buffers ready) and
    gives it back when it ends or is closed, so that a slider change does not rebuild
    them; concurrent runs on one topology get different solvers.
    """
    with _POOL_LOCK:
        idle = topology.derived.setdefault(_POOL_KEY, [])
        solver = idle.pop() if idle else None
    if solver is None:
        solver = OursSolver(topology=topology)
    try:
        return (yield from solver.steps(V, **params))
    finally:
        with _POOL_LOCK:
            idle = topology.derived.setdefault(_POOL_KEY, [])
            if len(idle) < POOL_IDLE:
                idle.append(solver)


OURS = Method(
    name="ours",
    label="Ours (Salim & Ben Hamza)",
    summary="Gaussian-kernel graph, Sinkhorn-balanced doubly stochastic Laplacian, "
    "CG solve of (I + (a+b)L) u = (I + aL) v (Algorithm 1)",
    iterate=_iterate,
    params=PARAMS,
    presets=PRESETS,
    reference="Salim & Ben Hamza, Fast Feature-Preserving Approach to Carpal Bone "
    "Surface Denoising",
)

