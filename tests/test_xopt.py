"""SafeESGenerator: the same algorithm as cbf_tune's SafeES inside Xopt (skipped without xopt)."""

from __future__ import annotations

import copy
import json
import re
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("xopt")

import pydantic
import yaml
from cbf_tune.comparisons.studies.steering import detuned_start
from cbf_tune.plants.steering import SteeringPlant
from xopt import VOCS, Evaluator, Xopt
from xopt.errors import DataError, SeqGeneratorError, VOCSError
from xopt.generators import get_generator

from cbf_tune import RunConfig, SafeES, run
from cbf_tune.errors import (
    BoundsError,
    ConfigError,
    NonFiniteError,
    ParameterError,
    SolverNotFoundError,
    UnknownOptionError,
)
from cbf_tune.filters import QPFilter
from cbf_tune.xopt import (
    CandidateMismatchError,
    MeasurementError,
    SafeESGenerator,
)

#: Slow tier (pytest -m integration, after the fast tier in .ci/run): needs the xopt extra (torch).
pytestmark = pytest.mark.integration

README = Path(__file__).resolve().parents[1] / "README.md"
NAMES = [k.name for k in SteeringPlant.knobs]
#: The steering study's 1-mrad-unit gains written in the data sheet's 5 mrad unit (a/5, k/25,
#: c·25, M⁺/25; dt, ω_f, ω, warm-up the paper's): stable on the surrogate, so the run
#: recovers. The VOCS box [−1, 1] is the plant's, so normalized = knob units.
GAINS = {"a": 0.02, "k": 0.0012, "c": 25.0, "m_plus": 400.0}
#: The paper's law (the generator's defaults add the dither margin and a trust radius,
#: tests/test_xopt_applied.py): these tests compare the generator with `cbf-tune run`, whose
#: default is the paper's law, and the paper's recovery of the steering study.
PAPER_LAW = {"dither_margin": 0.0, "trust_radius": float("inf")}
STEPS = 300


def steering_vocs(**extra) -> dict:
    return {
        "variables": {n: [-1.0, 1.0] for n in NAMES},
        "objectives": {"I_b": "MINIMIZE"},
        "constraints": {"I_c": ["GREATER_THAN", -0.5]},
        **extra,
    }


def evaluator(plant: SteeringPlant) -> Evaluator:
    def f(inputs: dict) -> dict:
        m = plant.measure(np.array([inputs[n] for n in NAMES]))
        return {"I_b": float(m.signals["I_b"]), "I_c": float(m.signals["I_c"])}

    return Evaluator(function=f)


def steering_xopt(plant: SteeringPlant, **gen_kw) -> Xopt:
    kw = {
        "vocs": steering_vocs(),
        "params": {**GAINS, **PAPER_LAW},
        "constraint_scales": {"I_c": 0.1},
        "initial_point": dict(zip(NAMES, detuned_start("unsafe").tolist())),
        **gen_kw,
    }
    return Xopt(generator=SafeESGenerator(**kw), evaluator=evaluator(plant))


@pytest.mark.parametrize("noise", [False, True])
def test_steering_matches_cbf_tune_run(noise):
    """Xopt + SafeESGenerator + an Evaluator gives `cbf-tune run steering`'s θ̂ at every step.

    Same algorithm, same arithmetic except h: the Xopt run forms (I_c + 0.5)/0.1 from the
    Evaluator's I_c, the plant 10·(0.5 + I_c), which can differ by one rounding (1e-16
    relative). 1e-12 is the issue's bound; with noise, both plants draw the same noise
    from seed 0 in the same order (one measurement per step).
    """
    u0 = detuned_start("unsafe")
    ref = run(
        RunConfig(
            plant="steering",
            plant_options={"noise": noise},
            params=GAINS,
            theta0=u0.tolist(),
            steps=STEPS,
            seed=0,
            record_exact=False,
        )
    )
    plant = SteeringPlant(noise=noise, seed=0)
    X = steering_xopt(plant)
    got = []
    for _ in range(STEPS):
        X.step()
        got.append(X.generator.theta_hat_normalized)
    want = np.concatenate([ref.theta_hat[1:, 0], ref.theta_hat_final])
    assert np.max(np.abs(np.array(got) - want)) <= 1e-12
    # the evaluated points are the ask() points of the run, mapped by x = θ·2/2 + 0
    assert np.max(np.abs(X.data[NAMES].to_numpy() - ref.theta[:, 0])) <= 1e-12
    if not noise:  # it recovers: the model at θ̂ has I_b ≤ −1.75 mA (the study's threshold)
        sig = SteeringPlant(noise=False).exact(np.array(got[-1])).signals
        assert sig["I_b"] <= -1.75


