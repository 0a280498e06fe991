"""Method ``ours``: the stopping rules of ``default``, solver reuse, intermediate estimates.

No timing here: the speed is measured by ``benchmarks/bench_default.py`` (docs/ours-speed.md).
"""

from __future__ import annotations

import numpy as np
import pytest
from conftest import icosphere

from carpal_denoise import Progress, Topology, add_noise, get_method
from carpal_denoise.method import algorithm
from carpal_denoise.method.algorithm import PAPER, PRESETS, OursSolver

# these tests are about the vertex scheme (Algorithm 1); the coarse test spheres read as
# creased to scheme="auto", which would take the face-normal path (test_ours_feature.py)
DEFAULT = {**PRESETS["default"], "scheme": "vertices"}


def noisy_sphere(sub=3, level=0.5, seed=4):
    V, F = icosphere(sub)
    return V, add_noise(V, F, level, model="normal", seed=seed), F


def mean_edge(V, F):
    e = Topology(F, len(V)).edges
    return float(np.linalg.norm(V[e[:, 0]] - V[e[:, 1]], axis=1).mean())


ONE_STEP = {**PAPER, "rhs": "previous", "alpha": 0.0, "beta": 4.0, "outer_iterations": 1,
            "kernel": "position-normal", "normal_sigma": 0.35}


@pytest.mark.parametrize("tol", [0.05, 0.01, 0.002])
def test_motion_tol_bounds_the_rms_vertex_error_of_a_solve(tol):
    _, N, F = noisy_sphere()
    solver = OursSolver(F, len(N))
    exact, info_exact = solver.run(N, **{**ONE_STEP, "cg_tol": 1e-13})
    U, info = solver.run(N, **{**ONE_STEP, "motion_tol": tol})
    rms = np.sqrt(((U - exact) ** 2).sum(axis=1).mean())
    assert rms <= tol * mean_edge(N, F)
    # the rule did stop early (the test can fail): fewer iterations, a different answer
    assert info["records"][0]["cg_iterations"] < info_exact["records"][0]["cg_iterations"]
    assert rms > 0


def test_motion_tol_does_not_stall_many_small_steps():
    _, N, F = noisy_sphere()
    small = {**ONE_STEP, "beta": 0.01, "outer_iterations": 40}
    solver = OursSolver(F, len(N))
    exact, _ = solver.run(N, **small)
    U, info = solver.run(N, **{**small, "motion_tol": 0.05})
    # each step moves far less than 5 % of an edge, yet every step is taken
    assert all(r["cg_iterations"] >= 1 for r in info["records"])
    moved, err = np.linalg.norm(exact - N, axis=1).mean(), np.linalg.norm(U - exact, axis=1).mean()
    assert err < 0.1 * moved


def test_kernel_tol_reuses_the_operators_until_the_mesh_moved():
    _, N, F = noisy_sphere()
    params = {**DEFAULT, "warm_start": False, "kernel_rounds": None}
    solver = OursSolver(F, len(N))
    U_every, info_every = solver.run(N, **{**params, "kernel_tol": None})
    U_never, info_never = solver.run(N, **{**params, "kernel_tol": 10.0})
    U, info = solver.run(N, **params)
    built = [r["kernel_built"] for r in info["records"]]
    assert all(r["kernel_built"] for r in info_every["records"])
    assert [r["kernel_built"] for r in info_never["records"]] == [True] + [False] * 23
    assert built[0] and 1 < sum(built) < len(built)
    # reused steps did no balancing
    assert all(r["sinkhorn_matvecs"] == 0 for r, b in zip(info["records"], built, strict=True) if not b)
    # the reuse changes the answer a little, a kernel never rebuilt changes it more
    e = mean_edge(N, F)
    d = np.sqrt(((U - U_every) ** 2).sum(axis=1).mean())
    d_never = np.sqrt(((U_never - U_every) ** 2).sum(axis=1).mean())
    assert 0 < d < 0.1 * e and d < d_never


