"""The ``carpal-denoise`` command line.

Exit status: 0 success, 2 bad input or usage (one line ``error: ...`` on stderr, no
traceback), 1 internal error.
"""

from __future__ import annotations

import argparse
import os
import sys
import warnings
from collections.abc import Sequence
from pathlib import Path

from .mesh import MeshError

__all__ = ["main"]


class UsageError(MeshError):
    """Wrong command-line usage (also exit status 2)."""


class _Parser(argparse.ArgumentParser):
    """argparse that reports usage errors as one ``error:`` line with status 2."""

    def error(self, message):  # noqa: D401 - argparse API
        raise UsageError(message)


def _add_run(sub) -> None:
    p = sub.add_parser(
        "run",
        help="denoise one mesh and measure it",
        description=(
            "Denoise INPUT with one method. With --noise, INPUT is clean: noise is injected and "
            "metrics are taken against INPUT. With --clean, INPUT is already noisy and CLEAN is "
            "the reference. With neither, only Q and timing are measured."
        ),
    )
    p.add_argument("input", metavar="INPUT", help="mesh file (ply, stl, obj, off, vtk, vtp)")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--noise", type=float, metavar="LEVEL",
                   help="inject noise of LEVEL x mean edge length into INPUT")
    g.add_argument("--clean", metavar="CLEAN", help="clean reference of an already noisy INPUT")
    from .noise import NOISE_MODELS

    p.add_argument("--noise-model", default="normal", choices=list(NOISE_MODELS),
                   help="noise model (default: normal)")
    p.add_argument("--seed", type=int, default=0, help="noise seed (default: 0)")
    p.add_argument("--method", default="ours", help="method name, see `carpal-denoise methods`")
    p.add_argument("--preset", default="default", help="preset of the method (default: default)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a parameter; repeatable")
    p.add_argument("--out", metavar="OUT", help="write the denoised mesh (ply, obj, off, stl, vtp)")
    p.add_argument("--csv", metavar="CSV", help="write the metric row as CSV")
    p.add_argument("--quiet", action="store_true", help="no progress bar, no table on stdout")


def _parse_sets(method, items: Sequence[str]) -> dict:
    out = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise UsageError(f"--set expects KEY=VALUE, got {item!r}")
        out[key.strip()] = method.param(key.strip()).parse(value)
    return out


def _cmd_run(args) -> int:
    from .pipeline import evaluate, load_case, row_for, write_csv  # noqa: F401
    from .registry import get_method

    method = get_method(args.method)
    overrides = _parse_sets(method, args.set)
    method.resolve(args.preset, overrides)  # validate before reading files
    for path in (args.out, args.csv):
        if path is not None:
            _check_writable_target(path, [args.input, args.clean])
    case = load_case(args.input, noise=args.noise, noise_model=args.noise_model, seed=args.seed,
                     clean_path=args.clean)
    bar = None
    if not args.quiet and sys.stderr.isatty():
        from tqdm import tqdm

        bar = tqdm(total=100, desc=method.name, unit="%", leave=False, file=sys.stderr)

    def progress(p):
        if bar is not None:
            bar.n = round(100 * p.fraction)
            bar.set_postfix_str(p.message[:40], refresh=True)

    try:
        row, result = evaluate(case, method.name, preset=args.preset, overrides=overrides,
                               callback=progress)
    finally:
        if bar is not None:
            bar.close()
    protect = [args.input, args.clean]
    if args.out:
        from .io import write_mesh

        write_mesh(args.out, result.U, case.F, protect=protect)
    if args.csv:
        write_csv(args.csv, [row], protect=protect)
    if not args.quiet:
        _print_row(row)
    return 0


def _check_writable_target(path: str, inputs) -> None:
    from .io import WRITE_FORMATS

    dest = Path(path)
    for p in inputs:
        if p is not None and Path(p).exists() and dest.exists() and os.path.samefile(p, dest):
            raise UsageError(f"{dest}: refusing to overwrite the input file")
    if not dest.parent.is_dir():
        raise UsageError(f"{dest}: folder {dest.parent} does not exist")
    if dest.suffix.lower() not in WRITE_FORMATS + (".csv",):
        raise UsageError(f"{dest}: unsupported output format {dest.suffix!r}")


def _print_row(row: dict) -> None:
    keys = ("method", "preset", "Eo_deg", "Ef", "Q", "mean_dist", "hausdorff", "volume_change",
            "flipped", "seconds", "iterations")
    for k in keys:
        v = row[k]
        if isinstance(v, float):
            v = "n/a" if v != v else f"{v:.6g}"
        print(f"{k:>14}: {v}")


def _cmd_methods(args) -> int:
    from .registry import all_methods

    for m in all_methods():
        print(f"{m.name} — {m.label}")
        if m.summary:
            print(f"    {m.summary}")
        if m.reference:
            print(f"    reference: {m.reference}")
        print(f"    presets: {', '.join(m.presets)}")
        for p in m.params:
            print(f"    --set {p.describe()}")
            if p.help:
                print(f"          {p.help}")
        for name, values in m.presets.items():
            if values:
                shown = ", ".join(f"{k}={v}" for k, v in values.items())
                print(f"    preset {name}: {shown}")
        print()
    return 0


def _cmd_info(args) -> int:
    from .io import read_mesh
    from .mesh import mesh_report

    V, F = read_mesh(args.mesh)
    print(f"file: {args.mesh}")
    for line in mesh_report(V, F).lines():
        print(line)
    return 0


def _cmd_view(args, rest: list[str]) -> int:
    from app.__main__ import main as view_main

    return int(view_main(rest) or 0)


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="carpal-denoise",
        description="Feature-preserving bone surface denoising and its baselines.",
    )
    from . import __version__

    parser.add_argument("--version", action="version", version=f"carpal-denoise {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    _add_run(sub)
    sub.add_parser("methods", help="list every method, its presets and parameters")
    p = sub.add_parser("info", help="report a mesh's size and defects")
    p.add_argument("mesh", metavar="MESH")
    sub.add_parser("view", help="open the comparison viewer (see `carpal-denoise view --help`)",
                   add_help=False)
    return parser


def _silence_vtk() -> None:
    os.environ.setdefault("VTK_SILENCE_GET_VOID_POINTER_WARNINGS", "1")


def _show_warning(message, category, filename, lineno, file=None, line=None) -> None:
    print(f"warning: {message}", file=sys.stderr)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the console script; returns the exit status."""
    argv = list(sys.argv[1:] if argv is None else argv)
    _silence_vtk()
    parser = build_parser()
    try:
        if argv and argv[0] == "view":
            return _cmd_view(None, argv[1:])
        args = parser.parse_args(argv)
        if args.command is None:
            parser.print_help()
            return 2
        with warnings.catch_warnings():
            warnings.simplefilter("default")
            warnings.showwarning = _show_warning
            if args.command == "run":
                return _cmd_run(args)
            if args.command == "methods":
                return _cmd_methods(args)
            if args.command == "info":
                return _cmd_info(args)
        raise UsageError(f"unknown command {args.command!r}")
    except MeshError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("error: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
