"""Method ``ours``: the maths of Algorithm 1, its solvers and its robustness."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp
from conftest import cube, grid_plane, icosphere

from carpal_denoise import Topology, add_noise, get_method
from carpal_denoise.method.algorithm import PAPER, PRESETS, OursSolver, denoise
from carpal_denoise.method.algorithm import PRESETS as PRESETS_
from carpal_denoise.method.balancing import knight_ruiz, sinkhorn_knopp
from carpal_denoise.method.kernel import KernelGraph, bandwidth
from carpal_denoise.method.solve import cg

RNG_SEED = 20240611


def noisy_sphere(sub=2, level=0.4, seed=3):
    V, F = icosphere(sub)
    return V, add_noise(V, F, level, model="gaussian", seed=seed), F


def operators(V, F, **params):
    solver = OursSolver(F, len(V))
    return solver, solver.operators(solver.graph.restrict(V), **params)


# ------------------------------------------------------------ operator properties
@pytest.mark.parametrize("params", [
    {},
    {"bandwidth_rule": "mean-edge"},
    {"bandwidth_rule": "mean", "self_loops": False},
    {"bandwidth_rule": "median", "kernel": "position-normal", "normal_sigma": 0.3},
])
def test_W_symmetric_doubly_stochastic_and_L_psd(params):
    _, N, F = noisy_sphere()
    _, ops = operators(N, F, **params)
    W = ops.W.toarray()
    assert ops.balance_info.converged
    assert np.abs(W - W.T).max() < 1e-14
    assert np.abs(W.sum(axis=1) - 1).max() <= 1.01e-10
    assert np.abs(W.sum(axis=0) - 1).max() <= 1.01e-10
    assert W.min() >= 0
    L = np.eye(len(W)) - W
    assert np.abs(L @ np.ones(len(W))).max() <= 1.01e-10
    assert np.linalg.eigvalsh(L).min() > -1e-9
    # the kernel really depends on the geometry in these settings (the test can fail)
    if params.get("bandwidth_rule") == "mean-edge":
        assert np.ptp(ops.s) > 0.05


def test_paper_kernel_values():
    _, N, F = noisy_sphere()
    solver, ops = operators(N, F, **PAPER)
    g = solver.graph
    lengths = np.linalg.norm(N[g.edges[:, 0]] - N[g.edges[:, 1]], axis=1)
    # Eq. 17 by a loop over vertices (the reference), METHOD.md's reading
    mads = []
    for i in range(len(N)):
        nb = np.flatnonzero((g.edges == i).any(axis=1))
        x = lengths[nb]
        mads.append(np.median(np.abs(x - np.median(x))))
    h = 1.4826 * np.sum(mads)
    assert ops.h == pytest.approx(h, rel=1e-12)
    assert bandwidth(g, lengths, "mean") == pytest.approx(1.4826 * np.mean(mads), rel=1e-12)
    assert bandwidth(g, lengths, "median") == pytest.approx(1.4826 * np.median(mads), rel=1e-12)
    assert bandwidth(g, lengths, "mean-edge") == pytest.approx(lengths.mean(), rel=1e-12)
    np.testing.assert_allclose(ops.s, np.exp(-(lengths**2) / (2 * h * h)), rtol=1e-14)
    K = ops.K.toarray()
    np.testing.assert_array_equal(np.diag(K), 1.0)
    d = K.sum(axis=1) - 1.0
    assert ops.alpha == pytest.approx(1 / d.min(), rel=1e-12)
    assert ops.beta == pytest.approx(1 / d.max(), rel=1e-12)


# ------------------------------------------------------------------- balancing
def random_symmetric(n, density, seed, diag=True):
    rng = np.random.default_rng(seed)
    A = sp.random(n, n, density=density, random_state=rng, format="csr")
    A = A + A.T
    if diag:
        A = A + sp.eye(n)
    return A.tocsr()


@pytest.mark.parametrize("solver", [knight_ruiz, sinkhorn_knopp])
@pytest.mark.parametrize("tol", [1e-6, 1e-10])
def test_balancing_stopping_rule(solver, tol):
    K = random_symmetric(300, 0.02, RNG_SEED)
    history = []
    x, info = solver(K, tol=tol, callback=lambda x, r: history.append(r))
    res = np.abs(x * (K @ x) - 1).max()
    assert info.converged and res <= tol and info.residual == pytest.approx(res)
    assert len(history) == info.iterations
    assert all(r > tol for r in history[:-1])  # stopped at the first iterate that meets it
    assert np.all(x > 0)


def test_balancers_agree_and_warm_start():
    K = random_symmetric(200, 0.03, RNG_SEED + 1)
    x1, i1 = knight_ruiz(K, tol=1e-12)
    x2, i2 = sinkhorn_knopp(K, tol=1e-12)
    np.testing.assert_allclose(x1, x2, rtol=1e-9)
    x3, i3 = knight_ruiz(K, x0=x1, tol=1e-10)
    assert i3.iterations == 0 and i3.matvecs < i1.matvecs


def test_balancing_zero_rows():
    K = sp.csr_matrix(np.array([[1.0, 0.5, 0], [0.5, 1.0, 0], [0, 0, 0]]))
    x, info = knight_ruiz(K)
    assert info.zero_rows == 1 and x[2] == 0 and info.converged


def test_balancing_maxiter_reports_not_converged():
    K = random_symmetric(200, 0.03, RNG_SEED + 2)
    x, info = sinkhorn_knopp(K, tol=1e-14, maxiter=3)
    assert info.iterations == 3 and not info.converged and np.isfinite(x).all()


# ------------------------------------------------------------------------- CG
def test_cg_matches_direct_solve_and_meets_bound():
    rng = np.random.default_rng(RNG_SEED)
    n = 120
    M = rng.standard_normal((n, n))
    A = M @ M.T / n + np.eye(n)
    B = rng.standard_normal((n, 3)) * [1.0, 1e3, 1e-3]
    for rtol in (1e-4, 1e-10):
        steps: list[np.ndarray] = []
        X, info = cg(A, B, rtol=rtol, callback=lambda X, out=steps: out.append(X.copy()))
        assert info.converged
        rel = np.linalg.norm(B - A @ X, axis=0) / np.linalg.norm(B, axis=0)
        assert np.all(rel <= rtol * 1.0001)
        np.testing.assert_allclose(info.residual, rel, rtol=1e-6)
        # not a single iteration more than the rule needs
        prev = steps[-2]
        rel_prev = np.linalg.norm(B - A @ prev, axis=0) / np.linalg.norm(B, axis=0)
        assert rel_prev.max() > rtol
    np.testing.assert_allclose(X, np.linalg.solve(A, B), rtol=1e-7, atol=1e-12)
    x1, _ = cg(A, B[:, 1], rtol=1e-10)
    assert x1.shape == (n,)
    np.testing.assert_allclose(x1, X[:, 1], rtol=1e-6)


def test_cg_initial_guess_and_maxiter():
    rng = np.random.default_rng(RNG_SEED + 3)
    A = sp.diags(rng.uniform(1, 5, 50)).tocsr()
    B = rng.standard_normal((50, 3))
    X = np.linalg.solve(A.toarray(), B)
    x0 = X.copy()
    Y, info = cg(A, B, x0, rtol=1e-10)
    assert info.iterations == 0 and np.array_equal(Y, X) and Y is not x0
    _, info = cg(A, B, rtol=1e-14, maxiter=2)
    assert info.iterations == 2 and not info.converged


def test_cg_residual_bound_in_the_method():
    _, N, F = noisy_sphere()
    for tol in (1e-6, 1e-10):
        _, info = denoise(N, F, cg_tol=tol, rhs="previous", beta=2.0)
        for rec in info["records"]:
            assert rec["cg_converged"] and rec["cg_residual"] <= tol * 1.0001
            assert rec["sinkhorn_converged"] and rec["sinkhorn_residual"] <= 1e-10


# --------------------------------------------------------- dense reference
def dense_reference(V, F, *, iters, rule="paper-sum", rhs="input", self_loops=True,
                    alpha=None, beta=None, rounds=0, kernel="position", sigma=0.35,
                    kernel_rounds=None):
    """Algorithm 1 with dense numpy arrays, a loop per vertex and a direct solve."""
    n = len(V)
    Adj = np.zeros((n, n), bool)
    for a, b in ((0, 1), (1, 2), (2, 0)):
        Adj[F[:, a], F[:, b]] = Adj[F[:, b], F[:, a]] = True
    np.fill_diagonal(Adj, False)
    v = V.copy()
    u = V.copy()
    data = V.copy()
    for k in range(iters * (1 + rounds)):
        if k and k % iters == 0:
            data = data + (v - u)
        if kernel_rounds is None or k < iters * kernel_rounds:  # else: the last operators
            L, a, b = _dense_operators(u, F, Adj, rule, self_loops, alpha, beta, kernel, sigma)
        base = data if (rhs == "input" or k % iters == 0) else u
        u = np.linalg.solve(np.eye(n) + (a + b) * L, (np.eye(n) + a * L) @ base)
    return u


def _dense_operators(u, F, Adj, rule, self_loops, alpha, beta, kernel, sigma):
    """``(L, alpha, beta)`` of one outer iteration at ``u``, dense."""
    n = len(u)
    D = np.linalg.norm(u[:, None] - u[None], axis=2)
    mads = np.array([np.median(np.abs(D[i, Adj[i]] - np.median(D[i, Adj[i]])))
                     for i in range(n)])
    h = {"paper-sum": 1.4826 * mads.sum(), "mean": 1.4826 * mads.mean(),
         "mean-edge": D[np.triu(Adj)].mean()}[rule]
    S = np.where(Adj, np.exp(-(D**2) / (2 * h * h)), 0.0)
    if kernel == "normal":  # area-weighted unit vertex normals, their differences
        cross = np.cross(u[F[:, 1]] - u[F[:, 0]], u[F[:, 2]] - u[F[:, 0]])
        nv = np.zeros((n, 3))
        for c in range(3):
            np.add.at(nv, F[:, c], cross)
        nv /= np.linalg.norm(nv, axis=1, keepdims=True)
        Dn = np.linalg.norm(nv[:, None] - nv[None], axis=2)
        S = np.where(Adj, np.exp(-(Dn**2) / (2 * sigma * sigma)), 0.0)
    K = (S + S.T) / 2 + (np.eye(n) if self_loops else 0)
    x = np.ones(n)
    for _ in range(100000):  # plain symmetric Sinkhorn to machine precision
        x = np.sqrt(x / (K @ x))
        if np.abs(x * (K @ x) - 1).max() < 1e-14:
            break
    W = x[:, None] * K * x[None]
    d = S.sum(axis=1)
    a = 1 / d.min() if alpha is None else alpha
    b = 1 / d.max() if beta is None else beta
    return np.eye(n) - W, a, b


@pytest.mark.parametrize("params", [
    dict(iters=5),
    dict(iters=3, rule="mean-edge", rhs="previous"),
    dict(iters=2, rule="mean", self_loops=False, alpha=0.5, beta=3.0),
    dict(iters=2, rule="mean-edge", rhs="previous", alpha=0.0, beta=2.0, rounds=2),
    dict(iters=2, rule="paper-sum", rhs="input", beta=4.0, rounds=1),
    dict(iters=2, rhs="previous", alpha=0.0, beta=3.0, rounds=2, kernel="normal", sigma=0.5,
         kernel_rounds=2),
])
def test_sparse_equals_dense_reference(params):
    V, N, F = noisy_sphere(sub=1, level=0.5, seed=7)
    ref = dense_reference(N, F, **params)
    U, info = denoise(
        N, F, outer_iterations=params["iters"], bandwidth_rule=params.get("rule", "paper-sum"),
        rhs=params.get("rhs", "input"), self_loops=params.get("self_loops", True),
        alpha=params.get("alpha"), beta=params.get("beta"), cg_tol=1e-13, sinkhorn_tol=1e-13,
        feedback_rounds=params.get("rounds", 0), kernel=params.get("kernel", "position"),
        normal_sigma=params.get("sigma", 0.5), kernel_rounds=params.get("kernel_rounds"))
    assert np.abs(U - N).max() > 1e-3  # it moved (the comparison means something)
    np.testing.assert_allclose(U, ref, atol=1e-9 * np.abs(N).max())


# -------------------------------------------------------------- invariances
PRESET_CASES = [
    "paper",
    "default",
    {"rhs": "previous", "bandwidth_rule": "mean-edge", "beta": 3.0},
    {"rhs": "previous", "alpha": 0.0, "beta": 3.0, "outer_iterations": 2, "feedback_rounds": 1,
     "kernel": "position-normal", "bandwidth_rule": "mean"},
]


def run_case(V, F, case):
    if isinstance(case, str):
        # Algorithm 1 itself: the face-normal scheme that `default` picks on creased
        # meshes (a coarse noisy sphere is one) is tested in test_ours_feature.py
        return denoise(V, F, preset=case, scheme="vertices")[0]
    return denoise(V, F, preset="paper", **case)[0]


@pytest.mark.parametrize("case", PRESET_CASES, ids=str)
def test_vertex_permutation_invariance(case):
    _, N, F = noisy_sphere()
    rng = np.random.default_rng(RNG_SEED)
    perm = rng.permutation(len(N))
    inv = np.argsort(perm)
    U = run_case(N, F, case)
    Up = run_case(N[perm], inv[F], case)
    np.testing.assert_allclose(Up, U[perm], atol=1e-9)


@pytest.mark.parametrize("case", PRESET_CASES, ids=str)
def test_rigid_invariance_and_scale_equivariance(case):
    _, N, F = noisy_sphere()
    rng = np.random.default_rng(RNG_SEED + 5)
    Q, _ = np.linalg.qr(rng.standard_normal((3, 3)))
    t = np.array([3.0, -2.0, 5.0])
    U = run_case(N, F, case)
    Ur = run_case(N @ Q.T + t, F, case)
    np.testing.assert_allclose(Ur, U @ Q.T + t, atol=1e-8)
    scale = 37.5
    Us = run_case(N * scale, F, case)
    np.testing.assert_allclose(Us, U * scale, atol=1e-8 * scale)


def test_paper_fixed_point_ten_equals_five():
    _, N, F = noisy_sphere(sub=3)
    U5, i5 = denoise(N, F, preset="paper")
    U10, i10 = denoise(N, F, preset="paper", outer_iterations=10)
    assert i5["iterations"] == 5 and i10["iterations"] == 10
    assert np.abs(U5 - N).max() > 1e-3
    np.testing.assert_allclose(U10, U5, atol=1e-9)
    # rhs='previous' has no such fixed point: it keeps smoothing
    P5, _ = denoise(N, F, preset="paper", rhs="previous")
    P10, _ = denoise(N, F, preset="paper", rhs="previous", outer_iterations=10)
    assert np.abs(P10 - P5).max() > 1e-3


# ----------------------------------------------------------------- robustness
def awkward_mesh():
    """Two components (closed sphere + open plane), isolated vertices, a valence-2
    vertex, duplicate and degenerate faces."""
    Vs, Fs = icosphere(1)
    Vp, Fp = grid_plane(5)
    Vp = Vp + [3.0, 0, 0]
    V = np.concatenate([Vs, Vp, [[9.0, 9, 9], [8.0, 8, 8]]])
    iso = [len(Vs) + len(Vp), len(Vs) + len(Vp) + 1]
    F = np.concatenate([Fs, Fp + len(Vs)])
    # a valence-2 vertex: one triangle hanging off a plane boundary edge
    c0, c1 = len(Vs), len(Vs) + 1
    tip = len(V)
    V = np.concatenate([V, [[3.1, -0.3, 0.0]]])
    F = np.concatenate([F, [[c1, c0, tip]], Fs[:3], [[0, 0, 1]]])  # duplicates, degenerate
    return V, F.astype(np.int64), iso, tip


@pytest.mark.parametrize("params", [
    {"preset": "paper"},
    {"preset": "default", "scheme": "vertices"},
    {"preset": "paper", "self_loops": False},
    {"preset": "paper", "rhs": "previous", "bandwidth_rule": "mean-edge", "beta": 5.0},
    {"preset": "paper", "kernel": "position-normal", "bandwidth_rule": "median"},
    {"preset": "paper", "balancing": "sinkhorn"},
])
def test_awkward_mesh_is_handled(params):
    V, F, iso, tip = awkward_mesh()
    topo = Topology(F, len(V))
    assert topo.valence[tip] == 2 and topo.n_components == 4
    N = add_noise(V, F, 0.3, model="gaussian", seed=11)
    N[iso] = V[iso]
    before = N.copy()
    U, info = denoise(N, F, **params)
    assert np.array_equal(N, before)  # input untouched
    assert np.isfinite(U).all()
    np.testing.assert_array_equal(U[iso], N[iso])  # isolated vertices stay
    assert np.abs(U - N).max() > 0
    assert all(r["sinkhorn_converged"] for r in info["records"])


def test_flat_grid_zero_mad_bandwidth():
    # interior vertices of a regular grid have MAD 0; boundary ones do not
    V, F = grid_plane(12)
    U, info = denoise(V, F, preset="paper", bandwidth_rule="median")
    assert info["records"][0]["h"] < 1e-12  # 0 up to rounding of linspace
    assert np.isfinite(U).all()
    np.testing.assert_allclose(U, V, atol=1e-12)  # h~0: all weights 0, W = I, no motion


def test_all_zero_weights_without_self_loops():
    V, F = grid_plane(6)
    U, info = denoise(V, F, preset="paper", bandwidth=1e-6, self_loops=False)
    assert np.isfinite(U).all() and info["records"][0]["zero_rows"] == len(V)
    np.testing.assert_allclose(U, V)


def test_cube_is_denoised_by_default():
    """The default preset brings the noisy cube's normals closer to the clean ones."""
    from carpal_denoise.evaluation.metrics import compute_metrics

    V, F = cube(8)
    N = add_noise(V, F, 0.3, seed=2)
    U, _ = denoise(N, F, preset="default")
    assert np.isfinite(U).all()
    before, after = compute_metrics(V, N, F), compute_metrics(V, U, F)
    assert after.Eo_deg < 0.8 * before.Eo_deg  # measured 29.1 -> 20.2 degrees
    assert after.Ef < before.Ef


