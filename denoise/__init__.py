"""carpal-denoise core: the paper's denoiser, noise, metrics and mesh I/O.

numpy and scipy only at import time: no Qt, VTK or open3d is loaded by ``import
denoise`` (a test checks ``sys.modules``).
"""

from .geometry import Topology, face_areas, face_normals, vertex_normals
from .mesh import MeshError, MeshReport, as_mesh, mesh_report
from .metrics import Metrics, compute_metrics
from .noise import NOISE_MODELS, add_noise
from .registry import Method, Param, Progress, Result, all_methods, get_method, register

__version__ = "0.1.0"

__all__ = [
    "Topology",
    "face_areas",
    "face_normals",
    "vertex_normals",
    "MeshError",
    "MeshReport",
    "as_mesh",
    "mesh_report",
    "Metrics",
    "compute_metrics",
    "NOISE_MODELS",
    "add_noise",
    "Method",
    "Param",
    "Progress",
    "Result",
    "all_methods",
    "get_method",
    "register",
]
