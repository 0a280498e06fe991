"""The paper's figures for any mesh: Figures 1, 3, 6-8 and 9-13 as PNG files.

* Figure 1 — sparsity pattern of the normalized mesh Laplacian ``L = I - W`` of method
  ``ours`` at its ``paper`` preset (kernel, balancing, Eq. 13), computed on the clean mesh
  (:func:`normalized_laplacian`, ``matplotlib`` ``spy``).
* Figure 3 — the mesh coloured by eigenvectors 2, 8, 15 and 20 of that ``L`` (numbered
  from 1 by increasing eigenvalue; the first is constant), from ``scipy.sparse.linalg.eigsh``
  in shift-invert mode just below 0 (:func:`laplacian_eigenvectors`).
* Figures 6-8 — clean, noisy and every method side by side (top row), with the same
  magnified region of each below; the region is where the methods' face-normal errors
  differ most (:func:`choose_inset`) unless given.
* Figures 9-13 — per-face ``L2`` face-normal error ``|n(t) - n(t_hat)|`` (the integrand
  of Ef, Eq. 21) of every method: sorted-error curves and histograms.

Without a clean mesh (a real scan) the comparison shows the input and the methods, and
the error plots are replaced by the per-vertex displacement from the input, labelled as
such.  ``matplotlib`` and ``pyvista`` are imported inside the functions that draw, and
every file is written atomically (:func:`carpal_denoise.mesh.io.atomic_path`).

The viewer's menu calls :func:`make_figures` with the results it already has::

    >>> paths = make_figures(case, "figs", results={"ours": U1, "gnf": U2})   # doctest: +SKIP
"""

from __future__ import annotations

import math
import os
import sys
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import scipy.sparse as sp

from carpal_denoise.mesh.io import atomic_path
from carpal_denoise.mesh.topology import Topology, face_areas, face_normals, vertex_normals
from carpal_denoise.mesh.validate import MeshError

__all__ = [
    "EIGENVECTORS",
    "normalized_laplacian",
    "laplacian_eigenvectors",
    "face_normal_errors",
    "choose_inset",
    "figure_sparsity",
    "figure_eigenvectors",
    "figure_comparison",
    "figure_errors",
    "make_figures",
    "require_plotting",
]

#: Eigenvectors shown in Figure 3 (1-based, by increasing eigenvalue), as in the paper.
EIGENVECTORS = (2, 8, 15, 20)
_PANEL = (420, 420)  # pixels per rendered panel


#: What drawing needs beyond the core: the ``gui`` extra.
_PLOTTING_MODULES = ("matplotlib", "pyvista")


def require_plotting() -> None:
    """Raise MeshError naming the missing packages when the ``gui`` extra is absent."""
    import importlib.util

    missing = [m for m in _PLOTTING_MODULES if importlib.util.find_spec(m) is None]
    if missing:
        raise MeshError(f"figures need {', '.join(missing)}: pip install 'carpal-denoise[gui]'")


# ------------------------------------------------------------------ numerics
def normalized_laplacian(V, F, *, topology: Topology | None = None) -> tuple[sp.csr_matrix, np.ndarray]:
    """``L = I - W`` of method ``ours`` at its ``paper`` preset, on the vertices ``V``.

    Parameters
    ----------
    V : array_like, shape (n, 3)
    F : array_like, shape (m, 3)
    topology : Topology, optional

    Returns
    -------
    L : scipy.sparse.csr_matrix, shape (k, k)
        Symmetric, rows summing to 0, on the vertices that have an edge.
    active : numpy.ndarray of int, shape (k,)
        Mesh vertex of each row (vertices without an edge are left out, as in ``ours``).
    """
    from carpal_denoise.method.algorithm import OURS, OursSolver

    V = np.asarray(V, dtype=np.float64)
    topo = topology if topology is not None else Topology(np.asarray(F, np.int64), len(V))
    solver = OursSolver(topology=topo)
    g = solver.graph
    if g.n == 0:
        raise MeshError("the mesh has no edges: no Laplacian")
    ops = solver.operators(g.restrict(V), **OURS.resolve("paper"))
    L = (sp.identity(g.n, format="csr") - ops.W).tocsr()
    L.sort_indices()
    return L, g.active.copy()