# --------------------------------------------------------------- registry, API
def test_registry_presets_and_options():
    m = get_method("ours")
    assert {"paper", "default"} <= set(m.presets)
    names = {p.name for p in m.params}
    assert {"self_loops", "bandwidth_rule", "bandwidth", "bandwidth_scale", "rhs", "alpha",
            "beta", "outer_iterations", "sinkhorn_tol", "sinkhorn_maxiter", "cg_tol",
            "cg_maxiter"} <= names
    assert set(m.param("bandwidth_rule").choices) == {"paper-sum", "mean", "median", "mean-edge"}
    assert set(m.param("rhs").choices) == {"input", "previous"}
    paper = m.resolve("paper")
    assert paper == {**paper, **PAPER}
    assert PRESETS["paper"]["alpha"] is None and PRESETS["paper"]["beta"] is None


def test_registry_run_generator_and_shared_precompute():
    V, N, F = noisy_sphere()
    m = get_method("ours")
    topo = Topology(F, len(N))
    res = m.run(N, F, preset="paper", topology=topo)
    U, _ = denoise(N, F, preset="paper")
    np.testing.assert_allclose(res.U, U, atol=1e-12)
    assert len(res.info["records"]) == 5
    assert KernelGraph.for_topology(topo) is KernelGraph.for_topology(topo)
    gen = m.steps(N, F, preset="paper", topology=topo, outer_iterations=50)
    first = next(gen)
    while first.iteration is None:  # a yield inside the first outer iteration (slow machine)
        first = next(gen)
    assert first.iteration == 1
    gen.close()  # stopping between steps works
    rec = res.info["records"][0]
    for key in ("h", "alpha", "beta", "sinkhorn_iterations", "sinkhorn_residual",
                "cg_iterations", "cg_residual", "seconds"):
        assert key in rec


