"""Crease detector of ``ours`` ``scheme='auto'`` (issue 14): value and decision per mesh.

For every mesh and noise case prints the old statistic (:func:`feature_share`), the new
one (:func:`crease_score`: score and share of sharp jumps), the decision of the preset
``default`` and the detector's CPU time.  With ``--truth`` also runs the two schemes
alone (presets ``default`` with ``scheme='vertices'`` and ``'face-normals'``) on meshes
below 100k vertices and prints their Eo (first seed only), so the decision can be checked against the
scheme that wins (needs the clean mesh; the detector does not).

Meshes: the CAD parts and all bones of ``../shared/data`` (CT carpals, radius, ulna,
the hand bones, the 618k metacarpal), the embedded frog bone and sharp block, and
synthetic ones: icospheres, an ellipsoid, a cube, and two "scan-like" depth-map
surfaces on a jittered, non-uniform grid (a smooth one and a roof with a crease).

Usage::

    python benchmarks/bench_detector.py [--seeds 0,1,2] [--truth] [--only SUBSTRING] [--subdivided]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))

from conftest import cube, icosphere, scan_like  # noqa: E402

from carpal_denoise import Topology, add_noise, compute_metrics  # noqa: E402
from carpal_denoise.mesh.io import read_mesh  # noqa: E402
from carpal_denoise.method.algorithm import PRESETS  # noqa: E402
from carpal_denoise.method.normals import (  # noqa: E402
    auto_choice,
    crease_score,
    facing_share,
    feature_share,
)
from carpal_denoise.registry import get_method  # noqa: E402

DATA = ROOT.parent / "shared" / "data"
CASES = [("normal", 0.0), ("normal", 0.3), ("normal", 0.5), ("normal", 0.7), ("gaussian", 0.3)]


def midpoint_subdivision(V: np.ndarray, F: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Every triangle split in four at its edge midpoints (same shape, 4x the faces)."""
    topo = Topology(F, len(V))
    W = np.concatenate([V, V[topo.edges].mean(axis=1)])
    ab, bc, ca = (topo.face_edges + topo.n_vertices).T
    a, b, c = F.T
    return W, np.concatenate([np.stack(t, 1) for t in ((a, ab, ca), (b, bc, ab), (c, ca, bc), (ab, bc, ca))])


def meshes(subdivided: bool = False):
    if subdivided:  # the resolution check: the same shapes at 4x the faces
        for rel in ["cad/fandisk.obj", "cad/block.obj", "bones/ControlSample1_R_Pisiform.ply"]:
            name = Path(rel).stem.replace("ControlSample1_R_", "CT ")
            yield "subdivided", f"{name} x4", lambda r=rel: midpoint_subdivision(*read_mesh(DATA / r))
        frog = ROOT / "assets" / "frog_bone.ply"
        yield "subdivided", "frog_bone x4", lambda: midpoint_subdivision(*read_mesh(frog))
        return
    for name in ["fandisk.obj", "block.obj", "partLp.obj", "sharp_sphere.off", "rocker-arm.obj", "bumpy.off"]:
        yield "cad", name.split(".")[0], lambda n=name: read_mesh(DATA / "cad" / n)
    for path in sorted((DATA / "bones").glob("*.ply")):
        yield "bone", path.stem.replace("ControlSample1_R_", "CT "), lambda p=path: read_mesh(p)
    yield "bone", "MC3 618k", lambda: read_mesh(DATA / "large" / "MC3_loop2_618k.ply")
    for name in ["frog_bone", "sharp_block"]:
        yield "asset", name, lambda n=name: read_mesh(ROOT / "assets" / f"{n}.ply")
    yield "synthetic", "icosphere(2)", lambda: icosphere(2)
    yield "synthetic", "icosphere(4)", lambda: icosphere(4)
    yield "synthetic", "ellipsoid", lambda: (icosphere(4)[0] * [1.0, 0.6, 0.35], icosphere(4)[1])
    yield "synthetic", "cube(16)", lambda: cube(16)
    yield "synthetic", "scan smooth", lambda: scan_like("smooth")
    yield "synthetic", "scan roof", lambda: scan_like("roof")


def _vote(flags: list) -> str:
    return f"{sum(flags)}/{len(flags)}"


def _choices(picks: list) -> str:
    return ", ".join(f"{name} {picks.count(name)}/{len(picks)}" for name in sorted(set(picks)))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="0,1,2")
    ap.add_argument("--truth", action="store_true")
    ap.add_argument("--only", default="")
    ap.add_argument("--subdivided", action="store_true",
                    help="instead: fandisk, block, the CT pisiform and the frog bone, subdivided once")
    args = ap.parse_args(argv)
    seeds = [int(s) for s in args.seeds.split(",")]
    p = {**PRESETS["default"]}
    ours = get_method("ours")
    print(f"# load average at start: {open('/proc/loadavg').read().split()[:3]}", flush=True)
    print("| set | mesh | V | case | share (old) | score | sharp share | facing | old: creased | new: auto "
          "| detector CPU s |" + (" Eo vertices | Eo face | winner |" if args.truth else ""))
    print("|---|---|---|---|---|---|---|---|---|---|---|" + ("---|---|---|" if args.truth else ""))
    for kind, name, load in meshes(args.subdivided):
        if args.only and args.only not in name:
            continue
        try:
            V, F = load()
        except OSError:
            continue
        topo = Topology(F, len(V))
        for model, level in CASES:
            if level == 0.0 and seeds[0] != seeds[-1]:
                run_seeds = seeds[:1]
            else:
                run_seeds = seeds
            shares, scores, sharps, facing, old, new, cpu, ev, ef = [], [], [], [], [], [], [], [], []
            for seed in run_seeds:
                N = add_noise(V, F, level, model=model, seed=seed, topology=topo)
                shares.append(feature_share(N, F, topo))
                t = time.process_time()
                sc, sh = crease_score(N, F, topo)
                facing.append(facing_share(N, F, topo))
                cpu.append(time.process_time() - t)
                scores.append(sc)
                sharps.append(sh)
                old.append(shares[-1] >= 0.02)
                new.append(auto_choice(N, topo, p))
                if args.truth and seed == run_seeds[0] and len(V) < 100_000 and level > 0:
                    for scheme, out in (("vertices", ev), ("face-normals", ef)):
                        res = ours.run(N, F, preset="default", scheme=scheme, topology=topo)
                        out.append(compute_metrics(V, res.U, F, topology=topo).Eo_deg)
            case = "clean" if level == 0 else f"{model[0]}{level}"
            row = (f"| {kind} | {name} | {len(V)} | {case} | {statistics.mean(shares):.4f} | "
                   f"{statistics.mean(scores):.3f} ({min(scores):.3f}–{max(scores):.3f}) | "
                   f"{statistics.mean(sharps):.4f} | {statistics.mean(facing):.2f} | {_vote(old)} | "
                   f"{_choices(new)} | "
                   f"{statistics.median(cpu):.3f} |")
            if args.truth:
                if ev:
                    a, b = statistics.mean(ev), statistics.mean(ef)
                    row += f" {a:.2f} | {b:.2f} | {'face' if b < a else 'vertices'} |"
                else:
                    row += " | | |"
            print(row, flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