def laplacian_eigenvectors(L: sp.spmatrix, count: int = max(EIGENVECTORS)) -> tuple[np.ndarray, np.ndarray]:
    """The ``count`` smallest eigenpairs of a symmetric Laplacian.

    ``scipy.sparse.linalg.eigsh`` in shift-invert mode with ``sigma`` just below 0
    (``L - sigma I`` is then positive definite, so the factorization exists even though
    ``L`` is singular).  Each eigenvector's sign is fixed so its largest-magnitude entry
    is positive, making the colouring reproducible.

    Returns
    -------
    values : numpy.ndarray, shape (count,)
        Ascending.
    vectors : numpy.ndarray, shape (k, count)
        Unit columns.
    """
    from scipy.sparse.linalg import eigsh

    n = L.shape[0]
    if count >= n:
        raise MeshError(f"the mesh has {n} connected vertices; {count} eigenvectors need more")
    vals, vecs = eigsh(sp.csc_matrix(L), k=count, sigma=-1e-3, which="LM")
    order = np.argsort(vals)
    vals, vecs = vals[order], vecs[:, order]
    big = np.argmax(np.abs(vecs), axis=0)
    vecs = vecs * np.sign(vecs[big, np.arange(count)])
    return vals, vecs


def face_normal_errors(V_clean, U, F) -> np.ndarray:
    """Per-face ``|n(t) - n(t_hat)|`` (in [0, 2]), the integrand of Ef (Eq. 21)."""
    F = np.asarray(F, np.int64)
    return np.linalg.norm(face_normals(np.asarray(V_clean, float), F) - face_normals(np.asarray(U, float), F),
                          axis=1)


def choose_inset(
    clean,
    F,
    results: Mapping[str, np.ndarray],
    *,
    radius: float = 0.12,
    candidates: int = 400,
) -> tuple[np.ndarray, float]:
    """Centre and radius of the region where the methods' errors differ most.

    Parameters
    ----------
    clean : array_like, shape (n, 3)
        Clean (or input) vertices: the region is placed on this surface.
    F : array_like, shape (m, 3)
    results : mapping of label to array (n, 3)
        The methods to compare.  With two or more, each candidate ball (centred on one of
        ``candidates`` evenly spread face centroids) is scored by the spread (max - min)
        of the methods' area-weighted mean face-normal error inside it; with one, by its
        error; with none, the ball is put on the most curved spot.
    radius : float
        Ball radius as a fraction of the bounding-box diagonal.

    Returns
    -------
    center : numpy.ndarray, shape (3,)
    r : float
        Absolute radius.
    """
    from scipy.spatial import cKDTree

    V = np.asarray(clean, dtype=np.float64)
    F = np.asarray(F, dtype=np.int64)
    C = V[F].mean(axis=1)
    A = face_areas(V, F)
    r = float(radius * np.linalg.norm(V.max(axis=0) - V.min(axis=0)))
    if results:
        errors = np.stack([face_normal_errors(V, U, F) for U in results.values()])
    else:  # no method: the most curved place, measured as normal change to a smoothed copy
        N = face_normals(V, F)
        errors = (1.0 - np.einsum("ij,ij->i", N, vertex_normals(V, F)[F].mean(axis=1)))[None]
    step = max(1, len(C) // max(1, candidates))
    cand = np.arange(0, len(C), step)
    tree = cKDTree(C)
    best, best_score = cand[0], -math.inf
    for c, idx in zip(cand, tree.query_ball_point(C[cand], r), strict=True):
        idx = np.asarray(idx, dtype=np.int64)
        w = A[idx]
        if w.sum() <= 0:
            continue
        means = errors[:, idx] @ w / w.sum()
        score = float(means.max() - means.min()) if len(means) > 1 else float(means[0])
        if score > best_score:
            best, best_score = c, score
    return C[best].copy(), r


# ------------------------------------------------------------------ drawing
def _figure(figsize):
    from matplotlib.figure import Figure

    return Figure(figsize=figsize, layout="constrained")


def _save_matplotlib(fig, path) -> Path:
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=150)
    return Path(path)


