"""Classic baselines: laplacian, taubin (Open3D), bilateral, bnf, implicit-laplacian.

Every test is seeded and runs on small procedural meshes (a few hundred to a few thousand
vertices), so the module takes a few seconds.
"""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
from conftest import ROOT, cube, grid_plane, icosphere

from carpal_denoise.evaluation.metrics import compute_metrics, face_angle_error
from carpal_denoise.evaluation.noise import add_noise
from carpal_denoise.mesh.topology import Topology, face_normals
from carpal_denoise.registry import get_method

CLASSIC = ["laplacian", "taubin", "bilateral", "bnf", "implicit-laplacian"]


def _eo(V, U, F) -> float:
    return float(face_angle_error(V, U, F).mean())


def _run(name, V, F, **params):
    V0, F0 = V.copy(), F.copy()
    result = get_method(name).run(V, F, **params)
    # arrays in, new arrays out: the inputs are untouched
    np.testing.assert_array_equal(V, V0)
    np.testing.assert_array_equal(F, F0)
    assert result.U is not V
    return result


# ------------------------------------------------------------------- registry
@pytest.mark.parametrize("name", CLASSIC)
def test_registered_with_described_params(name):
    m = get_method(name)
    assert m.params, "every classic method exposes its parameters"
    for p in m.params:
        assert p.help, f"{name}.{p.name} has no help line"
    m.resolve()  # defaults validate


def test_open3d_parameter_names():
    assert [p.name for p in get_method("laplacian").params] == [
        "number_of_iterations", "lambda_filter"]
    assert [p.name for p in get_method("taubin").params] == [
        "number_of_iterations", "lambda_filter", "mu"]


def test_open3d_is_imported_lazily():
    code = (
        "import sys; import carpal_denoise.registry as r; r.all_methods(); "
        "import carpal_denoise.baselines.open3d_smoothing, carpal_denoise.baselines.bilateral, "
        "carpal_denoise.baselines.bnf, carpal_denoise.baselines.implicit_laplacian, "
        "carpal_denoise.baselines._common; "
        "sys.exit(1 if 'open3d' in sys.modules else 0)"
    )
    done = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True)
    assert done.returncode == 0, done.stderr or "open3d was imported at module level"


# ---------------------------------------------------------------- denoising
@pytest.mark.parametrize("name", CLASSIC)
@pytest.mark.parametrize("seed", [0, 1])
def test_reduces_error_on_noisy_sphere(name, seed):
    V, F = icosphere(3)
    Vn = add_noise(V, F, 0.5, seed=seed)
    before = _eo(V, Vn, F)
    after = _eo(V, _run(name, Vn, F).U, F)
    assert before > 30.0
    assert after < 0.25 * before, f"{name}: {before:.1f} -> {after:.1f} deg"


@pytest.mark.parametrize("name", CLASSIC)
@pytest.mark.parametrize("seed", [0, 1])
def test_reduces_error_on_noisy_cube(name, seed):
    V, F = cube(8)
    Vn = add_noise(V, F, 0.5, seed=seed)
    before = _eo(V, Vn, F)
    after = _eo(V, _run(name, Vn, F).U, F)
    assert after < 0.85 * before, f"{name}: {before:.1f} -> {after:.1f} deg"


@pytest.mark.parametrize("seed", [0, 1])
def test_bnf_keeps_sharp_edges_where_laplacian_rounds_them(seed):
    V, F = cube(12)
    Vn = add_noise(V, F, 0.3, seed=seed)
    bnf = _eo(V, _run("bnf", Vn, F).U, F)
    lap = _eo(V, _run("laplacian", Vn, F).U, F)
    assert bnf < 0.4 * lap, f"bnf {bnf:.1f} vs laplacian {lap:.1f} deg"


@pytest.mark.parametrize("name", CLASSIC)
def test_leaves_clean_plane_in_place(name):
    V, F = grid_plane(12)
    U = _run(name, V, F).U
    assert np.abs(U[:, 2]).max() < 1e-12, "the plane must stay flat"
    assert _eo(V, U, F) < 1e-6, "face normals must not change"
    if name in ("bilateral", "bnf"):  # they move vertices along normals only
        np.testing.assert_allclose(U, V, atol=1e-12)
    else:  # Laplacians pull the open boundary inwards, tangentially, within the square
        assert (U[:, :2] > -1e-12).all() and (U[:, :2] < 1 + 1e-12).all()
        drift = np.linalg.norm(U - V, axis=1)
        edge = 1.0 / 11.0
        # interior vertices far from the boundary (a fixed point of every umbrella
        # operator on this grid) hardly move
        far = (V[:, :2] > 0.3).all(axis=1) & (V[:, :2] < 0.7).all(axis=1)
        assert drift[far].max() < 0.25 * edge


