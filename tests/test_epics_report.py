"""What a machine run tells its operator: the start note, the log, the summary, the figure."""

from __future__ import annotations

import logging

import numpy as np
import pytest
from cbf_tune.plants.steering import SteeringPlant
from epics_support import (
    I_B,
    I_C,
    START,
    config_dict,
    epics,
    events,
    fresh_fixture,  # noqa: F401 - the fixtures ioc, fresh
    ioc_fixture,  # noqa: F401
)

from cbf_tune.epics import MachineTuner, parse_config, summarize
from cbf_tune.errors import BadReadingError
from cbf_tune.runs import figures
from cbf_tune.runs.journal import read_journal

pytest.importorskip("caproto")


def _floor_config() -> dict:
    """h ≈ 0 at START (its noise-free I_c subtracted), floor −0.05: the 10-sample h has
    σ = 10·0.02/√10 = 0.063, so each step is below the floor with probability ~0.2 and
    the floor is hit within a few steps (within 200 with probability 1 − 0.8^200)."""
    _, _, sig = SteeringPlant(noise=False).values(START)
    offset = 10 * (0.5 + float(np.asarray(sig["I_c"]).ravel()[0]))
    d = config_dict()
    d["objective"].update(h=f"10 * (0.5 + I_c) - {offset!r}", h_floor=-0.05)
    return d


@epics
def test_a_run_stopped_by_the_floor_names_the_step_it_hit_once(fresh, tmp_path, caplog):
    journal = tmp_path / "floor.jsonl"
    tuner = MachineTuner(parse_config(_floor_config()), journal)
    with caplog.at_level(logging.ERROR, logger="cbf_tune.epics"), tuner:
        res = tuner.run(steps=200)
    assert res.stop_reason == "h_floor", res.meta.get("error")
    k = read_journal(journal).steps[-1]["step"]  # the floor step is recorded, and last
    assert res.meta["stop_step"] == k and res.n_steps == k + 1
    text = summarize(res, journal=journal)
    assert f"the hard floor was hit at step {k} (recorded)" in text
    assert f"hard floor h_floor = -0.05: hit at step {k}" in text
    (msg,) = [r.getMessage() for r in caplog.records if "run stopped" in r.getMessage()]
    assert f"step {k}: h = " in msg and f"({k + 1} step(s) recorded)" in msg
    assert f"step {k + 1}" not in msg  # not "run stopped at step k+1: step k"


@epics
def test_the_summary_says_what_its_numbers_are_and_that_the_rollback_undid_the_tuning(
    fresh, tmp_path
):
    # settle 0.05 s > dt = 0.0359 s: every step after the first starts late (an overrun)
    cfg = parse_config(config_dict(settle=0.05))
    journal = tmp_path / "sum.jsonl"
    with MachineTuner(cfg, journal) as tuner:
        note = tuner.rollback_note()
        res = tuner.run(steps=24)
    assert "ramped back to these start values" in note and "--no-rollback" in note
    text = summarize(res, journal=journal)
    assert "steps: 24 of 24 · stop: steps (all steps done)" in text
    J = res.J[:, 0]
    assert (
        f"J [mA]: {J[:10].mean():.4g} -> {J[-10:].mean():.4g} (mean over the first 10 and the "
        f"last 10 of 24 steps; each step's J is the mean of n_average = 2 readings)"
    ) in text
    assert "overruns: 23 of 24 steps started late, because the step before took longer" in text
    assert "dt = 0.0359 s" in text and "median" in text
    assert "this run's tuning was undone" in text
    assert "--no-rollback or set [machine] rollback = false" in text
    np.testing.assert_array_equal(fresh.setpoints(), START)

    # kept (no rollback): the summary says where the parameters were left and how back
    with MachineTuner(parse_config(config_dict()), tmp_path / "kept.jsonl", rollback=False) as t:
        assert "rollback disabled" in t.rollback_note()
        kept = t.run(steps=5)
    text = summarize(kept, journal=tmp_path / "kept.jsonl")
    assert "rollback: disabled: the parameters were left at" in text
    assert f"cbf-tune restore --journal {tmp_path / 'kept.jsonl'}" in text


@epics
def test_held_attempts_are_counted_in_words_not_as_4_of_3(fresh, tmp_path, caplog):
    tuner = MachineTuner(parse_config(config_dict()), tmp_path / "held.jsonl")
    tuner.start()
    try:
        tuner.step()
        fresh.put("FAULT", "nan")
        with (
            caplog.at_level(logging.WARNING, logger="cbf_tune.epics"),
            pytest.raises(BadReadingError),
        ):
            tuner.step()
    finally:
        fresh.put("FAULT", "none")
        tuner.close(stop_reason="bad_readings")
    held = [r.getMessage() for r in caplog.records if "bad reading, attempt" in r.getMessage()]
    assert [m.split("attempt ")[1][:6] for m in held] == ["1 of 4", "2 of 4", "3 of 4", "4 of 4"]
    assert held[-1].endswith("the run stops") and "retrying" in held[0]
    assert not any("(4/3)" in r.getMessage() for r in caplog.records)
    res = tuner.result()
    assert "held attempts: 4 in 1 step(s)" in summarize(res)
    assert len(events(tuner.journal_path, "hold")) == 4


@epics
def test_the_figure_of_a_machine_run_shows_each_signal_in_its_unit_and_h_floor(fresh, tmp_path):
    with MachineTuner(parse_config(config_dict()), tmp_path / "fig.jsonl") as tuner:
        res = tuner.run(steps=5)
    assert figures.is_machine_run(res)
    fig = figures.plot_machine_run(res)
    labels = [ax.get_ylabel() for ax in fig.axes if ax.get_visible()]
    assert "I_b [mA]" in labels and "I_c [mA]" in labels and "J = I_b [mA]" in labels
    titles = " ".join(ax.get_title() for ax in fig.axes)
    assert I_B in titles and I_C in titles
    (h_ax,) = [ax for ax in fig.axes if ax.get_title().startswith("safety h")]
    floor = [ln for ln in h_ax.get_lines() if ln.get_label().startswith("h_floor")]
    assert floor and floor[0].get_ydata()[0] == -3.0  # the config's h_floor
    paths = figures.save(fig, tmp_path / "fig")
    assert all(p.stat().st_size > 0 for p in paths)