# ------------------------------------------------------------- quality checks
def test_default_denoises_and_feedback_limits_shrinkage():
    V, F = icosphere(3)
    N = add_noise(V, F, 0.5, seed=4)
    from carpal_denoise import compute_metrics

    e_noisy = compute_metrics(V, N, F).Eo_deg
    U, _ = denoise(N, F, preset="default", scheme="vertices")
    U0, _ = denoise(N, F, preset="default", scheme="vertices", feedback_rounds=0)
    assert compute_metrics(V, U, F).Eo_deg < 0.3 * e_noisy
    radius = lambda X: np.linalg.norm(X, axis=1).mean()  # noqa: E731
    assert abs(radius(U) - 1) < abs(radius(U0) - 1)  # the residual feedback undoes shrinkage


@pytest.mark.data
def test_real_bone_paper_barely_denoises_default_does():
    from conftest import shared_mesh

    from carpal_denoise import compute_metrics
    from carpal_denoise.mesh.io import read_mesh

    V, F = read_mesh(shared_mesh("bones/ControlSample1_R_Scaphoid.ply"))
    N = add_noise(V, F, 0.5, model="normal", seed=0)
    topo = Topology(F, len(V))
    e = {name: compute_metrics(V, denoise(N, F, preset=name, topology=topo)[0], F,
                               topology=topo).Eo_deg for name in ("paper", "default")}
    assert 36.0 < e["paper"] < 39.0  # METHOD.md: about 40 -> 37.5 degrees
    assert e["default"] < 4.2  # docs/ours-default.md: 3.87 over seeds 0-2