def test_warm_start_only_for_the_same_input_and_kernel():
    _, N, F = noisy_sphere()
    solver = OursSolver(F, len(N))
    params = DEFAULT
    U1, info1 = solver.run(N, **params)
    U2, info2 = solver.run(N, **{**params, "beta": 3.0})  # beta is not in the first kernel
    cold = info1["records"][0]["sinkhorn_matvecs"]
    assert info2["records"][0]["sinkhorn_matvecs"] < cold
    fresh, _ = OursSolver(F, len(N)).run(N, **{**params, "beta": 3.0})
    # the stored scaling already meets the tolerance on the same kernel: it is returned
    # as it is, so the result equals a cold run's bit for bit
    np.testing.assert_array_equal(U2, fresh)
    # another input, or another kernel parameter: a cold start again
    _, info3 = solver.run(N * 1.01, **params)
    assert info3["records"][0]["sinkhorn_matvecs"] == OursSolver(F, len(N)).run(
        N * 1.01, **params)[1]["records"][0]["sinkhorn_matvecs"]
    solver.run(N, **params)
    _, info4 = solver.run(N, **{**params, "normal_sigma": 0.5})
    assert info4["records"][0]["sinkhorn_matvecs"] == OursSolver(F, len(N)).run(
        N, **{**params, "normal_sigma": 0.5})[1]["records"][0]["sinkhorn_matvecs"]


def test_center_makes_loose_balancing_translation_equivariant():
    _, N, F = noisy_sphere()
    t = np.array([300.0, -200.0, 500.0])
    loose = {**DEFAULT, "sinkhorn_tol": 1e-4, "exact_rows": False}
    solver = OursSolver(F, len(N))
    for center, bound in ((True, 1e-9), (False, None)):
        U = solver.run(N, **{**loose, "center": center})[0]
        Ut = solver.run(N + t, **{**loose, "center": center})[0]
        err = np.abs(Ut - t - U).max()
        if bound is not None:
            assert err < bound
        else:  # without centering the position leaks in through L 1 != 0
            assert err > 1e3 * 1e-9


def test_registry_reuses_one_solver_per_topology_and_concurrent_runs_get_their_own():
    _, N, F = noisy_sphere(sub=2)
    topo = Topology(F, len(N))
    m = get_method("ours")
    ref = OursSolver(topology=topo).run(N, **{**DEFAULT, "warm_start": False})[0]
    m.run(N, F, preset="default", topology=topo, scheme="vertices")
    pool = topo.derived[algorithm._POOL_KEY]
    assert len(pool) == 1
    solver = pool[0]
    res = m.run(N, F, preset="default", topology=topo, warm_start=False, scheme="vertices")
    assert topo.derived[algorithm._POOL_KEY] == [solver]  # taken and given back, not rebuilt
    np.testing.assert_array_equal(res.U, ref)
    # two generators at once: the second gets a new solver; both give the right answer
    g1 = m.steps(N, F, preset="default", topology=topo, warm_start=False, scheme="vertices")
    g2 = m.steps(N, F, preset="default", topology=topo, warm_start=False, scheme="vertices")
    next(g1)
    next(g2)
    assert topo.derived[algorithm._POOL_KEY] == []
    out = []
    for g in (g1, g2):
        while True:
            try:
                next(g)
            except StopIteration as stop:
                out.append(stop.value.U)
                break
    for U in out:
        np.testing.assert_array_equal(U, ref)
    assert len(topo.derived[algorithm._POOL_KEY]) == 2
    # a closed (cancelled) run gives its solver back too
    g3 = m.steps(N, F, preset="default", topology=topo, scheme="vertices")
    next(g3)
    assert len(topo.derived[algorithm._POOL_KEY]) == 1
    g3.close()
    assert len(topo.derived[algorithm._POOL_KEY]) == 2


