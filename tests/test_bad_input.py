"""Bad input at the command line and in RunConfig: exit 2 with one line naming the value and
the fix, never a traceback, and nothing written (issue 10, items 1, 8, 10, 11)."""

import pytest

from cbf_tune import RunConfig
from cbf_tune.cli.main import main
from cbf_tune.errors import ConfigError

TOML = {
    "params3.toml": 'plant = "quadratic"\nparams = 3\n',
    "options.toml": 'plant = "quadratic"\nplant_options = "x"\n',
    "seed.toml": 'plant = "quadratic"\nseed = -1\n',
    "exact.toml": 'plant = "quadratic"\nrecord_exact = "no"\n',
    "bounds.toml": 'plant = "quadratic"\nfilter = "qp"\nrespect_bounds = "false"\n',
    "goal.toml": 'plant = "quadratic"\ngoal = "low"\n',
}


@pytest.fixture
def workdir(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    for name, text in TOML.items():
        (tmp_path / name).write_text(text, encoding="utf-8")
    (tmp_path / "latin1.toml").write_bytes('plant = "quadr\xe4tic"\n'.encode("latin-1"))
    (tmp_path / "a_file").write_text("not a directory\n")
    return tmp_path


@pytest.mark.parametrize(
    "argv, message",
    [
        # item 1: ω_f·dt = 200 · 0.012 = 2.4 >= 2, refused before the run
        (["run", "prad", "--set", "omega_f=200"], "ω_f·dt = 200 rad/s · 0.012 s = 2.4 >= 2"),
        (["run", "prad", "--set", "omegas=[5,5.000001,11,13]"], "resolvable"),
        (["run", "prad", "--set", "dt=true"], "dt must be a number, got True"),
        (["run", "prad", "--set", 'k="0.04"'], "k must be a number, got '0.04'"),
        # item 10
        (["run", "prad", "--set", "omegas=7,11"], "omegas must be a non-empty sequence"),
        (["run", "prad", "--set", "warmup_steps=nan"], "warmup_steps must be an integer"),
        (["run", "prad", "--option", "seed=abc"], "plant_options.seed must be an integer >= 0"),
        (["run", "steering", "--option", "n_average=nan"], "n_average"),
        (["run", "prad", "--filter-option", "max_step=0.01"], "closed-form filter option"),
        (["run", "prad", "--filter", "qp", "--filter-option", "bogus=1"], "'bogus'"),
        (["teach", "prad"], "teach draws a 2-knob plant; 'prad' has 4 knobs"),
        (["crosscheck", "--states", "-1"], "--states must be an integer >= 1, got -1"),
        (["crosscheck", "--n", "0"], "--n must be an integer >= 1, got 0"),
        (["plot", "r.nc", "--out", "a_file/fig.png"], "a_file is a file, not a directory"),
        (["teach", "quadratic", "--out", "a_file/t.png"], "a_file is a file, not a directory"),
        (["run", "--config", "params3.toml"], "params in the config file must be a table"),
        (["run", "--config", "options.toml"], "plant_options in the config file must be a table"),
        (["run", "--config", "seed.toml"], "seed must be an integer >= 0, got -1"),
        (["run", "--config", "latin1.toml"], "cannot read config latin1.toml"),
        # item 11
        (["run", "--config", "exact.toml"], "record_exact must be true or false"),
        (["run", "--config", "bounds.toml"], "respect_bounds must be true or false"),
        (["run", "--config", "goal.toml"], "goal must be a number"),
        (["run", "quadratic", "--goal", "nan"], "goal must be finite, got nan"),
        (["run", "quadratic", "--h-floor", "inf"], "h_floor must be finite"),
        (["crosscheck", "--c", "-1"], "--c must be > 0, got -1.0"),
        (["crosscheck", "--m-plus", "0"], "--m-plus must be > 0"),
        # item 8: --out checked before the run
        (["run", "quadratic", "--out", "a_file"], "--out a_file is a file, not a directory"),
        (["run", "quadratic", "--out", "a_file/sub"], "cannot write into --out a_file/sub"),
    ],
)
def test_cli_bad_input_exits_2_with_one_line(workdir, capsys, argv, message):
    before = sorted(p.name for p in workdir.rglob("*"))
    out = [] if "--out" in argv else ["--out", "out"] if argv[0] == "run" else []
    assert main([*argv, *out]) == 2
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1 and message in lines[0], err
    assert lines[0].startswith(f"cbf-tune {argv[0]}: error: ")
    assert sorted(p.name for p in workdir.rglob("*")) == before  # nothing written


def test_cli_out_holding_a_run_needs_overwrite(workdir, capsys):
    """Item 8: an earlier run is not replaced silently."""
    args = ["run", "quadratic", "--steps", "50", "--out", "o", "--quiet"]
    assert main(args) == 0
    first = (workdir / "o" / "record.nc").read_bytes()
    capsys.readouterr()
    assert main([*args[:3], "60", *args[4:]]) == 2
    err = capsys.readouterr().err
    assert "already holds a run (record.nc, run.png" in err and "--overwrite" in err
    assert (workdir / "o" / "record.nc").read_bytes() == first
    assert main([*args[:3], "60", *args[4:], "--overwrite"]) == 0
    from cbf_tune import load_record

    assert load_record(workdir / "o" / "record.nc").n_steps == 60
    assert sorted(p.name for p in (workdir / "o").iterdir()) == sorted(
        ["record.nc", "run.png", "run.pdf", "summary.txt", "config.json"]
    )


@pytest.mark.parametrize(
    "options, message",
    [
        (dict(record_exact="no"), "record_exact must be true or false"),
        (dict(respect_bounds=1), "respect_bounds must be true or false"),
        (dict(seed=-1), "seed must be an integer >= 0"),
        (dict(seed="abc"), "seed must be an integer >= 0"),
        (dict(plant_options="x"), "plant_options must be a table"),
        (dict(plant_options={"seed": 1.5}), "plant_options.seed"),
        (dict(params=3), "params must be a table"),
        (dict(filter_options={"max_step": 0.1}), "unknown closed-form filter option"),
        (dict(filter="qp", filter_options={"bogus": 1}), "unknown qp filter option 'bogus'"),
        (dict(spread=True), "spread must be a number"),
        (dict(spread=1.0), "spread must be a number in [0, 1)"),
        (dict(goal="abc"), "goal must be a number"),
        (dict(h_floor=float("nan")), "h_floor must be finite"),
        (dict(theta0="0.1, 0.2"), "theta0 must be a list of numbers"),
        (dict(plant=3), "plant must be a plant name"),
        (dict(solver=4), "solver must be a solver name"),
        (dict(on_nonfinite="skip"), "on_nonfinite must be 'hold' or 'stop'"),
        (dict(steps=True), "steps must be an integer"),
        (dict(episodes=2.5), "episodes must be an integer"),
    ],
)
def test_run_config_refuses_bad_fields(options, message):
    """The library refuses what the CLI refuses: Python users get the same errors."""
    with pytest.raises(ConfigError) as exc:
        RunConfig(**{"plant": "quadratic", **options})
    assert message in str(exc.value)


def test_filter_options_of_the_right_filter_are_accepted():
    RunConfig(plant="quadratic", filter="qp", filter_options={"max_step": 0.1})
    RunConfig(plant="quadratic", filter_options={"m_plus": 1e3})
    # explicit bounds win over respect_bounds' (build uses setdefault)
    RunConfig(plant="quadratic", filter="qp", respect_bounds=True, filter_options={"lower": 0})


@pytest.mark.parametrize("seed", ["abc", -1, 1.5, True])
def test_make_plant_refuses_a_bad_seed(seed):
    """A plant's seed is an integer >= 0, a numpy Generator or None (issue 10, item 10:
    ``make_plant(seed="abc")`` raised numpy's own TypeError)."""
    from cbf_tune import make_plant
    from cbf_tune.errors import ParameterError

    with pytest.raises(ParameterError, match=r"seed must be an integer >= 0, got"):
        make_plant("quadratic", seed=seed)