def _run(X: Xopt, n: int) -> list[np.ndarray]:
    out = []
    for _ in range(n):
        X.step()
        out.append(X.data[NAMES].to_numpy()[-1])
    return out


@pytest.mark.parametrize("fmt", ["yaml", "json"])
@pytest.mark.parametrize("two_rows", [False, True])
def test_dump_halfway_resumes_bit_for_bit(fmt, two_rows):
    """A dump after N steps, loaded into a fresh Xopt, continues exactly as the original.

    ``two_rows`` uses a BOUNDS constraint (two rows of h) through the QP filter (DAQP,
    stateless), so the resume covers the QP path too. Noise off: the plant's noise
    generator is not part of Xopt's dump.
    """
    kw = {}
    if two_rows:
        kw["vocs"] = steering_vocs(constraints={"I_c": ["BOUNDS", -0.5, 0.0]})
    plant = SteeringPlant(noise=False)
    X = steering_xopt(plant, **kw)
    _run(X, 60)
    text = X.yaml() if fmt == "yaml" else X.json()
    if fmt == "json":
        json.loads(text)  # it is JSON
    assert yaml.safe_load(text)["generator"]["state"]["step"] == 60
    cont = _run(X, 60)
    # what Xopt(text) does (YAML is a superset of JSON), with the evaluator replaced: the
    # dump names it by import path and this one is a closure
    d = yaml.safe_load(text)
    d["evaluator"] = evaluator(SteeringPlant(noise=False))
    Y = Xopt(**d)
    assert isinstance(Y.generator, SafeESGenerator)
    resumed = _run(Y, 60)
    assert np.array_equal(np.array(cont), np.array(resumed))
    assert X.generator.state == Y.generator.state
    assert X.generator.controller.safety_filter.name == Y.generator.controller.safety_filter.name
    if two_rows:
        assert isinstance(Y.generator.controller.safety_filter, QPFilter)


def test_registered_with_xopt():
    """Registered by name; its defaults read as Badger reads them (get_generator_defaults)."""
    from xopt.generators import get_generator_defaults

    assert get_generator("cbf_tune_safe_es") is SafeESGenerator
    d = get_generator_defaults("cbf_tune_safe_es")
    assert d["params"]["k"] == 0.03 and d["filter_options"] == {} and d["filter"] == "auto"
    a, b = SafeESGenerator(vocs=_ok_vocs()), SafeESGenerator(vocs=_ok_vocs())
    assert a.filter_options is not b.filter_options  # defaults are not shared


