"""Runner, run records (NetCDF and journal), replay, and the CLI end to end."""

import dataclasses
import json
import math
import os
import signal
import subprocess
import sys

import numpy as np
import pytest
import run_helpers
from run_helpers import cli_process, wait_for

import cbf_tune
from cbf_tune import ESParams, RunConfig, SafeES, load_record, replay, run, tune
from cbf_tune.cli.main import main
from cbf_tune.errors import ConfigError, RecordError, UnknownNameError, UnknownOptionError
from cbf_tune.runs.journal import JournalWriter, read_journal

QUICK = dict(steps=400)


def test_run_records_everything_and_summarizes():
    r = run(RunConfig(plant="quadratic", **QUICK), progress=False)
    assert r.n_steps == 400 and r.n_episodes == 1
    assert (
        r.theta.shape == (400, 1, 2) and r.h.shape == (400, 1, 1) and r.G_h.shape == (400, 1, 1, 2)
    )
    assert r.grad_J is not None and np.isfinite(r.grad_J).all()
    # θ_i = θ̂_i + S(t_i) at every step
    p = cbf_tune.default_params(cbf_tune.make_plant("quadratic"))
    S = p.amplitudes(2) * np.sin(np.outer(r.t, p.frequencies(2)))
    np.testing.assert_allclose(r.theta[:, 0] - r.theta_hat[:, 0], S, atol=1e-12)
    s = r.summary()
    assert s.episodes[0].J_start == pytest.approx(r.J[0, 0])
    assert s.episodes[0].h_min == pytest.approx(r.h.min())
    assert "J start" in str(s)


def test_record_roundtrip_netcdf_and_replay(tmp_path):
    cfg = RunConfig(plant="steering", steps=60, episodes=3, start="random", seed=5)
    r = run(cfg, progress=False)
    path = r.save(tmp_path / "rec.nc")
    back = load_record(path)
    for name in (
        "t",
        "theta",
        "theta_hat",
        "J",
        "h",
        "G_J",
        "eta_J",
        "G_h",
        "eta_h",
        "correction",
        "safety_active",
        "filter_status",
        "grad_J",
        "grad_h",
        "theta_hat_final",
    ):
        np.testing.assert_array_equal(getattr(back, name), getattr(r, name), err_msg=name)
    assert back.signals.keys() == r.signals.keys()
    assert back.config == r.config and back.knob_names == r.knob_names
    assert back.meta["versions"]["numpy"] == np.__version__
    new, diff = replay(path)  # noisy plant: the seed makes the replay exact
    assert diff == 0.0
    assert new.n_steps == r.n_steps


def test_record_to_pandas_and_xarray():
    r = run(RunConfig(plant="quadratic", steps=50), progress=False)
    df = r.to_pandas()
    assert len(df) == 50 and "theta_hat[theta1]" in df.columns and "h[h]" in df.columns
    ds = r.to_xarray()
    assert ds["G_h"].dims == ("step", "episode", "constraint", "knob")
    assert ds["J"].attrs["units"] == "1"


def test_record_save_is_atomic_and_load_errors(tmp_path):
    with pytest.raises(RecordError, match="no record"):
        load_record(tmp_path / "missing.nc")
    bad = tmp_path / "bad.nc"
    bad.write_bytes(b"not netcdf")
    with pytest.raises(RecordError):
        load_record(bad)
    r = run(RunConfig(plant="quadratic", steps=20), progress=False)
    with pytest.raises(RecordError):
        r.save(tmp_path / "no_such_dir" / "x.nc")
    assert not list(tmp_path.glob("**/*.part"))


def test_run_stops_on_error_with_partial_record():
    """A setting out of bounds mid-run ends the run; the completed steps are kept."""
    plant = cbf_tune.make_plant("quadratic")
    p = ESParams(dt=0.01, a=0.05, k=1.0, omega_f=4.0, omegas=[7.0, 11.0])

    class Failing(type(plant)):
        calls = 0

        def measure(self, theta, *, t=0.0):
            Failing.calls += 1
            if Failing.calls > 10:
                raise cbf_tune.errors.NonFiniteError("sensor returned NaN")
            return super().measure(theta, t=t)

    res = tune(Failing(), SafeES(p, [0.0, 0.0]), 100, progress=False)
    assert res.stop_reason == "error" and res.n_steps == 10 and "NaN" in res.error
    with pytest.raises(cbf_tune.errors.NonFiniteError):
        Failing.calls = 0
        tune(Failing(), SafeES(p, [0.0, 0.0]), 100, progress=False, on_error="raise")


