"""Feature-preserving baselines: ``gnf`` (Zhang et al. 2015), ``rmd`` (Yadav et al.
2018), ``msal`` (Huang & Ascher 2008) and their private helpers.

Small procedural meshes, seeded noise; every check names a behaviour that would break.
"""

from __future__ import annotations

from collections import deque

import numpy as np
import pytest
from conftest import cube, grid_plane, icosphere

from baselines import _guided
from carpal_denoise.baselines._common import NormalMatcher
from carpal_denoise.evaluation.metrics import face_angle_error
from carpal_denoise.evaluation.noise import add_noise
from carpal_denoise.mesh.topology import Topology, face_normals, vertex_normals
from carpal_denoise.registry import get_method

METHODS = ("gnf", "rmd", "msal")


def _eo(V, U, F):
    return float(face_angle_error(V, U, F).mean())


def _run(name, V, F, **kw):
    return get_method(name).run(V, F, **kw)


# ------------------------------------------------------------------ the registry
@pytest.mark.parametrize("name", METHODS)
def test_registered_with_valid_defaults(name):
    m = get_method(name)
    assert m.reference
    for preset in m.presets:
        values = m.resolve(preset)
        for p in m.params:
            assert p.validate(values[p.name]) == values[p.name]


def test_gnf_sharp_preset_beats_default_on_noisy_cube():
    # the CAD preset (more rounds, narrower range kernel) keeps a cube's edges better
    V, F = cube(12)
    Vn = add_noise(V, F, 0.5, seed=2)
    default = _eo(V, _run("gnf", Vn, F).U, F)
    sharp = _eo(V, _run("gnf", Vn, F, preset="sharp").U, F)
    assert sharp < default - 0.5, (default, sharp)


# ------------------------------------------------------------- denoising quality
@pytest.mark.parametrize("name", METHODS)
def test_reduces_error_on_noisy_sphere(name, sphere):
    V, F = sphere
    Vn = add_noise(V, F, 0.5, seed=1)
    before = _eo(V, Vn, F)
    res = _run(name, Vn, F)
    after = _eo(V, res.U, F)
    assert after < before / 3.0, (before, after)


@pytest.mark.parametrize("name", METHODS)
def test_reduces_error_on_noisy_cube(name):
    # 12 x 12 vertices a side: on the 8 x 8 fixture a 0.5-edge-length noise leaves too
    # few faces per side for any of the three to reach a third of the noisy error
    V, F = cube(12)
    Vn = add_noise(V, F, 0.5, seed=2)
    before = _eo(V, Vn, F)
    after = _eo(V, _run(name, Vn, F).U, F)
    assert after < before / 3.0, (before, after)


def _uniform_laplacian(V, F, iterations, lam=0.5):
    topo = Topology(F, len(V))
    A = topo.adjacency.copy()
    A.data[:] = 1.0
    deg = np.asarray(A.sum(axis=1)).ravel()
    U = V.copy()
    for _ in range(iterations):
        avg = (A @ U) / np.maximum(deg, 1)[:, None]
        U = U + lam * (avg - U)
    return U


def _edge_faces_error(V, U, F):
    """Mean normal error of the faces touching a sharp (>= 60 degree) clean edge."""
    topo = Topology(F, len(V))
    p = topo.face_adjacency_edge
    n = face_normals(V, F)
    sharp = np.einsum("ij,ij->i", n[p[:, 0]], n[p[:, 1]]) < 0.5
    faces = np.unique(p[sharp].ravel())
    return float(face_angle_error(V, U, F)[faces].mean())


@pytest.mark.parametrize("name", METHODS)
def test_keeps_cube_edges_better_than_laplacian(name, box):
    V, F = box
    Vn = add_noise(V, F, 0.4, seed=3)
    ours = _edge_faces_error(V, _run(name, Vn, F).U, F)
    best_lap = min(_edge_faces_error(V, _uniform_laplacian(Vn, F, k), F) for k in (2, 5, 10))
    assert ours < best_lap, (ours, best_lap)


