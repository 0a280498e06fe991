"""Scale and cancellation benchmark (issue 8).

1. Every registered method through the CLI (`carpal-denoise run`, its own process) on a
   large mesh: wall time of the method (the CSV `seconds`), total process time and peak
   resident memory (``ru_maxrss`` of the child).
2. Cancellation latency: the longest gap between two yields of each method's generator
   on a bone-sized mesh, i.e. how long a cancel can wait before the run stops.

Usage::

    python benchmarks/bench_scale.py [--large PATH] [--bone PATH] [--methods a,b] [--skip-large]
"""

from __future__ import annotations

import argparse
import csv
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
DATA = ROOT.parent / "shared" / "data"


def run_child(mesh: Path, method: str, noise: float) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "row.csv"
        cmd = [sys.executable, "-m", "carpal_denoise", "run", str(mesh), "--noise", str(noise),
               "--method", method, "--csv", str(out), "--quiet"]
        t0 = time.perf_counter()
        before = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
        proc = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT)
        wall = time.perf_counter() - t0
        peak_kb = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
        row = {"method": method, "process_s": wall, "rc": proc.returncode,
               "peak_MiB": peak_kb / 1024 if peak_kb > before else float("nan")}
        if proc.returncode == 0:
            r = next(csv.DictReader(out.open()))
            row.update(seconds=float(r["seconds"]), Eo_deg=float(r["Eo_deg"] or "nan"))
        else:
            row.update(seconds=float("nan"), Eo_deg=float("nan"),
                       error=proc.stderr.strip().splitlines()[-1][:120] if proc.stderr else "")
        return row


def peak_rss_of(mesh: Path, method: str, noise: float) -> dict:
    """Run in a fresh interpreter so that ru_maxrss is this run's alone."""
    code = (
        "import resource, sys, json; sys.argv = ['x']\n"
        f"sys.path.insert(0, {str(ROOT)!r})\n"
        "from bench_scale import run_child\n"
        f"r = run_child(__import__('pathlib').Path({str(mesh)!r}), {method!r}, {noise!r})\n"
        "print(json.dumps(r))\n"
    )
    env = dict(os.environ, PYTHONPATH=str(Path(__file__).parent))
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env)
    import json

    return json.loads(out.stdout.strip().splitlines()[-1])


def yield_gaps(mesh: Path, method: str, noise: float) -> tuple[float, int, float]:
    from carpal_denoise.evaluation.pipeline import load_case
    from carpal_denoise.registry import get_method

    case = load_case(mesh, noise=noise, seed=0)
    gen = get_method(method).steps(case.noisy, case.F, topology=case.topology)
    gaps, t = [], time.perf_counter()
    total0 = t
    try:
        while True:
            next(gen)
            now = time.perf_counter()
            gaps.append(now - t)
            t = now
    except StopIteration:
        gaps.append(time.perf_counter() - t)
    return max(gaps), len(gaps), time.perf_counter() - total0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--large", type=Path, default=DATA / "large" / "MC3_loop2_618k.ply")
    ap.add_argument("--bone", type=Path, default=DATA / "bones" / "ControlSample1_R_Scaphoid.ply")
    ap.add_argument("--methods", default="all")
    ap.add_argument("--noise", type=float, default=0.5)
    ap.add_argument("--skip-large", action="store_true")
    args = ap.parse_args()
    from carpal_denoise.registry import method_names

    methods = method_names() if args.methods == "all" else args.methods.split(",")
    print(f"## Cancellation latency on {args.bone.name} (longest gap between yields)\n")
    print("| method | longest gap (s) | yields | total (s) |\n|---|---:|---:|---:|")
    for m in methods:
        gap, n, total = yield_gaps(args.bone, m, args.noise)
        print(f"| {m} | {gap:.3f} | {n} | {total:.2f} |", flush=True)
    if args.skip_large or not args.large.is_file():
        return 0
    print(f"\n## Every method through the CLI on {args.large.name}\n")
    print("| method | method s | process s | peak RSS (MiB) | Eo (deg) | status |")
    print("|---|---:|---:|---:|---:|---|")
    for m in methods:
        r = peak_rss_of(args.large, m, args.noise)
        status = "ok" if r["rc"] == 0 else f"exit {r['rc']}: {r.get('error', '')}"
        print(f"| {m} | {r['seconds']:.2f} | {r['process_s']:.1f} | {r['peak_MiB']:.0f} | "
              f"{r['Eo_deg']:.2f} | {status} |", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
