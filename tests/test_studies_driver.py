"""The study driver (``run_study``), record reuse (``load_or_run``), the CLI and ``diff_reports``.

A toy study (a module made here with the four parts) exercises the driver without running a
real study; record reuse runs the quadratic plant for a few steps.
"""

from __future__ import annotations

import subprocess
import sys
import types
from pathlib import Path

import numpy as np
import pytest
from cbf_tune.comparisons import diff_reports
from cbf_tune.comparisons.study import (
    PARTS,
    STUDIES,
    Check,
    StudyContext,
    load_or_run,
    load_study,
    plant_version,
    pyplot,
    run_study,
)
from study_checks import assert_study_outputs

from cbf_tune import RunConfig, RunResult
from cbf_tune.errors import ConfigError, UnknownNameError
from cbf_tune.plant_api import get_plant_class


def _toy_study(budget: float | None = 1e9) -> types.ModuleType:
    """A study module with the four parts: one quadratic run, a check, a section, a figure."""
    mod = types.ModuleType("toy_study")
    mod.NAME = "toy"
    mod.TITLE = "A toy study"
    mod.FULL, mod.REDUCED = 40, 20
    if budget is not None:
        mod.TIME_BUDGET_S = budget

    def compute(ctx: StudyContext) -> dict:
        with ctx.timed("the run"):
            cfg = RunConfig(plant="quadratic", steps=ctx.size, seed=ctx.seed)
            rec = ctx.load_or_run(cfg, "toy.nc", save_to=ctx.out)
        return {"J_end": float(rec.J[-1, 0]), "steps": rec.n_steps}

    def checks(data: dict, ctx: StudyContext) -> list[Check]:
        return [Check("the run has its size", data["steps"] == ctx.size, f"{data['steps']}")]

    def sections(data: dict, ctx: StudyContext) -> list[tuple[str, str]]:
        return [("Result", f"J at the end {data['J_end']:.6f}.\n\n![toy](toy_figure.png)")]

    def figures(data: dict, ctx: StudyContext):
        fig, ax = pyplot().subplots()
        ax.plot([0, 1], [data["J_end"]] * 2)
        yield "toy_figure", fig

    mod.compute, mod.checks, mod.sections, mod.figures = compute, checks, sections, figures
    return mod


def test_driver_writes_the_report_figures_and_run_time(tmp_path):
    res = run_study(_toy_study(), tmp_path / "toy", reduced=True, seed=3)
    text = assert_study_outputs(res)
    assert res.name == "toy" and res.reduced and res.out == tmp_path / "toy"
    assert text.startswith("# A toy study\n")
    assert "`cbf-tune reproduce toy --reduced --seed 3`" in text
    assert f"J at the end {res.data['J_end']:.6f}." in text
    # the Run time section: total, the timed part, the figures, and where the record came from
    run_time = text.split("## Run time", 1)[1].split("## What matched", 1)[0]
    assert "| the run |" in run_time and "| figures |" in run_time
    assert "`toy.nc` run here" in run_time
    assert res.sources == {"toy.nc": res.sources["toy.nc"]} and (res.out / "toy.nc").exists()
    assert {p.name for p in res.figures} == {"toy_figure.png", "toy_figure.pdf"}
    # the size the study declared for --reduced, and no time budget at the reduced size
    assert res.data["steps"] == 20
    assert [c.claim for c in res.checks] == ["the run has its size"]


def test_driver_checks_the_time_budget_at_full_size(tmp_path):
    res = run_study(_toy_study(budget=1e9), tmp_path / "a", reduced=False)
    assert res.checks[-1].claim == "The full study runs in under 1000000000 s"
    assert res.checks[-1].ok and res.ok
    # a budget of 0 s cannot be met: the claim is reported as not holding
    res = run_study(_toy_study(budget=0.0), tmp_path / "b", reduced=False)
    assert not res.checks[-1].ok and not res.ok
    res = run_study(_toy_study(budget=None), tmp_path / "c", reduced=False)
    assert len(res.checks) == 1


def test_driver_names_the_missing_parts(tmp_path):
    mod = _toy_study()
    del mod.figures, mod.checks
    with pytest.raises(TypeError, match=r"lacks checks, figures; a study defines NAME, TITLE"):
        run_study(mod, tmp_path)
    with pytest.raises(UnknownNameError, match="unknown study 'nope'; studies are: prad-episodes"):
        run_study("nope", tmp_path)


def test_every_registered_study_has_the_parts():
    for name in STUDIES:
        mod = load_study(name)
        assert name == mod.NAME
        assert all(hasattr(mod, p) for p in PARTS), name


