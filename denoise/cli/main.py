"""The ``carpal-denoise`` command line.

Exit status: 0 success, 2 bad input or usage (one line ``error: ...`` on stderr, no
traceback), 1 internal error.
"""

from __future__ import annotations

import argparse
import os
import sys
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

from carpal_denoise.mesh.validate import MeshError
from carpal_denoise.runtime import (
    keep_freed_memory,
    limit_blas_threads,
    no_huge_pages,
    one_malloc_arena,
    release_freed_memory,
)

__all__ = ["main"]


class UsageError(MeshError):
    """Wrong command-line usage (also exit status 2)."""


COMMANDS_GROUP = "carpal_denoise.commands"
_CORE_COMMANDS = ("run", "bench", "figures", "methods", "info")


@dataclass(frozen=True)
class Command:
    """A subcommand that another part of the project (or a plug-in) adds to the CLI.

    Named by an entry point of the group ``carpal_denoise.commands``; ``main(argv)``
    parses its own arguments and returns the exit status.  The core never imports it
    by name: this is how the viewer's ``view`` reaches the command line.
    """

    name: str
    help: str
    main: Callable[[list[str]], int]


def _plugin_commands() -> dict[str, Command]:
    from importlib.metadata import entry_points

    found = {}
    for ep in entry_points(group=COMMANDS_GROUP):
        try:
            command = ep.load()
        except Exception as exc:  # a broken plug-in must not take the CLI down
            print(f"warning: command plug-in {ep.name!r} failed to load "
                  f"({type(exc).__name__}: {exc})".splitlines()[0], file=sys.stderr)
            continue
        if not isinstance(command, Command):
            print(f"warning: command plug-in {ep.name!r} names a {type(command).__name__}, "
                  "not a carpal_denoise.cli.main.Command", file=sys.stderr)
        elif command.name in _CORE_COMMANDS:
            print(f"warning: command plug-in {ep.name!r} may not replace the core's "
                  f"{command.name!r}", file=sys.stderr)
        else:
            found[command.name] = command
    return found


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
    p.add_argument("input", metavar="INPUT", nargs="?",
                   help="mesh file (ply, stl, obj, off, vtk, vtp); not with --session")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--noise", type=float, metavar="LEVEL",
                   help="inject noise of LEVEL x mean edge length into INPUT")
    g.add_argument("--clean", metavar="CLEAN", help="clean reference of an already noisy INPUT")
    from carpal_denoise.evaluation.noise import NOISE_MODELS

    p.add_argument("--noise-model", choices=list(NOISE_MODELS),
                   help="noise model (default: normal)")
    p.add_argument("--seed", type=int, help="noise seed (default: 0)")
    p.add_argument("--method", help="method name, see `carpal-denoise methods` (default: ours; "
                   "with --session: which of the session's methods)")
    p.add_argument("--preset", help="preset of the method (default: default)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a parameter; repeatable")
    p.add_argument("--out", metavar="OUT", help="write the denoised mesh (ply, obj, off, stl, vtp)")
    p.add_argument("--csv", metavar="CSV", help="write the metric row as CSV")
    p.add_argument("--session", metavar="FILE",
                   help="take INPUT, noise, seed, method, preset and parameters from a saved session")
    p.add_argument("--save-session", metavar="FILE",
                   help="save this run (mesh sha256, noise, method, parameters, result) as JSON")
    p.add_argument("--quiet", action="store_true", help="no progress bar, no table on stdout")
    p.add_argument("--timings", action="store_true",
                   help="print the wall and CPU seconds and the peak memory of each phase on stderr")


