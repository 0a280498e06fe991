"""The viewer's Qt-free model and the table model, without a window."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[2]


def test_state_imports_no_qt_and_worker_jobs_run_without_a_qt_application():
    """``app.state`` loads no Qt, VTK or pyvista; ``app.workers`` does (it defines the
    runner), but its jobs are plain generators: they run to a result in a process that
    never creates a Qt application, and create none."""
    code = """
import sys
from carpal_denoise.app import state
bad = [m for m in sys.modules if m.startswith(('PySide6', 'vtk', 'pyvista'))]
assert not bad, bad[:5]
from carpal_denoise.app import workers
from PySide6.QtCore import QCoreApplication
mesh = workers.load_job(None)
case = workers.noise_job(mesh, state.NoiseSettings(level=0.5, seed=1))
gen = workers.slot_job('laplacian:default', 'laplacian', 'default', {}, case)
steps = []
while True:
    try:
        steps.append(next(gen))
    except StopIteration as stop:
        done = stop.value
        break
assert QCoreApplication.instance() is None
assert isinstance(steps[-1], state.SlotResult) and steps[-1].row is None
assert done.row is not None and done.row['method'] == 'laplacian' and done.row['Ef'] > 0
print('ok', len(steps))
"""
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True)
    assert out.returncode == 0 and out.stdout.startswith("ok"), out.stdout + out.stderr


def test_default_slots_follow_the_registry():
    from carpal_denoise.app.state import default_slots
    from carpal_denoise.registry import all_methods

    slots = default_slots()
    assert slots[0].key == "noisy"
    for m in all_methods():
        if m.name == "none":
            continue
        keys = [s.key for s in slots if s.method == m.name]
        assert f"{m.name}:default" in keys
        assert (f"{m.name}:paper" in keys) == ("paper" in m.presets)


def test_slot_overrides_and_method_spec():
    from carpal_denoise.app.state import Slot, default_slots, parse_method_spec
    from carpal_denoise.mesh.validate import MeshError
    from carpal_denoise.registry import all_methods

    m = next(m for m in all_methods() if any(p.kind == "float" for p in m.params))
    p = next(p for p in m.params if p.kind == "float")
    slot = Slot(f"{m.name}:default", m.name)
    preset_value = slot.values()[p.name]
    slot.set_value(p.name, p.high)
    assert slot.values()[p.name] == p.high and p.name in slot.overrides
    slot.set_value(p.name, preset_value)
    assert p.name not in slot.overrides  # equal to the preset: no override
    with pytest.raises(MeshError):
        slot.set_value(p.name, p.high * 2 + 1)
    slots = default_slots()
    assert parse_method_spec(m.name, slots) >= {"noisy", f"{m.name}:default"}
    with pytest.raises(MeshError):
        parse_method_spec("no-such-method", slots)


def test_grid_shape_fits_every_view():
    from carpal_denoise.app.state import grid_shape

    for n in range(1, 20):
        r, c = grid_shape(n)
        assert r * c >= n and (r - 1) * c < n


def test_table_sorts_and_highlights_the_best(qtbot):
    from PySide6.QtCore import Qt

    from carpal_denoise.app.table import COLUMNS, RAW_ROLE, MetricTable, MetricTableModel

    model = MetricTableModel()
    view = MetricTable(model)
    qtbot.addWidget(view)
    model.set_slots([("noisy", "none", "default"), ("a", "a", "default"), ("b", "b", "paper")])

    def row(method, preset, eo, vol):
        return {"method": method, "preset": preset, "Eo_deg": eo, "Ef": 0.1, "Q": 0.6,
                "mean_dist": 1e-3, "hausdorff": 1e-2, "volume_change": vol, "flipped": 0,
                "seconds": 0.1, "iterations": 3, "params": "{}"}

    model.set_result("noisy", row("none", "default", 40.0, 0.0))
    model.set_result("a", row("a", "default", 5.0, -0.2))
    assert model.data(model.index(2, 2)) == "…"  # b still running
    model.set_result("b", row("b", "paper", 3.0, 0.1))
    eo, vol = [c for c, col in enumerate(COLUMNS) if col[0] in ("Eo_deg", "volume_change")]
    assert model.is_best(2, eo) and not model.is_best(1, eo)
    assert not model.is_best(0, vol)  # the noisy input is no contender
    assert model.is_best(2, vol)  # |0.1| < |-0.2|
    assert model.data(model.index(2, eo), Qt.ItemDataRole.BackgroundRole) is not None
    view.sortByColumn(eo, Qt.SortOrder.AscendingOrder)
    order = [view.model().index(r, eo).data(RAW_ROLE) for r in range(3)]
    assert order == sorted(order) == [3.0, 5.0, 40.0]
    assert np.isfinite(order).all()