def figure_sparsity(L: sp.spmatrix, path, *, title: str = "") -> Path:
    """Figure 1: ``spy`` plot of the Laplacian's sparsity pattern."""
    n, nnz = L.shape[0], L.nnz
    fig = _figure((6, 6))
    ax = fig.add_subplot()
    ax.spy(L, markersize=max(0.05, min(2.0, 60.0 / math.sqrt(max(nnz, 1)))), color="tab:blue")
    ax.set_title((title + "\n" if title else "") + f"n = {n:,}, nonzeros = {nnz:,}", fontsize=10)
    ax.set_xlabel("column j")
    ax.set_ylabel("row i")
    return _save_matplotlib(fig, path)


def _polydata(V, F):
    import pyvista as pv

    return pv.PolyData.from_regular_faces(np.asarray(V, float), np.asarray(F, np.int64))


def _plotter(rows: int, cols: int):
    if sys.platform.startswith("linux") and not os.environ.get("DISPLAY") \
            and not os.environ.get("WAYLAND_DISPLAY"):
        # headless: go straight to EGL instead of failing on X first (one warning per window)
        os.environ.setdefault("VTK_DEFAULT_OPENGL_WINDOW", "vtkEGLRenderWindow")
    import pyvista as pv

    return pv.Plotter(shape=(rows, cols), off_screen=True, border=False,
                      window_size=(cols * _PANEL[0], rows * _PANEL[1]))


def _screenshot(pl, path) -> Path:
    try:
        with atomic_path(path) as tmp:
            pl.screenshot(str(tmp))
    finally:
        pl.close()
    return Path(path)


def _view(pl, focal, direction, scale):
    """Parallel projection looking at ``focal`` along ``-direction``, half-height ``scale``."""
    d = np.asarray(direction, float)
    d = d / (np.linalg.norm(d) or 1.0)
    up = np.array([0.0, 0.0, 1.0])
    if abs(d @ up) > 0.9:
        up = np.array([0.0, 1.0, 0.0])
    up = up - (up @ d) * d
    up /= np.linalg.norm(up)
    cam = pl.camera
    cam.focal_point = tuple(focal)
    cam.position = tuple(np.asarray(focal) + d * 10.0 * max(scale, 1e-12))
    cam.up = tuple(up)
    pl.enable_parallel_projection()
    cam.parallel_scale = scale
    pl.renderer.reset_camera_clipping_range()


def figure_eigenvectors(V, F, vectors: np.ndarray, active: np.ndarray, path, *,
                        which: Sequence[int] = EIGENVECTORS, title: str = "") -> Path:
    """Figure 3: the mesh coloured by eigenvectors ``which`` (1-based), Gouraud shaded.

    ``vectors`` has one column per eigenvector on the ``active`` vertices; other vertices
    are drawn grey.  Blue is low, red high (``jet``), as in the paper.
    """
    V = np.asarray(V, float)
    pl = _plotter(1, len(which))
    center = (V.max(axis=0) + V.min(axis=0)) / 2
    scale = 0.4 * float(np.linalg.norm(V.max(axis=0) - V.min(axis=0)))
    direction = _overview_direction(V)
    for k, j in enumerate(which):
        if j > vectors.shape[1]:
            raise MeshError(f"eigenvector {j} was not computed (only {vectors.shape[1]})")
        pl.subplot(0, k)
        s = np.full(len(V), np.nan)
        s[active] = vectors[:, j - 1]
        mesh = _polydata(V, F)
        mesh.point_data["eigenvector"] = s
        lim = float(np.nanmax(np.abs(s))) or 1.0
        pl.add_mesh(mesh, scalars="eigenvector", cmap="jet", clim=(-lim, lim), smooth_shading=True,
                    nan_color="lightgrey", show_scalar_bar=False)
        pl.add_text(f"eigenvector {j}", font_size=10, position="upper_edge")
        _view(pl, center, direction, scale)
    if title:
        pl.subplot(0, 0)
        pl.add_text(title, font_size=9, position="lower_left")
    return _screenshot(pl, path)