def test_early_stop_goal_and_floor():
    r = run(RunConfig(plant="quadratic", steps=3000, goal=10.0), progress=False)
    assert r.stop_reason.startswith("goal") and r.J[-1, 0] <= 10.0 and r.n_steps < 3000
    r = run(
        RunConfig(plant="quadratic", algo="classical", steps=8000, h_floor=-0.5), progress=False
    )
    assert r.stop_reason.startswith("h below floor") and r.h[-1].min() < -0.5


def test_penalty_algorithm_is_classical_with_weight():
    with pytest.raises(ConfigError, match="penalty=W"):
        RunConfig(plant="quadratic", algo="penalty")
    r = run(
        RunConfig(plant="quadratic", algo="penalty", params={"penalty": 2.0}, steps=3000),
        progress=False,
    )
    assert r.meta["es_params"]["penalty"] == 2.0 and r.meta["controller"] == "ClassicalES"


def test_config_validation_names_choices():
    with pytest.raises(UnknownNameError, match="safe, classical, penalty"):
        RunConfig(algo="greedy")
    with pytest.raises(UnknownOptionError, match="valid run options"):
        RunConfig.from_mapping({"plant": "quadratic", "stepz": 3})
    with pytest.raises(UnknownOptionError, match="valid ES parameters"):
        RunConfig(plant="quadratic", params={"gain": 1})
    with pytest.raises(UnknownNameError, match="registered plants are"):
        run(RunConfig(plant="nope"))
    with pytest.raises(ConfigError, match="no safety filter"):
        RunConfig(algo="classical", filter="qp")


def test_multi_constraint_run_with_qp():
    r = run(
        RunConfig(
            plant="two_constraints",
            filter="qp",
            solver="daqp",
            steps=300,
            params=dict(dt=0.01, a=0.05, k=0.02, omega_f=2.0, omegas=[7.0, 11.0]),
        ),
        progress=False,
    )
    assert r.h.shape[2] == 2 and r.G_h.shape[2] == 2
    with pytest.raises(cbf_tune.errors.ParameterError, match="QPFilter"):
        run(
            RunConfig(
                plant="two_constraints",
                steps=10,
                params=dict(dt=0.01, a=0.05, k=0.02, omega_f=2.0, omegas=[7.0, 11.0]),
            )
        )


def test_journal_is_crash_safe(tmp_path):
    path = tmp_path / "run.jsonl"
    w = JournalWriter(path, {"config": {"plant": "x"}, "knob": ["a", "b"], "constraint": ["h"]})
    for i in range(5):
        w.append({"t": 0.1 * i, "theta": [i, i], "J": float(i), "h": [1.0]})
    w._f.write('{"kind":"step","t":0.5,"the')  # a torn line, as a SIGKILL mid-write leaves
    w._f.flush()
    j = read_journal(path)
    assert len(j.steps) == 5 and j.torn_tail and j.footer is None
    res = load_record(path)
    assert res.n_steps == 5 and "did not finish" in res.stop_reason
    np.testing.assert_array_equal(res.J[:, 0], np.arange(5.0))
    with pytest.raises(RecordError, match="exists"):
        JournalWriter(path, {})


# --------------------------------------------------------------------- the CLI
def test_cli_run_writes_record_figure_summary(tmp_path, capsys):
    out = tmp_path / "quad"
    assert main(["run", "quadratic", "--steps", "300", "--out", str(out), "--quiet"]) == 0
    text = capsys.readouterr().out
    assert "J start" in text and "min h" in text and "record.nc" in text
    for f in ("record.nc", "run.png", "run.pdf", "summary.txt", "config.json"):
        assert (out / f).stat().st_size > 0, f
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["plant"] == "quadratic" and cfg["steps"] == 300
    assert main(["plot", str(out / "record.nc"), "--out", str(tmp_path / "again.png")]) == 0
    assert (tmp_path / "again.png").exists() and (tmp_path / "again.pdf").exists()


@pytest.mark.parametrize(
    "argv, message",
    [
        (["run", "quadratic", "--set", "gain=1"], "valid ES parameters are"),
        (["run", "quadratic", "--set", "k"], "KEY=VALUE"),
        (["run", "nosuchplant"], "registered plants are"),
        (["run", "quadratic", "--set", "dt=-1"], "dt must be"),
        (["run", "quadratic", "--algo", "classical", "--filter", "qp"], "no safety filter"),
        (["run", "quadratic", "--filter", "qp", "--solver", "gurobi"], "pip install gurobipy"),
        (["run", "quadratic", "--option", "colour=1"], "colour"),
    ],
)
def test_cli_rejects_bad_input_and_writes_nothing(tmp_path, capsys, argv, message):
    out = tmp_path / "out"
    assert main([*argv, "--out", str(out), "--quiet"]) == 2
    assert message in capsys.readouterr().err
    assert not out.exists() and not list(tmp_path.iterdir())