def _saved_run(tmp_path: Path) -> tuple[RunConfig, Path]:
    cfg = RunConfig(plant="quadratic", steps=30, seed=0)
    _, src = load_or_run(cfg, "q.nc", [tmp_path], save_to=tmp_path)
    assert src.startswith("run here")
    return cfg, tmp_path / "q.nc"


def test_load_or_run_reuses_a_record_of_the_same_plant_version(tmp_path):
    cfg, path = _saved_run(tmp_path)
    rec, src = load_or_run(cfg, "q.nc", [tmp_path])
    assert src == f"loaded {path}"
    assert rec.meta.get("plant_version") == plant_version(cfg)


def test_load_or_run_refuses_a_record_of_another_plant_version(tmp_path, monkeypatch):
    cfg, path = _saved_run(tmp_path)
    cls = get_plant_class("quadratic")
    # the model changed since the record was made: it is run again, not reused
    monkeypatch.setattr(cls, "version", "test-changed", raising=False)
    assert plant_version(cfg) == "test-changed"
    rec, src = load_or_run(cfg, "q.nc", [tmp_path])
    assert src.startswith("run here"), src
    # a record made by that version is reused
    rec.meta["plant_version"] = "test-changed"
    rec.save(path)
    _, src = load_or_run(cfg, "q.nc", [tmp_path])
    assert src == f"loaded {path}"
    # a record without the key (made before plants had versions) counts as unknown
    rec.meta.pop("plant_version")
    rec.save(path)
    assert "plant_version" not in RunResult.load(path).meta
    _, src = load_or_run(cfg, "q.nc", [tmp_path])
    assert src.startswith("run here"), src


def test_reproduce_all_leaves_out_the_long_studies_only():
    """peers (extras, ~40 min), tuning (~10 min) and ares-ea (Xopt's ES, ~25 min) run by
    name; every other study in all."""
    from cbf_tune.comparisons.cli import study_names

    assert study_names("all") == [
        n for n in STUDIES if n not in ("peers", "tuning", "drift", "ares-ea")
    ]
    assert study_names("peers") == ["peers"] and study_names("tuning") == ["tuning"]


@pytest.mark.integration  # CLI subprocesses
def test_reproduce_help_has_examples_and_unknown_names_fail_first(tmp_path):
    out = subprocess.run(
        [sys.executable, "-m", "cbf_tune.cli", "reproduce", "--help"],
        capture_output=True,
        text=True,
        check=True,
    ).stdout
    assert "examples:" in out and "cbf-tune reproduce all --out studies/" in out
    for name in STUDIES:
        assert name in out
    bad = subprocess.run(
        [sys.executable, "-m", "cbf_tune.cli", "reproduce", "nope", "--out", str(tmp_path)],
        capture_output=True,
        text=True,
    )
    assert bad.returncode != 0 and "invalid choice: 'nope'" in bad.stderr
    assert not any(tmp_path.iterdir())


_REPORT = """# T

Run: `cbf-tune reproduce t` (full size), 2026-01-01 10:00, {total} s.

## Results

| run | J | wall time [s] |
|---|---|---|
| a | {J} | {wall} |

Loaded /tmp/{folder}/t/x.nc in {load} s; 12 episodes.

## Run time

{total} s in all.

## What matched

| holds | claim | measured |
|---|---|---|
| yes | J is small | J = {J} |
| yes | The full study runs in under 60 s | {total} s |
"""


def _write(folder: Path, **kw) -> None:
    (folder / "t").mkdir(parents=True)
    text = _REPORT.format(folder=folder.name, **kw)
    (folder / "t" / "report.md").write_text(text, encoding="utf-8")


def test_diff_reports_ignores_timings_and_paths_but_not_numbers(tmp_path):
    _write(tmp_path / "before", total=10.0, J=0.125, wall=1.5, load=0.25)
    _write(tmp_path / "after", total=99.0, J=0.125, wall=7.5, load=3.0)
    assert diff_reports.compare_folders(tmp_path / "before", tmp_path / "after") == []
    _write(tmp_path / "other", total=10.0, J=0.126, wall=1.5, load=0.25)
    diffs = diff_reports.compare_folders(tmp_path / "before", tmp_path / "other")
    assert len(diffs) == 2 and all("0.125" in d and "0.126" in d for d in diffs), diffs
    assert diff_reports.main([str(tmp_path / "before"), str(tmp_path / "other")]) == 1


