"""Error and quality metrics (paper Eqs. 20-22 and the extras of METHOD.md).

All metrics compare a result ``U`` with a clean ``V`` that share the face array ``F``.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from carpal_denoise.mesh.topology import (
    Topology,
    _corner_quality,
    _unit,
    face_areas,
    face_normals,
    for_blocks,
    triangle_quality,
)
from carpal_denoise.mesh.validate import MeshError

__all__ = [
    "Metrics",
    "compute_metrics",
    "face_angle_error",
    "face_normal_error",
    "mean_quality",
    "vertex_distance",
    "signed_volume",
]

METRIC_NAMES = ("Eo_deg", "Ef", "Q", "mean_dist", "hausdorff", "volume_change", "flipped")


def face_angle_error(V: np.ndarray, U: np.ndarray, F: np.ndarray, *,
                     clean_normals: np.ndarray | None = None) -> np.ndarray:
    """Angle in degrees between clean and result unit face normals, per face ``(m,)``.

    A degenerate face (zero normal) on either side counts as 90 degrees.
    ``clean_normals`` are ``face_normals(V, F)`` when the caller keeps them.
    """
    NV = face_normals(V, F) if clean_normals is None else clean_normals
    return _angles(NV, face_normals(U, F))


def _angles(NV: np.ndarray, NU: np.ndarray) -> np.ndarray:
    c = np.einsum("ij,ij->i", NV, NU)
    return np.degrees(np.arccos(np.clip(c, -1.0, 1.0)))


def face_normal_error(V: np.ndarray, U: np.ndarray, F: np.ndarray) -> float:
    """``Ef``: area-weighted mean of ``|n(t) - n(t_hat)|`` with the result's areas (Eq. 21)."""
    return _normal_error(face_normals(V, F), face_normals(U, F), face_areas(U, F))


def _normal_error(NV: np.ndarray, NU: np.ndarray, area: np.ndarray) -> float:
    return _weighted_mean(np.linalg.norm(NV - NU, axis=1), area)


def _weighted_mean(diff: np.ndarray, area: np.ndarray) -> float:
    total = area.sum()
    if total <= 0:
        return float(diff.mean())
    return float((area * diff).sum() / total)


def mean_quality(U: np.ndarray, F: np.ndarray) -> float:
    """``Q``: mean circumradius / shortest edge over the faces of ``U`` (Eq. 22).

    Faces with zero area are left out (their ratio is infinite); if all are, ``inf``.
    """
    return _mean_finite(triangle_quality(U, F))


def _mean_finite(q: np.ndarray) -> float:
    q = q[np.isfinite(q)]
    return float(q.mean()) if len(q) else float("inf")


def vertex_distance(V: np.ndarray, U: np.ndarray) -> np.ndarray:
    """Euclidean distance of each result vertex to its clean position ``(n,)``."""
    return np.linalg.norm(U - V, axis=1)


def signed_volume(V: np.ndarray, F: np.ndarray) -> float:
    """Signed enclosed volume by the divergence theorem (meaningful for closed meshes)."""
    v0, v1, v2 = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
    return float(np.einsum("ij,ij->i", v0, np.cross(v1, v2)).sum() / 6.0)


@dataclass(frozen=True)
class Metrics:
    """One row of the metric table.  ``nan`` marks a value that does not apply."""

    Eo_deg: float
    Ef: float
    Q: float
    mean_dist: float
    hausdorff: float
    volume_change: float
    flipped: int | float  # a count; nan without ground truth

    def as_dict(self) -> dict:
        return asdict(self)