def _add_bench(sub) -> None:
    from carpal_denoise.evaluation.noise import NOISE_MODELS
    from carpal_denoise.experiments.tune import DEFAULT_BUDGET, TUNE_SEED

    p = sub.add_parser(
        "bench",
        help="Tables 1-2: every mesh x noise level x seed x method, mean ± sd over seeds",
        description=(
            "Run every MESH x noise level x seed x method on Dask (a local cluster, or an existing "
            "one with --scheduler), append one CSV row per finished run (the `run` columns; "
            "--resume continues an interrupted CSV) and print Table 1 (Eo, Ef, Q as mean ± sd over the "
            "evaluation seeds 0..N-1; a column's best is bold only where its lead over the "
            "runner-up beats their paired spread over seeds) and Table 2 (seconds per "
            "iteration, iteration counts). --tune also tunes every method on noise seed "
            f"{TUNE_SEED} (never an evaluation seed) and reports it at its preset and tuned. "
            "A run that fails is reported as failed."
        ),
    )
    p.add_argument("meshes", metavar="MESH", nargs="*", help="clean meshes (noisy scans with --scan)")
    p.add_argument("--noise", type=float, nargs="+", metavar="L",
                   help="noise levels x mean edge length (default: 0.5 0.7)")
    p.add_argument("--noise-model", choices=list(NOISE_MODELS), help="noise model (default: normal)")
    p.add_argument("--seeds", type=int, metavar="N", help="evaluation seeds 0..N-1 (default: 3)")
    p.add_argument("--methods", metavar="LIST",
                   help="comma list of NAME or NAME:PRESET, or all (default: all)")
    p.add_argument("--tune", action="store_true",
                   help="also tune every method's parameters for the lowest Ef (bounded budget)")
    p.add_argument("--tune-budget", type=int, metavar="N",
                   help=f"evaluations per method, mesh and level when tuning (default: {DEFAULT_BUDGET})")
    p.add_argument("--scan", action="store_true",
                   help="MESHes are real noisy scans: no noise injected, no ground truth; "
                        "Q and displacement from the input only")
    p.add_argument("--csv", metavar="OUT", help="write one row per run")
    p.add_argument("--summary", metavar="OUT", help="write the tables as Markdown (.md) or LaTeX (.tex)")
    p.add_argument("--resume", action="store_true",
                   help="keep the rows already in --csv and run only the missing ones (runs are "
                        "matched on mesh sha256, noise model, level, seed, method, preset and params)")
    c = p.add_mutually_exclusive_group()
    c.add_argument("--jobs", type=int, metavar="N",
                   help="a local Dask cluster of N single-threaded worker processes (default: number "
                        "of CPUs; 1 = everything in this process, for clean timings)")
    c.add_argument("--scheduler", metavar="tcp://HOST:PORT",
                   help="run on the existing Dask cluster of this scheduler (`dask scheduler`)")
    c.add_argument("--scheduler-file", metavar="FILE",
                   help="run on the Dask cluster whose scheduler wrote FILE "
                        "(`dask scheduler --scheduler-file FILE`)")
    p.add_argument("--session", metavar="FILE", help="take meshes, noise, seeds, methods and tuning "
                   "(and tuned values) from a saved session")
    p.add_argument("--save-session", metavar="FILE",
                   help="save the benchmark (with tuned values and results) as JSON")
    p.add_argument("--quiet", action="store_true", help="no progress bar, no tables on stdout")


