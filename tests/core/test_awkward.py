"""Awkward but valid meshes through every registered method: shape kept, output finite."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import grid_plane, icosphere, shared_mesh

from carpal_denoise.evaluation.noise import add_noise
from carpal_denoise.mesh.io import read_mesh
from carpal_denoise.registry import all_methods

METHODS = [m.name for m in all_methods()]


def _isolated():
    V, F = icosphere(2)
    return np.vstack([V, [[3.0, 3.0, 3.0], [4.0, 0.0, 0.0]]]), F


def _components():
    V, F = icosphere(2)
    W, G = grid_plane(6)
    return np.vstack([V, V * 0.5 + 4.0, W - 3.0]), np.vstack([F, F + len(V), G + 2 * len(V)])


def _degenerate_and_duplicate():
    V, F = icosphere(2)
    V = V.copy()
    V[F[0, 1]] = V[F[0, 0]]  # a zero-length edge: two zero-area faces
    extra = np.array([[F[5, 0], F[5, 0], F[5, 1]]])  # a face naming one vertex twice
    return V, np.vstack([F, F[10:14], extra])  # and four duplicated faces


def _valence_two():
    # a fan of thin triangles around a tip, plus a strip vertex shared by only two faces
    V, F = grid_plane(5)
    tip = len(V)
    V = np.vstack([V, [[0.5, 1.3, 0.0]]])
    F = np.vstack([F, [[20, 21, tip]], [[21, 22, tip]]])
    return V, F


def _nonmanifold_edge():
    V, F = icosphere(1)
    e = F[0, :2]
    fin = len(V)
    V = np.vstack([V, V[e].mean(0) * 1.5])
    return V, np.vstack([F, [[e[0], e[1], fin]]])  # an edge shared by three faces


def _bow_tie():
    V, F = grid_plane(4)
    W = V.copy()
    W[:, :2] = -W[:, :2]  # a second sheet touching the first at the origin only
    F2 = F + len(V)
    merged = np.vstack([V, W])
    F2[F2 == len(V)] = 0  # weld the two sheets' corner vertices: a bow-tie vertex
    return merged, np.vstack([F, F2])


CASES = {
    "isolated_vertices": _isolated,
    "several_components": _components,
    "degenerate_and_duplicate_faces": _degenerate_and_duplicate,
    "valence_two": _valence_two,
    "non_manifold_edge": _nonmanifold_edge,
    "bow_tie": _bow_tie,
    "open_boundary": lambda: grid_plane(10),
}


@pytest.mark.parametrize("case", sorted(CASES))
@pytest.mark.parametrize("method", METHODS)
def test_awkward_meshes(method, case):
    V, F = CASES[case]()
    noisy = add_noise(V, F, 0.4, seed=11)
    m = next(x for x in all_methods() if x.name == method)
    result = m.run(noisy, F)
    assert result.U.shape == V.shape
    assert np.isfinite(result.U).all()
    referenced = np.zeros(len(V), bool)
    referenced[F.ravel()] = True
    np.testing.assert_array_equal(result.U[~referenced], noisy[~referenced])  # isolated stay put


@pytest.mark.parametrize("name", ["bones/right_pisiform.ply", "bones/ControlSample1_R_Ulna.ply"])
@pytest.mark.parametrize("method", METHODS)
def test_real_awkward_meshes(method, name):
    """The pisiform has non-manifold edges and a bow-tie vertex; the ulna an open cut."""
    V, F = read_mesh(shared_mesh(name))
    noisy = add_noise(V, F, 0.5, seed=0)
    m = next(x for x in all_methods() if x.name == method)
    result = m.run(noisy, F)
    assert result.U.shape == V.shape and np.isfinite(result.U).all()