def test_progress_carries_intermediate_estimates(monkeypatch):
    _, N, F = noisy_sphere(sub=2)
    monkeypatch.setattr(OursSolver, "estimate_seconds", 0.0)
    m = get_method("ours")
    shown, res = _collect(m.steps(N, F, preset="paper", outer_iterations=3))
    estimates = {p.iteration: p.estimate for p in shown
                 if p.estimate is not None and p.iteration is not None}
    assert sorted(estimates) == [1, 2]  # not after the last iteration: the result follows
    for k, U in estimates.items():
        np.testing.assert_array_equal(U, m.run(N, F, preset="paper", outer_iterations=k).U)
        assert not np.shares_memory(U, res.U)
    # the default draws every 0.1 s at most: a short run on a tiny mesh gives none
    monkeypatch.setattr(OursSolver, "estimate_seconds", 1e9)
    assert all(p.estimate is None for p in _progress(m, N, F))


def test_estimates_come_from_inside_an_outer_iteration_too(monkeypatch):
    # every yield inside the work (kernel build, balancing, CG iterations) may carry the
    # current iterate: on a large mesh an outer iteration outlasts estimate_seconds
    _, N, F = noisy_sphere(sub=3)
    monkeypatch.setattr(OursSolver, "estimate_seconds", 0.0)
    monkeypatch.setattr(OursSolver, "yield_seconds", 0.0)
    m = get_method("ours")
    inner, ends = [], []
    shown, res = _collect(m.steps(N, F, preset="default", scheme="vertices"),
                          keep=lambda p: p.estimate.copy())
    for p, kept in shown:
        (ends if p.iteration is not None else inner).append((p.message, p.estimate, kept))
    assert any("CG it" in msg for msg, _, _ in inner)
    assert any("CG it" not in msg for msg, _, _ in inner)  # kernel build and balancing
    for _, U, kept in inner + ends:
        assert U.shape == N.shape
        np.testing.assert_array_equal(U, kept)  # a new array: later work left it alone
        assert not np.shares_memory(U, res.U)
    # the CG iterates lie between the ends of the outer iterations: new surfaces
    end_surfaces = [U for _, U, _ in ends] + [N, res.U]
    cg = [U for msg, U, _ in inner if "CG it" in msg]
    assert any(min(np.abs(U - E).max() for E in end_surfaces) > 0 for U in cg)
    # the same result as without estimates
    np.testing.assert_array_equal(res.U, m.run(N, F, preset="default", scheme="vertices").U)


def _collect(gen, keep=None):
    """The items a generator yields and its return value; with ``keep``, only the items
    carrying an estimate, each as ``(item, keep(item))``."""
    items = []
    while True:
        try:
            p = next(gen)
        except StopIteration as stop:
            return items, stop.value
        if keep is None:
            items.append(p)
        elif p.estimate is not None:
            items.append((p, keep(p)))


def _progress(m, N, F):
    gen = m.steps(N, F, preset="default", scheme="vertices")
    out = []
    while True:
        try:
            out.append(next(gen))
        except StopIteration:
            return out


def test_exact_rows_make_loose_balancing_translation_equivariant():
    _, N, F = noisy_sphere()
    t = np.array([300.0, -200.0, 500.0])
    solver = OursSolver(F, len(N))
    loose = {**DEFAULT, "sinkhorn_tol": 0.1, "center": False}
    # W 1 = 1 to rounding whatever the balancing's tolerance, and not without the option
    for exact, bound in ((True, 1e-12), (False, None)):
        ops = solver.operators(N, **{**loose, "exact_rows": exact})
        defect = np.abs(ops.W @ np.ones(len(N)) - 1).max()
        assert defect < bound if bound else defect > 1e-6
    U = solver.run(N, **{**loose, "exact_rows": True})[0]
    Ut = solver.run(N + t, **{**loose, "exact_rows": True})[0]
    assert np.abs(Ut - t - U).max() < 1e-9
    # the rule changes the weights by about the tolerance only: the result stays close
    U_tight = solver.run(N, **{**loose, "exact_rows": True, "sinkhorn_tol": 1e-8})[0]
    assert np.sqrt(((U - U_tight) ** 2).sum(axis=1).mean()) < 0.05 * mean_edge(N, F)