def test_several_constraints_match_safe_es_with_qp_filter():
    """Two VOCS constraints → the QP filter; the θ̂ equals SafeES + QPFilter(daqp) driven by
    hand with the same rows of h, h₁ = (I_c + 0.5)/0.1, h₂ = (0 − I_b)/1 (exactly equal:
    the same operations in the same order)."""
    vocs = steering_vocs(constraints={"I_c": ["GREATER_THAN", -0.5], "I_b": ["LESS_THAN", 0.0]})
    vocs["objectives"] = {"I_b": "MINIMIZE"}
    plant = SteeringPlant(noise=False)
    u0 = detuned_start("unsafe")
    X = steering_xopt(plant, vocs=vocs)
    assert X.generator.problem.m == 2
    es = SafeES(
        X.generator.es_params,
        u0,
        safety_filter=QPFilter("daqp"),
        n_constraints=2,
    )
    ref = SteeringPlant(noise=False)
    for _ in range(120):
        X.step()
        th = es.ask()
        s = ref.measure(th).signals
        es.tell(float(s["I_b"]), np.array([(s["I_c"] - -0.5) / 0.1, -(s["I_b"] - 0.0) / 1.0]))
    assert np.array_equal(X.generator.theta_hat_normalized, es.theta_hat)


# --------------------------------------------------------------------- errors
@pytest.mark.parametrize(
    ("vocs", "match"),
    [
        ({"variables": {"x": [-1, 1]}, "constraints": {"c": ["GREATER_THAN", 0]}}, "no objective"),
        (
            {
                "variables": {"x": [-1, 1]},
                "objectives": {"f": "MINIMIZE", "g": "MAXIMIZE"},
                "constraints": {"c": ["GREATER_THAN", 0]},
            },
            "2 objectives",
        ),
        (
            {
                "variables": {"x": [-1, 1]},
                "objectives": {"f": "MINIMIZE"},
                "constraints": {"c": ["EQUAL", 0]},
            },
            "equality",
        ),
        (
            {
                "variables": {"x": [-1, 1]},
                "objectives": {"f": "MINIMIZE"},
                "constraints": {"c": {"type": "EqualityConstraint", "value": 0}},
            },
            "equality",
        ),
        (
            {
                "variables": {"x": [-1, 1]},
                "objectives": {"f": "MINIMIZE"},
                "constraints": {"c": ["GREATER_THAN", 0]},
                "observables": ["c"],
            },
            "both as observable and as constraint",
        ),
        (
            {
                "variables": {"x": "CONTEXTUAL"},
                "objectives": {"f": "MINIMIZE"},
                "constraints": {"c": ["GREATER_THAN", 0]},
            },
            "needs finite bounds",
        ),
        (
            {
                "variables": {"x": [-1.0]},
                "objectives": {"f": "MINIMIZE"},
                "constraints": {"c": ["GREATER_THAN", 0]},
            },
            "needs finite bounds",
        ),
        (
            {
                "variables": {"x": {"type": "ContinuousVariable"}},
                "objectives": {"f": "MINIMIZE"},
                "constraints": {"c": ["GREATER_THAN", 0]},
            },
            "needs finite bounds",
        ),
        (
            {
                "variables": {"x": [-np.inf, 1.0]},
                "objectives": {"f": "MINIMIZE"},
                "constraints": {"c": ["GREATER_THAN", 0]},
            },
            "needs finite bounds",
        ),
        (
            {
                "variables": {"x": [-1, 1]},
                "objectives": {"f": "EXPLORE"},
                "constraints": {"c": ["GREATER_THAN", 0]},
            },
            "MINIMIZE or MAXIMIZE",
        ),
    ],
)
def test_bad_vocs_clear_error(vocs, match):
    """Each gets a VOCSConfigError: a cbf_tune ConfigError (and an Xopt VOCSError)."""
    for form in ("dict", "object"):
        if form == "object":
            try:
                vocs_obj = VOCS(**copy.deepcopy(vocs))
            except pydantic.ValidationError:
                continue  # not expressible as a VOCS object (equality, a 1-element domain)
            arg = vocs_obj
        else:
            arg = copy.deepcopy(vocs)
        with pytest.raises(ConfigError, match=match) as ei:
            SafeESGenerator(vocs=arg, initial_point={"x": 0.0})
        assert isinstance(ei.value, VOCSError)


def _ok_vocs(**kw) -> dict:
    return {
        "variables": {"x": [-1, 1], "y": [-2, 2]},
        "objectives": {"f": "MINIMIZE"},
        "constraints": {"c": ["GREATER_THAN", 0]},
        **kw,
    }


