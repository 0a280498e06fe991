"""A small method plug-in, written out as a project of its own and installed with pip.

The project offers two entry points in the group ``carpal_denoise.methods``:
``theirs`` (umbrella smoothing with two parameters, a working method) and ``broken``
(its module raises ImportError when imported).  :func:`install_plugin` builds and
installs it into a ``--target`` folder; put that folder on ``PYTHONPATH`` (or
``sys.path``) and the plug-in is installed, for this process or a subprocess.
"""

from __future__ import annotations

import importlib.util
import os
import subprocess
import sys
import textwrap
from pathlib import Path

PLUGIN = "theirs"
BROKEN = "broken"
BROKEN_MODULE = "carpal_theirs_broken"

PYPROJECT = """\
[build-system]
requires = ["setuptools>=61"]
build-backend = "setuptools.build_meta"

[project]
name = "carpal-denoise-theirs"
version = "0.1.0"
dependencies = ["carpal-denoise"]

[project.entry-points."carpal_denoise.methods"]
theirs = "carpal_theirs:THEIRS"
broken = "carpal_theirs_broken:BROKEN"

[tool.setuptools]
py-modules = ["carpal_theirs", "carpal_theirs_broken"]
"""

MODULE = '''\
"""Umbrella smoothing as a carpal-denoise method plug-in."""

import numpy as np

from carpal_denoise.registry import Method, Param, Progress


def _iterate(V, F, *, topology, steps, step):
    A = topology.adjacency.astype(bool).astype(float)     # the mesh's edges
    degree = np.maximum(np.asarray(A.sum(axis=1)).ravel(), 1.0)
    U = V.copy()
    for k in range(steps):
        U = U + step * ((A @ U) / degree[:, None] - U)     # toward the neighbours' mean
        yield Progress((k + 1) / steps, f"step {k + 1}/{steps}", iteration=k + 1)
    return U, {"iterations": steps}


THEIRS = Method(
    name="theirs",
    label="Theirs (umbrella plug-in)",
    summary="Umbrella smoothing from a separately installed package.",
    iterate=_iterate,
    params=(
        Param("steps", 4, 1, 50, kind="int", help="smoothing passes"),
        Param("step", 0.5, 0.05, 1.0, help="fraction of the way to the neighbours' mean"),
    ),
    presets={"default": {}, "strong": {"steps": 12}},
)
'''

BROKEN_SOURCE = '''\
raise ImportError("carpal_theirs_broken needs the package 'no-such-dependency'")
'''


def write_project(root: Path) -> Path:
    """Write the plug-in project into the new folder ``root``; returns it."""
    root.mkdir(parents=True)
    (root / "pyproject.toml").write_text(PYPROJECT)
    (root / "carpal_theirs.py").write_text(textwrap.dedent(MODULE))
    (root / f"{BROKEN_MODULE}.py").write_text(BROKEN_SOURCE)
    return root


def _can_build_offline() -> bool:
    """setuptools >= 61 (``[project]`` tables) with a ``bdist_wheel``: built in from 70.1,
    from the ``wheel`` package before."""
    try:
        from importlib.metadata import version

        major, minor = (int(x) for x in version("setuptools").split(".")[:2])
    except Exception:  # not installed, or an unusual version string
        return False
    return (major, minor) >= (70, 1) or (major >= 61 and importlib.util.find_spec("wheel") is not None)


def install_plugin(workdir: Path) -> Path:
    """Build and install the plug-in project with pip into ``workdir / 'site'``.

    Offline (``--no-index --no-build-isolation``) when this interpreter can build a
    wheel with setuptools, else with pip's own isolated build (which downloads it).
    Returns the ``--target`` folder.
    """
    project = write_project(workdir / "carpal-denoise-theirs")
    target = workdir / "site"
    cmd = [sys.executable, "-m", "pip", "install", "--quiet", "--no-deps", "--target", str(target)]
    if _can_build_offline():
        cmd += ["--no-index", "--no-build-isolation"]
    env = {**os.environ, "PIP_DISABLE_PIP_VERSION_CHECK": "1"}
    done = subprocess.run([*cmd, str(project)], capture_output=True, text=True, env=env,
                          timeout=300)
    if done.returncode != 0:
        raise RuntimeError(f"pip could not install the plug-in:\n{done.stdout}\n{done.stderr}")
    return target


def cli(*args, site: Path, cwd: Path, timeout: float = 600) -> subprocess.CompletedProcess:
    """``carpal-denoise ARGS`` in a subprocess with the plug-in folder on ``PYTHONPATH``."""
    script = Path(sys.executable).with_name("carpal-denoise")
    head = [str(script)] if script.exists() else [sys.executable, "-m", "carpal_denoise"]
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(
        [str(site), *filter(None, [os.environ.get("PYTHONPATH")])])}
    return subprocess.run([*head, *map(str, args)], capture_output=True, text=True, cwd=cwd,
                          env=env, timeout=timeout)
