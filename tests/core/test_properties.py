"""Property tests: random small meshes, degenerate ones included, through every stage."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from carpal_denoise.evaluation.metrics import compute_metrics
from carpal_denoise.evaluation.noise import NOISE_MODELS, add_noise
from carpal_denoise.mesh.io import WRITE_FORMATS, MeshWarning, read_mesh, write_mesh
from carpal_denoise.mesh.validate import MeshError, mesh_report
from carpal_denoise.registry import all_methods

coords = st.floats(-10, 10, allow_nan=False, allow_infinity=False, width=32)


@st.composite
def small_meshes(draw, max_vertices=24, max_faces=40):
    n = draw(st.integers(3, max_vertices))
    V = draw(arrays(np.float64, (n, 3), elements=coords))
    if draw(st.booleans()):  # some coincident vertices
        k = draw(st.integers(0, n - 1))
        V[draw(st.integers(0, n - 1))] = V[k]
    m = draw(st.integers(1, max_faces))
    F = draw(arrays(np.int64, (m, 3), elements=st.integers(0, n - 1)))
    return V, F


SETTINGS = settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])


@SETTINGS
@given(mesh=small_meshes(), ext=st.sampled_from([e for e in WRITE_FORMATS if e != ".stl"]))
def test_io_round_trip(tmp_path_factory, mesh, ext):
    V, F = mesh
    path = write_mesh(tmp_path_factory.mktemp("rt") / f"m{ext}", V, F)
    V2, F2 = read_mesh(path)
    np.testing.assert_array_equal(F2, F)
    np.testing.assert_array_equal(V2, V)


@SETTINGS
@given(mesh=small_meshes(), model=st.sampled_from(list(NOISE_MODELS)),
       level=st.floats(0, 2), seed=st.integers(0, 2**32 - 1))
def test_noise_and_metrics_are_finite(mesh, model, level, seed):
    V, F = mesh
    report = mesh_report(V, F)
    assert report.vertices == len(V)
    N = add_noise(V, F, level, model=model, seed=seed)
    assert N.shape == V.shape and np.isfinite(N).all()
    m = compute_metrics(V, N, F)
    for key, value in m.as_dict().items():
        if key != "volume_change":
            assert not np.isnan(value), key


@pytest.mark.parametrize("method", [m.name for m in all_methods()])
def test_every_method_survives_random_meshes(method):
    m = next(x for x in all_methods() if x.name == method)
    ran, refused = [], []

    @settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.too_slow])
    @given(mesh=small_meshes(max_vertices=16, max_faces=24), seed=st.integers(0, 1000))
    def check(mesh, seed):
        V, F = mesh
        V = add_noise(V, F, 0.3, seed=seed)
        try:
            result = m.run(V, F)
        except MeshError as exc:
            refused.append(str(exc))  # a documented input error (e.g. CG not converging)
            return
        assert result.U.shape == V.shape
        assert np.isfinite(result.U).all()
        ran.append(len(V))

    check()
    # valid meshes: a refusal is the exception (none seen in 150 runs), so most examples ran
    assert len(ran) > len(refused), f"{method}: {len(ran)} ran, {len(refused)} refused: {refused[:2]}"


def _mutations(data: bytes, rng: np.random.Generator, count: int):
    """Byte flips, cuts, duplications and insertions of a valid file."""
    for _ in range(count):
        b = bytearray(data)
        kind = rng.integers(4)
        if kind == 0:
            for i in rng.integers(0, len(b), size=rng.integers(1, 16)):
                b[i] = rng.integers(256)
        elif kind == 1:
            b = b[: rng.integers(0, len(b))]
        elif kind == 2:
            i, j = sorted(rng.integers(0, len(b), size=2))
            b = b[:j] + b[i:j] + b[j:]
        else:
            i = rng.integers(0, len(b))
            b = b[:i] + bytes(rng.integers(0, 256, size=rng.integers(1, 64)).astype(np.uint8)) + b[i:]
        yield bytes(b)


@pytest.mark.parametrize("ext", [".ply", ".stl", ".obj", ".off", ".vtp"])
def test_fuzz_loaders_on_mutated_files(tmp_path, ext):
    """Mutated files either load as a valid mesh or raise MeshError; nothing else escapes."""
    from conftest import icosphere

    V, F = icosphere(1)
    good = write_mesh(tmp_path / f"good{ext}", V, F).read_bytes()
    rng = np.random.default_rng([ord(c) for c in ext])
    target = tmp_path / f"fuzz{ext}"
    loaded = failed = 0
    for blob in _mutations(good, rng, 150):
        target.write_bytes(blob)
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", MeshWarning)  # a mutation may make polygons
                V2, F2 = read_mesh(target)
        except MeshError as exc:
            assert "\n" not in str(exc)
            failed += 1
            continue
        assert V2.ndim == 2 and V2.shape[1] == 3 and np.isfinite(V2).all()
        assert F2.min() >= 0 and F2.max() < len(V2)
        loaded += 1
    assert failed > 0
