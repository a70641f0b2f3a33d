"""The machine config (no Channel Access): the example file, expressions, bad configs."""

from __future__ import annotations

import math
import time

import pytest
from epics_support import EXAMPLE, I_B, I_C, KNOBS, config_dict

from cbf_tune.epics import Expression, load_config, parse_config
from cbf_tune.errors import ConfigError


def test_the_example_config_has_the_papers_channels_and_designed_gains():
    cfg = load_config(EXAMPLE)
    assert cfg.knob_names == list(KNOBS)
    assert [m.pv for m in cfg.measurements] == [I_B, I_C]
    assert [m.safety for m in cfg.measurements] == [False, True]  # I_c is in h
    # the gains cbf-tune design steering gave (test_design_cli.py re-derives them)
    es = cfg.es
    assert cfg.algo == "compensated" and cfg.scaling.is_identity
    assert es.dt == 0.359 and es.omegas[-1] == 1.75 and es.warmup_steps == 22
    assert (round(es.a, 4), round(es.k, 5), round(es.omega_f, 3), round(es.c)) == (
        0.0136,
        0.00145,
        0.389,
        173,
    )
    assert cfg.J({"I_b": -1.8, "I_c": -0.5}) == -1.8
    assert cfg.h[0]({"I_b": -1.8, "I_c": -0.4}) == pytest.approx(1.0, rel=1e-12)


@pytest.mark.parametrize(
    ("source", "match"),
    [
        ("__import__('os').system('true')", "calling __import__"),
        ("I_b.real", "Attribute"),
        ("(lambda: 1)()", "calling"),
        ("[I_b for I_b in (1,)][0]", "Subscript|ListComp"),
        ("I_b if I_c else 0", "IfExp"),
        ("I_b < 0", "Compare"),
        ("'1' + I_b", "constant"),
        ("True + I_b", "constant"),
        ("I_x + 1", "I_x.*not a measurement"),
        ("sqrt", "needs parentheses"),
        ("min(I_b)", "at least 2"),
        ("sqrt(I_b, I_c)", "exactly 1"),
        ("I_b +", "not a valid expression"),
        ("", "expression in quotes"),
    ],
)
def test_expressions_allow_only_arithmetic_on_the_measurements(source, match):
    d = config_dict()
    d["objective"]["J"] = source
    with pytest.raises(ConfigError, match=match):
        parse_config(d)


def test_expression_arithmetic_failures_are_nan_not_errors_or_hangs():
    names = ["x"]
    assert math.isnan(Expression.compile("1 / x", names, "k")({"x": 0.0}))
    assert math.isnan(Expression.compile("log(x)", names, "k")({"x": -1.0}))
    t0 = time.perf_counter()
    # every constant is a float: 10 ** 10 ** 10 overflows at once instead of building an int
    assert math.isnan(Expression.compile("10 ** 10 ** 10", names, "k")({"x": 0.0}))
    assert time.perf_counter() - t0 < 1.0
    e = Expression.compile("-abs(x) + max(x, 2) * 3 ** 2", names, "k")
    assert e({"x": -4.0}) == -4.0 + 2 * 9 and e.names == ("x",)


@pytest.mark.parametrize(
    ("edit", "match"),
    [
        (lambda d: d["parameter"][0].pop("lower"), r"TBSM402P01.*missing 'lower'"),
        (lambda d: d["parameter"][2].pop("max_step"), "missing 'max_step'"),
        (lambda d: d["parameter"][0].pop("tolerance"), "missing 'tolerance'"),
        (lambda d: d["parameter"][0].update(uper=1.0), "did you mean 'upper'"),
        (lambda d: d["machine"].pop("max_age"), "missing 'max_age'"),
        (lambda d: d["objective"].pop("h_floor"), "missing 'h_floor'"),
        (lambda d: d["objective"].update(h_floor=0.5), "must be <= 0"),
        (lambda d: d["parameter"][1].update(lower=2.0), "must be below upper"),
        (lambda d: d["es"].update(omegas=[10.0, 13.75]), "omegas has 2 frequencies"),
        (lambda d: d["es"].pop("k"), r"\[es\]"),
        (lambda d: d["measurement"][1].update(name="I b"), "Python identifier"),
        (lambda d: d.update(extra={}), "unknown key"),
        # the dither alone (2a·sin(ω dt / 2) = 0.0062 for the fastest knob) exceeds it
        (lambda d: d["parameter"][2].update(max_step=0.006), "leaves no room"),
    ],
)
def test_invalid_configs_name_the_key_and_the_fix(edit, match):
    d = config_dict()
    edit(d)
    with pytest.raises(ConfigError, match=match):
        parse_config(d)