@pytest.mark.parametrize("name", CLASSIC)
def test_keeps_vertex_count_and_faces(name):
    V, F = icosphere(2)
    Vn = add_noise(V, F, 0.5, seed=3)
    result = _run(name, Vn, F)
    assert result.U.shape == V.shape
    assert np.isfinite(result.U).all()
    assert result.iterations > 0
    assert not np.allclose(result.U, Vn), "the method did nothing"


@pytest.mark.parametrize("name", CLASSIC)
def test_invariant_to_vertex_permutation(name):
    V, F = icosphere(2)
    Vn = add_noise(V, F, 0.5, seed=4)
    rng = np.random.default_rng(11)
    perm = rng.permutation(len(V))  # new vertex k is old vertex perm[k]
    inv = np.empty_like(perm)
    inv[perm] = np.arange(len(perm))
    U = _run(name, Vn, F).U
    Up = _run(name, Vn[perm], inv[F]).U
    np.testing.assert_allclose(Up, U[perm], atol=1e-9)


# ------------------------------------------------------------ open3d parity
def _o3d(V, F):
    import open3d as o3d

    return o3d.geometry.TriangleMesh(
        o3d.utility.Vector3dVector(V), o3d.utility.Vector3iVector(F.astype(np.int32)))


@pytest.mark.parametrize("iterations,lam", [(1, 0.5), (7, 0.3), (23, 0.9)])
def test_laplacian_equals_open3d(iterations, lam):
    V, F = icosphere(3)
    Vn = add_noise(V, F, 0.5, seed=5)
    ours = _run("laplacian", Vn, F, number_of_iterations=iterations, lambda_filter=lam).U
    ref = np.asarray(_o3d(Vn, F).filter_smooth_laplacian(
        number_of_iterations=iterations, lambda_filter=lam).vertices)
    np.testing.assert_allclose(ours, ref, rtol=0, atol=1e-12)
    assert np.abs(ours - Vn).max() > 1e-3


@pytest.mark.parametrize("iterations,lam,mu", [(1, 0.5, -0.53), (9, 0.6, -0.65), (31, 0.7, -0.73)])
def test_taubin_equals_open3d(iterations, lam, mu):
    V, F = icosphere(3)
    Vn = add_noise(V, F, 0.5, seed=6)
    ours = _run("taubin", Vn, F, number_of_iterations=iterations, lambda_filter=lam, mu=mu).U
    ref = np.asarray(_o3d(Vn, F).filter_smooth_taubin(
        number_of_iterations=iterations, lambda_filter=lam, mu=mu).vertices)
    np.testing.assert_allclose(ours, ref, rtol=0, atol=1e-12)
    lap = np.asarray(_o3d(Vn, F).filter_smooth_laplacian(
        number_of_iterations=iterations, lambda_filter=lam).vertices)
    assert np.abs(ours - lap).max() > 1e-4, "taubin must not reduce to a Laplacian"


# ------------------------------------------------------- method specifics
def test_bilateral_auto_sigma_s_differs_from_fixed():
    V, F = icosphere(3)
    Vn = add_noise(V, F, 0.5, seed=8)
    auto = _run("bilateral", Vn, F).U
    fixed = _run("bilateral", Vn, F, sigma_s=0.05).U
    assert np.abs(auto - fixed).max() > 1e-4
    # a tiny height scale suppresses all moves but those of near-coplanar neighbours
    assert _eo(V, fixed, F) > _eo(V, auto, F)


def test_bilateral_more_rings_reach_further():
    V, F = icosphere(3)
    Vn = add_noise(V, F, 0.5, seed=9)
    r1 = _run("bilateral", Vn, F, rings=1)
    r3 = _run("bilateral", Vn, F, rings=3, sigma_c=2.0)
    assert r3.info["mean_neighbours"] > 2 * r1.info["mean_neighbours"]


def test_bnf_normal_stage_needs_iterations():
    V, F = cube(12)
    Vn = add_noise(V, F, 0.3, seed=10)
    one = _eo(V, _run("bnf", Vn, F, normal_iterations=1).U, F)
    many = _eo(V, _run("bnf", Vn, F).U, F)
    assert many < 0.6 * one


