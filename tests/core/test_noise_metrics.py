import numpy as np
import pytest
from conftest import cube, grid_plane, icosphere

from carpal_denoise.evaluation.metrics import (
    compute_metrics,
    face_angle_error,
    face_normal_error,
    mean_quality,
)
from carpal_denoise.evaluation.noise import NOISE_MODELS, add_noise
from carpal_denoise.mesh.topology import Topology, face_areas, face_normals, vertex_normals
from carpal_denoise.mesh.validate import MeshError


@pytest.fixture(scope="module")
def sphere():
    return icosphere(4)  # 2562 vertices


@pytest.mark.parametrize("model", list(NOISE_MODELS))
def test_noise_is_seeded_and_new(sphere, model):
    V, F = sphere
    a = add_noise(V, F, 0.5, model=model, seed=7)
    b = add_noise(V, F, 0.5, model=model, seed=7)
    c = add_noise(V, F, 0.5, model=model, seed=8)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    assert a is not V and np.array_equal(V, icosphere(4)[0])


def test_normal_noise_statistics(sphere):
    V, F = sphere
    sigma = 0.5 * Topology(F, len(V)).mean_edge_length(V)
    D = add_noise(V, F, 0.5, model="normal", seed=1) - V
    N = vertex_normals(V, F)
    along = np.einsum("ij,ij->i", D, N)
    tangential = D - along[:, None] * N
    assert abs(along.std() / sigma - 1) < 0.03
    assert np.abs(tangential).max() < 1e-12 * sigma + 1e-15


def test_hadamard_and_gaussian_statistics(sphere):
    V, F = sphere
    sigma = 0.7 * Topology(F, len(V)).mean_edge_length(V)
    N = vertex_normals(V, F)
    D = add_noise(V, F, 0.7, model="hadamard", seed=2) - V
    # each coordinate is sigma * eta_k * n_k: variance sigma^2 * n_k^2
    expected = sigma**2 * (N**2).mean(axis=0)
    np.testing.assert_allclose((D**2).mean(axis=0), expected, rtol=0.08)
    G = add_noise(V, F, 0.7, model="gaussian", seed=3) - V
    assert abs(G.std() / sigma - 1) < 0.03


def test_impulsive_moves_a_fraction(sphere):
    V, F = sphere
    D = add_noise(V, F, 1.0, model="impulsive", seed=4, impulsive_fraction=0.2) - V
    moved = np.linalg.norm(D, axis=1) > 0
    assert 0.17 < moved.mean() < 0.23


def test_noise_rejects_bad_arguments(sphere):
    V, F = sphere
    with pytest.raises(MeshError, match="unknown noise model"):
        add_noise(V, F, 0.5, model="pink")
    with pytest.raises(MeshError, match=">= 0"):
        add_noise(V, F, -1)


def test_angle_error_of_a_rotated_face():
    V = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], float)
    F = np.array([[0, 1, 2]])
    theta = np.radians(30.0)
    R = np.array([[1, 0, 0], [0, np.cos(theta), -np.sin(theta)], [0, np.sin(theta), np.cos(theta)]])
    U = V @ R.T
    assert np.isclose(face_angle_error(V, U, F)[0], 30.0)
    # |n - n'| = 2 sin(theta / 2) for unit normals
    assert np.isclose(face_normal_error(V, U, F), 2 * np.sin(theta / 2))
    m = compute_metrics(V, U, F)
    assert np.isclose(m.Eo_deg, 30.0) and m.flipped == 0
    assert np.isnan(m.volume_change)  # a lone triangle is not closed


def test_flipped_faces_and_area_weighting():
    V, F = grid_plane(4)
    m = compute_metrics(V, V.copy(), F)
    assert m.Eo_deg == 0 and m.Ef == 0 and m.flipped == 0
    U = V * [-1.0, 1.0, 1.0]  # a mirror image reverses every face's orientation
    m = compute_metrics(V, U, F)
    assert m.flipped == len(F) and np.isclose(m.Eo_deg, 180.0) and np.isclose(m.Ef, 2.0)
    # Ef weighs by the result's areas: shrink the one flipped face to move the weight
    W = V.copy()
    W[:, 2] = 0
    W[F[0, 0]] += [0.0, 0.0, 5.0]  # tilt the faces around one corner vertex
    m = compute_metrics(V, W, F)
    errs = np.linalg.norm(face_normals(V, F) - face_normals(W, F), axis=1)
    areas = face_areas(W, F)
    assert np.isclose(m.Ef, (areas * errs).sum() / areas.sum())


def test_quality_and_distances():
    V, F = icosphere(2)
    assert mean_quality(V, F) < 0.7  # near-equilateral
    U = V * 1.1
    m = compute_metrics(V, U, F)
    diag = np.linalg.norm(V.max(0) - V.min(0))
    assert np.isclose(m.mean_dist, 0.1 / diag, rtol=1e-9)  # unit sphere: every vertex moves 0.1
    assert np.isclose(m.hausdorff, 0.1 / diag, rtol=1e-9)
    assert np.isclose(m.volume_change, 1.1**3 - 1)
    assert m.Eo_deg < 1e-6 and np.isclose(m.Q, mean_quality(V, F))


def test_volume_of_cube_and_no_ground_truth():
    V, F = cube(4)
    m = compute_metrics(V, V * 2, F)
    assert np.isclose(m.volume_change, 7.0)
    m = compute_metrics(None, V, F)
    assert np.isnan(m.Eo_deg) and np.isnan(m.Ef) and np.isnan(m.flipped) and np.isfinite(m.Q)


def test_degenerate_faces_give_finite_metrics():
    V, F = icosphere(1)
    U = V.copy()
    U[F[0, 1]] = U[F[0, 0]]  # collapse one edge: two zero-area faces
    m = compute_metrics(V, U, F)
    assert all(np.isfinite(getattr(m, k)) for k in ("Eo_deg", "Ef", "Q", "mean_dist"))
