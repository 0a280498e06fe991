"""Triangle meshes: validation (:mod:`.validate`), topology and geometry
(:mod:`.topology`), and file I/O (:mod:`.io`; VTK formats in :mod:`.vtk_formats`)."""

from carpal_denoise.mesh.io import MeshWarning, read_mesh, write_mesh
from carpal_denoise.mesh.topology import Topology, face_areas, face_normals, vertex_normals
from carpal_denoise.mesh.validate import MeshError, MeshReport, as_mesh, mesh_report

__all__ = [
    "MeshError",
    "MeshReport",
    "MeshWarning",
    "Topology",
    "as_mesh",
    "face_areas",
    "face_normals",
    "mesh_report",
    "read_mesh",
    "vertex_normals",
    "write_mesh",
]
