"""Which mesh library passes the bad-input corpus, the pinned behaviours and the fuzz suite, per format.

The measurement behind docs/io.md (issue 12, item 7).  Each candidate reads the files raw
(no header check of ours) and its output goes through ``as_mesh``; a library exception is
a refusal, a ``MemoryError``, a ``SystemExit`` or a read longer than 10 s a crash.
``ours`` is ``read_mesh`` of this tree.  Needs plyfile, meshio, trimesh and pyvista.

Usage (from the repository root)::

    python benchmarks/io_candidates.py
"""

from __future__ import annotations

import signal
import sys
import tempfile
import warnings
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT / "tests"), str(ROOT / "tests" / "core")]

import test_io  # noqa: E402
import test_properties  # noqa: E402
from conftest import SHARED_DATA, icosphere  # noqa: E402

from carpal_denoise.mesh.io import _triangulate, read_mesh, write_mesh  # noqa: E402
from carpal_denoise.mesh.validate import MeshError, as_mesh  # noqa: E402

NO_FACES = np.zeros((0, 3), np.int64)
PLY_HEAD = b"ply\nformat %s 1.0\nelement vertex %d\nproperty float x\nproperty float y\nproperty float z\n"
FACE_LIST = b"property list uchar int vertex_indices\n"


def read_plyfile(path: Path):
    import plyfile

    ply = plyfile.PlyData.read(str(path))
    v = ply["vertex"].data
    V = np.column_stack([v["x"], v["y"], v["z"]]).astype(float)
    if "face" not in ply:
        return V, NO_FACES
    return V, _triangulate([list(f) for f in ply["face"].data["vertex_indices"]], path)


def read_meshio(path: Path):
    import meshio

    mesh = meshio.read(str(path))
    polys = [list(r) for c in mesh.cells if c.type in ("triangle", "quad", "polygon") for r in c.data]
    return np.asarray(mesh.points, float)[:, :3], _triangulate(polys, path) if polys else NO_FACES


def read_trimesh(path: Path):
    import trimesh

    mesh = trimesh.load_mesh(str(path), process=False, maintain_order=True)
    return np.asarray(mesh.vertices, float), np.asarray(mesh.faces, np.int64)


READERS = {
    "ours": (read_mesh, (".ply", ".stl", ".obj", ".off")),
    "plyfile": (read_plyfile, (".ply",)),
    "meshio": (read_meshio, (".ply", ".stl", ".obj", ".off")),
    "trimesh": (read_trimesh, (".ply", ".stl", ".obj", ".off")),
}


def _alarm(*_):
    raise TimeoutError


def attempt(read, path: Path):
    """``('ok', V, F)``, ``('refused', message)`` or ``('crash', what)``."""
    signal.signal(signal.SIGALRM, _alarm)
    signal.alarm(10)
    try:
        V, F = as_mesh(*read(path))
        return ("ok", V, F)
    except MeshError as exc:
        return ("refused", str(exc))
    except TimeoutError:
        return ("crash", "hang > 10 s")
    except (MemoryError, SystemExit) as exc:
        return ("crash", type(exc).__name__)
    except Exception as exc:  # a library's own error: a guard would make it a MeshError
        return ("refused", f"{type(exc).__name__}: {exc}")
    finally:
        signal.alarm(0)


def ok(check=lambda V, F: True):
    return lambda r: r[0] == "ok" and check(r[1], r[2])


def refused(r):
    return r[0] == "refused"