# ------------------------------------------------- reordering, cancellation points
def test_reordered_graph_is_a_renumbering():
    _, N, F = noisy_sphere()
    topo = Topology(F, len(N))
    g0 = KernelGraph.for_topology(topo)
    g1 = KernelGraph.for_topology(topo, reorder=True)
    assert g1 is KernelGraph.for_topology(topo, reorder=True) and g1 is not g0
    assert sorted(g1.active) == list(range(len(N))) and not g1.identity
    assert not np.array_equal(g1.active, np.arange(len(N)))  # it did renumber
    back = np.sort(g1.active[g1.edges], axis=1)
    assert {tuple(e) for e in back} == {tuple(e) for e in topo.edges}
    # same K up to the renumbering
    ops0 = OursSolver(topology=topo).operators(N, **PAPER)
    P = sp.csr_matrix((np.ones(len(N)), (np.arange(len(N)), g1.active)), shape=(len(N),) * 2)
    s1 = np.exp(-g1.edge_lengths(N[g1.active]) ** 2 / (2 * ops0.h**2))
    K1 = g1.matrix(g1.fill(s1, 1.0))
    assert abs(P.T @ K1 @ P - ops0.K).max() < 1e-14


def test_steps_yield_inside_iterations_without_changing_the_result():
    _, N, F = noisy_sphere()
    topo = Topology(F, len(N))
    params = {**PRESETS["default"], "scheme": "vertices"}
    U_ref, _ = OursSolver(topology=topo).run(N, **params)
    solver = OursSolver(topology=topo)
    solver.yield_seconds = 0.0  # yield at every opportunity
    gen = solver.steps(N, **params)
    progress = []
    while True:
        try:
            progress.append(next(gen))
        except StopIteration as stop:
            U, info = stop.value
            break
    n_outer = len(info["records"])
    inner = [p for p in progress if p.iteration is None]
    assert [p.iteration for p in progress if p.iteration is not None] == list(range(1, n_outer + 1))
    # at least: kernel phases, balancing products and CG iterations of every outer iteration
    assert len(inner) > n_outer * 4
    assert any("CG it" in p.message for p in inner) and any("balanced" in p.message for p in inner)
    fractions = [p.fraction for p in progress]
    assert fractions == sorted(fractions) and fractions[-1] == 1.0
    np.testing.assert_array_equal(U, U_ref)