def _cmd_bench(args) -> int:
    from carpal_denoise.experiments.bench import (
        BenchConfig,
        config_from_session,
        run_bench,
        session_from_bench,
        summary_latex,
        summary_markdown,
    )
    from carpal_denoise.experiments.session import compare_results, load_session, parse_methods, save_session
    from carpal_denoise.experiments.tune import DEFAULT_BUDGET

    session = None
    if args.session is not None:
        given = [flag for flag, v in (("MESH", args.meshes or None), ("--noise", args.noise),
                                      ("--noise-model", args.noise_model), ("--seeds", args.seeds),
                                      ("--methods", args.methods), ("--scan", args.scan or None))
                 if v is not None]
        if given:
            raise UsageError(f"--session fixes meshes, noise, seeds and methods; remove {', '.join(given)}")
        session = load_session(args.session)
        cfg = config_from_session(session)
        if args.tune:
            cfg.tune = True
        if args.tune_budget is not None:
            cfg.tune_budget = args.tune_budget
    else:
        if not args.meshes:
            raise UsageError("the following arguments are required: MESH (or --session FILE)")
        if args.scan and args.noise is not None:
            raise UsageError("--noise is not allowed with --scan (real scans get no added noise)")
        seeds = 3 if args.seeds is None else args.seeds
        if seeds < 1:
            raise UsageError(f"--seeds must be at least 1, got {seeds}")
        cfg = BenchConfig(
            meshes=list(args.meshes),
            levels=list(args.noise) if args.noise else [0.5, 0.7],
            seeds=seeds,
            methods=parse_methods(args.methods or "all"),
            noise_model=args.noise_model or "normal",
            tune=args.tune,
            tune_budget=DEFAULT_BUDGET if args.tune_budget is None else args.tune_budget,
            scan=args.scan,
        )
    if args.jobs is not None and args.jobs < 1:
        raise UsageError(f"--jobs must be at least 1, got {args.jobs}")
    inputs = list(cfg.meshes)
    if args.csv:
        _check_writable_target(args.csv, inputs, (".csv",))
    if args.summary:
        _check_writable_target(args.summary, inputs, (".md", ".tex", ".txt"))
    if args.save_session:
        _check_writable_target(args.save_session, inputs, (".json",))

    def note(msg: str) -> None:
        if msg.startswith("failed"):
            print(f"warning: {msg}", file=sys.stderr)
        elif not args.quiet:
            print(f"note: {msg}", file=sys.stderr)

    if args.resume and not args.csv:
        raise UsageError("--resume needs --csv (the file to resume)")
    try:
        result = run_bench(cfg, jobs=args.jobs, scheduler=args.scheduler,
                           scheduler_file=args.scheduler_file, csv=args.csv, resume=args.resume,
                           protect=inputs, progress=False if args.quiet else None, log=note)
    except KeyboardInterrupt:
        if args.csv:
            print(f"note: the finished rows are in {args.csv}; add --resume to run only the rest",
                  file=sys.stderr)
        raise
    text = summary_markdown(result)
    if args.summary:
        from carpal_denoise.mesh.io import atomic_write

        body = summary_latex(result) if args.summary.lower().endswith(".tex") else text + "\n"
        with atomic_write(args.summary, protect=inputs, mode="w") as fh:
            fh.write(body)
    if session is not None and session.results:
        matched, diffs = compare_results(session.results, result.rows)
        for d in diffs[:20]:
            print(f"warning: not reproduced: {d}", file=sys.stderr)
        if len(diffs) > 20:
            print(f"warning: ... and {len(diffs) - 20} more differences", file=sys.stderr)
        if not diffs and not args.quiet:
            print(f"session: reproduced {matched}/{len(session.results)} stored results",
                  file=sys.stderr)
    if args.save_session:
        save_session(args.save_session, session_from_bench(result), protect=inputs)
    if not args.quiet:
        print(text)
    return 0


def _add_figures(sub) -> None:
    from carpal_denoise.evaluation.noise import NOISE_MODELS

    p = sub.add_parser(
        "figures",
        help="Figures 1, 3, 6-8, 9-13 of the paper for one mesh, as PNG",
        description=(
            "Figure 1: sparsity of the normalized Laplacian L = I - W (ours, paper preset); "
            "Figure 3: the mesh coloured by eigenvectors of L; Figures 6-8: clean, noisy and "
            "every method side by side with the same magnified region; Figures 9-13: per-face "
            "L2 face-normal errors (sorted curves, histograms). With --noise, MESH is clean and "
            "noise is injected; without, MESH is a real scan (no ground truth: displacement "
            "from the input instead of errors)."
        ),
    )
    p.add_argument("mesh", metavar="MESH")
    p.add_argument("--out", required=True, metavar="DIR", help="folder for the PNG files (created)")
    p.add_argument("--noise", type=float, metavar="L", help="noise level x mean edge length")
    p.add_argument("--noise-model", default="normal", choices=list(NOISE_MODELS))
    p.add_argument("--seed", type=int, default=0, help="noise seed (default: 0)")
    p.add_argument("--methods", metavar="LIST",
                   help="comma list of NAME or NAME:PRESET, or all (default: all but none)")
    p.add_argument("--inset", metavar="X,Y,Z,R",
                   help="magnified region: centre and radius in mesh units (default: automatic)")
    p.add_argument("--eigenvectors", metavar="LIST", default="2,8,15,20",
                   help="eigenvectors of Figure 3, 1-based (default: 2,8,15,20)")
    p.add_argument("--quiet", action="store_true", help="print nothing but errors")