def test_cli_unknown_option_and_help(capsys):
    with pytest.raises(SystemExit) as e:
        main(["run", "quadratic", "--stepz", "3"])
    assert e.value.code == 2
    with pytest.raises(SystemExit) as e:
        main(["run", "--help"])
    assert e.value.code == 0
    assert "examples:" in capsys.readouterr().out
    with pytest.raises(SystemExit):
        main(["run", "quadratic", "--algo", "greedy"])
    assert "invalid choice" in capsys.readouterr().err


def test_cli_config_file(tmp_path):
    cfg = tmp_path / "run.toml"
    cfg.write_text('plant = "quadratic"\nsteps = 200\n[params]\nk = 0.01\n', encoding="utf-8")
    out = tmp_path / "o"
    assert main(["run", "--config", str(cfg), "--set", "c=2", "--out", str(out), "--quiet"]) == 0
    saved = json.loads((out / "config.json").read_text())
    assert saved["params"] == {"k": 0.01, "c": 2} and saved["steps"] == 200
    bad = tmp_path / "bad.toml"
    bad.write_text('plant = "quadratic"\nsteppes = 3\n', encoding="utf-8")
    assert main(["run", "--config", str(bad), "--out", str(tmp_path / "b")]) == 2


@pytest.mark.integration  # several CLI runs (about 2 s)
def test_cli_plants_teach_crosscheck(tmp_path, capsys):
    assert main(["plants"]) == 0
    text = capsys.readouterr().out
    assert "TBSM402P01" in text and "quadratic" in text
    assert main(["teach", "quadratic", "--steps", "500", "--out", str(tmp_path / "t.png")]) == 0
    assert (tmp_path / "t.png").exists()
    assert main(["crosscheck", "--states", "40"]) == 0
    assert "qp:daqp" in capsys.readouterr().out
    assert main(["check-plant", "steering"]) == 0
    assert (
        main(["run", "quadratic", "--steps", "400", "--out", str(tmp_path / "q"), "--quiet"]) == 0
    )
    capsys.readouterr()
    assert (
        main(["crosscheck", "--record", str(tmp_path / "q" / "record.nc"), "--states", "50"]) == 0
    )
    assert "states visited by" in capsys.readouterr().out


def test_console_script_installed():
    """The README's entry point: `cbf-tune` is on PATH after pip install."""
    exe = os.path.join(os.path.dirname(sys.executable), "cbf-tune")
    out = subprocess.run([exe, "--version"], capture_output=True, text=True, check=True)
    assert out.stdout.startswith("cbf-tune ")


def test_runs_see_plant_drift():
    """The runner passes t_i to the plant: a drifting orbit error shows in the signals."""
    from cbf_tune import LinearDrift

    params = cbf_tune.default_params(cbf_tune.make_plant("steering"))
    rate = [0.01, 0.0]  # y0 grows by 0.01 mm per second
    runs = {}
    for label, drift in (("still", None), ("drift", LinearDrift(rate))):
        plant = cbf_tune.make_plant("steering", noise=False, drift=drift)
        runs[label] = tune(
            plant, cbf_tune.ClassicalES(params.replace(k=0.0), plant.default), 50, progress=False
        )
    t_end = runs["drift"].t[-1]
    dy = runs["drift"].signals["y"][-1, 0] - runs["still"].signals["y"][-1, 0]
    # y = y0 + A·kick: with the knobs frozen (k = 0) the centroid moves by the drift alone
    assert dy == pytest.approx(rate[0] * t_end, rel=1e-9)


# ------------------------------------------------ crash safety (issue 10, items 4, 7, 8)
def _faulty(fault, after=10):
    """A quadratic plant whose measure() goes wrong from its ``after``-th call on."""
    base = type(cbf_tune.make_plant("quadratic"))

    class Faulty(base):
        calls = 0

        def measure(self, theta, *, t=0.0):
            Faulty.calls += 1
            m = super().measure(theta, t=t)
            return fault(m) if Faulty.calls > after else m

    return Faulty()


def _raise(exc):
    def fault(m):
        raise exc

    return fault


P_QUAD = dict(dt=0.01, a=0.05, k=1.0, omega_f=4.0, omegas=[7.0, 11.0])


PlantError = cbf_tune.errors.PlantError