def test_cg_block_steps_known_residual_and_yields():
    from carpal_denoise.method.solve import cg_block_steps

    rng = np.random.default_rng(RNG_SEED + 9)
    n = 80
    M = rng.standard_normal((n, n))
    A = sp.csr_matrix(M @ M.T / n + np.eye(n))
    Bt = rng.standard_normal((3, n))
    X0 = rng.standard_normal((3, n))
    R0 = Bt - np.stack([A @ x for x in X0])
    out = {}
    for key, r0 in (("computed", None), ("given", R0)):
        gen = cg_block_steps(A, Bt.T, X0.T, R0=None if r0 is None else r0.T, rtol=1e-10,
                             yield_every=2)
        ticks = []
        while True:
            try:
                ticks.append(next(gen))
            except StopIteration as stop:
                out[key] = stop.value
                break
        # 0 after the set-up, then every second iteration
        assert ticks == [0, *range(2, out[key][1].iterations, 2)][: len(ticks)] and len(ticks) > 1
    np.testing.assert_array_equal(out["computed"][0], out["given"][0])
    np.testing.assert_allclose(out["given"][0], np.linalg.solve(A.toarray(), Bt.T), rtol=1e-7)
    assert np.array_equal(R0, Bt - np.stack([A @ x for x in X0]))  # R0 not modified


