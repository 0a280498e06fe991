"""The core packages load no GUI, VTK or open3d module at import time."""

import json
import subprocess
import sys

import pytest

FORBIDDEN = ("PySide6", "pyvista", "pyvistaqt", "vtk", "vtkmodules", "open3d", "superqt", "matplotlib")


@pytest.mark.parametrize("stmt", [
    "import carpal_denoise",
    "import carpal_denoise.baselines",
    "import carpal_denoise.cli.main, carpal_denoise.evaluation.pipeline, carpal_denoise.mesh.io",
    "import carpal_denoise.registry as r; r.all_methods()",
])
def test_core_imports_no_gui_or_vtk(stmt):
    code = f"{stmt}\nimport sys, json\nprint(json.dumps(sorted(sys.modules)))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    loaded = json.loads(out.stdout.strip().splitlines()[-1])
    bad = sorted(m for m in loaded if m.split(".")[0] in FORBIDDEN)
    assert bad == [], f"{stmt!r} loaded {bad[:5]}"
