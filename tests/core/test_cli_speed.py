"""The faster paths around the method (issue 13, CLI at 618k): each one against a plain
reference, to the last bit, on meshes with every defect the reference handles."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
import scipy.sparse as sp
from conftest import cube, icosphere

from carpal_denoise.evaluation import metrics
from carpal_denoise.evaluation.metrics import compute_metrics
from carpal_denoise.evaluation.noise import add_noise
from carpal_denoise.mesh import topology
from carpal_denoise.mesh.io import default_mesh_path, read_mesh, sharp_mesh_path
from carpal_denoise.mesh.topology import Topology, _cross, _unit, triangle_quality, vertex_normals
from carpal_denoise.method import normals
from carpal_denoise.registry import get_method


def messy_mesh(seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Random triangles: repeated corners, duplicate and reversed faces, non-manifold
    edges, unreferenced vertices and an all-one-vertex face."""
    rng = np.random.default_rng(seed)
    V = rng.standard_normal((70, 3))
    F = rng.integers(0, 60, (400, 3))
    F[::7, 1] = F[::7, 0]
    F = np.concatenate([F, F[:25], F[5:12, [1, 0, 2]], [[3, 3, 3]]])
    return V, F


def meshes():
    V, F = icosphere(2)
    yield "sphere", V, F
    yield "cube", *cube(4)
    yield "sharp block", *read_mesh(sharp_mesh_path())
    yield "messy", *messy_mesh()
    yield "open", V, F[:-9]