def test_kernel_rounds_keep_the_last_operators_in_later_rounds():
    _, N, F = noisy_sphere()
    params = {**DEFAULT, "warm_start": False, "kernel_tol": None, "kernel_rounds": 2}
    info = OursSolver(F, len(N)).run(N, **params)[1]
    per_round = params["outer_iterations"]
    built = [r["kernel_built"] for r in info["records"]]
    assert all(built[:2 * per_round]) and not any(built[2 * per_round:])


def test_estimates_only_where_someone_can_see_them(monkeypatch):
    from carpal_denoise.registry import Method, estimates_wanted, register, unregister

    seen_flags = []

    def iterate(V, F, *, topology):
        seen_flags.append(estimates_wanted())
        yield Progress(0.5, "half")
        return V.copy(), {}

    register(Method(name="probe-estimates", label="probe", summary="", iterate=iterate))
    try:
        _, N, F = noisy_sphere()
        probe = get_method("probe-estimates")
        probe.run(N, F)  # nobody looks
        probe.run(N, F, callback=lambda p: None)
        list(probe.steps(N, F))
        assert seen_flags[-3:] == [False, True, True]  # (a warm-up run may come first)
    finally:
        unregister("probe-estimates")
    assert estimates_wanted()  # reset after the run
    # ours gives estimates to a consumer, none when nobody looks
    monkeypatch.setattr(OursSolver, "estimate_seconds", 0.0)
    ours = get_method("ours")
    shown = []
    ours.run(N, F, preset="default", scheme="vertices", callback=shown.append)
    steps = DEFAULT["outer_iterations"] * (1 + DEFAULT["feedback_rounds"])
    ends = [p for p in shown if p.iteration is not None]  # the ends of outer iterations
    assert sum(p.estimate is not None for p in ends) == steps - 1  # every one but the last
    monkeypatch.setattr(algorithm, "estimates_wanted", lambda: False)
    gen = ours.steps(N, F, preset="default", scheme="vertices")
    assert all(p.estimate is None for p in gen)


def test_a_topology_and_what_the_methods_built_from_it_are_freed_together():
    import gc
    import weakref

    _, N, F = noisy_sphere()
    topo = Topology(F, len(N))
    for name in ("ours", "laplacian", "gnf", "bnf"):
        get_method(name).run(N, F, topology=topo)
    get_method("ours").run(N, F, topology=topo, preset="feature")  # the face graph too
    assert topo.derived  # the graphs, solvers and neighbourhoods live there
    ref = weakref.ref(topo)
    del topo
    gc.collect()
    assert ref() is None


def test_the_crease_detector_yields_and_can_be_stopped(monkeypatch):
    # scheme='auto' reads the noisy input first (the crease detector, about 1.3 s at 618k
    # vertices on a first run): it yields between its phases like the rest of the run
    _, N, F = noisy_sphere()
    monkeypatch.setattr(OursSolver, "yield_seconds", 0.0)
    m = get_method("ours")
    topo = Topology(F, len(N))
    gen = m.steps(N, F, preset="default", topology=topo)
    first = next(gen)
    assert first.message.startswith("crease detector")
    gen.close()  # stopped inside the detector: no decision is remembered
    assert "method.normals.choice" not in topo.derived
    messages = []
    res = m.run(N, F, preset="default", topology=topo, callback=lambda p: messages.append(p.message))
    detector = [msg for msg in messages if msg.startswith("crease detector")]
    assert {"crease detector: face normals", "crease detector: smoothing",
            "crease detector: guidance normals"} <= set(detector)
    assert topo.derived["method.normals.choice"][1] == "vertices"
    np.testing.assert_array_equal(res.U, m.run(N, F, preset="default").U)
    # the remembered decision: a second run does not read the input again
    messages.clear()
    m.run(N, F, preset="default", topology=topo, callback=lambda p: messages.append(p.message))
    assert not any(msg.startswith("crease detector") for msg in messages)
