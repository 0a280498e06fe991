"""Open3D's Laplacian and Taubin smoothing (methods ``laplacian`` and ``taubin``).

These are the real ``open3d.geometry.TriangleMesh.filter_smooth_laplacian`` and
``filter_smooth_taubin`` calls, with the parameters under Open3D's own names.  Open3D's
Laplacian uses inverse-distance weights ``w_n = 1 / (||v - v_n|| + 1e-12)`` over the
triangle adjacency; one Taubin iteration is a ``lambda_filter`` pass followed by a ``mu``
pass.  ``open3d`` is imported inside the functions only, so importing this module (and
the registry) does not load it.

Defaults (measured on the ControlSample1 CT bones at 0.5 noise, ``docs/carpal_denoise.baselines.md``):
``laplacian`` keeps Open3D's ``lambda_filter=0.5`` with 12 iterations (the error minimum;
more iterations over-smooth).  ``taubin`` uses ``lambda_filter=0.9, mu=-0.93`` with 25
iterations: with Open3D's inverse-distance weights, long runs (e.g. 100 iterations at
0.7/-0.73, which reach the same error) collapse a few short edges into slivers (mean
``Q`` in the 1e5 range), while this setting reaches about the same error with no face of
``Q > 10``.

The iterations are run in a few chunks, each a call of the same Open3D filter on the
previous chunk's output, so that the GUI gets progress and can stop between chunks; the
result equals one call with all iterations (tested).
"""

from __future__ import annotations

import numpy as np

from carpal_denoise.registry import Method, Param, Progress

__all__ = ["laplacian", "taubin"]

_CHUNKS = 10


def _o3d_mesh(V: np.ndarray, F: np.ndarray):
    import open3d as o3d

    return o3d.geometry.TriangleMesh(
        o3d.utility.Vector3dVector(np.ascontiguousarray(V, dtype=np.float64)),
        o3d.utility.Vector3iVector(np.ascontiguousarray(F, dtype=np.int32)),
    )


def _chunks(total: int) -> list[int]:
    """Split ``total`` iterations into at most ``_CHUNKS`` nearly equal positive parts."""
    k = max(1, min(_CHUNKS, total))
    base, extra = divmod(total, k)
    return [base + (1 if i < extra else 0) for i in range(k)]


def _run(V, F, call, number_of_iterations: int, label: str):
    """Apply ``call(mesh, iterations)`` in chunks; yield progress; return ``(U, info)``."""
    mesh = _o3d_mesh(V, F)
    done = 0
    for part in _chunks(int(number_of_iterations)):
        mesh = call(mesh, part)
        done += part
        yield Progress(done / number_of_iterations, f"{label} {done}/{number_of_iterations}", done)
    U = np.array(mesh.vertices, dtype=np.float64)
    # Open3D leaves unreferenced vertices in place; guard against any non-finite row
    # (e.g. coincident vertices with 1e-12-regularised weights) by keeping the input.
    bad = ~np.isfinite(U).all(axis=1)
    if bad.any():
        U[bad] = V[bad]
    return U, {"iterations": int(number_of_iterations), "non_finite_restored": int(bad.sum())}


def laplacian(V, F, *, topology, number_of_iterations, lambda_filter):
    """Open3D Laplacian smoothing, as a registry generator.

    Parameters
    ----------
    V : numpy.ndarray, shape (n, 3)
        Noisy vertices (not modified).
    F : numpy.ndarray, shape (m, 3)
        Faces.
    topology : carpal_denoise.mesh.topology.Topology
        Unused (Open3D builds its own adjacency); accepted for the registry interface.
    number_of_iterations : int
        Open3D's ``number_of_iterations``.
    lambda_filter : float
        Open3D's ``lambda_filter``: step towards the weighted neighbour mean.

    Yields
    ------
    Progress
        After each chunk of iterations.

    Returns
    -------
    U : numpy.ndarray, shape (n, 3)
    info : dict
        ``iterations``.

    Examples
    --------
    >>> from carpal_denoise.registry import get_method
    >>> result = get_method("laplacian").run(V, F, number_of_iterations=5)  # doctest: +SKIP
    """
    import open3d as o3d

    scope = o3d.geometry.FilterScope.Vertex

    def call(mesh, k):
        return mesh.filter_smooth_laplacian(
            number_of_iterations=k, lambda_filter=float(lambda_filter), filter_scope=scope
        )

    return (yield from _run(V, F, call, number_of_iterations, "laplacian"))


def taubin(V, F, *, topology, number_of_iterations, lambda_filter, mu):
    """Open3D Taubin (lambda|mu) smoothing, as a registry generator.

    Parameters
    ----------
    V : numpy.ndarray, shape (n, 3)
        Noisy vertices (not modified).
    F : numpy.ndarray, shape (m, 3)
        Faces.
    topology : carpal_denoise.mesh.topology.Topology
        Unused; accepted for the registry interface.
    number_of_iterations : int
        Open3D's ``number_of_iterations`` (each is a lambda pass and a mu pass).
    lambda_filter : float
        Shrinking step, > 0.
    mu : float
        Inflating step, < 0 with ``|mu| > lambda_filter``.

    Returns
    -------
    U : numpy.ndarray, shape (n, 3)
    info : dict
        ``iterations``.
    """
    import open3d as o3d

    scope = o3d.geometry.FilterScope.Vertex

    def call(mesh, k):
        return mesh.filter_smooth_taubin(
            number_of_iterations=k,
            lambda_filter=float(lambda_filter),
            mu=float(mu),
            filter_scope=scope,
        )

    return (yield from _run(V, F, call, number_of_iterations, "taubin"))


_ITER_HELP = "Open3D number_of_iterations (each a pass over all vertices)"

LAPLACIAN = Method(
    name="laplacian",
    label="Laplacian (Open3D)",
    summary="Open3D filter_smooth_laplacian: inverse-distance-weighted Laplacian smoothing.",
    iterate=laplacian,
    params=(
        Param("number_of_iterations", 12, 1, 500, kind="int", scale="log", help=_ITER_HELP),
        Param("lambda_filter", 0.5, 0.01, 1.0, help="step towards the neighbour mean per pass"),
    ),
    reference="open3d.geometry.TriangleMesh.filter_smooth_laplacian; Vollmer et al. 1999",
)

TAUBIN = Method(
    name="taubin",
    label="Taubin (Open3D)",
    summary="Open3D filter_smooth_taubin: alternating shrink (lambda) and inflate (mu) passes.",
    iterate=taubin,
    params=(
        Param("number_of_iterations", 25, 1, 1000, kind="int", scale="log", help=_ITER_HELP),
        Param("lambda_filter", 0.9, 0.01, 1.0, help="shrinking step of each iteration"),
        Param("mu", -0.93, -1.0, -0.01, help="inflating step (negative, |mu| > lambda)"),
    ),
    reference="open3d.geometry.TriangleMesh.filter_smooth_taubin; Taubin 1995",
)
