"""Sets of bones: a list dock, each bone keeps its settings and results, exports cover all."""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from carpal_denoise.app.state import NoiseSettings
from carpal_denoise.evaluation.pipeline import evaluate, load_case

pytestmark = pytest.mark.gui
ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture
def bones(tmp_path):
    from conftest import icosphere

    from carpal_denoise.mesh.io import write_mesh

    V, F = icosphere(3)
    folder = tmp_path / "wrist"
    folder.mkdir()
    a = write_mesh(folder / "capitate.ply", V * [1.6, 1.0, 0.8], F)
    b = write_mesh(folder / "lunate.ply", V * [1.0, 0.7, 0.9], F)
    return folder, [a, b]


def _cli(path, noise, row):
    case = load_case(path, noise=noise.level, noise_model=noise.model, seed=noise.seed)
    out, _ = evaluate(case, row["method"], preset=row["preset"], overrides=json.loads(row["params"]))
    return out


def test_bone_list_keeps_each_bone(qtbot, tmp_path, bones, open_window):
    _, paths = bones
    win = open_window(meshes=paths, noise=NoiseSettings(0.5, "normal", 3),
                      methods="laplacian,taubin", size=(1200, 760))
    st = win.state
    assert win.bones_dock.isVisible()
    assert [win.bone_list.item(i).text() for i in range(2)] == ["capitate", "lunate"]
    assert st.mesh.model == "capitate" and win.bone_list.currentRow() == 0
    # bone 0: taubin with 5 iterations
    taubin = st.slot("taubin:default")
    with qtbot.waitSignal(win.all_finished, timeout=60000):
        taubin.set_value("number_of_iterations", 5)
        win._slot_edited("taubin:default")
    kept = st.results["taubin:default"]
    # bone 1: noise 0.7
    with qtbot.waitSignal(win.all_finished, timeout=60000):
        win.bone_list.setCurrentRow(1)
    assert st.mesh.model == "lunate"
    with qtbot.waitSignal(win.all_finished, timeout=60000):
        win.noise_panel.quick_buttons[1].click()
    assert st.noise.level == 0.7
    win.grab().save(str(tmp_path / "bones.png"))
    import shutil
    shutil.copy(tmp_path / "bones.png", "/tmp/bones.png")
    # back to bone 0: its noise, parameters and results, not recomputed
    with qtbot.waitSignal(win.all_finished, timeout=5000):
        win.bone_list.setCurrentRow(0)
    assert st.mesh.model == "capitate" and st.noise.level == 0.5
    assert taubin.overrides == {"number_of_iterations": 5}
    assert win.noise_panel.noise().level == 0.5
    assert st.results["taubin:default"] is kept
    assert not any(k.startswith("slot:") for k in win.runner.live_keys())
    # one CSV with every bone's rows, equal to `carpal-denoise run`
    out = win.export_csv(tmp_path / "all.csv")
    with open(out, newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert [r["model"] for r in rows] == ["capitate"] * 3 + ["lunate"] * 3
    assert [r["noise_level"] for r in rows] == ["0.5"] * 3 + ["0.7"] * 3
    for r, path in zip(rows, [paths[0]] * 3 + [paths[1]] * 3, strict=True):
        noise = NoiseSettings(float(r["noise_level"]), "normal", 3)
        ref = _cli(path, noise, r)
        for col in ("Eo_deg", "Ef", "Q", "mean_dist"):
            assert float(r[col]) == ref[col], (r["model"], r["method"], col)


def test_script_mode_writes_every_bone(tmp_path, bones):
    folder, paths = bones
    out = tmp_path / "out"
    out.mkdir()
    proc = subprocess.run(
        [sys.executable, "-m", "carpal_denoise", "view", str(folder), "--methods", "laplacian",
         "--seed", "3", "--screenshot", str(out / "{model}.png"), "--metrics-csv",
         str(out / "wrist.csv"), "--exit-after-export", "--size", "700x450", "--quiet"],
        cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert sorted(p.name for p in out.iterdir()) == ["capitate.png", "lunate.png", "wrist.csv"]
    from PIL import Image

    a, b = (np.asarray(Image.open(out / f"{m}.png").convert("RGB")) for m in ("capitate", "lunate"))
    assert a.shape == b.shape and np.abs(a.astype(int) - b).mean() > 0.5  # two bones drawn
    with open(out / "wrist.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert [(r["model"], r["method"]) for r in rows] == [
        ("capitate", "none"), ("capitate", "laplacian"), ("lunate", "none"), ("lunate", "laplacian")]
    for r, path in zip(rows, [paths[0], paths[0], paths[1], paths[1]], strict=True):
        ref = _cli(path, NoiseSettings(0.5, "normal", 3), r)
        assert float(r["Eo_deg"]) == ref["Eo_deg"] and float(r["Q"]) == ref["Q"]
    # several meshes need {model} in the screenshot path
    bad = subprocess.run(
        [sys.executable, "-m", "carpal_denoise", "view", *map(str, paths), "--screenshot",
         str(out / "grid.png"), "--exit-after-export"],
        cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert bad.returncode == 2 and bad.stderr.startswith("error:") and "{model}" in bad.stderr


def test_file_menu_exports_a_grid_of_every_bone(qtbot, tmp_path, bones, open_window):
    """File ▸ Export a grid of every bone: one PNG per bone, the bone not run yet is run first."""
    from PIL import Image

    from carpal_denoise.app.views import BACKGROUND

    _, paths = bones
    win = open_window(meshes=paths, noise=NoiseSettings(0.5, "normal", 3),
                      methods="laplacian", size=(900, 600))
    c = win.controller
    assert c.bone == 0 and 1 not in c._bones  # lunate has never been loaded
    assert win.export_bones_action.text().startswith("Export a grid of every")
    out = tmp_path / "grids"
    out.mkdir()
    with qtbot.waitSignal(win.bones_exported, timeout=120000) as done:
        win.export_bones(out, scale=1, transparent=False)
    written = done.args[0]
    assert [p.name for p in written] == ["capitate.png", "lunate.png"]
    assert sorted(p.name for p in out.iterdir()) == ["capitate.png", "lunate.png"]  # no temp files left
    assert c.bone == 0 and win.state.mesh.model == "capitate"  # the bone shown before is back
    assert win.status_label.text().startswith("wrote 2 grids")
    bg = np.array([int(BACKGROUND[i:i + 2], 16) for i in (1, 3, 5)])
    imgs = [np.asarray(Image.open(p).convert("RGB")).astype(int) for p in written]
    for img in imgs:
        surface = np.abs(img - bg).sum(axis=2) > 40
        assert surface.mean() > 0.05  # bones drawn, not an empty grid
    assert imgs[0].shape == imgs[1].shape and np.abs(imgs[0] - imgs[1]).mean() > 0.5  # two bones
    import shutil

    for p in written:
        shutil.copy(p, f"/tmp/export_bone_{p.name}")