def _overview_direction(V) -> np.ndarray:
    """A fixed, reproducible oblique view direction."""
    return np.array([1.0, -1.4, 0.9])


def figure_comparison(
    panels: Sequence[tuple[str, np.ndarray]],
    F,
    path,
    *,
    inset: tuple[np.ndarray, float],
    reference=None,
    title: str = "",
) -> Path:
    """Figures 6-8: every panel's mesh (top) and the same magnified region of it (bottom).

    Parameters
    ----------
    panels : sequence of (label, vertices)
        E.g. clean, noisy, then one per method; all share ``F``.
    inset : (center, radius)
        The magnified ball; drawn as a red ring on the top row.
    reference : array_like, optional
        Vertices used to choose the view direction and the faces of the inset (the clean
        mesh); default the first panel's.
    """
    import pyvista as pv

    F = np.asarray(F, np.int64)
    ref = np.asarray(panels[0][1] if reference is None else reference, float)
    center, r = np.asarray(inset[0], float), float(inset[1])
    C = ref[F].mean(axis=1)
    near = np.linalg.norm(C - center, axis=1) < 1.6 * r
    if not near.any():
        raise MeshError("the inset region contains no face of the mesh")
    A = face_areas(ref, F)[near]
    d = (face_normals(ref, F)[near] * A[:, None]).sum(axis=0)
    if np.linalg.norm(d) == 0:
        d = _overview_direction(ref)
    d = d / np.linalg.norm(d)
    bb_c = (ref.max(axis=0) + ref.min(axis=0)) / 2
    scale = 0.4 * float(np.linalg.norm(ref.max(axis=0) - ref.min(axis=0)))
    pl = _plotter(2, len(panels))
    ring = pv.Disc(center=center + d * 1.5 * r, inner=0.92 * r, outer=r, normal=d, c_res=64)
    for k, (label, X) in enumerate(panels):
        X = np.asarray(X, float)
        pl.subplot(0, k)
        pl.add_mesh(_polydata(X, F), color="lightgrey", smooth_shading=False, specular=0.2)
        pl.add_mesh(ring, color="red")
        pl.add_text(label, font_size=11, position="upper_edge")
        _view(pl, bb_c, d, scale)
        pl.subplot(1, k)
        pl.add_mesh(_polydata(X, F[near]), color="lightgrey", smooth_shading=False, specular=0.2)
        pl.add_text("magnified", font_size=8, position="upper_left")
        _view(pl, center, d, 1.1 * r)
    if title:
        pl.subplot(0, 0)
        pl.add_text(title, font_size=9, position="lower_left")
    return _screenshot(pl, path)