@pytest.mark.parametrize("reorder", [False, True])
def test_vertex_normals_and_normal_kernel_against_a_direct_formula(reorder):
    from carpal_denoise.method.kernel import edge_similarity

    V, F, iso, _ = awkward_mesh()  # degenerate and duplicate faces, isolated vertices
    N = add_noise(V, F, 0.3, model="gaussian", seed=5)
    topo = Topology(F, len(N))
    g = KernelGraph.for_topology(topo, reorder=reorder)
    # reference: per-face cross products summed at the corners (a repeated corner once)
    C = np.cross(N[F[:, 1]] - N[F[:, 0]], N[F[:, 2]] - N[F[:, 0]])
    S = np.zeros_like(N)
    for f, c in zip(F, C, strict=True):
        for i in set(f.tolist()):
            S[i] += c
    norm = np.linalg.norm(S, axis=1, keepdims=True)
    ref = np.divide(S, norm, out=np.zeros_like(S), where=norm > 0)[g.active]
    U = N[g.active]
    got = g.vertex_normals(U)
    np.testing.assert_allclose(got, ref, atol=1e-12)
    assert np.abs(np.linalg.norm(got, axis=1) - 1).max() < 1e-12
    h, sigma = 0.7, 0.35
    s = edge_similarity(g, U, h, kernel="position-normal", normal_sigma=sigma)
    e = g.edges
    want = (np.exp(-np.sum((U[e[:, 0]] - U[e[:, 1]]) ** 2, axis=1) / (2 * h * h))
            * np.exp(-np.sum((ref[e[:, 0]] - ref[e[:, 1]]) ** 2, axis=1) / (2 * sigma**2)))
    np.testing.assert_allclose(s, want, rtol=1e-12)
    assert np.ptp(s) > 0.1  # the normal term really varies here


