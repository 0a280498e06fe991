"""Mesh reading speed (issue 12, item 7): ``read_mesh`` against an older revision and the libraries.

Times, interleaved in one process, on one large PLY:

- ``read_mesh`` of this tree,
- ``read_mesh`` of the io.py at ``--before`` (a git revision; the hand-written parser),
- plyfile alone (fixed-length face lists, as ``read_mesh`` calls it), meshio and trimesh
  (each only when installed), each without the header check and validation.

Every reader must return the same arrays as this tree's ``read_mesh``.  Medians and the
spread over ``--repeat`` rounds, and the load average before and after.

Usage::

    python benchmarks/bench_io.py [--mesh PATH] [--before REV] [--repeat N]
"""

from __future__ import annotations

import argparse
import importlib.util
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from carpal_denoise.mesh.io import read_mesh

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data"


def _old_reader(rev: str):
    """``read_mesh`` from ``denoise/mesh/io.py`` at a git revision."""
    src = subprocess.run(["git", "show", f"{rev}:denoise/mesh/io.py"], cwd=ROOT, check=True,
                         capture_output=True, text=True).stdout
    folder = Path(tempfile.mkdtemp())
    (folder / "old_io.py").write_text(src)
    spec = importlib.util.spec_from_file_location("old_io", folder / "old_io.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.read_mesh


def _libraries(path: Path) -> dict:
    readers = {}
    try:
        import plyfile

        def read_plyfile():
            ply = plyfile.PlyData.read(str(path), known_list_len={"face": {"vertex_indices": 3}})
            v = ply["vertex"].data
            return (np.column_stack([v["x"], v["y"], v["z"]]).astype(np.float64),
                    ply["face"].data["vertex_indices"].astype(np.int64))

        readers["plyfile (raw)"] = read_plyfile
    except ImportError:
        pass
    try:
        import meshio

        def read_meshio():
            m = meshio.read(str(path))
            return m.points.astype(np.float64), m.cells_dict["triangle"].astype(np.int64)

        readers["meshio (raw)"] = read_meshio
    except ImportError:
        pass
    try:
        import trimesh

        def read_trimesh():
            m = trimesh.load_mesh(str(path), process=False, maintain_order=True)
            return np.asarray(m.vertices, np.float64), np.asarray(m.faces, np.int64)

        readers["trimesh (raw)"] = read_trimesh
    except ImportError:
        pass
    return readers


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--mesh", type=Path, default=DATA / "large" / "MC3_loop2_618k.ply")
    ap.add_argument("--before", default="3fa1c37", help="git revision of the hand-written parser")
    ap.add_argument("--repeat", type=int, default=7)
    args = ap.parse_args(argv)
    if not args.mesh.is_file():
        print(f"error: {args.mesh}: no such file", file=sys.stderr)
        return 2
    readers = {"read_mesh (this tree)": lambda: read_mesh(args.mesh)}
    old = _old_reader(args.before)
    readers[f"read_mesh ({args.before})"] = lambda: old(args.mesh)
    readers.update(_libraries(args.mesh))
    V, F = read_mesh(args.mesh)
    for name, fn in readers.items():  # warm-up and agreement
        V2, F2 = fn()
        if not (np.array_equal(V2, V) and np.array_equal(F2, F)):
            print(f"error: {name} reads a different mesh", file=sys.stderr)
            return 1
    load = Path("/proc/loadavg").read_text().split()[:3]
    times = {name: [] for name in readers}
    for _ in range(args.repeat):
        for name, fn in readers.items():
            t0 = time.perf_counter()
            fn()
            times[name].append(time.perf_counter() - t0)
    print(f"{args.mesh.name}: {len(V)} vertices, {len(F)} faces; {args.repeat} interleaved rounds")
    print(f"{'reader':28s} {'median ms':>10s} {'min':>8s} {'max':>8s}")
    for name, ts in times.items():
        print(f"{name:28s} {1e3 * statistics.median(ts):10.1f} {1e3 * min(ts):8.1f} {1e3 * max(ts):8.1f}")
    print(f"load average before {' '.join(load)}, after "
          f"{' '.join(Path('/proc/loadavg').read_text().split()[:3])}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
