"""``carpal-denoise view [MESH]`` / ``python -m carpal_denoise.app``: open the comparison viewer.

Scriptable for figures and tests::

    carpal-denoise view bone.ply --noise 0.5 --seed 1 --seeds 3 --methods ours,bilateral \\
        --screenshot grid.png --metrics-csv metrics.csv --exit-after-export

In script mode (``--exit-after-export``) a progress bar runs on stderr when it is a
terminal (not with ``--quiet``): the mean fraction of the methods and the latest
method's own label.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

__all__ = ["build_parser", "main"]


def build_parser() -> argparse.ArgumentParser:
    from carpal_denoise.evaluation.noise import NOISE_MODELS

    from .state import COLOR_MODES, NOISE_MAX

    p = argparse.ArgumentParser(
        prog="carpal-denoise view",
        description="Compare denoisers side by side in linked 3D views with a live metric table.",
    )
    p.add_argument("mesh", nargs="*", metavar="MESH",
                   help="clean mesh (ply, stl, obj, off, vtk, vtp), several meshes or a folder of "
                        "them (a set of bones, one list); default: the embedded bone")
    p.add_argument("--scan", action="store_true",
                   help="MESH is a real noisy scan: no noise is injected and there is no "
                        "ground truth (displacement from the input and Q only)")
    p.add_argument("--noise", type=float, default=0.5, metavar="L",
                   help=f"noise level in mean edge lengths, 0..{NOISE_MAX} (default: 0.5)")
    p.add_argument("--noise-model", default="normal", choices=list(NOISE_MODELS),
                   help="noise model (default: normal)")
    p.add_argument("--seed", type=int, default=0, help="noise seed (default: 0)")
    p.add_argument("--seeds", type=int, default=1, metavar="N",
                   help="noise draws per method, seeds SEED .. SEED+N-1: the views show the "
                        "first, the table mean ± sd over all, the CSV one row per seed "
                        "(default: 1)")
    p.add_argument("--methods", metavar="A,B:PRESET,…",
                   help="methods to show: NAME (all its views) or NAME:PRESET; default: all")
    p.add_argument("--color", default="angle", choices=list(COLOR_MODES),
                   help="surface colouring (default: angle)")
    p.add_argument("--screenshot", metavar="PATH",
                   help="write the grid as PNG when all finished; '{model}' in PATH is the mesh's "
                        "name (needed with several meshes: one file per bone)")
    p.add_argument("--metrics-csv", metavar="PATH",
                   help="write the metric table as CSV (the CLI's columns) when all finished")
    p.add_argument("--scale", type=int, default=1, help="screenshot resolution factor (default: 1)")
    p.add_argument("--transparent", action="store_true", help="transparent screenshot background")
    p.add_argument("--size", default="1600x1000", metavar="WxH", help="window size (default: 1600x1000)")
    p.add_argument("--exit-after-export", action="store_true",
                   help="quit once the exports are written (status 2 on any error)")
    p.add_argument("--quiet", action="store_true", help="no progress bar in script mode")
    p.add_argument("--quit-after-first-frame", action="store_true", help=argparse.SUPPRESS)
    return p


def _mesh_paths(items) -> list:
    """The meshes named on the command line; a folder gives its mesh files, sorted."""
    from carpal_denoise.mesh.io import READ_FORMATS
    from carpal_denoise.mesh.validate import MeshError

    out = []
    for item in items or []:
        p = Path(item)
        if p.is_dir():
            found = sorted(q for q in p.iterdir() if q.is_file() and q.suffix.lower() in READ_FORMATS)
            if not found:
                raise MeshError(f"{p}: no mesh file ({', '.join(READ_FORMATS)}) in this folder")
            out.extend(found)
        else:
            out.append(p)
    return out


def _options(args, parser):
    from carpal_denoise.mesh.validate import MeshError

    from .main_window import ViewerOptions
    from .state import NoiseSettings

    try:
        noise = NoiseSettings(args.noise, args.noise_model, args.seed, args.seeds)
    except MeshError as exc:
        parser.error(str(exc))
    try:
        w, h = (int(x) for x in args.size.lower().split("x"))
    except ValueError:
        parser.error(f"--size expects WxH, got {args.size!r}")
    if args.scale < 1:
        parser.error("--scale must be at least 1")
    for path in (args.screenshot, args.metrics_csv):
        if path is not None and not Path(path).parent.is_dir():
            parser.error(f"{path}: folder {Path(path).parent} does not exist")
    meshes = _mesh_paths(args.mesh)
    if len(meshes) > 1 and args.screenshot and "{model}" not in args.screenshot:
        raise MeshError("with several meshes --screenshot needs '{model}' in its path "
                        "(one file per bone)")
    return ViewerOptions(
        mesh=meshes[0] if meshes else None, meshes=meshes, noise=noise, methods=args.methods,
        color=args.color, screenshot=Path(args.screenshot) if args.screenshot else None,
        metrics_csv=Path(args.metrics_csv) if args.metrics_csv else None,
        exit_after_export=args.exit_after_export, scale=args.scale, transparent=args.transparent,
        size=(w, h), quit_after_first_frame=args.quit_after_first_frame, scan=args.scan,
    )


def main(argv: list[str] | None = None) -> int:
    """Run the viewer; returns the exit status (0, or 2 for bad input)."""
    parser = build_parser()
    args = parser.parse_args(sys.argv[1:] if argv is None else list(argv))
    os.environ.setdefault("VTK_SILENCE_GET_VOID_POINTER_WARNINGS", "1")
    from carpal_denoise.mesh.validate import MeshError
    from carpal_denoise.runtime import keep_freed_memory, limit_blas_threads, no_huge_pages

    limit_blas_threads()  # the same reduction order as `carpal-denoise run`
    keep_freed_memory()  # as `carpal-denoise run`: large arrays reused, not faulted again
    no_huge_pages()  # as `carpal-denoise run`: no stalls on first touching 2 MB pages

    try:
        options = _options(args, parser)
        if options.methods:
            from .state import default_slots, parse_method_spec

            parse_method_spec(options.methods, default_slots())  # fail before opening a window
    except MeshError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    from PySide6.QtWidgets import QApplication

    from .main_window import MainWindow

    app = QApplication.instance() or QApplication(["carpal-denoise"])
    app.setApplicationName("carpal-denoise")
    win = MainWindow(options)
    bar = _ScriptProgress(win) if options.exit_after_export and not args.quiet else None
    win.show()
    try:
        app.exec()
    finally:
        if bar is not None:
            bar.close()
    return win.exit_code


class _ScriptProgress:
    """The terminal bar of script mode, fed by the window's signals (GUI thread only).

    The fraction is the mean over the enabled methods (a finished one counts 1); the
    label names the method that reported last and its own message.
    """

    def __init__(self, win):
        from carpal_denoise.cli.progress import Bar

        self.win = win
        self.bar = Bar("view")
        self.fractions: dict[str, float] = {}
        if not self.bar.enabled:
            return
        self.bar.step("reading the mesh")
        win.mesh_loaded.connect(lambda: self.bar.step("adding noise"))
        win.runner.progressed.connect(self._progressed)
        win.slot_finished.connect(self._finished)
        win.all_finished.connect(self.close)
        win.error_shown.connect(lambda _msg: self.close())  # before the error line

    def _fraction(self) -> float:
        keys = [s.key for s in self.win.state.enabled_slots()]
        return sum(self.fractions.get(k, 0.0) for k in keys) / max(len(keys), 1)

    def _progressed(self, key: str, progress) -> None:
        from carpal_denoise.registry import Progress

        if not key.startswith("slot:") or not isinstance(progress, Progress):
            return
        k = key[5:]
        if not self.fractions:
            self.bar.step("running", 0.0)
        self.fractions[k] = float(progress.fraction)
        self.bar.update(self._fraction(), f"{k} {progress.message}")

    def _finished(self, key: str) -> None:
        self.fractions[key] = 1.0
        self.bar.update(self._fraction(), f"{key} done")

    def close(self) -> None:
        self.bar.close()


if __name__ == "__main__":
    sys.exit(main())
