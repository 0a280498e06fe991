"""carpal-denoise: the Salim & Ben Hamza bone-surface denoiser beside classic baselines.

The import root of the project.  This package is the core (numpy and scipy only at
import time: no Qt, VTK, open3d or matplotlib is loaded by ``import carpal_denoise``, a
test checks ``sys.modules``):

``carpal_denoise.mesh``
    validation, topology and file I/O
``carpal_denoise.method``
    the paper's method: kernel, balancing, solve, Algorithm 1 (and a plain reference)
``carpal_denoise.evaluation``
    noise models, metrics, the run-and-measure pipeline
``carpal_denoise.experiments``
    bench (Tables 1-2), tuning, sessions, figures
``carpal_denoise.cli``
    the ``carpal-denoise`` command
``carpal_denoise.registry``
    :class:`Method` and :class:`Param`, found through the entry-point group
    ``carpal_denoise.methods``

Above the core sit ``carpal_denoise.baselines`` (the comparison methods) and
``carpal_denoise.app`` (the Qt viewer, installed with the ``gui`` extra).

Arrays in, arrays out: ``V`` is ``(n, 3) float64`` and ``F`` is ``(m, 3) int64``.

>>> import carpal_denoise as cd                                    # doctest: +SKIP
>>> V, F = cd.read_mesh("bone.ply")
>>> noisy = cd.add_noise(V, F, 0.5, seed=0)
>>> result = cd.get_method("ours").run(noisy, F)
>>> cd.compute_metrics(result.U, F, V).Eo_deg
"""

from carpal_denoise.evaluation.metrics import Metrics, compute_metrics
from carpal_denoise.evaluation.noise import NOISE_MODELS, add_noise
from carpal_denoise.mesh.io import read_mesh, write_mesh
from carpal_denoise.mesh.topology import Topology, face_areas, face_normals, vertex_normals
from carpal_denoise.mesh.validate import MeshError, MeshReport, as_mesh, mesh_report
from carpal_denoise.method.algorithm import OursSolver, denoise
from carpal_denoise.registry import (
    Method,
    Param,
    Progress,
    Result,
    all_methods,
    get_method,
    load_errors,
    register,
)

__version__ = "0.2.0"

__all__ = [
    "read_mesh",
    "write_mesh",
    "add_noise",
    "NOISE_MODELS",
    "compute_metrics",
    "Metrics",
    "get_method",
    "all_methods",
    "register",
    "load_errors",
    "Method",
    "Param",
    "Progress",
    "Result",
    "denoise",
    "OursSolver",
    "Topology",
    "face_areas",
    "face_normals",
    "vertex_normals",
    "MeshError",
    "MeshReport",
    "as_mesh",
    "mesh_report",
]