def _floats(text: str, count: int | None, what: str) -> list[float]:
    try:
        vals = [float(t) for t in text.split(",") if t.strip()]
    except ValueError:
        raise UsageError(f"{what} expects comma-separated numbers, got {text!r}") from None
    if count is not None and len(vals) != count:
        raise UsageError(f"{what} expects {count} comma-separated numbers, got {text!r}")
    return vals


def _cmd_figures(args) -> int:
    from carpal_denoise.evaluation.pipeline import load_case
    from carpal_denoise.experiments.figures import make_figures, require_plotting
    from carpal_denoise.experiments.session import parse_methods

    require_plotting()  # before any folder is made
    inset = None
    if args.inset is not None:
        x, y, z, r = _floats(args.inset, 4, "--inset")
        if not r > 0:
            raise UsageError(f"--inset radius must be positive, got {r}")
        inset = ((x, y, z), r)
    which = [int(v) for v in _floats(args.eigenvectors, None, "--eigenvectors")]
    if not which or min(which) < 1:
        raise UsageError("--eigenvectors are numbered from 1")
    specs = None
    if args.methods is not None:
        every = "all" in [t.strip() for t in args.methods.split(",")]
        specs = [s for s in parse_methods(args.methods) if not (every and s.name == "none")]
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise UsageError(f"{out}: exists and is not a folder")
    if not out.parent.is_dir():
        raise UsageError(f"{out}: folder {out.parent} does not exist")
    from carpal_denoise.cli.progress import Bar, write_line

    log = None if args.quiet else (lambda m: write_line(f"note: {m}"))
    with Bar("figures", enabled=False if args.quiet else None) as bar:
        bar.step(f"reading {Path(args.mesh).name}"
                 + (f", adding noise {args.noise:g}" if args.noise is not None else ""))
        case = load_case(args.mesh, noise=args.noise, noise_model=args.noise_model, seed=args.seed)
        out.mkdir(exist_ok=True)
        bar.step("starting", 0.0)
        paths = make_figures(case, out, methods=specs, inset=inset, which=which, log=log,
                             progress=bar.update,
                             stage_progress=lambda fraction, label: bar.step(label, fraction))
    if not args.quiet:
        for name, path in paths.items():
            print(f"{name}: {path}")
    return 0


def _parse_sets(method, items: Sequence[str]) -> dict:
    out = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise UsageError(f"--set expects KEY=VALUE, got {item!r}")
        out[key.strip()] = method.param(key.strip()).parse(value)
    return out


def _run_inputs(args):
    """Resolve INPUT, noise, method and parameters from the flags or from ``--session``."""
    from carpal_denoise.experiments.session import MethodSpec, load_session
    from carpal_denoise.registry import get_method

    if args.session is None:
        if args.input is None:
            raise UsageError("the following arguments are required: INPUT (or --session FILE)")
        method = get_method(args.method or "ours")
        preset = args.preset or "default"
        overrides = _parse_sets(method, args.set)
        method.resolve(preset, overrides)  # validate before reading files
        return (None, args.input, args.clean, args.noise, args.noise_model or "normal",
                0 if args.seed is None else args.seed, MethodSpec(method.name, preset, overrides))
    given = [flag for flag, v in (("INPUT", args.input), ("--noise", args.noise),
                                  ("--clean", args.clean), ("--noise-model", args.noise_model),
                                  ("--seed", args.seed), ("--preset", args.preset)) if v is not None]
    if given:
        raise UsageError(f"--session fixes the input, noise, seed and preset; remove {', '.join(given)}")
    session = load_session(args.session)
    if len(session.meshes) > 1 or len(session.noise_levels) > 1 or len(session.seeds) > 1:
        raise UsageError(f"{args.session}: a benchmark session (several meshes, levels or seeds); "
                         "use `carpal-denoise bench --session`")
    specs = session.methods
    if args.method is not None:
        specs = [s for s in specs if args.method in (s.name, s.key)]
        if not specs:
            names = ", ".join(s.key for s in session.methods)
            raise UsageError(f"{args.session}: no method {args.method!r}; the session has {names}")
    if len(specs) > 1:
        names = ", ".join(s.key for s in specs)
        raise UsageError(f"{args.session}: has several methods ({names}); choose one with --method")
    spec = specs[0]
    method = get_method(spec.name)
    sets = _parse_sets(method, args.set)
    if sets:
        spec = MethodSpec(spec.name, spec.preset, {**spec.params, **sets}, spec.label)
    spec.resolve()
    ref = session.mesh
    return (session if not sets else None, ref.path, ref.clean_path, session.noise_level,
            session.noise_model, session.seed, spec)