# ----------------------------------------------------------------- invariants
@pytest.mark.parametrize("name", METHODS)
def test_clean_plane_stays_put(name, plane):
    V, F = plane
    U = _run(name, V, F).U
    assert np.abs(U[:, 2]).max() < 1e-9
    # interior vertices do not drift either (no tangential smoothing of a regular grid
    # beyond round-off, except what the method documents)
    assert np.abs(U - V).max() < 0.05


@pytest.mark.parametrize("name", METHODS)
def test_shapes_kept_and_inputs_untouched(name, sphere):
    V, F = sphere
    Vn = add_noise(V, F, 0.3, seed=4)
    V0, F0 = Vn.copy(), F.copy()
    res = _run(name, Vn, F)
    assert res.U.shape == Vn.shape
    assert res.U is not Vn
    assert np.array_equal(Vn, V0) and np.array_equal(F, F0)
    assert res.info["iterations"] >= 1


@pytest.mark.parametrize("name", METHODS)
def test_permutation_invariance(name):
    V, F = icosphere(2)
    Vn = add_noise(V, F, 0.4, seed=5)
    rng = np.random.default_rng(6)
    pv = rng.permutation(len(V))
    pf = rng.permutation(len(F))
    inv = np.empty_like(pv)
    inv[pv] = np.arange(len(pv))
    Vp = Vn[pv]  # new vertex k is old vertex pv[k]
    Fp = inv[F][pf]
    Fp = np.roll(Fp, 1, axis=1)  # rotate the corners too (orientation kept)
    U = _run(name, Vn, F).U
    Up = _run(name, Vp, Fp).U
    np.testing.assert_allclose(Up, U[pv], atol=1e-9)


def _awkward():
    """Sphere + open noisy patch + isolated vertices + degenerate and duplicate faces."""
    Vs, Fs = icosphere(2)
    Vp, Fp = grid_plane(6)
    Vp = Vp + [3.0, 0.0, 0.0]
    V = np.concatenate([Vs, Vp, [[10.0, 10.0, 10.0], [-5.0, 2.0, 1.0]]])
    Fp = Fp + len(Vs)
    extra = np.array(
        [
            Fs[0],  # duplicate face
            [Fs[1, 0], Fs[1, 0], Fs[1, 1]],  # repeated index
            [Fp[0, 0], Fp[0, 1], Fp[0, 1]],  # repeated index on the open patch
        ]
    )
    F = np.concatenate([Fs, Fp, extra]).astype(np.int64)
    # a zero-area face: three collinear new vertices attached to nothing else
    a = len(V)
    V = np.concatenate([V, [[0.0, 5.0, 0.0], [0.5, 5.0, 0.0], [1.0, 5.0, 0.0]]])
    F = np.concatenate([F, [[a, a + 1, a + 2]]])
    return V, F


@pytest.mark.parametrize("name", METHODS)
def test_no_nan_on_awkward_mesh(name):
    V, F = _awkward()
    rng = np.random.default_rng(7)
    Vn = V + 0.02 * rng.standard_normal(V.shape)
    isolated = ~Topology(F, len(V)).referenced
    res = _run(name, Vn, F)
    assert np.isfinite(res.U).all()
    np.testing.assert_array_equal(res.U[isolated], Vn[isolated])


@pytest.mark.parametrize("name", METHODS)
def test_single_triangle(name):
    V = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]])
    F = np.array([[0, 1, 2]])
    assert np.isfinite(_run(name, V, F).U).all()


# ------------------------------------------------------------------- helpers
def test_tukey_is_the_papers_biweight():
    x = np.array([0.0, 0.5, 1.0, 2.5])
    w = _guided.tukey(x, 2.0)
    np.testing.assert_allclose(w, [1.0, (1 - 0.0625) ** 2, (1 - 0.25) ** 2, 0.0])
    # the typo 1 - x^2 / sigma * sigma would give 1 - 0.25 = 0.75 at x = 0.5
    assert abs(w[1] - 0.75) > 0.1


