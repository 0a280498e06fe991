import numpy as np
from conftest import grid_plane, icosphere

from denoise.geometry import Topology, face_areas, face_normals, triangle_quality, vertex_normals
from denoise.mesh import mesh_report


def test_topology_counts_on_closed_sphere():
    V, F = icosphere(2)
    t = Topology(F, len(V))
    assert len(t.edges) == 3 * len(F) // 2
    assert np.all(t.edge_face_count == 2)
    assert len(V) - len(t.edges) + len(F) == 2  # Euler characteristic of a sphere
    A = t.adjacency
    assert (A != A.T).nnz == 0
    # .data maps each stored entry back to its edge
    rows = np.repeat(np.arange(len(V)), np.diff(A.indptr))
    e = t.edges[A.data]
    assert np.all(np.sort(np.stack([rows, A.indices], 1), axis=1) == e)
    assert len(t.face_adjacency_edge) == len(t.edges)


def test_plane_boundary_and_normals():
    V, F = grid_plane(5)
    t = Topology(F, len(V))
    assert int((t.edge_face_count == 1).sum()) == 4 * 4
    N = face_normals(V, F)
    assert np.allclose(np.abs(N[:, 2]), 1.0)
    assert np.isclose(face_areas(V, F).sum(), 1.0)
    assert np.allclose(np.abs(vertex_normals(V, F)[:, 2]), 1.0)


def test_equilateral_quality_is_inverse_sqrt3():
    V = np.array([[0, 0, 0], [1, 0, 0], [0.5, np.sqrt(3) / 2, 0]], float)
    assert np.isclose(triangle_quality(V, np.array([[0, 1, 2]]))[0], 1 / np.sqrt(3))
    # right isosceles: R = hypotenuse/2 = sqrt(2)/2, shortest edge 1
    V = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], float)
    assert np.isclose(triangle_quality(V, np.array([[0, 1, 2]]))[0], np.sqrt(2) / 2)


def test_report_on_awkward_mesh():
    V, F = icosphere(1)
    V2 = np.vstack([V, V + 5, [[9, 9, 9]]])  # two spheres and an isolated vertex
    F2 = np.vstack([F, F + len(V), F[:1]])  # and one duplicate face
    r = mesh_report(V2, F2)
    assert r.components == 3
    assert r.unreferenced_vertices == 1
    assert r.duplicate_faces == 1
    assert r.non_manifold_edges == 3  # the duplicated face's edges are used three times
    assert not r.closed
