"""The viewer's Figures menu, run in a child process: ``python -m carpal_denoise.app.figure_proc INPUT.npz``.

:func:`carpal_denoise.experiments.figures.make_figures` draws with matplotlib and an off-screen VTK window.
Run inside the viewer it would either block the GUI thread for seconds or touch VTK
from a worker thread; a child process does neither and can be stopped at any time.

The viewer writes the case and its results with :func:`write_input`; the child prints
one line per step and, last, ``written <json>`` (figure name to path).  Exit status 2
and ``error: ...`` on stderr for a bad input (a :class:`~carpal_denoise.mesh.validate.MeshError`).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

__all__ = ["write_input", "read_input", "main"]


def write_input(path, case, results: dict, out_dir, *, laplacian: bool = True) -> Path:
    """Save what :func:`main` needs: the case's arrays, the results and the options.

    Parameters
    ----------
    path : path
        ``.npz`` file to write.
    case : carpal_denoise.evaluation.pipeline.Case
    results : dict
        Label to result vertices ``(n, 3)``.
    out_dir : path
        Folder the figures go to.
    laplacian : bool
        Also draw Figures 1 and 3.
    """
    meta = {"model": case.model, "noise_model": case.noise_model, "noise_level": case.noise_level,
            "seed": case.seed, "labels": list(results), "out": str(out_dir),
            "laplacian": bool(laplacian), "has_truth": case.has_truth}
    arrays = {"F": case.F, "noisy": case.noisy, "meta": np.array(json.dumps(meta))}
    if case.has_truth:
        arrays["clean"] = case.clean
    for i, U in enumerate(results.values()):
        arrays[f"result_{i}"] = U
    path = Path(path)
    with open(path, "wb") as fh:
        np.savez(fh, **arrays)
    return path


def read_input(path):
    """The case, results, output folder and ``laplacian`` flag saved by :func:`write_input`."""
    from carpal_denoise.evaluation.pipeline import Case
    from carpal_denoise.mesh.topology import Topology

    with np.load(path, allow_pickle=False) as z:
        meta = json.loads(str(z["meta"]))
        F = z["F"]
        noisy = z["noisy"]
        clean = z["clean"] if meta["has_truth"] else None
        results = {label: z[f"result_{i}"] for i, label in enumerate(meta["labels"])}
    case = Case(meta["model"], F, noisy, clean, meta["noise_model"], meta["noise_level"],
                meta["seed"], Topology(F, len(noisy)))
    return case, results, Path(meta["out"]), bool(meta["laplacian"])


def main(argv: list[str] | None = None) -> int:
    """Draw the figures of a saved case; print progress and the files written."""
    from carpal_denoise.experiments import figures
    from carpal_denoise.mesh.validate import MeshError

    args = sys.argv[1:] if argv is None else list(argv)
    if len(args) != 1:
        print("usage: python -m carpal_denoise.app.figure_proc INPUT.npz", file=sys.stderr)
        return 2
    try:
        case, results, out, laplacian = read_input(args[0])
        written = figures.make_figures(case, out, results=results, laplacian=laplacian,
                                       log=lambda m: print(m, flush=True))
    except MeshError as exc:
        print(f"error: {exc}", file=sys.stderr, flush=True)
        return 2
    print("written " + json.dumps({k: str(v) for k, v in written.items()}), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
