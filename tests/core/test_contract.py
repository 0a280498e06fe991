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


def test_headless_commands_load_no_gui_module(tmp_path):
    """methods, info, run and bench (in one process) never import the gui extra's packages."""
    out = tmp_path / "out.ply"
    code = (
        "import json, sys\n"
        "from carpal_denoise.cli.main import main\n"
        "from carpal_denoise.mesh.io import default_mesh_path\n"
        "bone = str(default_mesh_path())\n"
        "rc = [main(['methods']), main(['info', bone]),\n"
        f"      main(['run', bone, '--noise', '0.5', '--quiet', '--out', {str(out)!r}]),\n"
        "      main(['bench', bone, '--noise', '0.5', '--seeds', '1', '--methods', 'ours,laplacian',\n"
        "            '--jobs', '1', '--quiet'])]\n"
        "print(json.dumps([rc, sorted(sys.modules)]))\n"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    rc, loaded = json.loads(done.stdout.strip().splitlines()[-1])
    assert rc == [0, 0, 0, 0] and out.is_file()
    gui = [m for m in FORBIDDEN if m != "open3d"]  # open3d is a base dependency (laplacian)
    bad = sorted(m for m in loaded if m.split(".")[0] in gui)
    assert bad == [], bad[:5]
