"""Every registered plant: conformance, and a test module that claims it (cheetah-style).

A plant added to the registry without a test module listing it in ``TESTED_PLANTS``
fails ``test_every_plant_has_a_test_module``.
"""

import ast
from pathlib import Path
from typing import ClassVar

import numpy as np
import pytest

import cbf_tune
from cbf_tune import (
    ESParams,
    Knob,
    Measurement,
    Plant,
    RunConfig,
    SafeES,
    SignalInfo,
    check_plant,
    make_plant,
    plant_names,
    register_plant,
    tune,
)
from cbf_tune.errors import PlantError, UnknownNameError, UnknownOptionError

HERE = Path(__file__).parent


def _claimed() -> dict[str, str]:
    out = {}
    for f in HERE.glob("test_*.py"):
        tree = ast.parse(f.read_text(encoding="utf-8"))
        for node in tree.body:
            if isinstance(node, ast.Assign) and any(
                isinstance(t, ast.Name) and t.id == "TESTED_PLANTS" for t in node.targets
            ):
                for name in ast.literal_eval(node.value):
                    out[name] = f.name
    return out


BUILTIN = ["quadratic", "nonconvex", "two_constraints", "steering", "prad", "lebt"]


def test_builtin_plants_are_registered_by_entry_points():
    names = plant_names()
    for name in BUILTIN:
        if name == "lebt" and name not in names:
            pytest.skip("lebt not registered yet")
        assert name in names


def test_every_plant_has_a_test_module():
    claimed = _claimed()
    missing = [n for n in plant_names() if n not in claimed]
    assert not missing, f"plants without a test module listing them in TESTED_PLANTS: {missing}"


@pytest.mark.parametrize("name", plant_names())
def test_every_plant_conforms(name):
    plant = make_plant(name)
    report = check_plant(plant, n_random=3)
    assert report.ok
    assert plant.es_defaults, f"{name} has no default ES parameters (cbf-tune run needs them)"


class ToyMachine(Plant):
    """A user's own plant, not written in CasADi: J = (x - 1)², h = 1 - |y|."""

    name = "toy"
    version = "1"
    knobs = (Knob("x", "A", 0.0, -3.0, 3.0), Knob("y", "A", 0.5, -3.0, 3.0))
    cost = SignalInfo("J", "1", "")
    safety = (SignalInfo("h", "1", ""),)
    es_defaults: ClassVar[dict] = {
        "dt": 0.01,
        "a": 0.05,
        "k": 0.05,
        "omega_f": 2.0,
        "omegas": (7.0, 11.0),
        "steps": 300,
    }

    def measure(self, theta, *, t=0.0):
        th, batched = self.check_theta(theta)
        J = (th[:, 0] - 1.0) ** 2
        h = (1.0 - np.abs(th[:, 1]))[:, None]
        return Measurement(J=J if batched else J[0], h=h if batched else h[0], signals={}, t=t)


@pytest.fixture
def scratch_registry(monkeypatch):
    """Registrations made by a test vanish after it."""
    monkeypatch.setattr(
        cbf_tune.plant_api.registry._DEFAULT,
        "_factories",
        dict(cbf_tune.plant_api.registry._DEFAULT._factories),
    )


def test_user_plant_registers_runs_and_conforms(scratch_registry):
    register_plant("toy", ToyMachine)
    assert "toy" in plant_names()
    plant = make_plant("toy")
    rep = check_plant(plant)  # no exact model: the gradient checks are skipped
    assert rep.ok and not plant.has_exact
    res = cbf_tune.run(RunConfig(plant="toy", steps=300), progress=False)
    assert res.n_steps == 300 and res.grad_J is None
    es = SafeES(ESParams(dt=0.01, a=0.05, k=0.05, omega_f=2.0, omegas=[7.0, 11.0]), plant.default)
    assert tune(plant, es, 50, progress=False).n_steps == 50


def test_registry_errors(scratch_registry):
    with pytest.raises(UnknownNameError, match="registered plants are"):
        make_plant("no-such-plant")
    with pytest.raises(UnknownNameError, match="already registered"):
        register_plant("quadratic", ToyMachine)
    with pytest.raises(UnknownOptionError, match="valid option of plant"):
        make_plant("quadratic", colour="red")
    register_plant("broken", lambda **kw: object())
    with pytest.raises(PlantError, match=r"not a cbf_tune\.Plant"):
        make_plant("broken")


def test_conformance_catches_a_wrong_gradient():
    """The checker must fail a plant whose reported gradient is wrong."""
    from cbf_tune.plants.quadratic import QuadraticPlant

    class Wrong(QuadraticPlant):
        def exact(self, theta, *, t=0.0):
            ex = super().exact(theta, t=t)
            return type(ex)(ex.J, ex.h, ex.grad_J * 1.01, ex.grad_h, ex.signals, ex.t)

    rep = check_plant(Wrong(), raise_on_failure=False)
    assert not rep.ok
    assert any("central differences" in r.name for r in rep.failures)