def test_bad_options_clear_errors():
    start = {"x": 0.0, "y": 0.0}
    with pytest.raises(pydantic.ValidationError, match="greater than 0"):
        SafeESGenerator(vocs=_ok_vocs(), params={"k": 0.01, "a": -1.0})
    with pytest.raises(pydantic.ValidationError, match="Extra inputs"):
        SafeESGenerator(vocs=_ok_vocs(), params={"kk": 0.01})
    with pytest.raises(pydantic.ValidationError):
        SafeESGenerator(vocs=_ok_vocs(), filter="newton")
    with pytest.raises(ParameterError, match="distinct"):
        SafeESGenerator(vocs=_ok_vocs(), params={"omegas": [1.0, 1.0]}, initial_point=start)
    with pytest.raises(ParameterError, match="2 parameters"):
        SafeESGenerator(vocs=_ok_vocs(), params={"omegas": [0.5, 1.0, 1.5]})
    with pytest.raises(UnknownOptionError, match="max_stp"):
        SafeESGenerator(vocs=_ok_vocs(), filter="qp", filter_options={"max_stp": 0.1})
    with pytest.raises(SolverNotFoundError):
        SafeESGenerator(vocs=_ok_vocs(), filter="qp", solver="no-such-solver")
    with pytest.raises(ConfigError, match="unknown constraint scale"):
        SafeESGenerator(vocs=_ok_vocs(), constraint_scales={"d": 0.1})
    with pytest.raises(ConfigError, match="no constraint"):
        SafeESGenerator(vocs={"variables": {"x": [-1, 1]}, "objectives": {"f": "MINIMIZE"}})
    two = _ok_vocs(constraints={"c": ["BOUNDS", 0, 1]})
    with pytest.raises(ConfigError, match="closed-form filter handles one"):
        SafeESGenerator(vocs=two, filter="closed-form")
    assert SafeESGenerator(vocs=two).controller is None  # "auto" picks the QP
    with pytest.raises(ConfigError, match="has no safety filter"):
        SafeESGenerator(vocs=_ok_vocs(), algorithm="classical", filter="qp")
    gen = SafeESGenerator(vocs=_ok_vocs())
    with pytest.raises(ConfigError, match="needs a start"):
        gen.generate()
    gen = SafeESGenerator(vocs=_ok_vocs(), initial_point={"x": 0.0, "y": 5.0})
    with pytest.raises(BoundsError, match="y = 5"):
        gen.generate()
    # an invalid assignment is refused and leaves the generator as it was
    gen = SafeESGenerator(vocs=_ok_vocs(), initial_point=start)
    with pytest.raises(ParameterError):
        gen.params = {"omegas": [2.0, 2.0]}
    assert gen.params.omegas is None
    gen.params = {"k": 0.5}
    assert gen.es_params.k == 0.5


def test_sequential_generator_contract():
    """One candidate at a time, validate_point, reset, and data added by hand."""
    plant = SteeringPlant(noise=False)
    X = steering_xopt(plant)
    gen = X.generator
    with pytest.raises(SeqGeneratorError):
        gen.generate(2)
    X.step()
    cand = gen.generate()[0]
    gen.validate_point(cand)
    other = {k: v + 1e-3 for k, v in cand.items()}
    with pytest.raises(CandidateMismatchError, match="not Safe ES's last candidate") as ei:
        X.evaluate_data(other)
    assert isinstance(ei.value, SeqGeneratorError)
    X.evaluate_data(cand)  # the candidate itself is fine
    with pytest.raises(CandidateMismatchError, match="already used"):
        X.evaluate_data(cand)  # ... but only once
    assert gen.state.step == 2
    gen.reset()
    assert gen.state is None and not gen.is_active
    X.evaluate_data({n: 0.0 for n in NAMES})  # inactive: any data, no tell
    X.step()  # restarts from initial_point
    np.testing.assert_array_equal(gen.state.theta_hat, detuned_start("unsafe"))
    assert gen.state.step == 1


