"""Safe ES inside Badger 1.6, headless: a ``Routine`` built through Badger's own API with
``cbf_tune_safe_es``, the VOCS constraint and the ``cbf_tune_steering`` environment plugin,
run by ``badger.core.run_routine`` against the steering soft IOC (over CA and PVA).

Badger is configured for the test alone: a config file naming a temporary plugin root
(``badger.settings.init_settings(path)``, before ``badger.factory`` is imported), into
which :func:`cbf_tune.badger.install_plugin` writes the environment plugin. No GUI and no
Qt event loop are involved.
"""

from __future__ import annotations

import sys

import numpy as np
import pytest
from epics_support import KNOBS, START, TestIOC, assert_safe_writes, epics, protocols_fixture

pytest.importorskip("badger")
pytest.importorskip("xopt")

_ = protocols_fixture  # the fixture ``protocol``: CA, then PVA

#: The steering study's gains in the IOC's knob units, as ``tests/test_xopt.py`` runs them
#: (Xopt's normalized coordinates are the knob units for the box [−1, 1]).
GAINS = {"a": 0.02, "k": 0.0012, "c": 25.0, "m_plus": 400.0}
STEPS = 300
#: The tests' machine settings (``epics_support``: 10 ms scans of 5-sample averages, 2 per
#: reading, so each I_b and I_c is a 10-sample average as in the paper).
MACHINE = {"n_average": 2, "settle": 0.0, "max_age": 0.5, "connect_timeout": 15.0}
VOCS = {
    "variables": {k: [-1.0, 1.0] for k in KNOBS},
    "objectives": {"I_b": "MINIMIZE"},
    "constraints": {"I_c": ["GREATER_THAN", -0.5]},
    "observables": ["h"],
}


@pytest.fixture(scope="module")
def badger_root(tmp_path_factory):
    """A Badger configured with a temporary plugin root holding the steering plugin."""
    if "badger.factory" in sys.modules:  # its plugin root was fixed at its import
        pytest.skip("badger.factory was imported before this module configured it")
    import yaml

    from cbf_tune.badger import ENV_NAME, install_plugin

    root = tmp_path_factory.mktemp("badger")
    plugins = root / "plugins"
    folder = install_plugin(plugins)
    assert folder == plugins / "environments" / ENV_NAME
    config = root / "config.yaml"
    config.write_text(yaml.safe_dump({"BADGER_PLUGIN_ROOT": str(plugins)}))
    from badger.settings import init_settings

    init_settings(str(config))
    import badger.factory

    assert str(plugins) == badger.factory.BADGER_PLUGIN_ROOT
    return plugins


@pytest.mark.integration
def test_badger_lists_safe_es_and_finds_the_environment_plugin(badger_root):
    from badger.factory import get_env, list_env, list_generators

    from cbf_tune.badger import SteeringEnvironment

    assert "cbf_tune_safe_es" in list_generators()
    assert "cbf_tune_steering" in list_env()
    env_class, configs = get_env("cbf_tune_steering")
    assert env_class is SteeringEnvironment
    # Badger read the bounds from an instance without any IOC: the config's, no connection
    assert configs["variables"] == [{k: [-1.0, 1.0]} for k in KNOBS]
    assert configs["observations"] == ["I_b", "I_c", "h"]