@pytest.mark.parametrize(
    "fault, exc, message",
    [
        (_raise(RuntimeError("sensor driver")), RuntimeError, "RuntimeError: sensor driver"),
        (_raise(ZeroDivisionError("bug")), ZeroDivisionError, "ZeroDivisionError: bug"),
        (lambda m: None, PlantError, "not a Measurement"),
        (lambda m: dataclasses.replace(m, J=np.ones(3)), PlantError, "J of shape (3,)"),
        (lambda m: dataclasses.replace(m, J=None), PlantError, "not a number"),
        (lambda m: dataclasses.replace(m, h="abc"), PlantError, "not a number"),
    ],
    ids=["RuntimeError", "a bug", "None", "wrong shape", "J None", "h a string"],
)
def test_any_plant_failure_keeps_the_completed_steps(fault, exc, message):
    """Issue 10, item 7: whatever the plant does wrong, the 10 completed steps are kept
    and the record says why the run stopped."""
    res = tune(_faulty(fault), SafeES(ESParams(**P_QUAD), [0.0, 0.0]), 100, progress=False)
    assert res.stop_reason == "error" and res.n_steps == 10
    assert message in res.error
    assert np.isfinite(res.theta_hat).all() and res.theta_hat_final.shape == (1, 2)
    with pytest.raises(exc):
        tune(_faulty(fault), SafeES(ESParams(**P_QUAD), [0.0, 0.0]), 100, on_error="raise")


def test_callback_failure_keeps_the_completed_steps():
    def callback(i, meas, info):
        if i == 4:
            raise KeyError("logbook")

    plant = cbf_tune.make_plant("quadratic")
    res = tune(plant, SafeES(ESParams(**P_QUAD), plant.default), 50, callback=callback)
    assert res.stop_reason == "error" and res.n_steps == 5 and "KeyError" in res.error
    assert "Traceback" in res.meta["traceback"]  # where the bug is, for its author


def test_tune_and_config_refuse_bad_goal_before_running():
    plant = cbf_tune.make_plant("quadratic")
    es = SafeES(ESParams(**P_QUAD), plant.default)
    for goal in ("abc", math.nan, True):
        with pytest.raises(cbf_tune.errors.ParameterError, match="goal"):
            tune(plant, es, 10, goal=goal)
        with pytest.raises(ConfigError, match="goal"):
            RunConfig(plant="quadratic", goal=goal)
    with pytest.raises(cbf_tune.errors.ParameterError, match="h_floor"):
        tune(plant, es, 10, h_floor="low")
    assert es.step == 0


def test_error_stop_replays_its_completed_steps(tmp_path):
    """The config of a run stopped early says steps = the completed steps: replay is exact."""
    from cbf_tune.runs import runner

    cfg = RunConfig(plant="quadratic", steps=300, seed=3)
    plant, ctrl, steps = runner.build(cfg)
    plant.measure = _faulty(lambda m: None, after=120).measure
    res = tune(plant, ctrl, steps, config=cfg.to_dict())
    assert res.n_steps == 120 and res.config["steps"] == 120
    assert res.meta["steps_requested"] == 300
    new, diff = replay(res.save(tmp_path / "r.nc"))
    assert diff == 0.0 and new.n_steps == 120


def _nan_episode(episode, steps):
    base = type(cbf_tune.make_plant("quadratic"))

    class NaNEpisode(base):
        calls = 0

        def measure(self, theta, *, t=0.0):
            m = super().measure(theta, t=t)
            NaNEpisode.calls += 1
            if NaNEpisode.calls in steps:
                J = np.array(m.J, dtype=float)
                J[episode] = np.nan
                m = dataclasses.replace(m, J=J)
            return m

    return NaNEpisode()


def test_one_bad_episode_does_not_stop_the_batch(tmp_path):
    """Issue 10, item 4: NaN from episode 1 at steps 100-109: held, marked in the record
    and the summary; the other episodes are exactly those of a clean run."""
    starts = np.array([[1.0, 0.5], [0.8, 0.7], [0.9, 0.2]])
    p = ESParams(**{**P_QUAD, "k": 0.05})
    clean = tune(cbf_tune.make_plant("quadratic"), SafeES(p, starts), 300, progress=False)
    res = tune(_nan_episode(1, range(101, 111)), SafeES(p, starts), 300, progress=False)
    assert res.stop_reason == "steps" and res.n_steps == 300
    assert res.nonfinite[:, 1].sum() == 10 and res.nonfinite[100:110, 1].all()
    assert not res.nonfinite[:, [0, 2]].any()
    for b in (0, 2):
        np.testing.assert_array_equal(res.theta_hat[:, b], clean.theta_hat[:, b])
    assert (res.theta_hat[100:111, 1] == res.theta_hat[100, 1]).all()  # frozen while held
    s = res.summary()
    assert s.episodes[1].steps_nonfinite == 10 and np.isfinite(s.episodes[1].J_end)
    assert "NaN/inf measurements: 10 step(s) held in 1 episode(s)" in str(s)
    back = load_record(res.save(tmp_path / "held.nc"))
    np.testing.assert_array_equal(back.nonfinite, res.nonfinite)
    stop = tune(_nan_episode(1, range(101, 111)), SafeES(p, starts, on_nonfinite="stop"), 300)
    assert stop.stop_reason == "error" and stop.n_steps == 100 and "NaN" in stop.error