def test_bad_measurement_keeps_state():
    """NaN from the evaluator: MeasurementError (NonFiniteError and Xopt DataError), state kept;
    with strict=False Xopt skips it and the next candidate is the same point."""
    calls = {"n": 0}

    def f(inputs):
        calls["n"] += 1
        x = np.array([inputs["x"], inputs["y"]])
        return {"f": float(x @ x), "c": float("nan") if calls["n"] == 3 else 1.0}

    gen = SafeESGenerator(vocs=_ok_vocs(), initial_point={"x": 0.1, "y": 0.1})
    X = Xopt(generator=gen, evaluator=Evaluator(function=f))
    X.step()
    X.step()
    with pytest.raises(MeasurementError, match="'c' is nan") as ei:
        X.step()
    assert isinstance(ei.value, NonFiniteError) and isinstance(ei.value, DataError)
    assert X.generator.state.step == 2
    X.strict = False
    X.generator.reset()
    X.generator.initial_point = {"x": 0.1, "y": 0.1}
    calls["n"] = 0
    X.step()
    X.step()
    X.step()  # NaN again: skipped
    p3 = X.data.iloc[-1][["x", "y"]].to_numpy(dtype=float)
    X.step()
    p4 = X.data.iloc[-1][["x", "y"]].to_numpy(dtype=float)
    np.testing.assert_array_equal(p3, p4)
    assert X.generator.state.step == 3


def test_respect_bounds_keeps_candidates_inside():
    """Starting at a bound, the closed form steps outside (BoundsError); respect_bounds adds the
    bound rows ±(1 − a) to the QP and every candidate stays inside the VOCS box."""

    def f(inputs):
        return {"f": -inputs["x"] - inputs["y"], "c": 1.0}

    vocs = _ok_vocs()
    X = Xopt(
        generator=SafeESGenerator(vocs=vocs, initial_point={"x": 1.0, "y": 0.0}),
        evaluator=Evaluator(function=f),
    )
    with pytest.raises(BoundsError, match="leaves the VOCS bounds"):
        for _ in range(5):
            X.step()
    gen = SafeESGenerator(
        vocs=vocs,
        respect_bounds=True,
        params={"k": 0.5, "warmup_steps": 5},
        initial_point={"x": 0.5, "y": 0.0},
    )
    X = Xopt(generator=gen, evaluator=Evaluator(function=f))
    for _ in range(300):
        X.step()
    assert isinstance(X.generator.controller.safety_filter, QPFilter)
    assert X.data["x"].max() <= 1.0 and X.data["y"].max() <= 2.0
    assert X.data["x"].max() > 0.9  # it did press against the bound


def test_maximize_and_scales():
    gen = SafeESGenerator(
        vocs={
            "variables": {"x": [0.0, 4.0]},
            "objectives": {"f": "MAXIMIZE"},
            "constraints": {"c": ["LESS_THAN", 2.0], "d": ["BOUNDS", -1.0, 3.0]},
        },
        constraint_scales={"c": 0.5},
    )
    pr = gen.problem
    J, h = pr.measurement({"f": 3.0, "c": 1.0, "d": 0.0})
    assert J == -3.0
    np.testing.assert_array_equal(h, [(2.0 - 1.0) / 0.5, 0.0 + 1.0, 3.0 - 0.0])
    np.testing.assert_array_equal(pr.to_normalized([0.0]), [-1.0])
    np.testing.assert_array_equal(pr.from_normalized([0.5]), [3.0])
    with pytest.raises(MeasurementError, match="no constraint 'd'"):
        pr.measurement({"f": 3.0, "c": 1.0})