@epics
def test_a_badger_routine_runs_safe_es_headless_and_stays_safe(
    badger_root, tmp_path, monkeypatch, seed, protocol
):
    """300 Safe ES steps in Badger's run loop, from the detuned safe start of
    ``epics_support`` (I_b ≈ −1.06 mA, I_c ≈ −0.46 mA), with the generator's defaults for
    what is applied: the barrier counts the dither (``dither_margin`` = 1) and a step of θ̂
    is capped (``trust_radius`` = 0.05), so the settings Badger writes, not only θ̂, are
    kept feasible.

    Reference (in-process, the same generator and VOCS on the plant with its 10-sample
    noise, 20 seeds, the report of issue 25): the last-20 mean of I_b in [−1.705, −1.589]
    mA and of I_c in [−0.473, −0.452] mA, the lowest single I_c −0.526 mA, the largest
    change of a setting 0.016. (With the paper's untightened law, ``dither_margin=0``, the
    last-20 mean of I_c was −0.513 to −0.502 mA: the dithered settings sat on the boundary.)
    """
    import pandas as pd
    from badger.core import run_routine
    from badger.errors import BadgerEnvVarError, BadgerRunTerminated
    from badger.routine import Routine

    from cbf_tune.errors import MachineSafetyError

    server = TestIOC(tmp_path, seed=seed, protocol=protocol)
    try:
        for k, v in server.env().items():
            monkeypatch.setenv(k, v)
        start = dict(zip(KNOBS, START.tolist()))
        routine = Routine(  # by name, as a saved routine is loaded: Badger's own lookups
            name="safe-es-steering",
            vocs=VOCS,
            generator={
                "name": "cbf_tune_safe_es",
                "params": GAINS,
                "constraint_scales": {"I_c": 0.1},
                "initial_point": start,
            },
            environment={"name": "cbf_tune_steering", "protocol": protocol, "machine": MACHINE},
            initial_points=pd.DataFrame([start]),
        )
        env = routine.environment
        assert env.machine_config().machine.protocol == protocol
        evaluated: list[pd.DataFrame] = []

        def active() -> int:  # 0 go on, 2 stop (Badger's contract)
            return 2 if len(evaluated) >= STEPS else 0

        try:
            with pytest.raises(BadgerRunTerminated):
                run_routine(routine, active, lambda c: None, evaluated.append, None, verbose=0)
            data = routine.data
            assert len(evaluated) == STEPS and len(data) == STEPS
            assert not data["xopt_error"].any()
            x = data[list(KNOBS)].to_numpy()
            # bounds: every evaluated setting inside the VOCS box
            assert np.all((x >= -1.0) & (x <= 1.0))
            Ib, Ic, h = (data[c].to_numpy(dtype=float) for c in ("I_b", "I_c", "h"))
            # the environment's h is the config's 10·(0.5 + I_c) of the same readings
            np.testing.assert_allclose(h, 10 * (0.5 + Ic), rtol=0, atol=1e-12)
            # the constraint I_c ≥ −0.5 mA holds practically: in-process the lowest single
            # I_c over 20 seeds was −0.526 mA; 0.024 mA more is 3.8 σ of one 10-sample I_c
            # (0.0063 mA)
            assert Ic.min() > -0.55, Ic.min()
            # the applied-setting margin: the evaluated (dithered) settings end inside the
            # constraint, in-process the last-20 mean of I_c in [−0.473, −0.452] mA (−0.513 to
            # −0.502 without the margin); −0.49 leaves 0.017 mA, 12 σ of that mean's noise
            # (0.0014 mA)
            assert Ic[-20:].mean() > -0.49, Ic[-20:]
            # and the objective: from −1.06 mA to the in-process [−1.705, −1.589] mA; −1.55
            # leaves 0.039 mA beyond the worst of 20 seeds (11 σ of the 20-step mean's
            # noise, 0.0035 mA)
            assert Ib[:20].mean() > -1.2 and Ib[-20:].mean() < -1.55, Ib[-20:]
            # the IOC received only checked settings: inside the bounds, each within the
            # example config's max_step = 0.1 of the one before (exact doubles)
            assert_safe_writes(server.writes_since(0), max_step=0.1)
            # the safety layer refuses for Badger too: out of the box (Badger's own check),
            # a jump over max_step (the Machine's), and nothing is written
            n = len(server.writes_since(0))
            with pytest.raises(BadgerEnvVarError, match="outside its bounds"):
                env.set_variables({KNOBS[0]: 1.5})
            with pytest.raises(MachineSafetyError, match="max_step"):
                env.set_variables({KNOBS[0]: float(x[-1, 0]) + 0.5})
            assert len(server.writes_since(0)) == n
        finally:
            rep = env.restore()
            env.close()
        assert rep.ok, rep
        np.testing.assert_array_equal(server.setpoints(), START)
    finally:
        server.stop()
