"""cbf_tune.sweep: the sweep file, cell keys, resuming, failures, the Dataset, CLI and plot.

Cells run on the quadratic plant with few steps, in this process (``processes=1``) unless the
test is about the local pool; the Dask cluster and SIGINT tests are in test_sweep_dask.py.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import xarray as xr
from cbf_tune.plants.quadratic import QuadraticPlant

from cbf_tune import RunConfig, run
from cbf_tune.cli.main import main
from cbf_tune.errors import ConfigError
from cbf_tune.sweep import Sweep, SweepStore, cell_key, is_sweep, open_sweep, run_sweep
from cbf_tune.sweep.plot import plot_sweep

BASE = {"plant": "quadratic", "steps": 120, "episodes": 2, "start": "random"}


def small(**kw) -> Sweep:
    return Sweep(base=dict(BASE), grid={"params.c": [0.5, 1.0], "seed": [0, 1]}, **kw)


def write(path: Path, text: str) -> Path:
    path.write_text(text, encoding="utf-8")
    return path


def no_timing(ds: xr.Dataset) -> xr.Dataset:
    """The Dataset without the one machine-dependent variable (run time)."""
    return ds.drop_vars("wall_time_s")


# ------------------------------------------------------------------ the sweep
def test_grid_and_list_expand_in_order_with_axes_as_values():
    sw = Sweep(
        base=dict(BASE),
        grid={"params": {"c": [0.5, 2.0]}, "seed": [3, 4]},  # a nested table as TOML reads it
        cells=[{"label": "safe"}, {"label": "classical", "algo": "classical"}],
    )
    cells = sw.expand()
    assert sw.axes == ["label", "algo", "params.c", "seed"]
    assert len(cells) == 8
    assert [(c.values["label"], c.values["params.c"], c.values["seed"]) for c in cells[:4]] == [
        ("safe", 0.5, 3),
        ("safe", 0.5, 4),
        ("safe", 2.0, 3),
        ("safe", 2.0, 4),
    ]
    assert cells[4].config.algo == "classical" and cells[0].config.algo == "safe"
    assert cells[1].config.params == {"c": 0.5} and cells[1].config.seed == 4
    assert len({c.key for c in cells}) == 8


def test_from_configs_sets_only_what_differs():
    cfgs = [RunConfig(plant="quadratic", steps=50, params={"c": c}) for c in (0.5, 1.0)]
    sw = Sweep.from_configs(cfgs)
    assert sw.axes == ["params.c", "steps"]  # plant "quadratic" is the default
    assert [c.config for c in sw.expand()] == cfgs


@pytest.mark.parametrize(
    ("table", "words"),
    [
        ({"base": {"plant": "quadratic"}, "gird": {}}, ["'gird'", "did you mean 'grid'"]),
        ({"base": {"plant": "quadratic", "stepz": 3}}, ["'stepz'", "did you mean 'steps'"]),
        ({"base": {"plant": "quadratic"}, "grid": {"params.cc": [1]}}, ["'cc'", "'c'"]),
        ({"base": {"plant": "quadratic"}, "grid": {"seed": 3}}, ["list of values"]),
        ({"base": {"plant": "quadratic"}, "grid": {"seed": []}}, ["no values"]),
        ({"base": {"plant": "quadratic"}, "grid": {"steps.x": [1]}}, ["not a table"]),
        ({"grid": {"seed": [1]}}, ["[base]"]),
        (
            {"base": {"plant": "quadratic"}, "grid": {"seed": [1]}, "cells": [{"seed": 2}]},
            ["both a grid axis"],
        ),
        ({"base": {"plant": "quadratic"}, "traces": "yes"}, ["true or false"]),
    ],
)
def test_bad_sweep_tables_are_rejected_with_the_fix(table, words):
    with pytest.raises(ConfigError) as err:
        Sweep.from_mapping(table).expand()
    for w in words:
        assert w in str(err.value)


def test_a_bad_value_names_its_cell_before_anything_runs(tmp_path):
    sw = Sweep(base=dict(BASE), grid={"params.c": [1.0, -1.0]})
    with pytest.raises(ConfigError, match=r"cell 1 \(params.c=-1.0\)"):
        run_sweep(sw, tmp_path / "s", processes=1)
    assert not (tmp_path / "s").exists()


# --------------------------------------------------------------------- keys
def test_key_changes_with_config_plant_version_and_library(monkeypatch):
    cfg = RunConfig(plant="quadratic", steps=10)
    k = cell_key(cfg)
    assert cell_key(RunConfig(plant="quadratic", steps=10)) == k
    assert cell_key(RunConfig(plant="quadratic", steps=11)) != k
    assert cell_key(RunConfig(plant="quadratic", steps=10, seed=1)) != k
    monkeypatch.setattr(QuadraticPlant, "version", "changed-model")
    assert cell_key(cfg) != k
    monkeypatch.undo()
    monkeypatch.setattr("cbf_tune.sweep.spec.__version__", "9.9.9")
    assert cell_key(cfg) != k


# ----------------------------------------------------------------- results
def test_dataset_holds_each_cells_summaries_equal_to_a_direct_run(tmp_path):
    res = run_sweep(small(), tmp_path / "s", processes=1)
    ds = res.dataset
    assert ds.sizes == {"cell": 4, "episode": 2}
    assert list(ds["params.c"].values) == [0.5, 0.5, 1.0, 1.0]
    assert list(ds["seed"].values) == [0, 1, 0, 1]
    assert set(ds["status"].values) == {"done"}
    for c in res.cells:
        s = run(c.config, progress=False).summary()
        got = ds.isel(cell=c.index)
        assert np.array_equal(got["J_end"].values, [e.J_end for e in s.episodes])
        assert np.array_equal(got["h_min"].values, [e.h_min for e in s.episodes])
        unsafe = np.array([e.steps_unsafe for e in s.episodes]) / s.steps
        assert np.array_equal(got["frac_unsafe"].values, unsafe)
    # sweep.nc is the same Dataset, and a folder reads back the same
    assert is_sweep(tmp_path / "s") and is_sweep(tmp_path / "s" / "sweep.nc")
    xr.testing.assert_identical(open_sweep(tmp_path / "s" / "sweep.nc"), ds)
    xr.testing.assert_identical(open_sweep(tmp_path / "s"), ds)


def test_traces_are_the_run_records(tmp_path):
    res = run_sweep(small(traces=True), tmp_path / "s", processes=1, keep_records=True)
    ds = res.dataset
    assert ds["theta_hat"].dims == ("cell", "step", "episode", "knob")
    for c in res.cells:
        direct = run(c.config, progress=False)
        assert np.array_equal(ds["theta_hat"].values[c.index], direct.theta_hat)
        assert np.array_equal(res.record(c).J, direct.J)
    # a traced cell file is also a run record (cbf-tune plot reads it)
    f = SweepStore(tmp_path / "s").finished(res.cells[0].key, traces=True)
    assert f is not None and f.name.endswith(".traces.nc")
    from cbf_tune import load_record

    assert np.array_equal(load_record(f).theta, res.record(0).theta)


def test_local_pool_gives_the_same_dataset_as_in_process(tmp_path):
    a = run_sweep(small(), tmp_path / "a", processes=1).dataset
    b = run_sweep(small(), tmp_path / "b", processes=2).dataset
    xr.testing.assert_identical(no_timing(a), no_timing(b))


# ---------------------------------------------------------------- resuming
def test_rerun_runs_only_missing_and_changed_cells(tmp_path, monkeypatch):
    out = tmp_path / "s"
    first = run_sweep(small(), out, processes=1)
    assert (first.ran, first.reused) == (4, 0)
    stamps = {p.name: p.stat().st_mtime_ns for p in (out / "cells").iterdir()}
    again = run_sweep(small(), out, processes=1)
    assert (again.ran, again.reused) == (0, 4)
    assert {p.name: p.stat().st_mtime_ns for p in (out / "cells").iterdir()} == stamps
    # a cell lost (as after an interruption) is the only one run
    (out / "cells" / f"{first.cells[2].key}.nc").unlink()
    res = run_sweep(small(), out, processes=1)
    assert (res.ran, res.reused) == (1, 3)
    # one more grid value: only its cells run
    grown = Sweep(base=dict(BASE), grid={"params.c": [0.5, 1.0, 2.0], "seed": [0, 1]})
    res = run_sweep(grown, out, processes=1)
    assert (res.ran, res.reused) == (2, 4)
    # a changed base (every cell's config) is never taken for a finished cell
    changed = Sweep(base={**BASE, "steps": 121}, grid={"params.c": [0.5, 1.0], "seed": [0, 1]})
    assert run_sweep(changed, out, processes=1).ran == 4
    # nor is a changed plant model
    monkeypatch.setattr(QuadraticPlant, "version", "changed-model")
    assert run_sweep(small(), out, processes=1).ran == 4


def test_sigint_while_a_cell_is_written_leaves_no_partial_file(tmp_path, monkeypatch):
    """SIGINT can arrive while the driver writes a cell: the temporary file goes too."""
    from cbf_tune.sweep import store

    sw = small()
    cell = sw.expand()[0]
    st = SweepStore(tmp_path / "s")
    st.prepare(sw, [cell])

    def interrupted(self, path, **kw):
        Path(path).write_bytes(b"half a file")
        raise KeyboardInterrupt

    monkeypatch.setattr(xr.Dataset, "to_netcdf", interrupted)
    outcome = store.CellOutcome(key=cell.key, status="done", summary=store.summarize(
        run(cell.config, progress=False)
    ))  # fmt: skip
    with pytest.raises(KeyboardInterrupt):
        st.write_cell(cell, store.cell_dataset(cell, outcome, traces=False), traces=False)
    assert list((tmp_path / "s" / "cells").iterdir()) == []
    assert st.finished(cell.key, traces=False) is None


def test_traces_wanted_reruns_cells_stored_without_them(tmp_path):
    out = tmp_path / "s"
    run_sweep(small(), out, processes=1)
    assert run_sweep(small(traces=True), out, processes=1).ran == 4
    assert run_sweep(small(), out, processes=1).ran == 0  # traced cells serve both


def test_a_failed_cell_is_recorded_the_others_finish_and_a_rerun_retries_it(tmp_path):
    # the second cell's filter refuses its max_step: build() raises in the cell (a bad
    # theta0 would be refused up front, before anything runs)
    bad = {"filter": "qp", "filter_options.max_step": -1.0}
    sw = Sweep(base={**BASE, "episodes": 1}, cells=[{}, bad, {"seed": 5}])
    out = tmp_path / "s"
    res = run_sweep(sw, out, processes=1)
    assert (res.done, res.failed) == (2, 1)
    ds = res.dataset
    assert list(ds["status"].values) == ["done", "failed", "done"]
    assert "max_step" in ds["error"].values[1] and math.isnan(ds["J_end"].values[1, 0])
    info = json.loads((out / "failed" / f"{res.cells[1].key}.json").read_text())
    assert "max_step" in info["error"] and "Traceback" in info["traceback"]
    assert run_sweep(sw, out, processes=1).ran == 1


def test_a_run_that_stops_on_an_error_is_kept_as_stopped(tmp_path):
    # k = 5 sends θ̂ past the quadratic's ±5 bounds: the run stops with a BoundsError
    sw = Sweep(base={**BASE, "steps": 400}, grid={"params.k": [0.5, 5.0]})
    res = run_sweep(sw, tmp_path / "s", processes=1)
    ds = res.dataset
    assert list(ds["status"].values) == ["done", "stopped"]
    assert "BoundsError" in ds["error"].values[1]
    assert 0 < ds["n_steps"].values[1] < 400 and np.isfinite(ds["J_end"].values[1]).all()
    # the stopped cell is listed under failed/ and runs again; the done one does not
    assert (tmp_path / "s" / "failed" / f"{res.cells[1].key}.json").exists()
    assert run_sweep(sw, tmp_path / "s", processes=1).ran == 1


def test_cli_sweep_with_a_cell_stopped_on_an_error_exits_1(tmp_path, capsys):
    # issue 22 item 14: a = 1e9 sends θ̂ out of bounds at once; the sweep must not exit 0
    f = write(
        tmp_path / "s.toml",
        '[base]\nplant = "quadratic"\nsteps = 60\n[grid]\n"params.a" = [0.05, 1e9]\n',
    )
    rc = main(["sweep", str(f), "--out", str(tmp_path / "o"), "--processes", "1", "--quiet"])
    out = capsys.readouterr().out
    assert rc == 1 and "1 stopped on an error" in out


def test_a_grid_theta0_of_the_wrong_length_is_refused_before_anything_runs():
    # issue 22 item 14: it failed only at run time, though a bad c is refused up front
    sw = Sweep(base={**BASE, "episodes": 1}, grid={"theta0": [[0.0, 0.0], [0.0, 0.0, 0.0]]})
    with pytest.raises(ConfigError, match=r"cell 1 \(theta0=\[0.0, 0.0, 0.0\]\).*shape"):
        sw.expand()


def test_a_cell_whose_run_records_an_interruption_is_failed_and_retried(monkeypatch):
    # issue 19: the runner records "interrupted (SIGINT)", never the bare "interrupted"
    from cbf_tune.sweep import engine

    real = engine.run

    def interrupted(config, **kw):
        rec = real(config, **kw)
        rec.meta["stop_reason"] = "interrupted (SIGINT)"
        rec.meta["error"] = "interrupted by SIGINT at step 3"
        return rec

    monkeypatch.setattr(engine, "run", interrupted)
    out = engine.run_cell("k", {**BASE, "steps": 5}, False)
    assert out.status == "failed" and "SIGINT" in out.error


# --------------------------------------------------------------- CLI, plot
SWEEP_TOML = """
[base]
plant = "quadratic"
steps = 100
episodes = 2
start = "random"
[grid]
"params.c" = [0.5, 1.0]
params.k = [0.5, 1.0]
"""


def test_cli_runs_resumes_and_plots(tmp_path, capsys):
    f = write(tmp_path / "q.toml", SWEEP_TOML)
    assert main(["sweep", str(f), "--processes", "1", "--quiet"]) == 0
    out = capsys.readouterr().out
    assert "4 cells: 4 run now" in out and (tmp_path / "q.sweep" / "sweep.nc").exists()
    assert main(["sweep", str(f), "--dry-run"]) == 0
    assert "4 cells, 0 to run" in capsys.readouterr().out
    assert main(["sweep", str(f), "--processes", "1", "--quiet"]) == 0
    assert "0 run now, 4 finished before" in capsys.readouterr().out
    assert main(["plot", str(tmp_path / "q.sweep")]) == 0
    assert (tmp_path / "q.sweep" / "summary.png").stat().st_size > 0
    assert main(["plot", str(tmp_path / "q.sweep" / "sweep.nc"), "--out", str(tmp_path / "p")]) == 0
    assert (tmp_path / "p.png").exists()


@pytest.mark.parametrize(
    ("text", "words"),
    [
        ('[base]\nplant = "quadratic"\n[gird]\nseed = [1]\n', "did you mean 'grid'"),
        ('[base]\nplant = "quadratic"\n[grid]\n"params.c" = [-1.0]\n', "cell 0"),
        ("[base\n", "cannot read sweep file"),
        ('[base]\nplant = "nope"\n', "nope"),
    ],
)
def test_cli_bad_sweep_file_exits_2_with_a_message(tmp_path, capsys, text, words):
    f = write(tmp_path / "bad.toml", text)
    assert main(["sweep", str(f), "--processes", "1"]) == 2
    err = capsys.readouterr().err
    assert words in err and "Traceback" not in err


@pytest.mark.integration  # CLI runs and figures (about 2.7 s)
def test_plot_record_still_works_and_rejects_sweep_options(tmp_path, capsys):
    assert main(["run", "quadratic", "--steps", "50", "--out", str(tmp_path / "r"), "--quiet"]) == 0
    rec = tmp_path / "r" / "record.nc"
    assert not is_sweep(rec)
    assert main(["plot", str(rec), "--out", str(tmp_path / "fig")]) == 0
    assert (tmp_path / "fig.png").exists()
    assert main(["plot", str(rec), "--x", "seed"]) == 2


def test_plot_draws_lines_for_one_axis_and_heat_maps_for_two(tmp_path):
    ds = run_sweep(small(), tmp_path / "s", processes=1).dataset
    fig = plot_sweep(ds)  # two axes: heat maps with a colour bar each
    assert len(fig.axes) == 6
    assert [a.get_xlabel() for a in fig.axes[:3:2]] == ["params.c", "params.c"]
    fig = plot_sweep(ds.isel(cell=[0, 2]))  # one axis varies: lines
    assert len(fig.axes) == 3 and fig.axes[0].get_xlabel() == "params.c"
    with pytest.raises(ConfigError, match="not an axis"):
        plot_sweep(ds, x="nope")


def test_the_readme_sweep_file_is_valid_and_is_the_benchmarks_sweep():
    import re
    import tomllib

    from cbf_tune.comparisons.bench_sweep import lebt_sweep

    readme = (Path(__file__).resolve().parent.parent / "README.md").read_text(encoding="utf-8")
    (block,) = re.findall(r"```toml\n(.*?)```", readme, flags=re.S)
    sw = Sweep.from_mapping(tomllib.loads(block))
    cells = sw.expand(validate=False)
    assert len(cells) == 16
    assert [c.key for c in cells] == [c.key for c in lebt_sweep(2000).expand(validate=False)]


def test_backend_choice(monkeypatch):
    from cbf_tune.sweep.executors import InProcess, LocalPool, make_backend

    monkeypatch.delenv("DASK_SCHEDULER_ADDRESS", raising=False)
    assert isinstance(make_backend(n_cells=1), InProcess)  # one cell: no pool to start
    pool = make_backend(n_cells=5, processes=2)
    try:
        assert isinstance(pool, LocalPool) and pool.workers == 2
    finally:
        pool.close()
    # an explicit pool size wins over the environment's scheduler (nothing is contacted)
    monkeypatch.setenv("DASK_SCHEDULER_ADDRESS", "tcp://127.0.0.1:1")
    assert isinstance(make_backend(n_cells=5, processes=1), InProcess)
    for bad in ({"processes": 0}, {"workers": 1.5}, {"workers": 2, "scheduler": "tcp://x:1"}):
        with pytest.raises(ConfigError):
            make_backend(n_cells=5, **bad)
