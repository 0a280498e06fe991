"""``carpal-denoise view [MESH]`` / ``python -m carpal_denoise.app``: open the comparison viewer.

Scriptable for figures and tests::

    carpal-denoise view bone.ply --noise 0.5 --seed 1 --methods ours,bilateral \\
        --screenshot grid.png --metrics-csv metrics.csv --exit-after-export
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
    p.add_argument("mesh", nargs="?", metavar="MESH",
                   help="clean mesh (ply, stl, obj, off, vtk, vtp); default: the embedded bone")
    p.add_argument("--scan", action="store_true",
                   help="MESH is a real noisy scan: no noise is injected and there is no "
                        "ground truth (displacement from the input and Q only)")
    p.add_argument("--noise", type=float, default=0.5, metavar="L",
                   help=f"noise level in mean edge lengths, 0..{NOISE_MAX} (default: 0.5)")
    p.add_argument("--noise-model", default="normal", choices=list(NOISE_MODELS),
                   help="noise model (default: normal)")
    p.add_argument("--seed", type=int, default=0, help="noise seed (default: 0)")
    p.add_argument("--methods", metavar="A,B:PRESET,…",
                   help="methods to show: NAME (all its views) or NAME:PRESET; default: all")
    p.add_argument("--color", default="angle", choices=list(COLOR_MODES),
                   help="surface colouring (default: angle)")
    p.add_argument("--screenshot", metavar="PATH", help="write the grid as PNG when all finished")
    p.add_argument("--metrics-csv", metavar="PATH",
                   help="write the metric table as CSV (the CLI's columns) when all finished")
    p.add_argument("--scale", type=int, default=1, help="screenshot resolution factor (default: 1)")
    p.add_argument("--transparent", action="store_true", help="transparent screenshot background")
    p.add_argument("--size", default="1600x1000", metavar="WxH", help="window size (default: 1600x1000)")
    p.add_argument("--exit-after-export", action="store_true",
                   help="quit once the exports are written (status 2 on any error)")
    p.add_argument("--quit-after-first-frame", action="store_true", help=argparse.SUPPRESS)
    return p


def _options(args, parser):
    from carpal_denoise.mesh.validate import MeshError

    from .main_window import ViewerOptions
    from .state import NoiseSettings

    try:
        noise = NoiseSettings(args.noise, args.noise_model, args.seed)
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
    return ViewerOptions(
        mesh=Path(args.mesh) if args.mesh else None, noise=noise, methods=args.methods,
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
    from carpal_denoise.runtime import limit_blas_threads

    limit_blas_threads()  # the same reduction order as `carpal-denoise run`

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
    win.show()
    app.exec()
    return win.exit_code


if __name__ == "__main__":
    sys.exit(main())