def test_bnf_fixed_boundary_keeps_boundary():
    V, F = grid_plane(10)
    Vn = add_noise(V, F, 0.3, seed=12, model="gaussian")
    topo = Topology(F, len(V))
    b = topo.boundary_vertices
    fixed = _run("bnf", Vn, F).U
    free = _run("bnf", Vn, F, fixed_boundary=False).U
    np.testing.assert_array_equal(fixed[b], Vn[b])
    assert np.abs(free[b] - Vn[b]).max() > 1e-6


def test_implicit_laplacian_solves_its_system():
    from carpal_denoise.baselines.implicit_laplacian import fairing_matrix

    V, F = icosphere(2)
    Vn = add_noise(V, F, 0.5, seed=13)
    topo = Topology(F, len(V))
    result = get_method("implicit-laplacian").run(Vn, F, topology=topo, lam=4.0, iterations=1)
    M, d = fairing_matrix(topo, 4.0)
    dense = np.linalg.solve(M.toarray(), d[:, None] * Vn)
    np.testing.assert_allclose(result.U, dense, atol=1e-8)
    assert result.info["residual"] <= 1e-9
    # (I + lam L) u = v with L = I - D^-1 A, written out
    A = _pattern(topo.adjacency).astype(float)
    L = np.eye(len(V)) - A / A.sum(axis=1, keepdims=True)
    np.testing.assert_allclose((np.eye(len(V)) + 4.0 * L) @ result.U, Vn, atol=1e-7)


def _pattern(S) -> np.ndarray:
    """Dense boolean sparsity pattern (``adjacency.data`` holds edge ids, 0 included)."""
    out = np.zeros(S.shape, dtype=bool)
    rows = np.repeat(np.arange(S.shape[0]), np.diff(S.indptr))
    out[rows, S.indices] = True
    return out


# ---------------------------------------------------------- awkward meshes
def _awkward():
    """Two spheres, an open plane, an isolated vertex, duplicate and degenerate faces."""
    Va, Fa = icosphere(2)
    Vb, Fb = icosphere(1, radius=0.5)
    Vc, Fc = grid_plane(6)
    Vb = Vb + [3.0, 0.0, 0.0]
    Vc = Vc + [0.0, 3.0, 0.0]
    V = np.concatenate([Va, Vb, Vc, [[9.0, 9.0, 9.0]]])
    nb, nc = len(Va), len(Va) + len(Vb)
    F = np.concatenate([Fa, Fb + nb, Fc + nc])
    extra = np.array([Fa[0], Fa[5], [Fa[1][0], Fa[1][0], Fa[1][1]]])  # 2 duplicates, 1 repeated
    F = np.concatenate([F, extra]).astype(np.int64)
    return V, F


@pytest.mark.parametrize("name", CLASSIC)
def test_robust_on_awkward_mesh(name):
    V, F = _awkward()
    Vn = add_noise(V, F, 0.3, seed=14)
    # flatten one face completely (collinear corners) as well
    Vn[F[10, 2]] = 0.5 * (Vn[F[10, 0]] + Vn[F[10, 1]])
    U = _run(name, Vn, F).U
    assert np.isfinite(U).all()
    np.testing.assert_array_equal(U[-1], Vn[-1])  # isolated vertex stays put
    m = compute_metrics(V, U, F)
    assert np.isfinite(m.Eo_deg)


# -------------------------------------------------------------- _common
def test_match_normals_recovers_shape_from_clean_normals():
    from carpal_denoise.baselines._common import match_normals

    V, F = cube(8)
    Vn = add_noise(V, F, 0.3, seed=15)
    topo = Topology(F, len(V))
    U = match_normals(Vn, F, face_normals(V, F), topology=topo, iterations=30)
    assert _eo(V, U, F) < 0.1 * _eo(V, Vn, F)
    np.testing.assert_allclose(match_normals(V, F, face_normals(V, F), topology=topo), V,
                               atol=1e-12)


def test_face_neighbourhood_structure():
    from carpal_denoise.baselines._common import face_neighbourhood

    V, F = icosphere(1)
    topo = Topology(F, len(V))
    nb = face_neighbourhood(topo, "vertex", include_self=False)
    assert nb is face_neighbourhood(topo, "vertex", include_self=False)  # cached
    # a face of a valence-5/6 sphere touches 3 edge neighbours and 9-12 in total
    counts = np.diff(nb.indptr)
    assert counts.min() >= 9 and counts.max() <= 12
    pairs = set(zip(nb.rows.tolist(), nb.cols.tolist(), strict=True))
    assert all((j, i) in pairs for i, j in pairs) and all(i != j for i, j in pairs)
    edge = face_neighbourhood(topo, "edge", include_self=True)
    assert (np.diff(edge.indptr) == 4).all()
    r, c, _ = nb.upper
    assert (r < c).all() and 2 * len(r) == len(nb.rows)
    x = np.arange(len(F), dtype=float)
    np.testing.assert_allclose(nb.weighted_sum(np.ones(len(nb.rows)), x),
                               np.bincount(nb.rows, x[nb.cols], minlength=len(F)))


