import os
import select
import shutil
import signal
import stat
import subprocess
import sys
import tempfile
import warnings
from pathlib import Path

import numpy as np
import pytest
from conftest import icosphere, shared_mesh

from carpal_denoise.mesh.io import MeshWarning, atomic_write, read_mesh, write_mesh
from carpal_denoise.mesh.validate import MeshError


@pytest.fixture
def mesh():
    return icosphere(2)


@pytest.mark.parametrize("ext", [".ply", ".obj", ".off", ".vtp"])
def test_round_trip_keeps_order(tmp_path, mesh, ext):
    V, F = mesh
    path = write_mesh(tmp_path / f"m{ext}", V, F)
    V2, F2 = read_mesh(path)
    assert V2.dtype == np.float64 and F2.dtype == np.int64
    np.testing.assert_array_equal(F2, F)
    np.testing.assert_allclose(V2, V, rtol=0, atol=1e-15)


def _same_geometry(V, F, V2, F2, atol):
    """Equal meshes up to a relabelling of vertices (STL has no vertex identity)."""
    assert len(V2) == len(V) and len(F2) == len(F)
    key = lambda X: np.lexsort(np.round(X, 5).T)  # noqa: E731
    a, b = key(V), key(V2)
    np.testing.assert_allclose(V2[b], V[a], atol=atol)
    relabel = np.empty(len(V), np.int64)
    relabel[b] = a
    assert {tuple(f) for f in np.sort(relabel[F2], 1)} == {tuple(f) for f in np.sort(F, 1)}


def test_stl_binary_round_trip(tmp_path, mesh):
    V, F = mesh
    V2, F2 = read_mesh(write_mesh(tmp_path / "m.stl", V, F))
    _same_geometry(V, F, V2, F2, atol=1e-6)  # float32 storage


def test_foreign_writers(tmp_path, mesh):
    pv = pytest.importorskip("pyvista")
    V, F = mesh
    poly = pv.PolyData.from_regular_faces(V, F)
    for name, kw in [("a.ply", {"binary": False}), ("b.ply", {"binary": True}), ("c.vtk", {})]:
        poly.save(tmp_path / name, **kw)
        V2, F2 = read_mesh(tmp_path / name)
        np.testing.assert_array_equal(F2, F)
        np.testing.assert_allclose(V2, V, atol=1e-6)
    poly.save(tmp_path / "d.stl", binary=False)
    _same_geometry(V, F, *read_mesh(tmp_path / "d.stl"), atol=1e-5)


def test_big_endian_ply_and_extra_properties(tmp_path):
    V = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], ">f4")
    F = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])
    head = (b"ply\nformat binary_big_endian 1.0\nelement vertex 4\nproperty float x\n"
            b"property float y\nproperty float z\nproperty uchar red\nelement face 4\n"
            b"property list uchar int vertex_indices\nend_header\n")
    vrec = np.zeros(4, [("x", ">f4"), ("y", ">f4"), ("z", ">f4"), ("r", "u1")])
    vrec["x"], vrec["y"], vrec["z"] = V.T
    frec = np.zeros(4, [("n", "u1"), ("i", ">i4", (3,))])
    frec["n"], frec["i"] = 3, F
    (tmp_path / "be.ply").write_bytes(head + vrec.tobytes() + frec.tobytes())
    V2, F2 = read_mesh(tmp_path / "be.ply")
    np.testing.assert_array_equal(V2, V.astype(float))
    np.testing.assert_array_equal(F2, F)


def test_quads_are_split_with_a_warning(tmp_path):
    (tmp_path / "q.obj").write_text("v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nf 1 2 3 4\n")
    with pytest.warns(MeshWarning, match="split into triangles"):
        V, F = read_mesh(tmp_path / "q.obj")
    assert len(V) == 4 and F.tolist() == [[0, 1, 2], [0, 2, 3]]
    (tmp_path / "q.off").write_text("OFF\n4 1 0\n0 0 0\n1 0 0\n1 1 0\n0 1 0\n4 0 1 2 3\n")
    with pytest.warns(MeshWarning):
        assert read_mesh(tmp_path / "q.off")[1].shape == (2, 3)


def test_ply_polygons_are_split_in_face_order(tmp_path):
    """A binary PLY mixing a quad and triangles: the variable-length path, faces kept in order."""
    head = (b"ply\nformat binary_little_endian 1.0\nelement vertex 5\nproperty double x\n"
            b"property double y\nproperty double z\nelement face 3\n"
            b"property list uchar int vertex_indices\nend_header\n")
    V = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [0.5, 0.5, 1]], "<f8")
    faces = b"".join(np.array([len(f)], "u1").tobytes() + np.array(f, "<i4").tobytes()
                     for f in ([0, 1, 4], [0, 1, 2, 3], [2, 3, 4]))
    (tmp_path / "p.ply").write_bytes(head + V.tobytes() + faces)
    with pytest.warns(MeshWarning, match="1 polygons"):
        V2, F2 = read_mesh(tmp_path / "p.ply")
    np.testing.assert_array_equal(V2, V)
    assert F2.tolist() == [[0, 1, 4], [0, 1, 2], [0, 2, 3], [2, 3, 4]]