# ------------------------------------------------------------ per-vertex MAD
def test_sorting_networks_sort_every_zero_one_input():
    import itertools

    from carpal_denoise.method.kernel import NETWORK_MAX, sorting_network

    assert len(sorting_network(6)) == 12  # the optimum for the common valence
    for k in range(1, NETWORK_MAX + 1):
        net = sorting_network(k)
        assert all(0 <= i < j < k for i, j in net)
        if k > 12:
            continue  # 2^k inputs: the smaller sizes cover the construction
        for bits in itertools.product((0, 1), repeat=k):  # 0-1 principle
            v = list(bits)
            for i, j in net:
                if v[i] > v[j]:
                    v[i], v[j] = v[j], v[i]
            assert v == sorted(v)


@pytest.mark.parametrize("k", [1, 2, 3, 4, 5, 6, 7, 8, 9, 12, 16, 17, 23])
def test_block_mad_equals_numpy_median(k):
    from carpal_denoise.method.kernel import _mad_in_place

    rng = np.random.default_rng(RNG_SEED + k)
    X = rng.random((k, 500))
    X[:, :100] = np.round(X[:, :100], 1)  # ties
    med = np.median(X, axis=0)
    want = np.median(np.abs(X - med), axis=0)

    block = np.full((k + 4, 500), np.nan)
    block[:k] = X
    np.testing.assert_array_equal(_mad_in_place(block, k), want)


# ------------------------------------------------- products into buffers, KR box
def test_add_product_equals_matmul():
    from carpal_denoise.method.solve import add_product

    A = random_symmetric(300, 0.02, RNG_SEED + 11)
    rng = np.random.default_rng(RNG_SEED + 11)
    x, X = rng.standard_normal(300), rng.standard_normal((300, 3))
    np.testing.assert_array_equal(add_product(A, x, np.zeros(300)), A @ x)
    np.testing.assert_array_equal(add_product(A, X, np.zeros((300, 3))), A @ X)
    Y = rng.standard_normal((300, 3))
    np.testing.assert_allclose(add_product(A, X, Y.copy()), Y + A @ X, rtol=1e-14, atol=1e-14)
    D = A.toarray()  # not CSR: through A @ X
    np.testing.assert_allclose(add_product(D, X, Y.copy()), Y + D @ X, rtol=1e-14, atol=1e-14)


@pytest.mark.parametrize("threads", [2, 3])
def test_split_product_is_bit_identical(monkeypatch, threads):
    import carpal_denoise.method.solve as solve

    A = random_symmetric(300, 0.02, RNG_SEED + 13)
    rng = np.random.default_rng(RNG_SEED + 13)
    x, X, Y = rng.standard_normal(300), rng.standard_normal((300, 3)), rng.standard_normal((300, 3))
    whole = solve.add_product(A, X, Y.copy()), solve.add_product(A, x, np.zeros(300))
    monkeypatch.setattr(solve, "SPLIT_MIN_NNZ", 1)
    monkeypatch.setenv("CARPAL_DENOISE_THREADS", str(threads))
    assert len(solve._row_split(A.indptr, threads)) == threads
    np.testing.assert_array_equal(solve.add_product(A, X, Y.copy()), whole[0])
    np.testing.assert_array_equal(solve.add_product(A, x, np.zeros(300)), whole[1])


def test_split_products_leave_ours_bit_identical(monkeypatch):
    import carpal_denoise.method.solve as solve

    _, N, F = noisy_sphere(sub=3)
    one, _ = denoise(N, F, preset="paper")
    monkeypatch.setattr(solve, "SPLIT_MIN_NNZ", 1)
    monkeypatch.setenv("CARPAL_DENOISE_THREADS", "2")
    two, _ = denoise(N, F, preset="paper")
    np.testing.assert_array_equal(one, two)


