"""The run-and-measure path shared by the CLI, the viewer and the benchmark.

A :class:`Case` is one input: a clean mesh with injected noise, a noisy mesh with its
clean reference, or a noisy mesh alone.  :func:`evaluate` runs one registered method on
it and returns one CSV row.  Because every entry point goes through here, the same mesh,
noise model, level and seed give the same numbers everywhere.
"""

from __future__ import annotations

import csv
import io as _io
import math
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from carpal_denoise.evaluation.metrics import compute_metrics
from carpal_denoise.evaluation.noise import add_noise
from carpal_denoise.mesh.io import atomic_write, read_mesh
from carpal_denoise.mesh.topology import Topology
from carpal_denoise.mesh.validate import MeshError, as_mesh
from carpal_denoise.registry import Progress, Result, get_method

__all__ = ["CSV_COLUMNS", "Case", "make_case", "load_case", "evaluate", "write_csv", "format_row",
           "parse_row"]

CSV_COLUMNS = (
    "model", "vertices", "faces", "noise_model", "noise_level", "seed", "method", "preset",
    "params", "Eo_deg", "Ef", "Q", "mean_dist", "hausdorff", "volume_change", "flipped",
    "seconds", "iterations",
)


@dataclass
class Case:
    """One denoising input and, when known, its ground truth.

    Attributes
    ----------
    model : str
        Name for tables (the file stem).
    F : numpy.ndarray (m, 3)
    noisy : numpy.ndarray (n, 3)
        What the methods receive.
    clean : numpy.ndarray (n, 3) or None
        Ground truth; ``None`` for a real scan (only ``Q`` and timing are measured).
    noise_model, noise_level, seed
        How ``noisy`` was made from ``clean``; ``None`` when it was not made here.
    topology : Topology
        Built once and reused by every method run on this case.
    """

    model: str
    F: np.ndarray
    noisy: np.ndarray
    clean: np.ndarray | None
    noise_model: str | None
    noise_level: float | None
    seed: int | None
    topology: Topology

    @property
    def has_truth(self) -> bool:
        return self.clean is not None


def make_case(
    V,
    F,
    *,
    model: str = "mesh",
    noise: float | None = None,
    noise_model: str = "normal",
    seed: int = 0,
    clean=None,
) -> Case:
    """Build a case from arrays.

    With ``noise``, ``V`` is clean and noise is injected with ``add_noise(V, F, noise,
    model=noise_model, seed=seed)``.  With ``clean``, ``V`` is already noisy and
    ``clean`` (same shape) is the reference.  With neither, there is no ground truth.
    """
    V, F = as_mesh(V, F)
    topo = Topology(F, len(V))
    if noise is not None and clean is not None:
        raise MeshError("give either a noise level (clean input) or a clean mesh (noisy input), not both")
    if noise is not None:
        noisy = add_noise(V, F, noise, model=noise_model, seed=seed, topology=topo)
        return Case(model, F, noisy, V, noise_model, float(noise), int(seed), topo)
    if clean is not None:
        C = np.asarray(clean, dtype=np.float64)
        if C.shape != V.shape:
            raise MeshError(f"clean mesh has {len(C)} vertices, input has {len(V)}")
        return Case(model, F, V, C, None, None, None, topo)
    return Case(model, F, V, None, None, None, None, topo)


def load_case(
    path,
    *,
    noise: float | None = None,
    noise_model: str = "normal",
    seed: int = 0,
    clean_path=None,
) -> Case:
    """Read ``path`` (and ``clean_path``) and build the case, see :func:`make_case`."""
    V, F = read_mesh(path)
    clean = None
    if clean_path is not None:
        Vc, Fc = read_mesh(clean_path)
        if Vc.shape != V.shape or Fc.shape != F.shape or not np.array_equal(Fc, F):
            raise MeshError(
                f"{clean_path}: clean mesh must have the input's vertices and faces "
                f"(clean {len(Vc)} V / {len(Fc)} F, input {len(V)} V / {len(F)} F)"
            )
        clean = Vc
    return make_case(V, F, model=Path(path).stem, noise=noise, noise_model=noise_model, seed=seed,
                     clean=clean)


def evaluate(
    case: Case,
    method: str,
    *,
    preset: str = "default",
    overrides: Mapping[str, Any] | None = None,
    callback: Callable[[Progress], Any] | None = None,
) -> tuple[dict, Result]:
    """Run one method on a case; return its CSV row (a dict over :data:`CSV_COLUMNS`) and result."""
    m = get_method(method)
    result = m.run(case.noisy, case.F, preset=preset, topology=case.topology, callback=callback,
                   **dict(overrides or {}))
    return row_for(case, result), result


def row_for(case: Case, result: Result) -> dict:
    """The CSV row of a finished result on ``case``."""
    metrics = compute_metrics(case.clean, result.U, case.F, topology=case.topology)
    row = {
        "model": case.model,
        "vertices": len(case.noisy),
        "faces": len(case.F),
        "noise_model": case.noise_model or "",
        "noise_level": "" if case.noise_level is None else case.noise_level,
        "seed": "" if case.seed is None else case.seed,
        "method": result.method,
        "preset": result.preset,
        "params": result.params_json(),
        **metrics.as_dict(),
        "seconds": result.seconds,
        "iterations": result.iterations,
    }
    return row


def _cell(value) -> str:
    if isinstance(value, float):
        return "" if math.isnan(value) else repr(value)
    return str(value)


def format_row(row: Mapping) -> list[str]:
    """CSV cells of a row: floats at full precision, NaN as an empty cell."""
    return [_cell(row[c]) for c in CSV_COLUMNS]


_INT_COLUMNS = ("vertices", "faces", "iterations")
_FLOAT_COLUMNS = ("Eo_deg", "Ef", "Q", "mean_dist", "hausdorff", "volume_change", "seconds")


def parse_row(cells: Mapping[str, str]) -> dict:
    """A row read back from CSV text (the inverse of :func:`format_row`).

    Empty metric cells become NaN; an empty ``noise_level``, ``seed`` or ``flipped`` cell
    stays ``''`` (no injected noise, no ground truth), as in the rows :func:`row_for` makes
    for such runs.
    """

    def num(text: str, kind):
        try:
            return kind(text)
        except ValueError:
            raise MeshError(f"not a number in a CSV row: {text!r}") from None

    row = {c: cells[c] for c in CSV_COLUMNS}
    for c in _INT_COLUMNS:
        row[c] = num(row[c], int)
    for c in _FLOAT_COLUMNS:
        row[c] = math.nan if row[c] == "" else num(row[c], float)
    if row["noise_level"] != "":
        row["noise_level"] = num(row["noise_level"], float)
    if row["seed"] != "":
        row["seed"] = num(row["seed"], int)
    if row["flipped"] != "":
        row["flipped"] = num(row["flipped"], int)
    return row


def csv_text(rows: Iterable[Mapping]) -> str:
    buf = _io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(CSV_COLUMNS)
    for r in rows:
        w.writerow(format_row(r))
    return buf.getvalue()


def write_csv(path, rows: Iterable[Mapping], *, protect: Iterable = ()) -> Path:
    """Write rows with the CSV header, atomically."""
    text = csv_text(rows)
    with atomic_write(path, protect=protect, mode="w") as fh:
        fh.write(text)
    return Path(path)