def compute_metrics(
    V_clean, U, F, *, topology: Topology | None = None, closed: bool | None = None
) -> Metrics:
    """All metrics of a result against its clean mesh.

    Parameters
    ----------
    V_clean : numpy.ndarray, shape (n, 3) or None
        Clean vertices.  ``None`` (a real scan, no ground truth): only ``Q`` is
        computed and every other value is ``nan``.
    U : numpy.ndarray, shape (n, 3)
        Result vertices.
    F : numpy.ndarray, shape (m, 3)
        Faces shared by both.
    closed : bool, optional
        Whether the volume is meaningful; derived from ``topology`` (no boundary or
        non-manifold edge) when not given.

    Returns
    -------
    Metrics
        ``Eo_deg`` mean face-normal angle in degrees; ``Ef`` Eq. 21; ``Q`` Eq. 22;
        ``mean_dist`` and ``hausdorff`` the mean and max vertex distance divided by
        the clean bounding-box diagonal; ``volume_change`` relative, closed meshes
        only; ``flipped`` faces whose normal turned by more than 90 degrees.
    """
    U = np.asarray(U, dtype=np.float64)
    F = np.asarray(F, dtype=np.int64)
    nan = float("nan")
    V = None
    if V_clean is not None:
        V = np.asarray(V_clean, dtype=np.float64)
        if V.shape != U.shape:
            raise MeshError(f"clean mesh has shape {V.shape}, result has shape {U.shape}")
        if closed is None:
            topo = topology if topology is not None else Topology(F, len(V))
            closed = bool(np.all(topo.edge_face_count == 2))
    faces = _face_terms(V, U, F, volume=bool(closed))
    Q = _mean_finite(faces["quality"])
    if V is None:
        return Metrics(nan, nan, Q, nan, nan, nan, nan)
    angles = faces["angle"]
    dist = vertex_distance(V, U)
    diag = float(np.linalg.norm(V.max(axis=0) - V.min(axis=0))) or 1.0
    vol_change = nan
    if closed:
        v0 = float(faces["volume_clean"].sum() / 6.0)
        if v0 != 0:
            vol_change = (float(faces["volume"].sum() / 6.0) - v0) / abs(v0)
    return Metrics(
        Eo_deg=float(angles.mean()),
        Ef=_weighted_mean(faces["normal_diff"], faces["area"]),
        Q=Q,
        mean_dist=float(dist.mean() / diag),
        hausdorff=float(dist.max() / diag),
        volume_change=float(vol_change),
        flipped=int((angles > 90.0).sum()),
    )


def _face_terms(V: np.ndarray | None, U: np.ndarray, F: np.ndarray, *, volume: bool) -> dict:
    """Per-face terms of the metrics, computed in blocks of faces.

    Each value is what the whole-array formulas of this module give (every face's terms
    are computed from its own corners only, by the same operations), so the metrics
    reduce these arrays exactly as before; a block's corner coordinates are gathered
    once and shared by every term (blocks of
    :func:`~carpal_denoise.mesh.topology.for_blocks`).  ``V`` None: the quality alone.
    """
    m = len(F)
    keys = ["quality"] + (["angle", "normal_diff", "area"] if V is not None else [])
    keys += ["volume", "volume_clean"] if V is not None and volume else []
    out = {k: np.empty(m) for k in keys}

    def block(lo: int, hi: int) -> None:
        f = F[lo:hi]
        sl = slice(lo, hi)
        u0, u1, u2 = (np.take(U, f[:, k], axis=0) for k in range(3))
        CU = np.cross(u1 - u0, u2 - u0)  # as _cross(U, F)
        out["quality"][sl] = _corner_quality(u0, u1, u2, CU)
        if V is None:
            return
        v0, v1, v2 = (np.take(V, f[:, k], axis=0) for k in range(3))
        NV, NU = _unit(np.cross(v1 - v0, v2 - v0)), _unit(CU)
        out["angle"][sl] = _angles(NV, NU)
        out["normal_diff"][sl] = np.linalg.norm(NV - NU, axis=1)
        out["area"][sl] = 0.5 * np.linalg.norm(CU, axis=1)
        if volume:
            out["volume"][sl] = np.einsum("ij,ij->i", u0, np.cross(u1, u2))
            out["volume_clean"][sl] = np.einsum("ij,ij->i", v0, np.cross(v1, v2))

    for_blocks(m, block)
    return out
