"""Feature-preserving ``ours`` (issue 14): CAD parts and CT bones, error and CPU time.

Every method at its ``default`` preset (``ours`` also at ``feature`` and ``paper`` if
asked), noise ``add_noise(V, F, level, model, seed)`` for the cases below, seeds 0-2.
CPU time (``time.process_time``) of each run is recorded: the machine is shared, and CPU
time is less sensitive to the other processes than wall time.  Methods run one after the
other on the same noisy mesh (interleaved), so load changes hit all of them alike.

Usage::

    python benchmarks/bench_ours_feature.py cad   [--methods ours,gnf,rmd,bnf] [--seeds 0,1,2]
    python benchmarks/bench_ours_feature.py bones [--methods ours,gnf,rmd,bnf]

Prints a Markdown table per mesh and case (mean Eo over the seeds, median CPU s), and for
the crease score of the detector of ``scheme='auto'`` (:func:`crease_score`, mean over seeds).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from carpal_denoise import Topology, add_noise, compute_metrics  # noqa: E402
from carpal_denoise.mesh.io import read_mesh  # noqa: E402
from carpal_denoise.method.normals import crease_score  # noqa: E402
from carpal_denoise.registry import get_method  # noqa: E402

DATA = ROOT.parent / "shared" / "data"
CAD = ["fandisk.obj", "block.obj", "partLp.obj", "sharp_sphere.off", "rocker-arm.obj"]
CAD_CASES = [("normal", 0.3), ("normal", 0.5), ("gaussian", 0.3)]
BONES = ["Scaphoid", "Lunate", "Capitate", "Pisiform"]
BONE_CASES = [("normal", 0.5), ("normal", 0.7)]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("set", choices=("cad", "bones"))
    ap.add_argument("--methods", default="ours,gnf,rmd,bnf",
                    help="comma-separated; METHOD:PRESET picks a preset (default: default)")
    ap.add_argument("--seeds", default="0,1,2")
    args = ap.parse_args(argv)
    seeds = [int(s) for s in args.seeds.split(",")]
    specs = [m.partition(":") for m in args.methods.split(",")]
    specs = [(name, preset or "default") for name, _, preset in specs]
    if args.set == "cad":
        paths, cases = [DATA / "cad" / n for n in CAD], CAD_CASES
    else:
        paths, cases = [DATA / "bones" / f"ControlSample1_R_{b}.ply" for b in BONES], BONE_CASES
    print(f"# load average at start: {open('/proc/loadavg').read().split()[:3]}", flush=True)
    rows = []
    for path in paths:
        V, F = read_mesh(path)
        topo = Topology(F, len(V))
        for model, level in cases:
            err: dict = {s: [] for s in specs}
            cpu: dict = {s: [] for s in specs}
            scores = []
            for seed in seeds:
                N = add_noise(V, F, level, model=model, seed=seed, topology=topo)
                scores.append(crease_score(N, F, topo)[0])
                for name, preset in specs:
                    t = time.process_time()
                    res = get_method(name).run(N, F, preset=preset, topology=topo)
                    cpu[(name, preset)].append(time.process_time() - t)
                    err[(name, preset)].append(compute_metrics(V, res.U, F, topology=topo).Eo_deg)
            row = {"mesh": path.stem, "case": f"{model} {level}", "score": statistics.mean(scores)}
            for s in specs:
                row[s] = (statistics.mean(err[s]), statistics.median(cpu[s]))
            rows.append(row)
            print(f"{path.stem} {model} {level} crease score {row['score']:.3f} "
                  + " ".join(f"{n}:{p} {row[(n, p)][0]:.2f} ({row[(n, p)][1]:.2f}s)" for n, p in specs),
                  file=sys.stderr, flush=True)
    head = " | ".join(f"{n}" + ("" if p == "default" else f":{p}") for n, p in specs)
    print(f"| mesh | case | crease score | {head} |")
    print("|---|---|---|" + "---|" * len(specs))
    for row in rows:
        cells = " | ".join(f"{row[s][0]:.2f} ({row[s][1]:.2f} s)" for s in specs)
        print(f"| {row['mesh']} | {row['case']} | {row['score']:.3f} | {cells} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
