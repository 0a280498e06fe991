"""The tuner: search space, distinct tuning seed, a known optimum, budget and time caps."""

import time

import numpy as np
import pytest
from conftest import icosphere

import carpal_denoise.experiments.tune as tune_mod
from carpal_denoise.evaluation.metrics import face_normal_error
from carpal_denoise.evaluation.pipeline import evaluate, make_case
from carpal_denoise.experiments.tune import TUNE_SEED, TuneResult, search_space, tune, tune_steps, tuning_case
from carpal_denoise.mesh.validate import MeshError
from carpal_denoise.registry import Method, Param, Progress, get_method

OPTIMUM = 0.37


def _radial(V, F, *, topology, t, mode, slow, inner_tol):
    """Pulls vertices onto the unit sphere; exactly there (Ef = 0) at t = OPTIMUM, mode 'a'.

    On the noisy sphere, ``|u| = |v| ** (3 |t - OPTIMUM|)``: the radial noise shrinks to
    nothing only at the optimum.  ``mode='b'`` adds a fixed bump; ``slow`` sleeps.
    """
    r = np.linalg.norm(V, axis=1, keepdims=True)
    U = V / r * r ** (3.0 * abs(t - OPTIMUM))
    if mode == "b":
        U = U * (1.0 + 0.05 * np.sin(7 * V[:, :1]))
    for k in range(20 if slow else 1):
        if slow:
            time.sleep(0.05)
        yield Progress((k + 1) / 20, "step")
    return U, {"iterations": 1}


FAKE = Method(
    name="radial", label="radial", summary="test method", iterate=_radial,
    params=(Param("t", 0.9, 0.0, 1.0), Param("mode", "b", kind="choice", choices=("a", "b")),
            Param("slow", False, kind="bool"), Param("inner_tol", 1e-3, 1e-9, 1.0, scale="log")),
)


@pytest.fixture
def fake(monkeypatch):
    real = tune_mod.get_method
    monkeypatch.setattr(tune_mod, "get_method", lambda n: FAKE if n == "radial" else real(n))
    return FAKE


@pytest.fixture
def case():
    V, F = icosphere(2)
    return make_case(V, F, noise=0.5, seed=0)


def test_search_space_leaves_solver_controls_alone():
    names = [p.name for p in search_space(get_method("ours"))]
    assert "outer_iterations" in names and "rhs" in names
    assert not [n for n in names if n.endswith("_tol") or n.endswith("maxiter")]
    assert [p.name for p in search_space("ours", ["cg_tol"])] == ["cg_tol"]
    with pytest.raises(MeshError, match="no parameter"):
        search_space("ours", ["nope"])


def test_tuning_case_redraws_the_noise_only(case):
    t = tuning_case(case)
    assert t.seed == TUNE_SEED and t.topology is case.topology
    np.testing.assert_array_equal(t.clean, case.clean)
    assert not np.allclose(t.noisy, case.noisy)
    # same level: the noise amplitude is comparable
    a = np.linalg.norm(t.noisy - t.clean, axis=1).std()
    b = np.linalg.norm(case.noisy - case.clean, axis=1).std()
    assert 0.7 < a / b < 1.4
    with pytest.raises(MeshError, match="needs a clean mesh"):
        tuning_case(make_case(case.noisy, case.F))


def test_finds_a_known_optimum_within_budget(fake, case):
    res = tune("radial", case, budget=40, max_eval_seconds=10)
    assert res.evaluations <= 40 and len(res.history) == res.evaluations
    assert res.params["mode"] == "a" and res.params["slow"] is False
    assert abs(res.params["t"] - OPTIMUM) < 0.01
    assert res.params["inner_tol"] == 1e-3  # a solver control is not searched
    assert res.best < res.baseline and res.best < 0.02
    assert res.distinct_seed and res.seed == TUNE_SEED
    assert res.changed == {k: v for k, v in res.params.items() if v != FAKE.resolve()[k]}
    # the reported best is the Ef of the tuned values on the tuning case
    tc = tuning_case(case)
    U = FAKE.run(tc.noisy, tc.F, **res.params).U
    assert face_normal_error(tc.clean, U, tc.F) == pytest.approx(res.best, rel=1e-12)


def test_budget_stops_the_search(fake, case):
    res = tune("radial", case, budget=3)
    assert res.evaluations == 3 and res.stopped == "budget"
    assert tune("radial", case, budget=3).params == res.params  # deterministic


def test_slow_settings_are_abandoned(fake, case):
    res = tune("radial", case, params=["slow", "t"], budget=12, max_eval_seconds=0.2)
    slow = [h for h in res.history if h.changed.get("slow")]
    assert slow and all(h.Ef == float("inf") and "abandoned" in h.note for h in slow)
    assert slow[0].seconds < 0.5  # stopped at the next step, not after 1 s
    assert res.params["slow"] is False


def test_generator_can_be_cancelled(monkeypatch, case):
    """Closing the search closes the running method at its current step; nothing runs after."""
    events = []

    def counting(V, F, *, topology, t, mode, slow, inner_tol):
        try:
            for k in range(20):
                events.append("step")
                yield Progress((k + 1) / 20, "step")
        except GeneratorExit:
            events.append("closed")
            raise
        return V.copy(), {"iterations": 1}

    counter = Method(name="counting", label="counting", summary="test method", iterate=counting,
                     params=FAKE.params, warmup=lambda: None)
    monkeypatch.setattr(tune_mod, "get_method", lambda n: counter)
    gen = tune_steps("counting", case, budget=50)
    steps = [next(gen) for _ in range(5)]
    assert all(0 <= p.fraction <= 1 for p in steps) and events == ["step"] * 5
    gen.close()
    assert events == ["step"] * 5 + ["closed"]  # closed at its 5th step, not run on
    with pytest.raises(StopIteration):
        next(gen)
    assert events == ["step"] * 5 + ["closed"]


def test_real_method_tuned_beats_default_on_other_seeds():
    V, F = icosphere(2)
    c = make_case(V, F, noise=0.5, seed=1)
    res = tune("ours", c, budget=25)
    assert res.best <= res.baseline
    for name, value in res.params.items():
        get_method("ours").param(name).validate(value)
    d, _ = evaluate(c, "ours")
    t, _ = evaluate(c, "ours", overrides=res.params)
    assert t["Ef"] < d["Ef"]  # evaluated on seed 1, tuned on TUNE_SEED


def test_json_round_trip(fake, case):
    res = tune("radial", case, params=["slow"], budget=3, max_eval_seconds=0.2)
    back = TuneResult.from_json(res.to_json())
    assert back.params == res.params and back.history[1].Ef == float("inf")
    assert back.spec().label == "tuned" and back.spec().params == res.params
