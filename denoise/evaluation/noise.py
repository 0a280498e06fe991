"""Seeded noise models (paper Eqs. 18-19 and the readings of METHOD.md).

``sigma = level * mean_edge_length`` of the clean mesh.  The same ``(V, F, level,
model, seed)`` gives the same noisy mesh in the API, the CLI and the GUI, because they
all call :func:`add_noise`.
"""

from __future__ import annotations

import numpy as np

from carpal_denoise.mesh.topology import Topology, vertex_normals
from carpal_denoise.mesh.validate import MeshError, as_mesh

__all__ = ["NOISE_MODELS", "add_noise", "noise_sigma"]

NOISE_MODELS = {
    "normal": "scalar N(0,1) times sigma along the clean unit vertex normal (the paper's text)",
    "hadamard": "3-vector N(0,1) Hadamard-multiplied with the clean unit normal (Eq. 19 as printed)",
    "gaussian": "isotropic 3-vector N(0, sigma^2)",
    "impulsive": "a random fraction of vertices moved by N(0,1) times sigma along the normal",
}


def noise_sigma(V: np.ndarray, F: np.ndarray, level: float, *, topology: Topology | None = None) -> float:
    """``level`` times the mean edge length of ``(V, F)`` (Eq. 18)."""
    topo = topology if topology is not None else Topology(F, len(V))
    return float(level) * topo.mean_edge_length(V)


def add_noise(
    V,
    F,
    level: float,
    *,
    model: str = "normal",
    seed: int = 0,
    impulsive_fraction: float = 0.1,
    topology: Topology | None = None,
) -> np.ndarray:
    """Return a noisy copy of the vertices.

    Parameters
    ----------
    V : array_like, shape (n, 3)
        Clean vertices.
    F : array_like, shape (m, 3)
        Triangles, used for normals and the mean edge length.
    level : float
        Noise standard deviation as a multiple of the mean edge length (>= 0).
    model : {'normal', 'hadamard', 'gaussian', 'impulsive'}
        See :data:`NOISE_MODELS`.
    seed : int
        Seed of ``numpy.random.default_rng``.  Every model draws its numbers in a
        fixed order, so a seed fully determines the result.
    impulsive_fraction : float
        Share of vertices displaced by the ``impulsive`` model.

    Returns
    -------
    numpy.ndarray, shape (n, 3)
        New vertex array; ``V`` is not modified.  Unreferenced vertices have no normal
        and are not moved by the normal-based models.
    """
    V, F = as_mesh(V, F)
    if model not in NOISE_MODELS:
        raise MeshError(f"unknown noise model {model!r}; choose from {', '.join(NOISE_MODELS)}")
    level = float(level)
    if not np.isfinite(level) or level < 0:
        raise MeshError(f"noise level must be a finite number >= 0, got {level}")
    if not 0.0 <= impulsive_fraction <= 1.0:
        raise MeshError(f"impulsive fraction must lie in [0, 1], got {impulsive_fraction}")
    rng = np.random.default_rng(int(seed))
    sigma = noise_sigma(V, F, level, topology=topology)
    n = len(V)
    if model == "gaussian":
        return V + sigma * rng.standard_normal((n, 3))
    N = vertex_normals(V, F)
    if model == "hadamard":
        return V + sigma * rng.standard_normal((n, 3)) * N
    eta = rng.standard_normal(n)
    if model == "impulsive":
        hit = rng.random(n) < impulsive_fraction
        eta = np.where(hit, eta, 0.0)
    return V + sigma * eta[:, None] * N
