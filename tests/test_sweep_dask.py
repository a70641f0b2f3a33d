"""Sweeps on a real ``distributed.LocalCluster`` (2 worker processes), a worker killed mid-sweep,
and a rerun after SIGINT of ``cbf-tune sweep`` (a subprocess).

Every cluster and subprocess is stopped in a ``finally`` (fixtures), also when a test fails.
Waits are on conditions (a number of finished cell files), each bounded by a generous
deadline only so that a broken sweep fails the test instead of hanging it.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import xarray as xr

from cbf_tune.sweep import Sweep, SweepStore, run_sweep

#: Slow tier (pytest -m integration, after the fast tier in .ci/run): Dask clusters.
pytestmark = pytest.mark.integration

distributed = pytest.importorskip("distributed")

#: Bound on any wait for a sweep's progress [s]: far above the few seconds it takes, so that
#: only a sweep that is stuck reaches it (the machine is shared and may be slow).
DEADLINE_S = 300.0


def cells_done(out: Path) -> list[Path]:
    d = out / "cells"
    return sorted(d.glob("*.nc")) if d.exists() else []


def wait_for(cond, what: str, deadline: float = DEADLINE_S) -> None:
    t0 = time.monotonic()
    while not cond():
        if time.monotonic() - t0 > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.05)


def quad_sweep(n_seeds: int, steps: int, *, traces: bool = False) -> Sweep:
    base = {"plant": "quadratic", "steps": steps, "episodes": 2, "start": "random"}
    return Sweep(
        base=base, grid={"params.c": [0.5, 1.0], "seed": list(range(n_seeds))}, traces=traces
    )


@pytest.fixture
def cluster() -> Iterator[tuple]:
    """A LocalCluster of 2 worker processes (one thread each) and its client."""
    cl = distributed.LocalCluster(
        n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None
    )
    try:
        client = distributed.Client(cl)
        try:
            yield cl, client
        finally:
            client.close()
    finally:
        cl.close()


def test_dask_cluster_gives_exactly_the_local_dataset(tmp_path, cluster):
    _, client = cluster
    sw = quad_sweep(3, 150, traces=True)
    local = run_sweep(sw, tmp_path / "local", processes=1).dataset
    dask = run_sweep(sw, tmp_path / "dask", client=client).dataset
    assert set(dask["status"].values) == {"done"}
    # everything but the run time of each cell (the only machine-dependent variable)
    xr.testing.assert_identical(local.drop_vars("wall_time_s"), dask.drop_vars("wall_time_s"))


def test_killing_a_worker_mid_sweep_loses_no_finished_cell(tmp_path, cluster):
    _, client = cluster
    sw = quad_sweep(8, 1500)  # 16 cells
    out = tmp_path / "s"
    pids = list(client.run(os.getpid).values())
    killed: dict[str, object] = {}

    def kill_one_when_two_are_done() -> None:
        try:
            wait_for(lambda: len(cells_done(out)) >= 2, "2 finished cells")
            killed["before"] = {p: p.stat().st_mtime_ns for p in cells_done(out)}
            os.kill(pids[0], signal.SIGKILL)  # the nanny starts a new worker
            killed["pid"] = pids[0]
        except BaseException as exc:  # reported by the test below
            killed["error"] = exc

    watcher = threading.Thread(target=kill_one_when_two_are_done, daemon=True)
    watcher.start()
    res = run_sweep(sw, out, client=client)
    watcher.join(timeout=DEADLINE_S)
    assert "error" not in killed, killed.get("error")
    before = killed["before"]
    assert 2 <= len(before) < 16, "the worker must be killed while cells are still to run"
    assert (res.done, res.failed) == (16, 0)
    # the cells finished before the kill are the same files, untouched
    for p, stamp in before.items():
        assert p.stat().st_mtime_ns == stamp
    # and the whole Dataset is the one of a local run
    local = run_sweep(sw, tmp_path / "local", processes=1).dataset
    xr.testing.assert_identical(
        local.drop_vars("wall_time_s"), res.dataset.drop_vars("wall_time_s")
    )


SIGINT_TOML = """
[base]
plant = "quadratic"
steps = 3000
episodes = 2
start = "random"
[grid]
"params.c" = [0.5, 1.0]
seed = [0, 1, 2, 3, 4, 5]
"""


@pytest.fixture
def sweep_process(tmp_path) -> Iterator[callable]:
    """Start ``cbf-tune sweep`` as a subprocess with SIGINT ignored (as a background job of a
    non-interactive shell starts); killed at the end if still running."""
    procs: list[subprocess.Popen] = []

    def start(*args: str) -> subprocess.Popen:
        p = subprocess.Popen(
            [sys.executable, "-m", "cbf_tune.cli", "sweep", *args],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_IGN),
            # a sweep that does not end is sent SIGABRT; faulthandler then prints every
            # thread's stack into the failure message
            env={**os.environ, "PYTHONFAULTHANDLER": "1"},
        )
        procs.append(p)
        return p

    try:
        yield start
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
            p.communicate(timeout=60)


@pytest.mark.parametrize("where", [["--workers", "2"], ["--processes", "2"]])
def test_rerun_after_sigint_runs_only_the_missing_cells(tmp_path, sweep_process, where):
    """On a local Dask cluster of 2 workers (``--workers 2``) and on the local pool."""
    f = tmp_path / "s.toml"
    f.write_text(SIGINT_TOML, encoding="utf-8")
    out = tmp_path / "s.sweep"
    p = sweep_process(str(f), *where, "--quiet")
    wait_for(lambda: len(cells_done(out)) >= 2 or p.poll() is not None, "2 finished cells")
    assert p.poll() is None, f"the sweep ended before SIGINT: {p.communicate()}"
    p.send_signal(signal.SIGINT)
    try:
        _, err = p.communicate(timeout=DEADLINE_S)
    except subprocess.TimeoutExpired:
        p.send_signal(signal.SIGABRT)
        _, err = p.communicate(timeout=60)
        pytest.fail(f"the sweep did not end within {DEADLINE_S} s of SIGINT; its stacks:\n{err}")
    assert p.returncode == 130, err
    assert "interrupted" in err and "Run the same command again" in err
    before = {q: q.stat().st_mtime_ns for q in cells_done(out)}
    assert 2 <= len(before) < 12, "SIGINT must come while cells are still to run"
    assert not list((out / "cells").glob("*.part")), "no half-written cell is left"
    # the rerun runs exactly the cells that were not finished
    res = run_sweep(Sweep.from_toml(f), out, processes=1)
    assert (res.reused, res.ran) == (len(before), 12 - len(before))
    assert res.done == 12
    for q, stamp in before.items():
        assert q.stat().st_mtime_ns == stamp
    store = SweepStore(out)
    assert all(store.finished(c.key, traces=False) for c in res.cells)