def test_diff_reports_compares_records_bit_for_bit(tmp_path):
    cfg = RunConfig(plant="quadratic", steps=20, seed=0)
    for name in ("a", "b"):
        load_or_run(cfg, "q.nc", save_to=tmp_path / name)
    assert diff_reports.compare_records(tmp_path / "a" / "q.nc", tmp_path / "b" / "q.nc") == []
    rec = RunResult.load(tmp_path / "b" / "q.nc")
    rec.theta_hat[5, 0, 0] = np.nextafter(rec.theta_hat[5, 0, 0], np.inf)
    rec.save(tmp_path / "b" / "q.nc")
    diffs = diff_reports.compare_records(tmp_path / "a" / "q.nc", tmp_path / "b" / "q.nc")
    assert diffs == ["q.nc: array theta_hat differs"]


# ------------------------------------------------------------------ chains of studies
def test_reproduce_all_runs_in_chains_of_reused_records():
    """A study runs after the studies whose records it reuses; the rest are independent."""
    from cbf_tune.comparisons.cli import chains, study_names

    assert chains(study_names("all")) == [
        ["prad-episodes", "prad-trajectory", "filters"],
        ["lebt-c", "lebt-w", "lebt-envelope"],
        ["steering"],
        ["gradients"],
    ]
    # named in any order, a study comes after those it reuses
    assert study_names(["filters", "steering", "prad-episodes"]) == [
        "prad-episodes", "steering", "filters",
    ]  # fmt: skip
    assert chains(["lebt-w", "steering"]) == [["lebt-w"], ["steering"]]  # lebt-c not asked


def test_a_study_reads_only_the_records_it_declares(tmp_path):
    ctx = StudyContext(name="b", out=tmp_path / "b", reuses=("a",))
    assert ctx.sibling("a") == tmp_path / "a"
    with pytest.raises(ConfigError, match=r"add 'c' to its REUSES"):
        ctx.sibling("c")


def _cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "cbf_tune.cli", "reproduce", *args]


@pytest.mark.integration  # CLI subprocesses
def test_reproduce_runs_independent_chains_side_by_side(tmp_path):
    """--jobs 2: two worker processes; the chain's second study loads the first's records."""
    res = subprocess.run(
        _cli("prad-episodes", "prad-trajectory", "steering", "--reduced", "--jobs", "2",
             "--out", str(tmp_path)),
        capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    assert res.returncode == 0, res.stderr
    out = res.stdout
    assert out.startswith("2 chains on 2 processes: prad-episodes → prad-trajectory; steering")
    for name in ("prad-episodes", "prad-trajectory", "steering"):
        assert (tmp_path / name / "report.md").is_file()
        assert sum(line.startswith(name + " ") for line in out.splitlines()) == 1, out
    assert out.splitlines()[-1].startswith("total")
    traj = (tmp_path / "prad-trajectory" / "report.md").read_text(encoding="utf-8")
    assert f"loaded {tmp_path / 'prad-episodes' / 'safe.nc'}" in traj
    # without --strict the failed claims of the reduced size do not fail the command; with
    # it the workers' status says so
    strict = subprocess.run(
        _cli("prad-trajectory", "steering", "--reduced", "--jobs", "2", "--strict",
             "--out", str(tmp_path)),
        capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    assert strict.returncode == 1 and "--strict: claims not reproduced" in strict.stdout


@pytest.mark.integration  # CLI subprocesses
def test_sigterm_ends_the_workers(tmp_path):
    """SIGTERM to `reproduce` ends its worker processes and exits with 128 + 15."""
    import contextlib
    import os
    import signal
    import time

    proc = subprocess.Popen(
        _cli("gradients", "lebt-c", "--jobs", "2", "--out", str(tmp_path)),
        stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True, start_new_session=True,
    )  # fmt: skip
    try:
        first = proc.stdout.readline()
        assert first.startswith("2 chains on 2 processes"), first
        deadline = time.monotonic() + 120
        while len(_group_pids(proc.pid)) < 3:  # the command and its two workers
            assert time.monotonic() < deadline, "the workers did not start"
            time.sleep(0.1)
        proc.send_signal(signal.SIGTERM)
        rest, _ = proc.communicate(timeout=120)
        assert proc.returncode == 128 + signal.SIGTERM
        assert "interrupted (SIGTERM): the workers were ended" in rest
        deadline = time.monotonic() + 30
        while _group_pids(proc.pid):
            assert time.monotonic() < deadline, "a worker outlived the command"
            time.sleep(0.1)
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)


def _group_pids(pgid: int) -> list[int]:
    """Live (not zombie) processes of process group ``pgid`` (Linux /proc)."""
    pids = []
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            stat = (d / "stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(stat[2]) == pgid and stat[0] != "Z":
            pids.append(int(d.name))
    return pids
