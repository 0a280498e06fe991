"""Mesh validation, the input-error type and the mesh report.

Everything here takes plain arrays: ``V`` of shape ``(n, 3)`` float64 and ``F`` of
shape ``(m, 3)`` int64.  Nothing is ever modified in place.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

__all__ = ["MeshError", "MeshWarning", "MeshReport", "as_mesh", "mesh_report"]


class MeshWarning(UserWarning):
    """A file was read with a change the user should know of (e.g. polygons split)."""


class MeshError(ValueError):
    """Bad input: a file or array that does not describe a usable triangle mesh.

    The message is one line that says what was wrong and where; the CLI prints it as
    ``error: <message>`` and exits with status 2.
    """


def as_mesh(V, F, *, allow_empty_faces: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Validate and convert a vertex and a face array.

    Parameters
    ----------
    V : array_like, shape (n, 3)
        Vertex coordinates; converted to C-contiguous float64.
    F : array_like, shape (m, 3)
        Triangle vertex indices; converted to C-contiguous int64.
    allow_empty_faces : bool, optional
        Accept ``m == 0`` (a point set).  Off by default: every method needs faces.

    Returns
    -------
    V, F : numpy.ndarray
        New arrays (or the inputs themselves when they already had the right dtype,
        layout and content; they are never modified).

    Raises
    ------
    MeshError
        When a shape is wrong, a coordinate is not finite or an index is out of range.
    """
    V = np.asarray(V)
    F = np.asarray(F)
    if V.ndim != 2 or V.shape[1] != 3:
        raise MeshError(f"V should have shape (n, 3), shape is {V.shape}")
    if F.ndim != 2 or F.shape[1] != 3:
        if F.size == 0 and allow_empty_faces:
            F = F.reshape(0, 3)
        else:
            raise MeshError(f"F should have shape (m, 3), shape is {F.shape}")
    if V.shape[0] == 0:
        raise MeshError("the mesh has no vertices")
    if F.shape[0] == 0 and not allow_empty_faces:
        raise MeshError("the mesh has no faces")
    if not np.issubdtype(V.dtype, np.number) or np.issubdtype(V.dtype, np.complexfloating):
        raise MeshError(f"V should hold real numbers, dtype is {V.dtype}")
    if not (np.issubdtype(F.dtype, np.integer)):
        if np.issubdtype(F.dtype, np.floating) and np.all(np.mod(F, 1) == 0):
            pass
        else:
            raise MeshError(f"F should hold integer indices, dtype is {F.dtype}")
    V = np.ascontiguousarray(V, dtype=np.float64)
    F = np.ascontiguousarray(F, dtype=np.int64)
    if not np.isfinite(V).all():  # one pass over V; rows only to name the first bad one
        bad = ~np.isfinite(V).all(axis=1)
        i = int(np.flatnonzero(bad)[0])
        raise MeshError(f"{int(bad.sum())} vertices have NaN or infinite coordinates (first: vertex {i})")
    if F.size:
        lo, hi = int(F.min()), int(F.max())
        if lo < 0 or hi >= V.shape[0]:
            j = int(np.flatnonzero((F < 0).any(axis=1) | (F >= V.shape[0]).any(axis=1))[0])
            raise MeshError(
                f"face {j} has vertex index {F[j].tolist()} outside 0..{V.shape[0] - 1}"
            )
    return V, F


@dataclass(frozen=True)
class MeshReport:
    """Counts and sizes that tell whether a mesh is fit for denoising."""

    vertices: int
    faces: int
    unreferenced_vertices: int
    degenerate_faces: int
    duplicate_faces: int
    edges: int
    boundary_edges: int
    non_manifold_edges: int
    components: int
    manifold_patches: int
    mean_edge_length: float
    bbox_min: tuple[float, float, float]
    bbox_max: tuple[float, float, float]
    bbox_diagonal: float
    closed: bool

    def as_dict(self) -> dict:
        return asdict(self)

    def lines(self) -> list[str]:
        """Human-readable ``name: value`` lines, in a fixed order."""
        out = []
        for key, value in self.as_dict().items():
            if isinstance(value, float):
                value = f"{value:.6g}"
            elif isinstance(value, tuple):
                value = "(" + ", ".join(f"{x:.6g}" for x in value) + ")"
            out.append(f"{key.replace('_', ' ')}: {value}")
        return out


def mesh_report(V, F) -> MeshReport:
    """Describe a triangle mesh: size, defects, components and scale.

    A face is degenerate when two of its indices coincide or its area is below
    ``1e-12`` times the squared mean edge length.  An edge is a boundary edge when one
    face uses it, non-manifold when three or more do.  Components count vertices
    connected through faces; unreferenced vertices count one component each.  Manifold
    patches count faces connected across edges that exactly two faces share, i.e. the
    pieces left after cutting at non-manifold edges (a mesh with a bow-tie vertex or a
    fin is one component but several patches).
    """
    from carpal_denoise.mesh.topology import Topology, face_areas

    V, F = as_mesh(V, F, allow_empty_faces=True)
    topo = Topology(F, len(V))
    use = topo.edge_face_count
    mean_edge = topo.mean_edge_length(V)
    areas = face_areas(V, F)
    repeated = (F[:, 0] == F[:, 1]) | (F[:, 1] == F[:, 2]) | (F[:, 0] == F[:, 2])
    degenerate = repeated | (areas <= 1e-12 * max(mean_edge, 1e-300) ** 2)
    sorted_faces = np.sort(F, axis=1)
    duplicates = len(F) - len(np.unique(sorted_faces, axis=0)) if len(F) else 0
    lo, hi = V.min(axis=0), V.max(axis=0)
    boundary = int((use == 1).sum())
    non_manifold = int((use > 2).sum())
    return MeshReport(
        vertices=len(V),
        faces=len(F),
        unreferenced_vertices=int((~topo.referenced).sum()),
        degenerate_faces=int(degenerate.sum()),
        duplicate_faces=int(duplicates),
        edges=len(topo.edges),
        boundary_edges=boundary,
        non_manifold_edges=non_manifold,
        components=topo.n_components,
        manifold_patches=_manifold_patches(topo),
        mean_edge_length=float(mean_edge),
        bbox_min=tuple(float(x) for x in lo),
        bbox_max=tuple(float(x) for x in hi),
        bbox_diagonal=float(np.linalg.norm(hi - lo)),
        closed=bool(len(F) > 0 and boundary == 0 and non_manifold == 0),
    )


def _manifold_patches(topo) -> int:
    """Connected pieces of the faces across edges shared by exactly two faces."""
    from scipy.sparse.csgraph import connected_components

    if topo.n_faces == 0:
        return 0
    incidence = topo.face_edge_incidence[:, topo.edge_face_count == 2]
    return int(connected_components(incidence @ incidence.T, directed=False)[0])
