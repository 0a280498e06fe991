import csv
import json
import subprocess
import sys

import numpy as np
import pytest
from conftest import icosphere

from carpal_denoise.cli.main import main
from carpal_denoise.evaluation.noise import add_noise
from carpal_denoise.evaluation.pipeline import CSV_COLUMNS
from carpal_denoise.mesh.io import read_mesh, write_mesh


@pytest.fixture
def sphere_file(tmp_path):
    V, F = icosphere(2)
    return write_mesh(tmp_path / "sphere.ply", V, F)


def run_cli(*args):
    return subprocess.run([sys.executable, "-m", "carpal_denoise", *map(str, args)],
                          capture_output=True, text=True)


def test_run_none_exports_the_seeded_noisy_mesh(tmp_path, sphere_file):
    out, table = tmp_path / "noisy.ply", tmp_path / "m.csv"
    rc = main(["run", str(sphere_file), "--noise", "0.5", "--seed", "3", "--method", "none",
               "--out", str(out), "--csv", str(table), "--quiet"])
    assert rc == 0
    V, F = read_mesh(sphere_file)
    U, F2 = read_mesh(out)
    np.testing.assert_array_equal(U, add_noise(V, F, 0.5, seed=3))
    rows = list(csv.reader(table.open()))
    assert tuple(rows[0]) == CSV_COLUMNS and len(rows) == 2
    row = dict(zip(rows[0], rows[1], strict=True))
    assert row["method"] == "none" and row["noise_model"] == "normal" and row["seed"] == "3"
    assert json.loads(row["params"]) == {}
    assert float(row["Eo_deg"]) > 5 and int(row["flipped"]) >= 0


def test_clean_reference_gives_same_numbers(tmp_path, sphere_file):
    noisy = tmp_path / "noisy.ply"
    main(["run", str(sphere_file), "--noise", "0.3", "--seed", "1", "--method", "none",
          "--out", str(noisy), "--csv", str(tmp_path / "a.csv"), "--quiet"])
    main(["run", str(noisy), "--clean", str(sphere_file), "--method", "none",
          "--csv", str(tmp_path / "b.csv"), "--quiet"])
    a = list(csv.DictReader((tmp_path / "a.csv").open()))[0]
    b = list(csv.DictReader((tmp_path / "b.csv").open()))[0]
    for key in ("Eo_deg", "Ef", "Q", "mean_dist", "hausdorff", "volume_change", "flipped"):
        assert a[key] == b[key]
    assert b["noise_level"] == "" and b["noise_model"] == ""


def test_no_reference_measures_only_quality(tmp_path, sphere_file):
    main(["run", str(sphere_file), "--method", "none", "--csv", str(tmp_path / "c.csv"), "--quiet"])
    row = list(csv.DictReader((tmp_path / "c.csv").open()))[0]
    assert row["Eo_deg"] == "" and row["Ef"] == "" and row["flipped"] == "" and float(row["Q"]) > 0.5


@pytest.mark.parametrize("args, needle", [
    (["run", "{missing}"], "no such file"),
    (["run", "{sphere}", "--method", "nope"], "unknown method"),
    (["run", "{sphere}", "--method", "none", "--preset", "fast"], "no preset"),
    (["run", "{sphere}", "--method", "none", "--set", "x=1"], "no parameter"),
    (["run", "{sphere}", "--method", "none", "--set", "novalue"], "KEY=VALUE"),
    (["run", "{sphere}", "--noise", "0.5", "--clean", "{sphere}"], "not allowed with"),
    (["run", "{sphere}", "--noise-model", "pink"], "invalid choice"),
    (["run", "{sphere}", "--method", "none", "--out", "{sphere}"], "overwrite the input"),
    (["run", "{sphere}", "--method", "none", "--out", "{tmp}/x.xyz"], "unsupported output"),
    (["run", "{sphere}", "--method", "none", "--clean", "{other}"], "clean mesh must have"),
    (["info", "{garbage}"], "not a PLY file"),
    (["frobnicate"], "invalid choice"),
    (["run"], "required"),
])
def test_bad_input_exits_2_with_one_error_line(tmp_path, sphere_file, args, needle):
    other = write_mesh(tmp_path / "other.ply", *icosphere(1))
    garbage = tmp_path / "garbage.ply"
    garbage.write_bytes(b"\x00\x01 not a mesh")
    fill = {"missing": tmp_path / "missing.ply", "sphere": sphere_file, "tmp": tmp_path,
            "other": other, "garbage": garbage}
    before = sphere_file.read_bytes()
    r = run_cli(*[a.format(**fill) for a in args])
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), r.stderr
    assert needle in lines[0]
    assert "Traceback" not in r.stderr
    assert sphere_file.read_bytes() == before


def test_methods_and_info_print(sphere_file):
    r = run_cli("methods")
    assert r.returncode == 0 and "none" in r.stdout
    r = run_cli("info", sphere_file)
    assert r.returncode == 0
    assert "vertices: 162" in r.stdout and "closed: True" in r.stdout
