"""The fast path of method ``ours`` against the plain reference of Algorithm 1.

:mod:`carpal_denoise.method.reference` is written to be read beside the paper (one
function per equation, Sinkhorn--Knopp sweeps, textbook CG); the fast path uses
Knight--Ruiz, block CG, reordered graphs and buffers.  Both must give the same
``paper`` preset result on real bones and on small generated meshes.
"""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp
from conftest import icosphere, shared_mesh

from carpal_denoise import add_noise
from carpal_denoise.mesh.io import default_mesh_path, read_mesh
from carpal_denoise.method import reference
from carpal_denoise.method.algorithm import denoise as fast_denoise


def _compare(N, F, *, rtol, moved, **params):
    fast_params = {("bandwidth" if k == "h" else k): v for k, v in params.items()}
    U, info = fast_denoise(N, F, preset="paper", **fast_params)
    R = reference.denoise(N, F, **params)
    scale = np.abs(N).max()
    assert np.abs(U - N).max() > moved * scale  # it moved: the comparison means something
    assert np.abs(U - R).max() <= rtol * scale
    return U, R


@pytest.mark.data
@pytest.mark.slow
@pytest.mark.parametrize("name", ["bones/right_capitate.ply", "bones/ControlSample1_R_Lunate.ply"])
def test_paper_preset_equals_the_reference_on_real_bones(name):
    V, F = read_mesh(shared_mesh(name))
    N = add_noise(V, F, 0.5, seed=0)
    # the paper's own tolerances (1e-10 for the balancing and CG) on both sides
    _compare(N, F, rtol=2e-9, moved=1e-4)


@pytest.mark.slow
def test_paper_preset_equals_the_reference_on_the_embedded_bone():
    V, F = read_mesh(default_mesh_path())
    N = add_noise(V, F, 0.5, seed=1)
    _compare(N, F, rtol=1e-11, moved=1e-4, sinkhorn_tol=1e-13, cg_tol=1e-13)


@pytest.mark.parametrize("params", [
    {},
    {"bandwidth_rule": "mean-edge", "rhs": "previous"},
    {"bandwidth_rule": "mean", "self_loops": False, "alpha": 0.5, "beta": 3.0},
    {"bandwidth_rule": "median", "rhs": "previous", "alpha": 0.0, "beta": 4.0, "outer_iterations": 3},
    {"h": 0.1, "outer_iterations": 2},
])
def test_options_equal_the_reference_on_a_generated_mesh(params):
    V, F = icosphere(3)
    N = add_noise(V, F, 0.5, model="gaussian", seed=1)
    _compare(N, F, rtol=2e-9, moved=1e-3, **params)
    _compare(N, F, rtol=1e-11, moved=1e-3, sinkhorn_tol=1e-13, cg_tol=1e-13, **params)


def test_an_isolated_vertex_stays_and_the_rest_matches():
    V, F = icosphere(2)
    N = add_noise(V, F, 0.5, model="gaussian", seed=2)
    N = np.vstack([N[:5], [[3.0, 3.0, 3.0]], N[5:]])
    F = np.where(F >= 5, F + 1, F)  # vertex 5 is in no triangle
    U, R = _compare(N, F, rtol=2e-9, moved=1e-3)
    assert np.array_equal(R[5], N[5]) and np.array_equal(U[5], N[5])


def test_the_reference_steps_do_what_their_equations_say():
    V, F = icosphere(2)
    N = add_noise(V, F, 0.4, model="gaussian", seed=3)
    E = reference.edges_of(F)
    n = len(N)
    assert len(E) == 3 * len(F) // 2  # a closed triangle mesh
    s = reference.similarity(N, E, 0.1)
    K = reference.kernel_matrix(s, E, n)
    assert abs(K - K.T).max() == 0 and np.allclose(K.diagonal(), 1.0)  # Eq. 11, K_ii = 1
    x = reference.balance(K, tol=1e-13)
    assert np.abs(x * (K @ x) - 1).max() <= 1e-13  # Eq. 12
    L = reference.laplacian(K, x)
    W = sp.identity(n) - L
    assert np.abs(W.sum(axis=0) - 1).max() < 1e-12 and np.abs(W.sum(axis=1) - 1).max() < 1e-12
    d = reference.weighted_degree(s, E, n)
    assert np.allclose(d, np.asarray(K.sum(axis=1)).ravel() - 1.0)
    a, b = reference.data_and_smoothness_weights(d)
    assert (a, b) == (1 / d.min(), 1 / d.max())
    u = reference.solve_step(L, a, b, N, N, rtol=1e-13)
    I = sp.identity(n)
    # Eq. 16 holds, and so does the gradient of Eq. 14 being zero (Eq. 15)
    lhs, rhs = (I + (a + b) * L) @ u, (I + a * L) @ N
    assert np.abs(lhs - rhs).max() <= 1e-11 * np.abs(rhs).max()
    grad = -2 * (I + a * L) @ (N - u) + 2 * b * (L @ u)
    assert np.abs(grad).max() <= 1e-9 * np.abs(N).max()