def _cmd_run(args) -> int:
    from carpal_denoise.evaluation.pipeline import load_case, write_csv

    session, input_path, clean_path, noise, noise_model, seed, spec = _run_inputs(args)
    inputs = [input_path, clean_path]
    for path in (args.out, args.csv):
        if path is not None:
            _check_writable_target(path, inputs)
    if args.save_session is not None:
        _check_writable_target(args.save_session, inputs, (".json",))
    from carpal_denoise.cli.progress import Bar
    from carpal_denoise.cli.timing import Phases
    from carpal_denoise.evaluation.pipeline import row_for
    from carpal_denoise.registry import get_method

    phases = Phases(enabled=args.timings)
    with Bar(spec.name, enabled=False if args.quiet else None) as bar:
        bar.step(f"reading {Path(input_path).name}"
                 + (f", adding noise {noise:g}" if noise is not None else ""))
        phases.start("read" + (" + noise" if noise is not None else ""))
        case = load_case(input_path, noise=noise, noise_model=noise_model, seed=seed,
                         clean_path=clean_path)
        release_freed_memory()  # the reader's and the noise's temporaries
        bar.step("starting", 0.0)
        phases.start(f"method {spec.key}")
        # evaluate() is this run followed by row_for; split here to show "measuring".
        # No callback without a bar: then the method need not copy intermediate estimates
        result = get_method(spec.name).run(case.noisy, case.F, preset=spec.preset,
                                           topology=case.topology,
                                           callback=bar if bar.enabled else None, **spec.params)
        # one run: the solvers and graphs the method keeps for the next one go now
        case.topology.derived.clear()
        release_freed_memory()
        bar.step("measuring", 1.0)
        phases.start("metrics")
        row = row_for(case, result)
        if args.out:
            from carpal_denoise.mesh.io import write_mesh

            bar.step(f"writing {Path(args.out).name}", 1.0)
            phases.start("write")
            write_mesh(args.out, result.U, case.F, protect=inputs)
    row["preset"] = spec.row_preset
    protect = inputs
    if args.csv:
        if not args.out:
            phases.start("write")
        write_csv(args.csv, [row], protect=protect)
    if session is not None and session.results:
        from carpal_denoise.experiments.session import compare_results

        matched, diffs = compare_results(session.results, [row])
        for d in diffs:
            print(f"warning: not reproduced: {d}", file=sys.stderr)
        if matched and not diffs and not args.quiet:
            print(f"session: reproduced the stored result of {args.session}", file=sys.stderr)
    if args.save_session:
        from carpal_denoise.experiments.session import Session, save_session

        s = Session.for_run(input_path, methods=[spec], noise_level=noise, noise_model=noise_model,
                            seed=seed, clean=clean_path)
        s.results = [row]
        save_session(args.save_session, s, protect=protect)
    phases.stop()
    if not args.quiet:
        _print_row(row, truth=case.has_truth)
        if not case.has_truth:
            from carpal_denoise.experiments.bench import input_displacement

            d = input_displacement(case, result.U)
            print("  no ground truth (real scan): Q, timing and displacement from the input only")
            print(f"{'disp_mean':>14}: {d['mean']:.6g}  (mean |u - input| / bounding-box diagonal)")
            print(f"{'disp_max':>14}: {d['max']:.6g}  (max |u - input| / bounding-box diagonal)")
    return 0