def _brute_patches(F, m):
    sets = [set(f) for f in F]
    return [[j for j in range(m) if sets[i] & sets[j]] for i in range(m)]


def test_patch_consistency_matches_brute_force():
    V, F = icosphere(1)
    V = add_noise(V, F, 0.5, seed=8)
    topo = Topology(F, len(V))
    N = face_normals(V, F)
    ps = _guided.patch_structure(topo)
    H = _guided.patch_consistency(N, ps)
    patches = _brute_patches(F, len(F))
    edges = topo.face_adjacency_edge
    for j, P in enumerate(patches):
        D = max(np.linalg.norm(N[a] - N[b]) for a in P for b in P)
        inside = [e for e in edges if e[0] in P and e[1] in P]
        tv = [np.linalg.norm(N[a] - N[b]) for a, b in inside]
        expect = D * max(tv) / (sum(tv) + 1e-9)
        assert H[j] == pytest.approx(expect, rel=1e-5)  # pairwise part in float32


def test_patch_consistency_pads_and_flat_patches():
    # a fan of many faces around one vertex (patches above _LARGE_PATCH, Gram branch)
    # next to a plane with a boundary (patches of mixed sizes, padded within a block):
    # flat patches are exactly consistent, the rest match the brute force
    V, F = grid_plane(6)
    k = 48
    ang = np.linspace(0.0, 2 * np.pi, k, endpoint=False)
    ring = np.c_[3.0 + np.cos(ang), np.sin(ang), 0.3 * np.cos(3 * ang)]
    n0, m0 = len(V), len(F)
    V = np.vstack([V, [[3.0, 0.0, 0.5]], ring])
    fan = np.array([[n0, n0 + 1 + i, n0 + 1 + (i + 1) % k] for i in range(k)])
    F = np.vstack([F, fan])
    topo = Topology(F, len(V))
    N = face_normals(V, F)
    ps = _guided.patch_structure(topo)
    H = _guided.patch_consistency(N, ps)
    patches = _brute_patches(F, len(F))
    edges = topo.face_adjacency_edge
    assert max(len(P) for P in patches) > _guided._LARGE_PATCH
    assert len({len(P) for P in patches}) > 3
    for j, P in enumerate(patches):
        D = max(np.linalg.norm(N[a] - N[b]) for a in P for b in P)
        inside = [e for e in edges if e[0] in P and e[1] in P]
        tv = [np.linalg.norm(N[a] - N[b]) for a, b in inside]
        expect = D * max(tv, default=0.0) / (sum(tv) + 1e-9)
        if j < m0:  # the plane: every patch flat
            assert H[j] == 0.0
        else:
            assert H[j] == pytest.approx(expect, rel=1e-5, abs=1e-9)


def test_radius_neighbourhood_matches_breadth_first_search():
    V, F = icosphere(2)
    V = add_noise(V, F, 0.6, seed=9)
    topo = Topology(F, len(V))
    C = V[F].mean(axis=1)
    p = topo.face_adjacency_edge
    radius = 1.6 * np.linalg.norm(C[p[:, 0]] - C[p[:, 1]], axis=1).mean()
    nb = _guided.radius_neighbourhood(C, topo, radius)
    patches = _brute_patches(F, len(F))
    for i in range(0, len(F), 7):
        seen, queue, found = {i}, deque([i]), {i}
        while queue:
            f = queue.popleft()
            for g in patches[f]:
                if g not in seen:
                    seen.add(g)
                    if np.linalg.norm(C[g] - C[i]) <= radius:
                        found.add(g)
                        queue.append(g)
        got = set(nb.cols[nb.indptr[i] : nb.indptr[i + 1]].tolist())
        assert got == found


