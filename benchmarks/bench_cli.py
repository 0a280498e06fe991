"""The ``carpal-denoise run`` command at 618k vertices: time, CPU and peak memory per preset.

Runs ``python -m carpal_denoise run MESH --noise 0.5 --quiet --timings --preset P`` in a
child process ``--runs`` times per preset, the presets alternating, and prints per preset
the elapsed seconds (median, min-max), user + system CPU seconds and the peak resident
memory (``ru_maxrss`` of the child, as ``/usr/bin/time -v`` reports it), then the median
of every phase of ``--timings`` (start-up = interpreter and imports, read + noise, the
method, the metrics, writing).

``--split`` adds one in-process breakdown per preset in a fresh child: imports, reading,
topology + noise, the crease detector of ``scheme='auto'`` (``default`` only: it runs
inside the method's phase of ``--timings``), the method, the metrics.

``--tree DIR`` also runs the CLI of another checkout (e.g. ``git archive`` of an older
commit, its ``denoise`` folder importable as ``carpal_denoise``), interleaved with this
one, for before/after tables on the same machine state; its rows are labelled by the
folder.  The machine is shared: the load average is printed before and after.

Usage::

    python benchmarks/bench_cli.py [--runs 5] [--presets default,paper] [--split]
                                   [--mesh PATH] [--noise 0.5] [--tree DIR ...]
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
MESH = ROOT.parent.parent / "shared" / "data" / "large" / "MC3_loop2_618k.ply"
if not MESH.exists():
    MESH = Path("/work/shared/data/large/MC3_loop2_618k.ply")


def _loadavg() -> str:
    try:
        return Path("/proc/loadavg").read_text().strip()
    except OSError:
        return "n/a"


def _tree_env(tree: Path | None) -> dict:
    """Environment of a child that imports ``carpal_denoise`` from ``tree`` (None: this one)."""
    env = dict(os.environ)
    if tree is not None:
        pkg = Path(tempfile.gettempdir()) / f"bench_cli_{abs(hash(str(tree.resolve())))}"
        link = pkg / "carpal_denoise"
        if not link.exists():
            pkg.mkdir(parents=True, exist_ok=True)
            link.symlink_to(tree.resolve() / "denoise")
            for sub in ("baselines", "app", "assets"):  # package-dir of pyproject.toml
                target = tree.resolve() / "denoise" / sub
                if not target.exists() and (tree / sub).exists():
                    target.symlink_to(tree.resolve() / sub)
        env["PYTHONPATH"] = str(pkg) + os.pathsep + env.get("PYTHONPATH", "")
    return env


def run_cli(mesh: Path, noise: float, preset: str, tree: Path | None) -> dict:
    """One CLI run in a child process: elapsed, CPU, max RSS and the --timings rows."""
    cmd = [sys.executable, "-m", "carpal_denoise", "run", str(mesh), "--noise", str(noise),
           "--quiet", "--preset", preset]
    timings = tree is None or "--timings" in (tree / "denoise" / "cli" / "main.py").read_text()
    if timings:
        cmd.append("--timings")
    with tempfile.TemporaryFile("w+") as err:
        t0 = time.perf_counter()
        proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=err, env=_tree_env(tree))
        _, status, usage = os.wait4(proc.pid, 0)
        elapsed = time.perf_counter() - t0
        proc.returncode = os.waitstatus_to_exitcode(status)
        err.seek(0)
        text = err.read()
    if proc.returncode != 0:
        raise SystemExit(f"run failed ({proc.returncode}): {' '.join(cmd)}\n{text}")
    phases = {}
    for line in text.splitlines():
        words = line.rsplit(None, 4)
        if len(words) == 5 and words[0] not in ("phase",) and not line.startswith("total"):
            try:
                phases[words[0]] = (float(words[1]), float(words[2]), float(words[4]))
            except ValueError:
                pass
    return {"elapsed": elapsed, "user": usage.ru_utime, "sys": usage.ru_stime,
            "rss_mb": usage.ru_maxrss / 1024, "phases": phases}


def _med(values) -> str:
    values = list(values)
    return f"{statistics.median(values):.2f} ({min(values):.2f}-{max(values):.2f})"


def report(label: str, runs: list[dict]) -> None:
    print(f"\n{label}: {len(runs)} runs")
    print(f"  elapsed s       {_med(r['elapsed'] for r in runs)}")
    print(f"  user + sys s    {_med(r['user'] + r['sys'] for r in runs)}"
          f"   (user {statistics.median(r['user'] for r in runs):.2f}, "
          f"sys {statistics.median(r['sys'] for r in runs):.2f})")
    print(f"  max RSS MB      {_med(r['rss_mb'] for r in runs)}"
          f"   ({max(r['rss_mb'] for r in runs) * 1024:.0f} kB at most)")
    names = [n for n in runs[0]["phases"] if all(n in r["phases"] for r in runs)]
    if names:
        print(f"  {'phase':<22} {'wall s':>20} {'cpu s':>7} {'peak MB':>8}")
        for n in names:
            wall = [r["phases"][n][0] for r in runs]
            cpu = statistics.median(r["phases"][n][1] for r in runs)
            peak = statistics.median(r["phases"][n][2] for r in runs)
            print(f"  {n:<22} {_med(wall):>20} {cpu:7.2f} {peak:8.0f}")


# ------------------------------------------------------------------ in-process split
def split(mesh: Path, noise: float, preset: str) -> None:
    """Child: each phase of the CLI's run in turn, timed (wall, CPU) with the peak so far."""
    import resource

    t_start = time.perf_counter()
    from carpal_denoise.runtime import keep_freed_memory, limit_blas_threads

    limit_blas_threads()
    keep_freed_memory()
    try:
        from carpal_denoise.runtime import no_huge_pages, one_malloc_arena, release_freed_memory
    except ImportError:  # an older tree
        no_huge_pages = one_malloc_arena = release_freed_memory = lambda: None  # noqa: E731
    no_huge_pages()
    one_malloc_arena()  # as the CLI
    import importlib

    importlib.import_module("carpal_denoise.cli.main")
    from carpal_denoise.evaluation.pipeline import make_case, row_for
    from carpal_denoise.mesh.io import read_mesh
    from carpal_denoise.method.normals import auto_choice
    from carpal_denoise.registry import get_method

    rows = []
    mark = [t_start, 0.0]

    def phase(name: str) -> None:
        t, c = time.perf_counter(), time.process_time()
        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
        rows.append((name, t - mark[0], c - mark[1], peak))
        mark[:] = [t, c]

    method = get_method("ours")
    method.warm_up()
    phase("imports + warm-up")
    V, F = read_mesh(mesh)
    phase("read")
    case = make_case(V, F, model=mesh.stem, noise=noise)
    del V, F
    release_freed_memory()
    phase("topology + noise")
    params = method.resolve(preset)
    if params.get("scheme") == "auto":
        choice = auto_choice(case.noisy, case.topology, params)  # cached for the run below
        phase(f"detector ({choice})")
    result = method.run(case.noisy, case.F, preset=preset, topology=case.topology)
    case.topology.derived.clear()
    release_freed_memory()
    phase(f"method ({result.seconds:.2f} s own)")
    row_for(case, result)
    phase("metrics")
    print(f"\nin-process split, preset {preset} (load {_loadavg()})")
    print(f"  {'phase':<26} {'wall s':>7} {'cpu s':>7} {'peak MB':>8}")
    for name, wall, cpu, peak in rows:
        print(f"  {name:<26} {wall:7.2f} {cpu:7.2f} {peak:8.0f}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--presets", default="default,paper")
    ap.add_argument("--mesh", type=Path, default=MESH)
    ap.add_argument("--noise", type=float, default=0.5)
    ap.add_argument("--tree", type=Path, action="append", default=[],
                    help="also run the CLI of this checkout (interleaved)")
    ap.add_argument("--split", action="store_true", help="add the in-process breakdown")
    ap.add_argument("--child-split", metavar="PRESET", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child_split:
        split(args.mesh, args.noise, args.child_split)
        return 0
    if not args.mesh.exists():
        print(f"no mesh at {args.mesh}", file=sys.stderr)
        return 2
    presets = [p.strip() for p in args.presets.split(",") if p.strip()]
    trees: list[Path | None] = [None, *args.tree]
    print(f"{args.mesh.name}, noise {args.noise}, presets {', '.join(presets)}, {args.runs} runs each")
    print(f"load before: {_loadavg()}")
    results: dict[tuple, list] = {}
    for _ in range(args.runs):
        for preset in presets:
            for tree in trees:
                results.setdefault((tree, preset), []).append(run_cli(args.mesh, args.noise, preset, tree))
    print(f"load after: {_loadavg()}")
    for (tree, preset), runs in results.items():
        report(f"{'this tree' if tree is None else tree}, preset {preset}", runs)
    if args.split:
        for preset in presets:
            for tree in trees:
                if tree is not None:
                    print(f"\n(split of {tree})", end="")
                subprocess.run([sys.executable, __file__, "--child-split", preset, "--mesh", str(args.mesh),
                                "--noise", str(args.noise)], check=True, env=_tree_env(tree))
    return 0


if __name__ == "__main__":
    sys.exit(main())
