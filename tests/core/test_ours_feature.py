"""The feature-preserving scheme of ``ours`` (method/normals.py, issue 14)."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import cube, grid_plane, icosphere, scan_like

from carpal_denoise import Topology, add_noise, compute_metrics, get_method
from carpal_denoise.mesh.io import default_mesh_path, read_mesh, sharp_mesh_path
from carpal_denoise.method.balancing import knight_ruiz
from carpal_denoise.method.normals import (
    FaceGraph,
    auto_choice,
    crease_score,
    face_geometry,
    facing_share,
    feature_share,
    filter_face_normals,
    guidance_normals,
    residual_correlation,
    use_face_scheme,
)


@pytest.fixture(scope="module")
def block():
    V, F = read_mesh(sharp_mesh_path())
    return V, F, Topology(F, len(V))


def _crease_edges(V, F, topo, min_angle=20.0):
    """Edge-adjacent face pairs whose clean normals meet at ``min_angle`` degrees or more."""
    N, _, _ = face_geometry(V, F)
    P = topo.face_adjacency_edge
    ang = np.degrees(np.arccos(np.clip(np.einsum("ij,ij->i", N[P[:, 0]], N[P[:, 1]]), -1, 1)))
    return P[ang >= min_angle], ang[ang >= min_angle]


@pytest.mark.parametrize("kind", ["vertex", "edge"])
def test_balanced_face_operator_is_symmetric_and_doubly_stochastic(block, kind):
    V, F, topo = block
    Vn = add_noise(V, F, 0.5, seed=3, topology=topo)
    graph = FaceGraph(topo, kind)
    N, _, C = face_geometry(Vn, F)
    P = graph.pairs
    s = np.exp(-np.einsum("ij,ij->i", N[P[:, 0]] - N[P[:, 1]], N[P[:, 0]] - N[P[:, 1]]) / 0.1)
    K = graph.matrix(s, 1.0)
    assert abs(K - K.T).max() == 0
    x, info = knight_ruiz(K, tol=1e-12, maxiter=200)
    assert info.converged
    W = graph.matrix(s * x[P[:, 0]] * x[P[:, 1]], x * x)
    assert abs(W - W.T).max() < 1e-15
    np.testing.assert_allclose(np.asarray(W.sum(axis=1)).ravel(), 1.0, atol=1e-10)
    np.testing.assert_allclose(np.asarray(W.sum(axis=0)).ravel(), 1.0, atol=1e-10)
    # the graph is the one asked for: vertex-sharing pairs include the edge pairs
    assert len(P) == (len(topo.face_adjacency_edge) if kind == "edge"
                      else (topo.face_adjacency_vertex.nnz - topo.n_faces) // 2)


def test_filter_keeps_a_constant_field_and_returns_unit_normals(block):
    V, F, topo = block
    graph = FaceGraph.for_topology(topo, "vertex")
    _, _, C = face_geometry(V, F)
    const = np.tile([0.0, 0.6, 0.8], (topo.n_faces, 1))
    out = filter_face_normals(graph, const, C, iterations=2, beta=30.0, sigma_s=0.1, sigma_r=0.25,
                              tol=1e-10)
    np.testing.assert_allclose(out, const, atol=1e-8)
    Vn = add_noise(V, F, 0.5, seed=1, topology=topo)
    N, A, C = face_geometry(Vn, F)
    G = filter_face_normals(graph, N, C, iterations=1, beta=30.0, sigma_s=0.1, sigma_r=0.25,
                            guidance=guidance_normals(N, A, topo))
    np.testing.assert_allclose(np.linalg.norm(G, axis=1), 1.0, atol=1e-12)


def test_detector_tells_creases_from_a_smooth_surface(block):
    V, F, topo = block
    Vs, Fs = icosphere(4)
    ts = Topology(Fs, len(Vs))
    for seed in (0, 1):
        crease = feature_share(add_noise(V, F, 0.5, seed=seed, topology=topo), F, topo)
        smooth = feature_share(add_noise(Vs, Fs, 0.5, seed=seed, topology=ts), Fs, ts)
        assert crease > 0.02 > smooth, (crease, smooth)
    p = get_method("ours").resolve("default", {})
    assert use_face_scheme(add_noise(V, F, 0.5, seed=0, topology=topo), topo, p)


def _smooth_and_creased():
    Vs, Fs = icosphere(4)
    frog = read_mesh(default_mesh_path())
    smooth = {"sphere": (Vs, Fs), "ellipsoid": (Vs * [1.0, 0.6, 0.35], Fs), "frog bone": frog}
    creased = {"cube": cube(16), "sharp block": read_mesh(sharp_mesh_path())}
    return smooth, creased


@pytest.mark.parametrize("model, level", [("normal", 0.3), ("normal", 0.5), ("normal", 0.7),
                                          ("gaussian", 0.3)])
def test_crease_score_reads_boxes_creased_and_spheres_and_the_frog_bone_smooth(model, level):
    p = get_method("ours").resolve("default", {})
    assert p["feature_detector"] == "score"
    smooth, creased = _smooth_and_creased()
    for group, expect in ((smooth, False), (creased, True)):
        for name, (V, F) in group.items():
            topo = Topology(F, len(V))
            for seed in (0, 1):
                Vn = add_noise(V, F, level, model=model, seed=seed, topology=topo)
                score, _ = crease_score(Vn, F, topo)
                assert use_face_scheme(Vn, topo, p) is expect, (name, seed, score)
                # with a margin: smooth at most 0.2, creased at least 0.35 (threshold 0.3)
                assert (score >= 0.35) if expect else (score <= 0.2), (name, seed, score)


def test_crease_score_does_not_depend_on_the_resolution_as_the_share_does():
    # the clean frog bone reads "creased" by the share (0.042 > 0.02), smooth by the score
    V, F = read_mesh(default_mesh_path())
    topo = Topology(F, len(V))
    assert feature_share(V, F, topo) > 0.02
    assert crease_score(V, F, topo)[0] < 0.2
    # a cube at two resolutions: the share halves, the score stays
    shares, scores = [], []
    for n in (12, 24):
        Vc, Fc = cube(n)
        tc = Topology(Fc, len(Vc))
        Vn = add_noise(Vc, Fc, 0.3, seed=4, topology=tc)
        shares.append(feature_share(Vn, Fc, tc))
        scores.append(crease_score(Vn, Fc, tc)[0])
    assert shares[1] < 0.6 * shares[0], shares
    assert min(scores) > 0.5 and abs(scores[1] - scores[0]) < 0.15, scores


def test_default_on_the_noisy_frog_bone_runs_the_vertex_scheme_only():
    V, F = read_mesh(default_mesh_path())
    Vn = add_noise(V, F, 0.5, seed=0)
    ours = get_method("ours")
    res = ours.run(Vn, F, preset="default")
    assert "residual_correlation" not in res.info  # one scheme ran
    assert np.array_equal(res.U, ours.run(Vn, F, preset="default", scheme="vertices").U)


def _height_field(n=70, seed=3):
    """A depth-map-like open surface: gentle bumps over a jittered grid, denser at x = 0."""
    V, F = grid_plane(n)
    rng = np.random.default_rng(seed)
    V[:, :2] = np.clip(V[:, :2] + rng.uniform(-0.25, 0.25, (len(V), 2)) / n, 0.0, 1.0)
    V[:, 0] **= 1.6
    x, y = V[:, 0], V[:, 1]
    V[:, 2] = 0.2 * np.exp(-((x - 0.4) ** 2 + (y - 0.5) ** 2) / 0.05) + 0.08 * np.sin(3 * y)
    return V, F


def test_auto_choice_sends_a_range_scan_to_the_face_scheme_and_a_cut_tube_not():
    p = get_method("ours").resolve("default", {})
    V, F = _height_field()
    topo = Topology(F, len(V))
    Vn = add_noise(V, F, 0.5, seed=0, topology=topo)
    assert facing_share(Vn, F, topo) > 0.99
    assert auto_choice(Vn, topo, p) == "face-normals"
    # a sphere with its top cut off (open, normals all around): not a scan
    Vs, Fs = icosphere(4)
    keep = ~(Vs[Fs][:, :, 2] > 0.8).any(axis=1)
    Fc = Fs[keep]
    tc = Topology(Fc, len(Vs))
    Vc = add_noise(Vs, Fc, 0.5, seed=0, topology=tc)
    assert 0.3 < facing_share(Vc, Fc, tc) < 0.8
    assert auto_choice(Vc, tc, p) == "vertices"
    assert facing_share(Vs, Fs, Topology(Fs, len(Vs))) == 0.0  # closed
    assert auto_choice(add_noise(*cube(16), 0.5, seed=0), Topology(cube(16)[1], len(cube(16)[0])),
                       p) == "both"


def test_default_on_a_range_scan_is_the_face_scheme_and_beats_the_vertex_scheme():
    V, F = scan_like("smooth")
    topo = Topology(F, len(V))
    ours = get_method("ours")
    err = {"auto": [], "vertices": []}
    for seed in (0, 1):
        Vn = add_noise(V, F, 0.5, seed=seed, topology=topo)
        res = ours.run(Vn, F, preset="default", topology=topo)
        assert res.info["scheme"] == "face-normals"
        face = ours.run(Vn, F, preset="default", scheme="face-normals", topology=topo).U
        assert np.array_equal(res.U, face)
        err["auto"].append(compute_metrics(V, res.U, F, topology=topo).Eo_deg)
        U = ours.run(Vn, F, preset="default", scheme="vertices", topology=topo).U
        err["vertices"].append(compute_metrics(V, U, F, topology=topo).Eo_deg)
    # measured: 2.74 / 2.73 deg against 3.42 / 3.28 (seeds 0 / 1).  On
    # _height_field's gentler bumps the vertex scheme is 1-7 % better since issue #13's
    # default: the range-scan rule is a bet on surfaces like this one (docs/ours-default.md)
    assert np.mean(err["auto"]) < 0.9 * np.mean(err["vertices"]), err


def test_default_on_a_smooth_mesh_is_the_vertex_scheme_bit_for_bit():
    V, F = icosphere(4)
    Vn = add_noise(V, F, 0.5, seed=2)
    ours = get_method("ours")
    auto = ours.run(Vn, F, preset="default").U
    vertices = ours.run(Vn, F, preset="default", scheme="vertices").U
    assert np.array_equal(auto, vertices)


def test_paper_and_default_do_not_select_the_face_scheme_explicitly():
    ours = get_method("ours")
    assert ours.resolve("paper", {})["scheme"] == "vertices"
    assert ours.resolve("default", {})["scheme"] == "auto"
    assert ours.resolve("feature", {})["scheme"] == "face-normals"


def test_default_keeps_the_creases_of_a_noisy_block_better_than_the_vertex_scheme(block):
    V, F, topo = block
    pairs, clean_angle = _crease_edges(V, F, topo)
    assert len(pairs) > 100
    ours = get_method("ours")
    err = {}
    for scheme in ("vertices", "auto"):
        errs = []
        for seed in (0, 1):
            Vn = add_noise(V, F, 0.5, seed=seed, topology=topo)
            U = ours.run(Vn, F, preset="default", scheme=scheme, topology=topo).U
            N, _, _ = face_geometry(U, F)
            ang = np.degrees(np.arccos(np.clip(
                np.einsum("ij,ij->i", N[pairs[:, 0]], N[pairs[:, 1]]), -1, 1)))
            errs.append(np.mean(np.abs(ang - clean_angle)))
        err[scheme] = float(np.mean(errs))
    # dihedral angles at the creases: the vertex scheme rounds them off
    # (measured: 40.7 deg for the vertex scheme, 27.2 for the face scheme)
    assert err["auto"] < 0.8 * err["vertices"], err
    assert err["auto"] < 32.0, err


def test_face_scheme_reports_progress_and_leaves_isolated_vertices():
    V, F = icosphere(2)
    V = np.vstack([V, [[5.0, 5.0, 5.0]]])
    Vn = add_noise(V, F, 0.3, seed=0)
    seen = []
    res = get_method("ours").run(Vn, F, preset="feature", callback=seen.append)
    assert res.info["scheme"] == "face-normals"
    assert [p.iteration for p in seen if p.iteration is not None][-1] == res.info["iterations"]
    assert np.array_equal(res.U[-1], Vn[-1])
    assert np.isfinite(res.U).all()


def test_face_scheme_is_rigid_invariant_and_scale_equivariant():
    V, F = icosphere(2)
    N = add_noise(V, F, 0.4, model="gaussian", seed=3)
    rng = np.random.default_rng(7)
    Q, _ = np.linalg.qr(rng.standard_normal((3, 3)))
    t = np.array([3.0, -2.0, 5.0])
    ours = get_method("ours")
    run = lambda X: ours.run(X, F, preset="feature", face_tol=1e-12).U  # noqa: E731
    U = run(N)
    np.testing.assert_allclose(run(N @ Q.T + t), U @ Q.T + t, atol=1e-7)
    np.testing.assert_allclose(run(N * 37.5), U * 37.5, atol=1e-7 * 37.5)


def test_residual_correlation_is_near_zero_for_noise_and_positive_for_lost_shape(block):
    V, F, topo = block
    Vn = add_noise(V, F, 0.5, seed=5, topology=topo)
    assert abs(residual_correlation(Vn, V, topo)) < 0.05  # the residual is the noise itself
    # a flattened block (the roof crease gone): the residual is shape, smooth along the surface
    flat = V.copy()
    flat[:, 2] -= 0.5 * np.abs(V[:, 0])
    assert residual_correlation(Vn, flat, topo) > 0.5


def test_auto_runs_both_schemes_on_a_creased_mesh_and_keeps_the_whiter_residual(block):
    V, F, topo = block
    Vn = add_noise(V, F, 0.5, seed=0, topology=topo)
    res = get_method("ours").run(Vn, F, preset="default", topology=topo)
    scores = res.info["residual_correlation"]
    assert res.info["scheme"] == "face-normals"
    assert scores["face-normals"] < scores["vertices"]
    face = get_method("ours").run(Vn, F, preset="default", scheme="face-normals", topology=topo).U
    assert np.array_equal(res.U, face)


def test_auto_choice_is_kept_per_input_and_frees_the_detector_arrays_on_a_smooth_mesh(monkeypatch):
    from carpal_denoise.method import normals

    V, F = icosphere(4)
    topo = Topology(F, len(V))
    p = get_method("ours").resolve("default", {})
    Vn = add_noise(V, F, 0.5, seed=1, topology=topo)
    assert auto_choice(Vn, topo, p) == "vertices"
    # the face-ring matrix the detector built is not kept for the vertex scheme
    assert "face_adjacency_vertex" not in topo.__dict__
    key, choice = topo.derived["method.normals.choice"]
    assert choice == "vertices"
    score = normals.crease_score_steps

    def counted(*args, **kwargs):
        calls.append(1)
        return (yield from score(*args, **kwargs))

    calls = []
    monkeypatch.setattr(normals, "crease_score_steps", counted)
    assert auto_choice(Vn, topo, p) == "vertices"
    assert calls == []  # read back, not recomputed
    # another input is read again
    auto_choice(Vn * 1.001, topo, p)
    assert calls == [1] and topo.derived["method.normals.choice"][0] != key