def _check_writable_target(path: str, inputs, suffixes: Sequence[str] | None = None) -> None:
    from carpal_denoise.mesh.io import WRITE_FORMATS, check_destination

    dest = check_destination(path, protect=inputs)
    allowed = tuple(suffixes) if suffixes is not None else WRITE_FORMATS + (".csv",)
    if dest.suffix.lower() not in allowed:
        raise UsageError(f"{dest}: unsupported output format {dest.suffix!r}")


def _print_row(row: dict, *, truth: bool = True) -> None:
    keys = ("method", "preset", "Eo_deg", "Ef", "Q", "mean_dist", "hausdorff", "volume_change",
            "flipped", "seconds", "iterations")
    for k in keys:
        v = row[k]
        if k == "flipped" and not truth:
            v = "n/a"  # flipped relative to the clean mesh: there is none
        if isinstance(v, float):
            v = "n/a" if v != v else f"{v:.6g}"
        print(f"{k:>14}: {v}")


def _cmd_methods(args) -> int:
    from carpal_denoise.registry import all_methods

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
    from carpal_denoise.cli.progress import Bar
    from carpal_denoise.mesh.io import read_mesh
    from carpal_denoise.mesh.validate import mesh_report

    with Bar("info", enabled=False if args.quiet else None) as bar:
        bar.step(f"reading {Path(args.mesh).name}", 0.0)
        V, F = read_mesh(args.mesh)
        bar.step(f"checking {len(V):,} vertices, {len(F):,} faces", 0.5)
        report = mesh_report(V, F)
    print(f"file: {args.mesh}")
    for line in report.lines():
        print(line)
    return 0


def build_parser(commands: dict[str, Command] | None = None) -> argparse.ArgumentParser:
    parser = _Parser(
        prog="carpal-denoise",
        description="Feature-preserving bone surface denoising and its baselines.",
    )
    from carpal_denoise import __version__

    parser.add_argument("--version", action="version", version=f"carpal-denoise {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    _add_run(sub)
    _add_bench(sub)
    _add_figures(sub)
    sub.add_parser("methods", help="list every method, its presets and parameters")
    p = sub.add_parser("info", help="report a mesh's size and defects")
    p.add_argument("mesh", metavar="MESH")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    for command in (commands or {}).values():
        sub.add_parser(command.name, help=command.help, add_help=False)
    return parser


def _silence_vtk() -> None:
    os.environ.setdefault("VTK_SILENCE_GET_VOID_POINTER_WARNINGS", "1")


def _show_warning(message, category, filename, lineno, file=None, line=None) -> None:
    from carpal_denoise.cli.progress import write_line

    write_line(f"warning: {message}", sys.stderr)


def _clear_bars() -> None:
    """Clear any progress bar still on screen, so an ``error:`` line stands alone."""
    from carpal_denoise.cli.progress import clear_all

    clear_all()


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the console script; returns the exit status."""
    argv = list(sys.argv[1:] if argv is None else argv)
    _silence_vtk()
    limit_blas_threads()
    keep_freed_memory()  # large arrays reused, not faulted in again (glibc)
    no_huge_pages()  # no stalls on first touching 2 MB pages
    one_malloc_arena()  # what worker threads free, the next phase reuses
    commands = _plugin_commands()
    parser = build_parser(commands)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("default")
            warnings.showwarning = _show_warning  # one `warning:` line each, plug-in commands too
            if argv and argv[0] in commands:
                return int(commands[argv[0]].main(argv[1:]) or 0)
            args = parser.parse_args(argv)
            if args.command is None:
                parser.print_help()
                return 2
            if args.command == "run":
                return _cmd_run(args)
            if args.command == "bench":
                return _cmd_bench(args)
            if args.command == "figures":
                return _cmd_figures(args)
            if args.command == "methods":
                return _cmd_methods(args)
            if args.command == "info":
                return _cmd_info(args)
        raise UsageError(f"unknown command {args.command!r}")
    except MeshError as exc:
        _clear_bars()
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        _clear_bars()
        print("error: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # e.g. `carpal-denoise methods | head`: the reader left
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0


if __name__ == "__main__":
    sys.exit(main())