# ---------------------------------------------------------------- references
def ref_half_edges(F, n):
    """The edge table as np.unique gives it (the former implementation)."""
    first = np.concatenate([F[:, 0], F[:, 1], F[:, 2]])
    second = np.concatenate([F[:, 1], F[:, 2], F[:, 0]])
    low, high = np.minimum(first, second), np.maximum(first, second)
    key = np.where(low != high, low * n + high, -1)
    uniq, inverse, counts = np.unique(key, return_inverse=True, return_counts=True)
    valid = uniq >= 0
    edges = np.stack([uniq[valid] // n, uniq[valid] % n], 1).astype(np.int64)
    side = inverse.reshape(-1) - int((~valid).sum())
    return edges, side.reshape(3, -1).T, counts[valid]


def ref_face_pairs(topo, kind):
    """Face pairs from the face-by-edge (or face-by-vertex) incidence product."""
    A = topo.face_edge_incidence if kind == "edge" else topo.vertex_faces.T.tocsr()
    C = sp.triu(A @ A.T, k=1).tocoo()
    out = np.stack([C.row, C.col], axis=1).astype(np.int64)
    return out[np.lexsort((out[:, 1], out[:, 0]))]


def ref_guidance(N, areas, topo, ratio=None):
    """guidance_normals by its definition: row minima over the (m, m) patch pattern."""
    B = topo.face_adjacency_vertex
    S, total = B @ (areas[:, None] * N), B @ areas
    length = np.sqrt(np.einsum("ij,ij->i", S, S))  # as guidance_normals rounds it
    spread = 1.0 - np.divide(length, total, out=np.zeros_like(total), where=total > 0)
    best, lowest = np.empty(len(N), np.int64), np.empty(len(N))
    for i in range(len(N)):
        patch = B.indices[B.indptr[i]:B.indptr[i + 1]]
        lowest[i] = spread[patch].min()
        best[i] = patch[spread[patch] == lowest[i]].min()
    if ratio is not None:
        best = np.where(spread <= ratio * lowest + 1e-12, np.arange(len(N)), best)
    return normals._unit(S)[best]  # the unit rows of the method module


def same(a, b) -> bool:
    a, b = np.asarray(a), np.asarray(b)
    return a.dtype == b.dtype and a.shape == b.shape and np.array_equal(a, b)


# ---------------------------------------------------------------- topology
@pytest.mark.parametrize("name, V, F", list(meshes()), ids=[m[0] for m in meshes()])
def test_topology_tables_equal_the_unique_based_reference(name, V, F):
    topo = Topology(F, len(V))
    edges, side, counts = ref_half_edges(topo.F, len(V))
    assert same(topo.edges, edges) and same(topo.edge_face_count, counts)
    assert same(topo.face_edges, side)
    assert same(topo.face_adjacency_edge, ref_face_pairs(topo, "edge"))
    # face_adjacency_vertex also leaves the edge pairs behind: the same array
    other = Topology(F, len(V))
    B = other.face_adjacency_vertex
    assert "face_adjacency_edge" in other.__dict__
    assert same(other.face_adjacency_edge, topo.face_adjacency_edge)
    assert B.has_sorted_indices and np.all(B.data == 1.0)
    Bp = np.stack([np.repeat(np.arange(B.shape[0]), np.diff(B.indptr)), B.indices], 1)
    upper = Bp[Bp[:, 1] > Bp[:, 0]].astype(np.int64)
    assert same(upper, ref_face_pairs(topo, "vertex"))


def test_vertex_normals_equal_add_at_to_the_bit():
    for _, V, F in meshes():
        C = _cross(V, F)
        N = np.zeros_like(V)
        for k in range(3):
            np.add.at(N, F[:, k], C)
        assert same(vertex_normals(V, F), _unit(N))


def test_edgeless_topologies():
    t = Topology(np.array([[0, 0, 0]]), 3)
    assert t.edges.shape == (0, 2) and len(t.edge_face_count) == 0
    assert same(t.face_edges, -np.ones((1, 3), np.int64))
    assert t.face_adjacency_edge.shape == (0, 2)
    t = Topology(np.zeros((0, 3), np.int64), 0)
    assert t.edges.shape == (0, 2) and t.face_adjacency_edge.shape == (0, 2)


# ---------------------------------------------------------------- detector
@pytest.mark.parametrize("name, V, F", list(meshes()), ids=[m[0] for m in meshes()])
def test_guidance_normals_equal_the_patch_definition(name, V, F):
    topo = Topology(F, len(V))
    U = add_noise(V, F, 0.3, seed=2) if name != "messy" else V
    N, A, _ = normals.face_geometry(U, F)
    assert same(normals.guidance_normals(N, A, topo), ref_guidance(N, A, topo))
    assert same(normals.guidance_normals(N, A, topo, ratio=1.5), ref_guidance(N, A, topo, 1.5))


def test_guidance_ties_take_the_lowest_face():
    V, F = cube(3)  # flat sides: many patches of equal (zero) spread
    topo = Topology(F, len(V))
    N, A, _ = normals.face_geometry(V, F)
    assert same(normals.guidance_normals(N, A, topo), ref_guidance(N, A, topo))


def test_auto_choice_frees_only_what_the_detector_built():
    V, F = icosphere(3)
    U = add_noise(V, F, 0.5, seed=0)
    p = get_method("ours").resolve("default")
    topo = Topology(F, len(V))
    kept = topo.vertex_faces  # built before the detector: stays
    assert normals.auto_choice(U, topo, p) == "vertices"
    assert topo.__dict__.get("vertex_faces") is kept
    for name in ("face_adjacency_vertex", "face_adjacency_edge", "face_edges", "face_edge_incidence"):
        assert name not in topo.__dict__
    assert normals.auto_choice(U, topo, p) == "vertices"  # the cached decision


# ---------------------------------------------------------------- metrics
def whole_array_metrics(V, U, F, closed):
    """compute_metrics as the whole-array formulas of METHOD.md (the former code)."""
    CU = _cross(U, F)
    q = triangle_quality(U, F, cross=CU)
    q = q[np.isfinite(q)]
    NV, NU = _unit(_cross(V, F)), _unit(CU)
    angles = np.degrees(np.arccos(np.clip(np.einsum("ij,ij->i", NV, NU), -1.0, 1.0)))
    area = 0.5 * np.linalg.norm(CU, axis=1)
    diff = np.linalg.norm(NV - NU, axis=1)
    dist = np.linalg.norm(U - V, axis=1)
    diag = float(np.linalg.norm(V.max(axis=0) - V.min(axis=0))) or 1.0
    vol = float("nan")
    if closed:
        v0, u0 = metrics.signed_volume(V, F), metrics.signed_volume(U, F)
        vol = (u0 - v0) / abs(v0) if v0 != 0 else vol
    total = area.sum()
    return [float(angles.mean()), float((area * diff).sum() / total) if total > 0 else float(diff.mean()),
            float(q.mean()) if len(q) else float("inf"), float(dist.mean() / diag),
            float(dist.max() / diag), float(vol), int((angles > 90).sum())]


@pytest.mark.parametrize("block", [7, 64, 1 << 16])
def test_blocked_metrics_equal_the_whole_array_formulas(monkeypatch, block):
    monkeypatch.setattr(topology, "BLOCK_ROWS", block)
    for name, V, F in meshes():
        topo = Topology(F, len(V))
        closed = bool(np.all(topo.edge_face_count == 2))
        for U in (add_noise(V, F, 0.4, seed=1), V.copy()):
            U[F[2]] = U[F[2, 0]]  # a collapsed face: infinite quality, left out
            got = list(compute_metrics(V, U, F, topology=topo).as_dict().values())
            want = whole_array_metrics(V, U, F, closed)
            assert all(a == b or (a != a and b != b) for a, b in zip(got, want, strict=True)), name
            assert compute_metrics(None, U, F).Q == want[2]


# ---------------------------------------------------------------- CLI
def test_run_timings_prints_every_phase(tmp_path):
    out = tmp_path / "u.ply"
    proc = subprocess.run(
        [sys.executable, "-m", "carpal_denoise", "run", str(default_mesh_path()), "--noise", "0.5",
         "--quiet", "--timings", "--out", str(out), "--csv", str(tmp_path / "r.csv")],
        capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    lines = proc.stderr.splitlines()
    assert lines[0].split()[:3] == ["phase", "wall", "s"]
    names = [line.rsplit(None, 4)[0] for line in lines[1:-1]]
    assert names == ["start-up", "read + noise", "method ours", "metrics", "write"]
    assert lines[-1].startswith("total")
    walls = [float(line.rsplit(None, 4)[1]) for line in lines[1:-1]]
    # the total is the sum of the unrounded phases; each printed value is rounded to 0.01
    rounding = 0.005 * (len(walls) + 1) + 1e-9
    assert all(w >= 0 for w in walls)
    assert float(lines[-1].split()[1]) == pytest.approx(sum(walls), abs=rounding)
    assert out.exists() and proc.stdout == ""


def test_runtime_memory_settings_are_accepted():
    from carpal_denoise.runtime import keep_freed_memory, release_freed_memory

    code = ("import numpy as np; from carpal_denoise.runtime import no_huge_pages, one_malloc_arena; "
            "from numpy._core import multiarray as m; no_huge_pages(); "
            "print(m._get_madvise_hugepage(), one_malloc_arena())")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    want = "False True" if sys.platform.startswith("linux") else "False False"
    assert proc.returncode == 0 and proc.stdout.strip() == want, proc.stderr
    assert isinstance(release_freed_memory(), bool)
    if sys.platform.startswith("linux"):
        assert keep_freed_memory()