def figure_errors(errors: Mapping[str, np.ndarray], path, *, weights: np.ndarray | None = None,
                  title: str = "", quantity: str = "L2 face-normal error |n - n̂|",
                  summary: Mapping[str, str] | None = None) -> Path:
    """Figures 9-13: sorted per-element curves (left) and histograms (right) per method.

    Parameters
    ----------
    errors : mapping of label to array
        One value per face (or vertex) per method.
    quantity : str
        Axis label: what the values are.
    summary : mapping of label to str, optional
        Appended to each legend entry (e.g. ``'Ef=0.081'``).
    """
    fig = _figure((12, 4.6))
    left, right = fig.subplots(1, 2)
    top = max((float(np.max(e)) for e in errors.values() if len(e)), default=1.0) or 1.0
    bins = np.linspace(0.0, top, 61)
    for label, e in errors.items():
        e = np.asarray(e, float)
        name = label + (f" ({summary[label]})" if summary and label in summary else "")
        frac = (np.arange(len(e)) + 0.5) / max(len(e), 1)
        left.plot(frac, np.sort(e)[::-1], lw=1.4, label=name)
        right.hist(e, bins=bins, histtype="step", lw=1.4, label=name)
    left.set_xlabel("fraction of faces (sorted by error, largest first)")
    left.set_ylabel(quantity)
    left.set_yscale("symlog", linthresh=max(top * 1e-3, 1e-12))
    left.grid(alpha=0.3)
    right.set_xlabel(quantity)
    right.set_ylabel("count")
    right.set_yscale("log")
    right.grid(alpha=0.3)
    left.legend(fontsize=8)
    if title:
        fig.suptitle(title, fontsize=11)
    return _save_matplotlib(fig, path)


# ------------------------------------------------------------------ all of them
def _tag(case) -> str:
    if case.noise_level is None:
        return "input"
    return f"{case.noise_model}{case.noise_level:g}_seed{case.seed}"