# ------------------------------------------------------------ gains and scales (issue 11)
def _no_scaling(**es) -> dict:
    d = config_dict()
    d.pop("scaling")
    d["es"] = {**d["es"], **es}
    return d


def test_es_algo_selects_the_controller_and_its_parameters():
    from cbf_tune.core.fast_es import NewtonParams

    cfg = parse_config(_no_scaling(algo="newton", omega_h=0.5))
    assert cfg.algo == "newton" and isinstance(cfg.es, NewtonParams) and cfg.scaling is None
    with pytest.raises(ConfigError, match='algo = "newton"'):
        parse_config(_no_scaling(omega_h=0.5))  # a Newton key with the default algo
    with pytest.raises(ConfigError, match="safe algorithm"):
        parse_config(_no_scaling(algo="classical"))


def test_a_parameter_scale_turns_scaled_coordinates_on():
    d = _no_scaling()
    d["parameter"][0]["scale"] = 0.5  # the others: half their range [-1, 1], i.e. 1
    cfg = parse_config(d)
    assert cfg.scaling.scale == (0.5, 1.0, 1.0)
    a = cfg.es.a
    assert cfg.dither_amplitude().tolist() == [0.5 * a, a, a]  # PV units: scale ⊙ a


def test_a_gain_file_with_the_same_scales_merges_with_parameter_scales(tmp_path):
    """``tune --config machine.toml --config gains.toml``: the design file's [scaling] writes
    every knob's scale; beside [[parameter]] scale keys it must agree with them."""
    from epics_support import write_toml

    d = _no_scaling()
    for p in d["parameter"]:
        p["scale"] = 1.0
    machine = write_toml(d, tmp_path / "machine.toml")
    es = config_dict()["es"]
    for name, scale in (("ok", [1.0, 1.0, 1.0]), ("bad", [1.0, 2.0, 1.0])):
        write_toml({"es": {"algo": "compensated", **es}, "scaling": {"scale": scale}},
                   tmp_path / f"{name}.toml")  # fmt: skip
    cfg = load_config([machine, tmp_path / "ok.toml"])
    assert cfg.algo == "compensated" and cfg.scaling.scale == (1.0, 1.0, 1.0)
    with pytest.raises(ConfigError, match="given twice and differ"):
        load_config([machine, tmp_path / "bad.toml"])


def test_the_protocol_is_per_machine_or_per_pv_and_survives_the_journal():
    """``[machine] protocol`` is every PV's default; a ``[[parameter]]`` or
    ``[[measurement]]`` may set its own; the stored config (the journal's header, which
    ``cbf-tune restore`` reloads) keeps each; anything else is refused naming the key."""
    from cbf_tune.epics.config import config_from_record

    assert load_config(EXAMPLE).machine.protocol == "ca"
    cfg = parse_config(config_dict())  # no protocol key in a table: the machine's, "ca"
    assert set(cfg.pv_protocols().values()) == {"ca"}
    d = config_dict(protocol="pva")
    d["parameter"][1]["protocol"] = "ca"  # one steerer on a CA IOC
    d["measurement"][0]["protocol"] = "ca"
    cfg = parse_config(d)
    proto = cfg.pv_protocols()
    assert proto[KNOBS[1]] == proto[KNOBS[1] + ":RBV"] == "ca" and proto[I_B] == "ca"
    assert proto[KNOBS[0]] == proto[KNOBS[2] + ":RBV"] == proto[I_C] == "pva"
    back = config_from_record(cfg.to_dict())
    assert back.pv_protocols() == proto and back.machine.protocol == "pva"
    for where in ("machine", "parameter", "measurement"):
        d = config_dict()
        table = d[where][0] if isinstance(d[where], list) else d[where]
        table["protocol"] = "pvac"
        with pytest.raises(ConfigError, match=r"protocol = 'pvac'.*\"ca\".*\"pva\""):
            parse_config(d)