def test_classical_with_two_rows_resumes():
    """Classical ES ignores h; its dumped state (1-row zero G_h) loads back with 2 VOCS rows."""
    vocs = steering_vocs(constraints={"I_c": ["BOUNDS", -0.5, 0.0]})
    X = steering_xopt(SteeringPlant(noise=False), vocs=vocs, algorithm="classical")
    _run(X, 10)
    d = yaml.safe_load(X.yaml())
    d["evaluator"] = evaluator(SteeringPlant(noise=False))
    Y = Xopt(**d)
    assert np.array_equal(_run(X, 5), _run(Y, 5))


def test_classical_matches_cbf_tune_run():
    plant = SteeringPlant(noise=False)
    u0 = detuned_start("unsafe")
    ref = run(
        RunConfig(
            plant="steering",
            algo="classical",
            plant_options={"noise": False},
            params=GAINS,
            theta0=u0.tolist(),
            steps=100,
            record_exact=False,
        )
    )
    X = steering_xopt(plant, algorithm="classical")
    for _ in range(100):
        X.step()
    assert np.max(np.abs(X.generator.theta_hat_normalized - ref.theta_hat_final[0])) <= 1e-12


def test_readme_xopt_script_runs(tmp_path, monkeypatch):
    """The README's complete Xopt script runs as written and ends where it says."""
    monkeypatch.chdir(tmp_path)  # it dumps steering_xopt.yaml into the working directory
    text = README.read_text(encoding="utf-8")
    m = re.search(r"<!-- xopt-example -->\s*```python\n(.*?)```", text, re.S)
    assert m, "README lacks the Xopt example block"
    ns: dict = {}
    exec(compile(m.group(1), "README-xopt-example", "exec"), ns)
    X = ns["X"]
    assert len(X.data) == 300
    assert X.data["I_b"].iloc[-1] < -1.75
    assert (tmp_path / "steering_xopt.yaml").exists()


def test_designed_gains_run_compensated_safe_es_as_cbf_tune_run_does():
    """The example config's ``[es]`` table (``cbf-tune design steering``, Γ-compensated,
    scaling "bounds" = Xopt's normalized coordinates on the box [−1, 1]) given to the
    generator as it is: the same θ̂ as ``cbf_tune.run`` with that table at every step (the
    1e-12 of ``test_steering_matches_cbf_tune_run``, same reason), and a dump resumes it
    bit for bit."""
    import tomllib

    from cbf_tune.epics.testing import EXAMPLE_CONFIG

    table = tomllib.loads(EXAMPLE_CONFIG.read_text())
    es = dict(table["es"])
    algo = es.pop("algo")
    u0 = detuned_start("unsafe")
    ref = run(RunConfig.from_mapping({
        "plant": "steering", "plant_options": {"noise": False}, "es": table["es"],
        "scaling": table["scaling"], "theta0": u0.tolist(), "steps": 150, "seed": 0,
        "record_exact": False,
    }))  # fmt: skip
    assert ref.meta["controller"] == "CompensatedSafeES"
    X = steering_xopt(SteeringPlant(noise=False), algorithm=algo, params=es)
    got = []
    for _ in range(150):
        X.step()
        got.append(X.generator.theta_hat_normalized)
    want = np.concatenate([ref.theta_hat[1:, 0], ref.theta_hat_final])
    assert np.max(np.abs(np.array(got) - want)) <= 1e-12
    # it recovers: the model at θ̂ has I_b ≤ −1.75 mA (the design's goal)
    assert SteeringPlant(noise=False).exact(np.array(got[-1])).signals["I_b"] <= -1.75
    # a dump of the compensated generator continues exactly
    Y = steering_xopt(SteeringPlant(noise=False), algorithm=algo, params=es)
    _run(Y, 40)
    d = yaml.safe_load(Y.yaml())
    assert d["generator"]["algorithm"] == "compensated"
    d["evaluator"] = evaluator(SteeringPlant(noise=False))  # a closure: replaced (above)
    Z = Xopt(**d)
    np.testing.assert_array_equal(np.array(_run(Y, 20)), np.array(_run(Z, 20)))