def test_ply_count_beyond_the_file_is_refused_before_allocation(tmp_path):
    """100 million declared vertices in a 200-byte file: refused from the header alone."""
    (tmp_path / "lie.ply").write_bytes(
        b"ply\nformat binary_little_endian 1.0\nelement vertex 100000000\nproperty float x\n"
        b"property float y\nproperty float z\nend_header\n" + bytes(36))
    with pytest.raises(MeshError, match=r"truncated: vertex element declares 100000000 rows"):
        read_mesh(tmp_path / "lie.ply")


def test_obj_with_texture_and_negative_indices(tmp_path):
    (tmp_path / "t.obj").write_text(
        "v 0 0 0\nv 1 0 0\nv 0 1 0\nvt 0 0\nvn 0 0 1\nf 1/1/1 2/1/1 3/1/1\nf -3 -2 -1\n")
    _, F = read_mesh(tmp_path / "t.obj")
    assert F.tolist() == [[0, 1, 2], [0, 1, 2]]


BAD = {
    "empty.ply": b"",
    "blank.obj": b"   \n\n",
    "random.ply": bytes(range(256)) * 4,
    "random.stl": bytes(np.random.default_rng(0).integers(0, 256, 700, dtype=np.uint8)),
    "random.off": b"\x00\xff\x10garbage",
    "noheader.off": b"3 1 0\n0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n",
    "missing_counts.off": b"OFF\n",
    "short.off": b"OFF\n4 1 0\n0 0 0\n1 0 0\n",
    "oob.off": b"OFF\n3 1 0\n0 0 0\n1 0 0\n0 1 0\n3 0 1 7\n",
    "negative.obj": b"v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 -9\n",
    "nan.obj": b"v 0 0 nan\nv 1 0 0\nv 0 1 0\nf 1 2 3\n",
    "inf.off": b"OFF\n3 1 0\n0 0 inf\n1 0 0\n0 1 0\n3 0 1 2\n",
    "nofaces.obj": b"v 0 0 0\nv 1 0 0\nv 0 1 0\n",
    "noverts.obj": b"f 1 2 3\n",
    "absurd.ply": b"ply\nformat ascii 1.0\nelement vertex 99999999999999\nproperty float x\n"
                  b"property float y\nproperty float z\nend_header\n0 0 0\n",
    "absurd_faces.ply": b"ply\nformat binary_little_endian 1.0\nelement vertex 3\nproperty float x\n"
                        b"property float y\nproperty float z\nelement face 99999999999999\n"
                        b"property list uchar int vertex_indices\nend_header\n" + bytes(36),
    "no_xyz.ply": b"ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
                  b"element face 1\nproperty list uchar int vertex_indices\nend_header\n"
                  b"0 0\n1 0\n0 1\n3 0 1 2\n",
    "asciiply_short.ply": b"ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty "
                          b"float y\nproperty float z\nelement face 1\nproperty list uchar int "
                          b"vertex_indices\nend_header\n0 0 0\n1 0 0\n",
    "edge.obj": b"v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2\n",
    "notvtk.vtk": b"hello world\n",
    "notvtp.vtp": b"<xml>nothing</xml>",
    "ascii_stl_bad.stl": b"solid x\nfacet normal 0 0 1\nouter loop\nvertex 0 0 0\nendloop\n"
                         b"endfacet\nendsolid\n",
}


@pytest.mark.parametrize("name", sorted(BAD))
def test_bad_files_raise_one_line_mesh_error(tmp_path, name):
    path = tmp_path / name
    path.write_bytes(BAD[name])
    with pytest.raises(MeshError) as info:
        read_mesh(path)
    msg = str(info.value)
    assert "\n" not in msg and str(path) in msg