def cases(ext: str, tmp: Path):
    """``(name, path, check)`` for one format: the corpus of tests/core/test_io.py and more."""
    out = []

    def put(name: str, blob: bytes, check):
        p = tmp / f"{name}{ext}"
        p.write_bytes(blob)
        out.append((name, p, check))

    for name, blob in test_io.BAD.items():
        if name.endswith(ext):
            put("bad-" + name[: -len(ext)], blob, refused)
    V0, F0 = icosphere(2)
    full = write_mesh(tmp / f"full{ext}", V0, F0).read_bytes()
    exact = ok(lambda V, F: np.array_equal(F, F0) and np.allclose(V, V0, rtol=0, atol=1e-15))
    put("round-trip", full, ok() if ext == ".stl" else exact)
    put("cut-half", full[: len(full) // 2], refused)
    put("cut-7", full[:-7], refused)
    if ext == ".ply":
        import pyvista as pv

        poly = pv.PolyData.from_regular_faces(V0, F0)
        for binary in (False, True):
            poly.save(tmp / f"pv{binary}.ply", binary=binary)
            out.append((f"pyvista-binary={binary}", tmp / f"pv{binary}.ply",
                        ok(lambda V, F: np.array_equal(F, F0))))
        quad = PLY_HEAD % (b"ascii", 4) + b"element face 1\n" + FACE_LIST + b"end_header\n"
        put("ascii-quad", quad + b"0 0 0\n1 0 0\n1 1 0\n0 1 0\n4 0 1 2 3\n",
            ok(lambda V, F: F.tolist() == [[0, 1, 2], [0, 2, 3]]))
        huge = PLY_HEAD % (b"binary_little_endian", 3) + b"element face 99999999999999\n" + FACE_LIST
        put("huge-face-count", huge + b"end_header\n" + bytes(36), refused)
        oob = PLY_HEAD % (b"ascii", 3) + b"element face 1\n" + FACE_LIST + b"end_header\n"
        put("index-out-of-range", oob + b"0 0 0\n1 0 0\n0 1 0\n3 0 1 9\n", refused)
    if ext == ".stl":
        import pyvista as pv

        pv.PolyData.from_regular_faces(V0, F0).save(tmp / "pv.stl", binary=False)
        out.append(("pyvista-ascii", tmp / "pv.stl", ok(lambda V, F: len(V) == len(V0))))
        corners = V0[F0].reshape(-1, 3).astype(np.float32).astype(float)
        first = corners[np.sort(np.unique(corners, axis=0, return_index=True)[1])]
        put("weld-order", full, ok(lambda V, F: np.array_equal(V, first)))
    if ext == ".obj":
        put("quad", b"v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nf 1 2 3 4\n",
            ok(lambda V, F: F.tolist() == [[0, 1, 2], [0, 2, 3]]))
        put("texture-negative", b"v 0 0 0\nv 1 0 0\nv 0 1 0\nvt 0 0\nvn 0 0 1\nf 1/1/1 2/1/1 3/1/1\n"
            b"f -3 -2 -1\n", ok(lambda V, F: F.tolist() == [[0, 1, 2], [0, 1, 2]]))
        put("index-0", b"v 0 0 0\nv 1 0 0\nv 0 1 0\nf 0 1 2\n", refused)
        out.append(("fandisk", SHARED_DATA / "cad" / "fandisk.obj", ok(lambda V, F: len(V) == 6475)))
    if ext == ".off":
        put("quad", b"OFF\n4 1 0\n0 0 0\n1 0 0\n1 1 0\n0 1 0\n4 0 1 2 3\n", ok(lambda V, F: len(F) == 2))
        put("missing-face", b"OFF\n3 2 0\n0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n", refused)
        for name in ("bumpy", "sharp_sphere"):
            out.append((name, SHARED_DATA / "cad" / f"{name}.off", ok()))
    return [c for c in out if c[1].is_file()]


def fuzz(read, ext: str, tmp: Path):
    """The 150 mutations of tests/core/test_properties.py: loaded, refused, crashes."""
    V, F = icosphere(1)
    good = write_mesh(tmp / f"good{ext}", V, F).read_bytes()
    rng = np.random.default_rng([ord(c) for c in ext])
    target = tmp / f"fuzz{ext}"
    counts = {"ok": 0, "refused": 0}
    crashes = []
    for blob in test_properties._mutations(good, rng, 150):
        target.write_bytes(blob)
        r = attempt(read, target)
        if r[0] == "crash":
            crashes.append(r[1])
        else:
            counts[r[0]] += 1
    return counts, crashes


def main() -> int:
    tmp = Path(tempfile.mkdtemp())
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for lib, (read, formats) in READERS.items():
            for ext in formats:
                fails = []
                for name, path, check in cases(ext, tmp):
                    r = attempt(read, path)
                    if not check(r):
                        fails.append(f"{name}: {r[0]}" + (f" ({r[1][:70]})" if r[0] != "ok" else ""))
                counts, crashes = fuzz(read, ext, tmp)
                print(f"{lib:8s} {ext}: {len(fails)} pinned cases failed; fuzz: {counts['ok']} loaded, "
                      f"{counts['refused']} refused, {len(crashes)} crashed {sorted(set(crashes))}")
                for line in fails:
                    print("    ", line)
    return 0


if __name__ == "__main__":
    sys.exit(main())