def test_knight_ruiz_narrow_box_uses_the_exact_bound_check():
    K = random_symmetric(300, 0.02, RNG_SEED + 12)
    x, info = knight_ruiz(K, tol=1e-10, delta=0.95, Delta=1.05, maxiter=500)
    assert info.converged and np.abs(x * (K @ x) - 1).max() <= 1e-10
    x0, _ = knight_ruiz(K, tol=1e-12)
    np.testing.assert_allclose(x, x0, rtol=1e-8)


def test_cg_columns_of_very_different_size_each_meet_their_bound():
    _, N, F = noisy_sphere(sub=3)
    solver = OursSolver(F, len(N))
    ops = solver.operators(N, **PAPER)
    scale, shift = np.array([1e6, 1.0, 1e-6]), np.array([1e8, 0.0, 0.0])
    B = ops.b * scale + shift  # A 1 = 1: the shifted scaled start has the same relative residual
    X, info = cg(ops.A, B, N * scale + shift, rtol=1e-10)
    rel = np.linalg.norm(B - ops.A @ X, axis=0) / np.linalg.norm(B, axis=0)
    assert info.converged and np.all(rel <= 1.0001e-10)


# ------------------------------------------------------------ work buffers of a solver
def _mesh_with_isolated_vertex():
    _, N, F = noisy_sphere()
    # one vertex outside every face: the system graph is not the identity
    return np.vstack([N, [[5.0, 5.0, 5.0]]]), F


@pytest.mark.parametrize("preset", ["paper", "default"])
def test_solver_runs_repeat_bit_identically_and_return_new_arrays(preset):
    N, F = _mesh_with_isolated_vertex()
    topo = Topology(F, len(N))
    # warm_start deliberately starts from the last run (test_ours_speed.py); off here
    PRESETS = {name: {**values, "warm_start": False} for name, values in PRESETS_.items()}
    U_fresh, _ = OursSolver(topology=topo).run(N, **PRESETS[preset])
    solver = OursSolver(topology=topo).prepare()
    U1, info1 = solver.run(N, **PRESETS[preset])
    keep = U1.copy()
    U2, info2 = solver.run(N, **PRESETS[preset])
    np.testing.assert_array_equal(U1, U_fresh)
    np.testing.assert_array_equal(U2, U_fresh)
    np.testing.assert_array_equal(U1, keep)  # the second run did not write into U1
    assert [r["cg_iterations"] for r in info1["records"]] == [r["cg_iterations"] for r in info2["records"]]
    for buf in solver._work._buffers.values():
        assert not np.shares_memory(U1, buf) and not np.shares_memory(U2, buf)
    # another coordinate array in between, then the first again
    solver.run(N * 1.5, **PRESETS[preset])
    np.testing.assert_array_equal(solver.run(N, **PRESETS[preset])[0], U_fresh)


def test_abandoned_run_does_not_change_the_next_one():
    N, F = _mesh_with_isolated_vertex()
    topo = Topology(F, len(N))
    U_fresh, _ = OursSolver(topology=topo).run(N, **PAPER)
    solver = OursSolver(topology=topo)
    solver.yield_seconds = 0.0
    old = solver.steps(N * 0.9 + 0.1, **PAPER)
    for _ in range(7):  # stop inside the first outer iteration (balancing)
        next(old)
    U, _ = solver.run(N, **PAPER)
    np.testing.assert_array_equal(U, U_fresh)
    with pytest.raises(RuntimeError, match="newer run"):
        next(old)  # the abandoned generator may not use the buffers again


def test_knight_ruiz_work_buffers_and_true_final_residual():
    from carpal_denoise.method.balancing import balance_steps
    from carpal_denoise.method.solve import Workspace

    K = random_symmetric(300, 0.02, RNG_SEED)
    x_ref, info_ref = knight_ruiz(K, tol=1e-10)
    work = Workspace()
    for _ in range(2):
        gen = balance_steps(K, tol=1e-10, work=work)
        while True:
            try:
                next(gen)
            except StopIteration as stop:
                x, info = stop.value
                break
        np.testing.assert_array_equal(x, x_ref)
        assert info == info_ref
    # the reported residual is that of a true product, and it meets the tolerance
    assert info.residual == pytest.approx(np.abs(x * (K @ x) - 1).max(), abs=1e-15)
    assert info.residual <= 1e-10 and info.converged