def test_vertex_rings_match_adjacency():
    from carpal_denoise.baselines._common import vertex_rings

    V, F = icosphere(2)
    topo = Topology(F, len(V))
    R1 = vertex_rings(topo, 1)
    A = topo.adjacency
    np.testing.assert_array_equal(R1.indptr, A.indptr)
    np.testing.assert_array_equal(R1.indices, A.indices)
    R2 = _pattern(vertex_rings(topo, 2))
    A1 = _pattern(A)
    expected = (A1 | ((A1.astype(int) @ A1.astype(int)) > 0)) & ~np.eye(len(V), dtype=bool)
    np.testing.assert_array_equal(R2, expected)


@pytest.mark.parametrize("mesh", ["sphere", "cube", "plane", "awkward"])
def test_edge_adjacent_face_pairs_match_topology(mesh):
    from carpal_denoise.baselines._common import edge_adjacent_face_pairs

    V, F = {"sphere": lambda: icosphere(2), "cube": lambda: cube(5),
            "plane": lambda: grid_plane(6), "awkward": _awkward}[mesh]()
    topo = Topology(F, len(V))
    fast = {tuple(sorted(p)) for p in edge_adjacent_face_pairs(topo).tolist()}
    assert fast == {tuple(p) for p in topo.face_adjacency_edge.tolist()}


def test_normal_matcher_step_formula():
    """Lifting one vertex of a flat grid by delta: every face around it has centroid
    height delta/3 and target normal +z, so one step moves it by -2/3 delta (Eq. 10)."""
    from carpal_denoise.baselines._common import NormalMatcher

    V, F = grid_plane(7)
    topo = Topology(F, len(V))
    k = 24  # an interior vertex
    U = V.copy()
    U[k, 2] = 0.3
    target = np.tile([0.0, 0.0, 1.0], (len(F), 1))
    step = NormalMatcher(F, target, topology=topo).step(U)
    np.testing.assert_allclose(step[k], [V[k, 0], V[k, 1], 0.3 - 0.2], atol=1e-12)
    others = np.arange(len(V)) != k
    touching = np.zeros(len(V), bool)
    touching[F[(F == k).any(axis=1)].ravel()] = True
    # neighbours are pulled up a little, everything else stays
    assert (step[touching & others, 2] > 0).all()
    np.testing.assert_array_equal(step[~touching], U[~touching])


def test_block_pcg_stopping_rule_and_spsolve_agreement():
    import scipy.sparse.linalg as spla

    from carpal_denoise.baselines.implicit_laplacian import block_pcg, fairing_matrix
    from carpal_denoise.mesh.validate import MeshError

    V, F = icosphere(3)
    Vn = add_noise(V, F, 0.5, seed=16)
    topo = Topology(F, len(V))
    M, d = fairing_matrix(topo, 10.0)
    B = d[:, None] * Vn
    X, k, res = block_pcg(M, B, Vn, rtol=1e-10)
    np.testing.assert_allclose(X, spla.spsolve(M.tocsc(), B), atol=1e-8)
    assert res <= 1e-9 and 1 < k < 200
    loose, k_loose, res_loose = block_pcg(M, B, Vn, rtol=1e-3)
    assert k_loose < k and 1e-10 < res_loose <= 1.01e-3
    with pytest.raises(MeshError, match="did not converge"):
        block_pcg(M, B, Vn, rtol=1e-12, maxiter=2)


@pytest.mark.parametrize("name", ["bilateral", "bnf", "gnf"])
@pytest.mark.parametrize("scale", [1e-20, 1e-8, 1e6])
def test_float32_methods_are_scale_equivariant_down_to_tiny_meshes(name, scale):
    # Their float32 kernels once overflowed or underflowed on tiny meshes: bilateral
    # gave NaN at size 1e-16; at 1e-20 bilateral, bnf and gnf barely moved a vertex.
    V, F = icosphere(3)
    N = add_noise(V, F, 0.3, seed=4)
    unit = get_method(name).run(N, F).U
    scaled = get_method(name).run(N * scale, F).U
    assert np.isfinite(scaled).all()
    np.testing.assert_allclose(scaled / scale, unit, rtol=0, atol=1e-5)