def make_figures(
    case,
    out_dir,
    *,
    methods: Sequence[Any] | None = None,
    results: Mapping[str, np.ndarray] | None = None,
    inset: tuple[Sequence[float], float] | None = None,
    which: Sequence[int] = EIGENVECTORS,
    laplacian: bool = True,
    log: Callable[[str], None] | None = None,
    progress: Callable[[float, str], None] | None = None,
    stage_progress: Callable[[float, str], None] | None = None,
) -> dict[str, Path]:
    """Write every figure for one case into ``out_dir``.

    Parameters
    ----------
    case : carpal_denoise.evaluation.pipeline.Case
        With a clean mesh: clean, noisy and methods are compared and errors plotted.
        Without (a real scan): the input and the methods, and displacement from the input.
    out_dir : path
        Existing folder.
    methods : sequence of MethodSpec or str, optional
        Methods to run (default: every registered method except ``none``).  Ignored for
        labels already in ``results``.
    results : mapping of label to array (n, 3), optional
        Results computed elsewhere (the viewer's), used as they are.
    inset : (center, radius), optional
        The magnified region; default :func:`choose_inset`.
    which : sequence of int
        Eigenvectors of Figure 3.
    laplacian : bool
        Also draw Figures 1 and 3 (they depend on the mesh only).
    log : callable, optional
        Receives one line per step.
    progress : callable, optional
        ``progress(fraction, label)`` over the whole job (0..1): each step, and within a
        method run the method's own :class:`~carpal_denoise.registry.Progress`.
    stage_progress : callable, optional
        Called instead of ``progress`` at the start of each step (a figure or a method
        run), so that a consumer can show every step even when it rate-limits the rest.

    Returns
    -------
    dict
        Figure name (``'fig1'``, ``'fig3'``, ``'fig6-8'``, ``'fig9-13'``) to the path
        written.
    """
    from carpal_denoise.evaluation.pipeline import evaluate
    from carpal_denoise.experiments.session import MethodSpec
    from carpal_denoise.registry import method_names

    require_plotting()
    say = log or (lambda _m: None)
    tell = progress or (lambda _f, _m: None)
    out = Path(out_dir)
    if not out.is_dir():
        raise MeshError(f"{out}: folder does not exist")
    model, tag = case.model, _tag(case)
    base = case.clean if case.has_truth else case.noisy
    written: dict[str, Path] = {}
    res: dict[str, np.ndarray] = dict(results or {})
    if methods is None and results is None:
        methods = [n for n in method_names() if n != "none"]
    specs = [m if isinstance(m, MethodSpec) else MethodSpec(str(m)) for m in (methods or [])]
    runs = [s for s in specs if s.key not in res]
    # steps: Laplacian and eigenvectors, one per method run, comparison, error plots
    total = (2 if laplacian else 0) + len(runs) + 2
    done = [0]

    def stage(label: str) -> None:
        (stage_progress or tell)(done[0] / total, label)
        done[0] += 1

    if laplacian:
        stage("Figure 1: normalized Laplacian")
        say("normalized Laplacian (ours, paper preset)")
        L, active = normalized_laplacian(base, case.F, topology=case.topology)
        written["fig1"] = figure_sparsity(
            L, out / f"fig1_laplacian_sparsity_{model}.png",
            title=f"{model}: L = I - W of ours (paper preset)")
        stage("Figure 3: eigenvectors")
        say(f"eigenvectors {', '.join(map(str, which))} (eigsh, shift-invert)")
        _, vecs = laplacian_eigenvectors(L, max(which))
        written["fig3"] = figure_eigenvectors(base, case.F, vecs, active,
                                              out / f"fig3_eigenvectors_{model}.png", which=which,
                                              title=f"{model}: eigenvectors of L (ours, paper)")
    for spec in runs:
        label = spec.key
        say(f"running {label}")
        at = done[0]
        stage(f"{label}: starting")

        def inner(p, at=at, label=label):
            tell((at + min(max(float(p.fraction), 0.0), 1.0)) / total, f"{label}: {p.message}")

        try:
            _, r = evaluate(case, spec.name, preset=spec.preset, overrides=spec.params,
                            callback=inner)
        except MeshError:
            raise
        except Exception as exc:  # a method that fails is left out of the figures, said so
            say(f"{label} failed and is left out: {type(exc).__name__}: {exc}")
            continue
        res[label] = r.U
    compared = {k: v for k, v in res.items() if k != "none"}
    if inset is None:
        center, r = choose_inset(base, case.F, compared)
        say(f"inset at ({center[0]:.4g}, {center[1]:.4g}, {center[2]:.4g}), radius {r:.4g}")
    else:
        center, r = np.asarray(inset[0], float), float(inset[1])
    stage("Figures 6-8: comparison")
    if case.has_truth:
        panels = [("clean", case.clean), (f"noisy ({case.noise_model} {case.noise_level})"
                                          if case.noise_level is not None else "noisy", case.noisy)]
    else:
        panels = [("input (real scan)", case.noisy)]
    panels += list(res.items())
    written["fig6-8"] = figure_comparison(
        panels, case.F, out / f"fig6-8_comparison_{model}_{tag}.png", inset=(center, r),
        reference=base, title=f"{model} {tag}; inset centre ({center[0]:.3g}, {center[1]:.3g}, "
        f"{center[2]:.3g}) r={r:.3g}")
    stage("Figures 9-13: errors" if case.has_truth else "displacement plot")
    if case.has_truth:
        errs = {"noisy": face_normal_errors(case.clean, case.noisy, case.F)}
        errs.update({k: face_normal_errors(case.clean, U, case.F) for k, U in res.items()})
        from carpal_denoise.evaluation.metrics import face_normal_error

        ef = {"noisy": face_normal_error(case.clean, case.noisy, case.F)}
        ef.update({k: face_normal_error(case.clean, U, case.F) for k, U in res.items()})
        written["fig9-13"] = figure_errors(
            errs, out / f"fig9-13_normal_errors_{model}_{tag}.png",
            title=f"L2 face-normal errors, {model} ({tag})",
            summary={k: f"Ef={v:.4f}" for k, v in ef.items()})
    else:
        diag = float(np.linalg.norm(case.noisy.max(axis=0) - case.noisy.min(axis=0))) or 1.0
        disp = {k: np.linalg.norm(U - case.noisy, axis=1) / diag for k, U in res.items()}
        written["displacement"] = figure_errors(
            disp, out / f"displacement_{model}_{tag}.png",
            title=f"{model}: real scan, no ground truth — displacement from the input (not an error)",
            quantity="|u - input| / bounding-box diagonal")
    tell(1.0, "done")
    return written