def test_truncated_binary_files(tmp_path):
    V, F = icosphere(2)
    for ext in (".ply", ".stl"):
        full = write_mesh(tmp_path / f"full{ext}", V, F).read_bytes()
        for cut in (len(full) // 2, len(full) - 7):
            (tmp_path / f"cut{ext}").write_bytes(full[:cut])
            with pytest.raises(MeshError, match="truncated|declares"):
                read_mesh(tmp_path / f"cut{ext}")


def test_path_errors(tmp_path):
    with pytest.raises(MeshError, match="no such file"):
        read_mesh(tmp_path / "missing.ply")
    (tmp_path / "dir.ply").mkdir()
    with pytest.raises(MeshError, match="folder"):
        read_mesh(tmp_path / "dir.ply")
    with pytest.raises(MeshError, match="unknown mesh format"):
        read_mesh(tmp_path / "mesh.xyz")


def _read_in_child(path: Path, *, nobody: bool) -> str:
    """``read_mesh(path)`` in a forked child (as user nobody when asked): what it raised."""
    r, w = os.pipe()
    pid = os.fork()
    if pid == 0:  # the child: no new imports, only the read
        os.close(r)
        try:
            if nobody:
                os.setgid(65534)
                os.setuid(65534)
            read_mesh(path)
            msg = "no error"
        except BaseException as exc:
            msg = f"{type(exc).__name__}: {exc}"
        os.write(w, msg.encode())
        os._exit(0)
    os.close(w)
    ready, _, _ = select.select([r], [], [], 60)
    if not ready:  # never seen; a stuck child must not hang the suite
        os.kill(pid, signal.SIGKILL)
    with os.fdopen(r, "rb") as fh:
        out = fh.read().decode() if ready else "child timed out"
    os.waitpid(pid, 0)
    return out


def test_unreadable_file_and_folder(tmp_path):
    """Permission denied, for a file and for a folder on the way; as root, read as nobody."""
    root = os.geteuid() == 0
    top = Path(tempfile.mkdtemp()) if root else tmp_path  # pytest's tmp folders are 0700
    try:
        top.chmod(0o755)
        (top / "locked.ply").write_bytes(b"ply\n")
        (top / "locked.ply").chmod(0)
        (top / "closed").mkdir(mode=0o700)
        (top / "closed" / "m.ply").write_bytes(b"ply\n")
        if not root:
            (top / "closed").chmod(0)
        for path in (top / "locked.ply", top / "closed" / "m.ply"):
            msg = _read_in_child(path, nobody=root)
            assert msg == f"MeshError: {path}: permission denied", msg
    finally:
        (top / "closed").chmod(0o700)
        if root:
            shutil.rmtree(top)


def test_write_never_overwrites_input_and_is_atomic(tmp_path, mesh):
    V, F = mesh
    src = write_mesh(tmp_path / "in.ply", V, F)
    before = src.read_bytes()
    with pytest.raises(MeshError, match="overwrite the input"):
        write_mesh(src, V + 1, F, protect=[src])
    assert src.read_bytes() == before
    # an exception mid-write leaves neither a partial file nor a temporary one
    with pytest.raises(RuntimeError), atomic_write(tmp_path / "out.csv", mode="w") as fh:
        fh.write("half")
        raise RuntimeError("killed")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["in.ply"]


def test_write_to_readonly_folder_is_a_clear_error(tmp_path, mesh):
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(stat.S_IRUSR | stat.S_IXUSR)
    try:
        # root writes anywhere it may chmod; /proc takes no new file from anyone
        folder = ro if not os.access(ro, os.W_OK) else Path("/proc")
        if not folder.is_dir():
            pytest.skip("no folder this user cannot write in")
        with pytest.raises(MeshError, match="cannot write"):
            write_mesh(folder / "x.ply", *mesh)
    finally:
        ro.chmod(0o755)
    assert not (folder / "x.ply").exists()
    with pytest.raises(MeshError, match="does not exist"):
        write_mesh(tmp_path / "nope" / "x.ply", *mesh)


def test_real_meshes_load():
    V, F = read_mesh(shared_mesh("bones/ControlSample1_R_Scaphoid.ply"))
    assert V.shape == (15642, 3) and F.shape == (31280, 3)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        V, F = read_mesh(shared_mesh("cad/fandisk.obj"))
    assert V.shape[0] == 6475


def _child(code: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          cwd=str(Path(__file__).resolve().parents[2]), timeout=60)


def test_full_disk_is_a_clear_error_and_keeps_the_old_file(tmp_path):
    """A write that runs out of space (file-size limit, also as root) leaves the old file."""
    dest = tmp_path / "out.ply"
    dest.write_bytes(b"previous contents")
    code = f"""
import resource, signal, sys
sys.path.insert(0, 'tests')
from conftest import icosphere
from carpal_denoise.mesh.io import write_mesh
from carpal_denoise.mesh.validate import MeshError
signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
resource.setrlimit(resource.RLIMIT_FSIZE, (4096, 4096))
try:
    write_mesh({str(dest)!r}, *icosphere(4))
except MeshError as exc:
    print("MeshError:", exc)
"""
    r = _child(code)
    assert "MeshError:" in r.stdout and "write failed" in r.stdout, r.stdout + r.stderr
    assert dest.read_bytes() == b"previous contents"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.ply"]


def test_killed_export_leaves_no_partial_file(tmp_path):
    """SIGKILL in the middle of an export: the destination never appears half-written."""
    dest = tmp_path / "table.csv"
    code = f"""
import os, sys, time
from carpal_denoise.mesh.io import atomic_write
with atomic_write({str(dest)!r}, mode="w") as fh:
    fh.write("half a table" * 1000)
    fh.flush()
    print("writing", flush=True)
    time.sleep(60)
"""
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True,
                            cwd=str(Path(__file__).resolve().parents[2]))
    try:
        assert proc.stdout.readline().strip() == "writing"
        proc.kill()
        proc.wait(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert not dest.exists()
