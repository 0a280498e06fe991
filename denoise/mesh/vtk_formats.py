"""VTK file formats (``.vtk`` legacy, ``.vtp`` XML PolyData) through pyvista.

The only module of the core that imports pyvista/VTK, and only when such a file is read
or written; the import-linter contracts in ``pyproject.toml`` name it.  The callers in
:mod:`carpal_denoise.mesh.io` have checked the header and the destination.
"""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np

from carpal_denoise.mesh.validate import MeshError, MeshWarning

__all__ = ["read_vtk", "write_vtp"]


def _pyvista():
    try:
        import pyvista as pv
    except ImportError:
        raise MeshError(
            "VTK and VTP files need pyvista: pip install 'carpal-denoise[gui]'"
        ) from None
    return pv


def read_vtk(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Vertices and triangles of a VTK/VTP file (polygons split, with a MeshWarning)."""
    pv = _pyvista()
    from vtkmodules.vtkCommonCore import vtkLogger, vtkOutputWindow

    vtkLogger.SetStderrVerbosity(vtkLogger.VERBOSITY_OFF)
    previous = vtkOutputWindow.GetInstance().GetGlobalWarningDisplay()
    vtkOutputWindow.GetInstance().SetGlobalWarningDisplay(0)
    try:
        mesh = pv.read(str(path))
    except Exception as exc:  # VTK readers raise many types
        raise MeshError(f"VTK could not read the file ({type(exc).__name__})") from None
    finally:
        vtkOutputWindow.GetInstance().SetGlobalWarningDisplay(previous)
    if not isinstance(mesh, pv.PolyData):
        mesh = mesh.extract_surface()
    if mesh.n_points == 0:
        raise MeshError("the file holds no points")
    V = np.asarray(mesh.points, dtype=np.float64)
    if mesh.faces.size == 0:
        return V, np.zeros((0, 3), np.int64)
    if not mesh.is_all_triangles:
        tri = mesh.triangulate()
        if tri.n_points != mesh.n_points:
            raise MeshError("triangulating the polygons changed the vertex count")
        warnings.warn(
            f"{path.name}: polygons with more than 3 corners were split into triangles",
            MeshWarning,
            stacklevel=5,
        )
        mesh = tri
    F = np.asarray(mesh.regular_faces, dtype=np.int64)
    return V, F


def write_vtp(path: Path, V: np.ndarray, F: np.ndarray) -> None:
    """Write a binary VTK XML PolyData file at ``path`` (the caller makes it atomic)."""
    pv = _pyvista()
    pv.PolyData.from_regular_faces(V, F).save(str(path), binary=True)
