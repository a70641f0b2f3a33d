"""The probe's design checked on the steering soft IOC (issue 20): from the README's unsafe
detuned start, the README's probe command designs gains whose predicted interval of steps
holds the measured steps to the goal; a config without ``[es]`` can be probed."""

from __future__ import annotations

import re
import tomllib

import numpy as np
import pytest
from epics_support import (
    KNOBS,
    MAX_STEP,
    UNSAFE,
    TestIOC,
    config_dict,
    epics,
    write_toml,
)

from cbf_tune.cli.main import main
from cbf_tune.design.probe import measured_steps
from cbf_tune.epics import MachineTuner, load_config

pytest.importorskip("caproto")

#: The README's probe command ("Choosing gains"), on the tests' machine config.
README_PROBE = ["--probe", "500", "--goal", "-1.75", "--limit", "dip=0.5"]
GOAL = -1.75
INTERVAL = re.compile(
    r"predicted steps to J ≤ (\S+) \(10-step mean of the measured J, held 20 steps\): "
    r"(\d+)–(\d+)"
)


def assert_safe_writes(writes, start) -> None:
    """IOC side: every put accepted, inside [-1, 1], within max_step of the previous (the
    first of each knob from ``start``)."""
    assert writes, "expected writes"
    last = dict(zip(KNOBS, start))
    for w in writes:
        assert w["accepted"] and -1.0 <= w["value"] <= 1.0, w
        assert abs(w["value"] - last[w["pv"]]) <= MAX_STEP, (w, last[w["pv"]])
        last[w["pv"]] = w["value"]


def _ioc(tmp_path, monkeypatch, seed: int, start) -> TestIOC:
    ioc = TestIOC(tmp_path, seed=seed, start=start)
    for k, v in ioc.env().items():
        monkeypatch.setenv(k, v)
    return ioc


@epics
@pytest.mark.integration  # a 500-step probe and a 150-step run on a soft IOC (~45 s each)
@pytest.mark.parametrize("ioc_seed", [0, 1, 2])
def test_the_readme_probe_reaches_the_goal_within_its_interval(
    ioc_seed, tmp_path, capsys, monkeypatch
):
    ioc = _ioc(tmp_path, monkeypatch, ioc_seed, UNSAFE)
    try:
        machine = write_toml(config_dict(), tmp_path / "machine.toml")
        gains = tmp_path / "gains.toml"
        argv = ["design", "--config", str(machine), *README_PROBE,
                "--journal", str(tmp_path / "probe.jsonl"), "--out", str(gains)]  # fmt: skip
        code = main(argv)
        out = capsys.readouterr().out
        assert code == 0, out
        m = INTERVAL.search(out)
        assert m is not None, out
        lo, hi = int(m.group(2)), int(m.group(3))
        np.testing.assert_array_equal(ioc.setpoints(), UNSAFE)  # rolled back
        cfg = load_config([machine, gains])  # the file, unedited
        mark = ioc.reset()
        with MachineTuner(cfg, tmp_path / "tune.jsonl") as tuner:
            res = tuner.run(steps=150)
        assert res.stop_reason == "steps", res.meta.get("error")
        assert_safe_writes(ioc.writes_since(mark), UNSAFE)
        # the steps counted as the design counts them (10-step mean of the measured I_b)
        st = int(measured_steps(res.J[:, 0], GOAL)[0])
        assert 0 < st <= 150, (st, out)
        assert lo <= st <= hi, (st, lo, hi, out)
    finally:
        ioc.stop()


@epics
@pytest.mark.integration  # a 400-step probe on a soft IOC (~25 s)
def test_a_config_without_es_is_probed_with_its_own_dither(tmp_path, capsys, monkeypatch):
    ioc = _ioc(tmp_path, monkeypatch, 0, UNSAFE)
    try:
        d = config_dict()
        d.pop("es"), d.pop("scaling")
        machine = write_toml(d, tmp_path / "machine.toml")
        gains = tmp_path / "gains.toml"
        base = ["design", "--config", str(machine), "--probe", "400", "--goal", "-1.75",
                "--limit", "dip=0.5", "--journal", str(tmp_path / "probe.jsonl")]  # fmt: skip
        # without [es] the step period must be given: refused before the machine is touched
        assert main(base) == 2
        assert "--dt SECONDS" in capsys.readouterr().err
        assert ioc.writes_since(0) == []
        # the tests' step period (cbf_tune.epics.testing.steering_config)
        code = main([*base, "--dt", "0.0359", "--out", str(gains)])
        out = capsys.readouterr().out
        assert code in (0, 1), out  # designed (1: a margin fails, the table says which)
        np.testing.assert_array_equal(ioc.setpoints(), UNSAFE)  # rolled back
        es = tomllib.loads(gains.read_text())["es"]
        assert es["dt"] == 0.0359 and es["k"] > 0
        # stage 1's dither: a fifth of what fits the step limit (0.01) at the fastest ω
        writes = ioc.writes_since(0)
        assert_safe_writes(writes, UNSAFE)
        load_config([machine, gains])  # the gains fit the machine's step limits
    finally:
        ioc.stop()


#: A safe start on the steering optimum's flat valley (I_b = −1.551 mA, I_c = −0.390 mA):
#: the optimum moved by −0.29 along the eigenvector of ∇²J's second-smallest eigenvalue
#: (2.9; the largest is 480), rounded to 4 digits.
VALLEY = np.array([-0.0354, 0.1517, 0.0799])


@epics
@pytest.mark.integration  # a 500-step probe on a soft IOC (~35 s)
def test_newton_from_a_valley_probe_is_refused_with_the_reason(tmp_path, capsys, monkeypatch):
    ioc = _ioc(tmp_path, monkeypatch, 0, VALLEY)
    try:
        machine = write_toml(config_dict(), tmp_path / "machine.toml")
        gains = tmp_path / "gains.toml"
        argv = ["design", "--config", str(machine), *README_PROBE, "--algo", "newton",
                "--journal", str(tmp_path / "probe.jsonl"), "--out", str(gains)]  # fmt: skip
        code = main(argv)
        cap = capsys.readouterr()
        # the probe resolves the steep direction (λ ≈ 400 ± 60) but not the valley's
        # curvature, along which ∇J points: Newton's P there would be a guess
        assert code == 1, cap.out + cap.err
        assert "Newton refused" in cap.err and "not resolved" in cap.err, cap.err
        assert "--algo compensated" in cap.err
        assert not gains.exists()  # nothing designed, nothing written
        np.testing.assert_array_equal(ioc.setpoints(), VALLEY)  # rolled back
    finally:
        ioc.stop()
