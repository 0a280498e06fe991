import numpy as np
from conftest import grid_plane, icosphere

from carpal_denoise.mesh.topology import Topology, face_areas, face_normals, triangle_quality, vertex_normals
from carpal_denoise.mesh.validate import mesh_report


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
    # the face and its duplicate come off alone: they share all three edges with a third face
    assert r.manifold_patches == 4
    assert not r.closed


def test_manifold_patches_split_a_bow_tie_and_a_fin():
    V, F = icosphere(1)
    apex = int(F[0, 0])  # a second sphere sharing one vertex: a bow-tie vertex
    V2 = np.vstack([V, V + 2 * (V[apex] - V.mean(0))])
    F2 = np.vstack([F, np.where(F == apex, apex, F + len(V))])
    r = mesh_report(V2, F2)
    # the second copy of the apex is left unreferenced (a component of its own)
    assert r.components == 2 and r.unreferenced_vertices == 1 and r.non_manifold_edges == 0
    assert r.manifold_patches == 2
    fin = np.vstack([V, [[3.0, 3.0, 3.0]]])  # a third face on one edge: a fin
    F3 = np.vstack([F, [[F[0, 0], F[0, 1], len(V)]]])
    r = mesh_report(fin, F3)
    assert r.components == 1 and r.non_manifold_edges == 1
    assert r.manifold_patches == 2  # the fin comes off; the sphere holds via its other edges