def test_every_episode_bad_stops_the_run():
    starts = np.array([[1.0, 0.5], [0.8, 0.7]])
    plant = _faulty(lambda m: dataclasses.replace(m, J=np.full(2, np.nan)), after=20)
    res = tune(plant, SafeES(ESParams(**P_QUAD), starts), 100, progress=False)
    assert res.stop_reason == "error" and "every episode" in res.error
    assert res.n_steps == 21 and res.nonfinite[20].all()  # the held step is recorded


def test_run_config_on_nonfinite_reaches_the_controller():
    assert RunConfig(plant="quadratic", on_nonfinite="stop").on_nonfinite == "stop"
    with pytest.raises(ConfigError, match="on_nonfinite"):
        RunConfig(plant="quadratic", on_nonfinite="skip")
    from cbf_tune.runs.runner import build

    _, ctrl, _ = build(RunConfig(plant="quadratic", episodes=2, on_nonfinite="stop"))
    assert ctrl.on_nonfinite == "stop"


@pytest.mark.integration  # a CLI subprocess
@pytest.mark.parametrize(
    "sig, sigint_ignored, code",
    [
        (signal.SIGTERM, False, 143),
        (signal.SIGINT, False, 130),
        (signal.SIGINT, True, 130),  # a background job: SIGINT starts ignored
    ],
    ids=["SIGTERM", "SIGINT", "SIGINT in a background job"],
)
def test_signal_stops_the_run_and_keeps_the_record(tmp_path, sig, sigint_ignored, code):
    """Issue 10, item 7: a signal mid-run writes the completed steps, exits 128 + signal, and
    config.json (steps = completed) and replay make sense."""
    out, marker = tmp_path / "out", tmp_path / "marker"
    args = ["run", "marked", "--steps", "200000", "--out", str(out), "--quiet"]
    env = {"CBF_TUNE_TEST_MARKER": str(marker)}
    with cli_process(args, env=env, sigint_ignored=sigint_ignored) as proc:
        wait_for(lambda: marker.exists() or proc.poll() is not None, 120, "the run to start")
        proc.send_signal(sig)
        _, err = proc.communicate(timeout=120)
    assert proc.returncode == code, err
    assert "interrupted" in err and "Traceback" not in err
    rec = load_record(out / "record.nc")
    # The marker appears once MARKER_AT steps are complete, whatever the machine's speed.
    assert run_helpers.MARKER_AT <= rec.n_steps < 200000
    assert rec.stop_reason.startswith("interrupted")
    assert rec.meta["signal"] == signal.Signals(sig).name
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["steps"] == rec.n_steps and rec.meta["steps_requested"] == 200000
    run_helpers.register()
    new, diff = replay(out / "record.nc")
    assert diff == 0.0 and new.n_steps == rec.n_steps


@pytest.mark.integration  # a CLI subprocess
def test_sigkill_while_saving_leaves_no_hidden_folder(tmp_path):
    """Issue 10, item 8: a SIGKILL while the record is saved leaves no hidden temporary
    folder; what it leaves (record.nc.part, visible) the next run into --out removes."""
    out = tmp_path / "out"
    args = ["run", "marked", "--steps", "30", "--out", str(out), "--quiet"]
    with cli_process(args, env={"CBF_TUNE_TEST_KILL_ON_SAVE": "1"}) as proc:
        proc.communicate(timeout=300)
    assert proc.returncode == -signal.SIGKILL
    left = sorted(p.name for p in tmp_path.rglob("*"))
    assert not [n for n in left if n.startswith(".")], left
    assert left == ["out", "record.nc.part"]
    run_helpers.register()
    assert main(["run", "marked", "--steps", "30", "--out", str(out), "--quiet"]) == 0
    assert not list(out.glob("*.part")) and load_record(out / "record.nc").n_steps == 30
