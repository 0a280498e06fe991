"""Exports: PNG screenshots, the metric CSV and denoised meshes, all written atomically."""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path

import numpy as np

from carpal_denoise.evaluation.pipeline import write_csv
from carpal_denoise.mesh.io import WRITE_FORMATS, atomic_write, write_mesh
from carpal_denoise.mesh.validate import MeshError

__all__ = ["write_png", "write_metrics_csv", "write_summary_csv", "summary_path", "write_meshes",
           "mesh_filename"]


def write_png(path, image: np.ndarray, *, protect: Iterable = ()) -> Path:
    """Write an RGB or RGBA ``uint8`` image as PNG; the file appears only when complete.

    Parameters
    ----------
    path : str or os.PathLike
        Destination; must end in ``.png``.
    image : numpy.ndarray, shape (h, w, 3 or 4)
    protect : iterable of paths
        Files that must not be overwritten (the input mesh).
    """
    from PIL import Image

    dest = Path(path)
    if dest.suffix.lower() != ".png":
        raise MeshError(f"{dest}: a screenshot is written as .png")
    img = np.ascontiguousarray(image, dtype=np.uint8)
    if img.ndim != 3 or img.shape[2] not in (3, 4):
        raise MeshError(f"image should have shape (h, w, 3 or 4), shape is {img.shape}")
    with atomic_write(dest, protect=protect, mode="wb") as fh:
        Image.fromarray(img).save(fh, format="PNG")
    return dest


def write_metrics_csv(path, rows: Iterable[Mapping], *, protect: Iterable = ()) -> Path:
    """The metric table as CSV with the CLI's columns (see ``evaluation.pipeline.write_csv``)."""
    return write_csv(path, list(rows), protect=protect)


def summary_path(path) -> Path:
    """Where the summary of a metrics CSV goes: ``metrics.csv`` -> ``metrics.summary.csv``."""
    p = Path(path)
    return p.with_name(p.stem + ".summary" + (p.suffix or ".csv"))


def write_summary_csv(path, draws: Mapping[str, Sequence[Mapping]], *, protect: Iterable = ()) -> Path:
    """The statistics over noise draws as CSV: one row per method view.

    Columns: model, vertices, faces, noise_model, noise_level, seeds (space-separated),
    draws, method, preset, params, then ``<metric>_mean``, ``<metric>_sd`` and
    ``<metric>_best`` for every metric of the table (``best``: its lead over the
    runner-up beats the paired spread over seeds; ``single draw``: best on one draw).
    """
    import csv
    import io
    import math

    from .state import SUMMARY_HEAD, summary_rows
    from .table import ranked_columns

    cols = ranked_columns()
    header = list(SUMMARY_HEAD) + [f"{c}_{k}" for c, _ in cols for k in ("mean", "sd", "best")]
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(header)
    for row in summary_rows(draws, cols):
        cells = []
        for h in header:
            v = row.get(h, "")
            cells.append("" if isinstance(v, float) and math.isnan(v)
                         else repr(v) if isinstance(v, float) else str(v))
        w.writerow(cells)
    with atomic_write(path, protect=protect, mode="w") as fh:
        fh.write(buf.getvalue())
    return Path(path)


def mesh_filename(model: str, method: str, preset: str, ext: str = ".ply") -> str:
    """``<model>_<method>_<preset><ext>``, safe for every file system."""
    stem = f"{model}_{method}_{preset}"
    safe = "".join(c if c.isalnum() or c in "-_." else "_" for c in stem)
    return safe + ext


def write_meshes(folder, model: str, results: Iterable[tuple[str, str, np.ndarray]],
                 F: np.ndarray, *, ext: str = ".ply", protect: Iterable = ()) -> list[Path]:
    """Write each ``(method, preset, U)`` as ``<model>_<method>_<preset><ext>`` in ``folder``.

    Returns
    -------
    list of pathlib.Path
        The files written.
    """
    folder = Path(folder)
    if ext.lower() not in WRITE_FORMATS:
        raise MeshError(f"unsupported mesh format {ext!r}; choose from {', '.join(WRITE_FORMATS)}")
    if not folder.is_dir():
        raise MeshError(f"{folder}: not a folder")
    out = []
    for method, preset, U in results:
        dest = folder / mesh_filename(model, method, preset, ext)
        out.append(write_mesh(dest, U, F, protect=protect))
    return out
