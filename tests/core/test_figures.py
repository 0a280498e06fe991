"""Figures: the Laplacian and its eigenvectors, the inset choice, PNG output, CLI."""

import json
import subprocess
import sys

import numpy as np
import pytest
import scipy.sparse as sp
from conftest import icosphere

from carpal_denoise.evaluation.pipeline import make_case
from carpal_denoise.experiments.figures import (
    choose_inset,
    face_normal_errors,
    figure_errors,
    laplacian_eigenvectors,
    make_figures,
    normalized_laplacian,
)
from carpal_denoise.mesh.io import write_mesh
from carpal_denoise.mesh.topology import Topology
from carpal_denoise.method.algorithm import OURS, OursSolver

PNG = b"\x89PNG\r\n\x1a\n"


def run_cli(*args):
    return subprocess.run([sys.executable, "-m", "carpal_denoise", *map(str, args)],
                          capture_output=True, text=True)


def test_importing_figures_loads_no_plotting_library():
    code = ("import carpal_denoise, carpal_denoise.experiments.figures, carpal_denoise.experiments.bench, "
            "carpal_denoise.experiments.tune, carpal_denoise.experiments.session, sys, json\n"
            "print(json.dumps(sorted(sys.modules)))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    loaded = json.loads(out.stdout.strip().splitlines()[-1])
    assert not [m for m in loaded if m.split(".")[0] in ("matplotlib", "pyvista", "vtk", "vtkmodules")]


def test_laplacian_is_the_ours_paper_operator():
    V, F = icosphere(2)
    L, active = normalized_laplacian(V, F)
    assert L.shape == (len(V), len(V)) and np.array_equal(active, np.arange(len(V)))
    assert abs(L - L.T).max() < 1e-12
    np.testing.assert_allclose(np.asarray(L.sum(axis=1)).ravel(), 0.0, atol=1e-9)
    topo = Topology(F, len(V))
    W = OursSolver(topology=topo).operators(V, **OURS.resolve("paper")).W
    assert abs(L - (sp.identity(len(V)) - W)).max() < 1e-14
    # the pattern is the mesh graph plus the diagonal
    A = topo.adjacency.copy()
    A.data[:] = 1.0  # data holds edge ids, one of them 0
    pattern = (A + sp.identity(len(V))).astype(bool)
    assert L.nnz == pattern.nnz and (L.astype(bool) != pattern).nnz == 0


def test_eigenvectors_match_a_dense_solve():
    V, F = icosphere(2)
    L, _ = normalized_laplacian(V, F)
    vals, vecs = laplacian_eigenvectors(L, 20)
    dense = np.linalg.eigvalsh(L.toarray())[:20]
    np.testing.assert_allclose(vals, dense, atol=1e-8)
    assert abs(vals[0]) < 1e-9 and np.ptp(vecs[:, 0]) < 1e-8  # constant first eigenvector
    np.testing.assert_allclose(L @ vecs, vecs * vals, atol=1e-8)
    np.testing.assert_allclose(vecs.T @ vecs, np.eye(20), atol=1e-8)
    assert (vecs[np.argmax(np.abs(vecs), axis=0), np.arange(20)] > 0).all()  # fixed signs


def test_inset_goes_where_the_methods_differ():
    V, F = icosphere(3)
    target = V[17]
    bumpy = V.copy()
    near = np.linalg.norm(V - target, axis=1) < 0.3
    rng = np.random.default_rng(0)
    bumpy[near] += 0.02 * rng.standard_normal((near.sum(), 3))
    center, r = choose_inset(V, F, {"good": V.copy(), "bad": bumpy})
    assert np.linalg.norm(center - target) < 0.3
    assert r == pytest.approx(0.12 * np.linalg.norm(V.max(0) - V.min(0)))


def test_error_plot_is_a_png(tmp_path):
    V, F = icosphere(2)
    U = V + 0.01 * np.random.default_rng(1).standard_normal(V.shape)
    e = face_normal_errors(V, U, F)
    assert e.shape == (len(F),) and (e >= 0).all() and (e <= 2).all()
    path = figure_errors({"a": e, "b": e / 2}, tmp_path / "e.png", summary={"a": "Ef=1"})
    assert path.read_bytes()[:8] == PNG
    assert [p.name for p in tmp_path.iterdir()] == ["e.png"]  # no temporary left


def _png_size(path):
    data = path.read_bytes()
    assert data[:8] == PNG
    return int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")


@pytest.mark.slow
def test_make_figures_writes_every_figure(tmp_path):
    V, F = icosphere(2)
    case = make_case(V, F, noise=0.5, seed=0)
    fake = case.noisy + 0.5 * (case.clean - case.noisy)
    paths = make_figures(case, tmp_path, methods=["ours"], results={"half": fake})
    assert set(paths) == {"fig1", "fig3", "fig6-8", "fig9-13"}
    w, h = _png_size(paths["fig6-8"])
    assert w > h and w >= 4 * 300  # clean, noisy, half, ours
    assert _png_size(paths["fig3"])[0] >= 4 * 300
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(p.name for p in paths.values())


@pytest.mark.slow
def test_scan_figures_plot_displacement_not_error(tmp_path):
    V, F = icosphere(2)
    case = make_case(V, F)  # no ground truth
    paths = make_figures(case, tmp_path, methods=[], laplacian=False,
                         results={"moved": V * 1.01}, inset=((0, 0, 1), 0.3))
    assert set(paths) == {"fig6-8", "displacement"}


@pytest.mark.slow
def test_cli_figures(tmp_path):
    mesh = write_mesh(tmp_path / "ball.ply", *icosphere(2))
    out = tmp_path / "figs"
    r = run_cli("figures", mesh, "--out", out, "--noise", "0.4", "--methods", "ours",
                "--inset", "0,0,1,0.3", "--eigenvectors", "2,3")
    assert r.returncode == 0, r.stderr
    assert len(list(out.glob("*.png"))) == 4 and "fig9-13" in r.stdout


@pytest.mark.parametrize("args, needle", [
    (["--inset", "1,2,3"], "4 comma-separated numbers"),
    (["--inset", "0,0,0,-1"], "radius must be positive"),
    (["--eigenvectors", "0,2"], "numbered from 1"),
    (["--methods", "nope"], "unknown method"),
])
def test_cli_figures_bad_input(tmp_path, args, needle):
    mesh = write_mesh(tmp_path / "ball.ply", *icosphere(1))
    r = run_cli("figures", mesh, "--out", tmp_path / "f", *args)
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and needle in lines[0]
    r = run_cli("figures", mesh, "--out", tmp_path / "no" / "such")
    assert r.returncode == 2 and "does not exist" in r.stderr