def test_vertex_update_equals_common_matcher():
    V, F = icosphere(2)
    Vn = add_noise(V, F, 0.5, seed=10)
    topo = Topology(F, len(V))
    N = face_normals(V, F)
    ours = _guided.VertexUpdate(F, N, topology=topo).run(Vn, 5)
    theirs = Vn
    matcher = NormalMatcher(F, N, topology=topo)
    for _ in range(5):
        theirs = matcher.step(theirs)
    np.testing.assert_allclose(ours, theirs, atol=1e-12)


def test_gnf_guidance_picks_flat_patch_next_to_edge(box):
    # on a clean cube a face with a flat candidate patch (consistency 0) gets its own
    # side's normal as guidance, even when it touches an edge of the cube
    V, F = box
    topo = Topology(F, len(V))
    from carpal_denoise.baselines.gnf import guidance_normals

    N = face_normals(V, F)
    G = guidance_normals(N, np.full(len(F), 1.0), topo)
    patches = _brute_patches(F, len(F))
    flat = np.array([all(np.allclose(N[a], N[j]) for a in patches[j]) for j in range(len(F))])
    has_flat = np.array([flat[patches[i]].any() for i in range(len(F))])
    near_edge = np.array([not flat[i] for i in range(len(F))])
    assert (has_flat & near_edge).sum() > 0.1 * len(F)
    np.testing.assert_allclose(G[has_flat], N[has_flat], atol=1e-12)


def test_gnf_defaults_are_the_papers():
    m = get_method("gnf")
    v = m.resolve("default")
    assert v == {
        "neighbourhood": "geometric",
        "radius": 2.0,
        "sigma_s": 1.0,
        "sigma_r": 0.35,
        "normal_iterations": 20,
        "vertex_iterations": 10,
    }


def _loop_gnf(V, F, rounds, steps, radius=2.0, sigma_s=1.0, sigma_r=0.35):
    """gnf written face by face from its description (Zhang et al. 2015, local scheme, as
    in the authors' implementation): every round computes guidance from the current
    mesh, filters the normals once and moves the vertices ``steps`` times."""
    V = np.array(V, dtype=float)
    m = len(F)
    patches = _brute_patches(F, m)
    inner = [tuple(e) for e in Topology(F, len(V)).face_adjacency_edge]
    vertex_faces = [[f for f in range(m) if v in F[f]] for v in range(len(V))]

    def geometry(X):
        cr = np.cross(X[F[:, 1]] - X[F[:, 0]], X[F[:, 2]] - X[F[:, 0]])
        norm = np.linalg.norm(cr, axis=1)
        return cr / norm[:, None], 0.5 * norm, X[F].mean(axis=1)

    def adjacent_distance(C):
        return np.mean([np.linalg.norm(C[a] - C[b]) for a, b in inner])

    _, _, C = geometry(V)
    r = radius * adjacent_distance(C)
    hood = []
    for i in range(m):  # breadth-first through shared vertices, within r of c_i
        seen, queue, found = {i}, deque([i]), [i]
        while queue:
            for g in patches[queue.popleft()]:
                if g not in seen:
                    seen.add(g)
                    if np.linalg.norm(C[g] - C[i]) <= r:
                        found.append(g)
                        queue.append(g)
        hood.append(found)
    for _ in range(rounds):
        N, A, C = geometry(V)
        s = sigma_s * adjacent_distance(C)
        H, mean = np.zeros(m), np.zeros((m, 3))
        for j, P in enumerate(patches):
            D = max(np.linalg.norm(N[a] - N[b]) for a in P for b in P)
            tv = [np.linalg.norm(N[a] - N[b]) for a, b in inner if a in P and b in P]
            H[j] = D * max(tv, default=0.0) / (sum(tv) + 1e-9)
            g = sum(A[f] * N[f] for f in P)
            mean[j] = g / np.linalg.norm(g)
        G = np.array([mean[min(patches[i], key=lambda j: (H[j], j))] for i in range(m)])
        T = np.zeros((m, 3))
        for i in range(m):
            t = sum(A[j] * np.exp(-np.sum((C[i] - C[j]) ** 2) / (2 * s * s))
                    * np.exp(-np.sum((G[i] - G[j]) ** 2) / (2 * sigma_r**2)) * N[j] for j in hood[i])
            T[i] = t / np.linalg.norm(t)
        for _ in range(steps):
            C = V[F].mean(axis=1)
            V = np.array([x + sum(T[f] * (T[f] @ (C[f] - x)) for f in fs) / max(1, len(fs))
                          for x, fs in zip(V, vertex_faces, strict=True)])
    return V


@pytest.mark.parametrize("mesh", ("cube", "sphere"))
def test_gnf_equals_a_face_by_face_reading(mesh):
    # the vectorised, chunked, cached implementation against the plain loops above:
    # guidance, filter, iteration structure (vertex update after every round)
    V, F = cube(5) if mesh == "cube" else icosphere(2)
    Vn = add_noise(V, F, 0.5, seed=4)
    ours = _run("gnf", Vn, F, normal_iterations=3, vertex_iterations=4).U
    loops = _loop_gnf(Vn, F, rounds=3, steps=4)
    np.testing.assert_allclose(ours, loops, atol=1e-6)
    # and it is not trivially close: the result moved well away from the input
    assert np.abs(ours - Vn).max() > 100 * 1e-6


def test_vertex_normals_helper_sanity():
    # the noise model moves vertices along these normals; a flat plane has +z normals
    V, F = grid_plane(5)
    n = vertex_normals(V, F)
    assert np.allclose(np.abs(n[:, 2]), 1.0)


def test_blocked_builds_equal_single_block(monkeypatch):
    # the radius search and the inner-edge lists are built in blocks of rows on large
    # meshes; tiny blocks must give the same structures as one block
    V, F = icosphere(2)
    V = add_noise(V, F, 0.5, seed=11)
    C = V[F].mean(axis=1)
    one_nb = _guided.radius_neighbourhood(C, Topology(F, len(V)), 0.3)
    one_ps = _guided.patch_structure(Topology(F, len(V)))
    monkeypatch.setattr(_guided, "_ROWS", 7)
    many_nb = _guided.radius_neighbourhood(C, Topology(F, len(V)), 0.3)
    many_ps = _guided.patch_structure(Topology(F, len(V)))
    np.testing.assert_array_equal(one_nb.indptr, many_nb.indptr)
    np.testing.assert_array_equal(one_nb.rows, many_nb.rows)
    np.testing.assert_array_equal(one_nb.cols, many_nb.cols)
    np.testing.assert_array_equal(one_ps.inner_indptr, many_ps.inner_indptr)
    np.testing.assert_array_equal(one_ps.inner_pairs, many_ps.inner_pairs)
    N = face_normals(V, F)
    np.testing.assert_array_equal(
        _guided.patch_consistency(N, one_ps), _guided.patch_consistency(N, many_ps)
    )


def test_row_chunks_cover_every_row_once():
    indptr = np.array([0, 0, 5, 6, 6, 20, 21, 30])
    for target in (1, 3, 7, 100):
        got = list(_guided.row_chunks(indptr, target))
        assert got[0][0] == 0 and got[-1][1] == 7
        assert all(a[1] == b[0] and a[0] < a[1] for a, b in zip(got, got[1:], strict=False))
        assert all(indptr[hi] - indptr[lo] <= target or hi == lo + 1 for lo, hi in got)


@pytest.mark.parametrize("name", ("gnf", "rmd"))
def test_chunked_pair_work_equals_one_chunk(name, monkeypatch):
    # gnf and rmd compute their per-pair weights by chunks of rows (bounded memory on
    # large meshes); chunks of a few pairs must give the very same result as one chunk
    V, F = icosphere(2)
    Vn = add_noise(V, F, 0.5, seed=12)
    one = _run(name, Vn, F, normal_iterations=3).U
    monkeypatch.setattr(_guided, "_CHUNK", 5)
    monkeypatch.setattr(_guided, "_BLOCK", 50)
    many = _run(name, Vn, F, normal_iterations=3).U
    np.testing.assert_array_equal(one, many)
