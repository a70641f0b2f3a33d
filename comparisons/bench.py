"""Every benchmark in one command, each figure beside its target, and the README's table.

Run: ``python -m cbf_tune.comparisons.bench [--full] [--readme README.md] [--no-epics]``

In one process, on this machine as it is (the load average is printed before and after):

* the Safe ES core on a replayed pRad run and the in-loop QP solves
  (:mod:`~cbf_tune.comparisons.bench_core`);
* Safe ES with each QP filter against the closed form at B = 100, in interleaved rounds
  (:mod:`~cbf_tune.comparisons.bench_qp`);
* the plants' ``measure`` and ``exact`` (:mod:`~cbf_tune.comparisons.bench_plants`);
* exact recording: ``cbf-tune run prad --episodes 100 --steps 2500`` with and without it,
  interleaved in this process, and whether the two runs give the same numbers;
* start-up: ``import cbf_tune`` and ``cbf-tune --help`` in fresh processes;
* the Channel Access benchmark (:mod:`~cbf_tune.comparisons.bench_epics`, its own output).

Each figure is printed with its target and "met" or "NOT met". With ``--readme PATH`` the
table between the ``<!-- bench:begin -->`` and ``<!-- bench:end -->`` lines of PATH is
replaced by these figures, with the load average they were measured at.
"""

from __future__ import annotations

import argparse
import os
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
from cbf_tune.comparisons.timing import Figure, load, ratio

BEGIN, END = "<!-- bench:begin -->", "<!-- bench:end -->"
EXACT_CMD = "python -m cbf_tune.comparisons.bench"


def exact_recording(rounds: int) -> tuple[list[Figure], bool]:
    """The 100 × 2,500 pRad run (the CLI's default config) with and without exact recording,
    interleaved; and whether both give the same measured run and the exact values are
    ``plant.exact`` at the recorded θ̂ (checked at 50 steps)."""
    from cbf_tune.runs.runner import RunConfig, build, tune

    def one(exact: bool):
        cfg = RunConfig(plant="prad", episodes=100, steps=2500, record_exact=exact)
        plant, ctrl, steps = build(cfg)
        t0 = time.perf_counter()
        res = tune(plant, ctrl, steps, record_exact=exact, progress=False)
        return time.perf_counter() - t0, res, plant

    t = {False: [], True: []}
    res = {}
    for _ in range(rounds):
        for ex in (False, True):
            dt, res[ex], plant = one(ex)
            t[ex].append(dt)
    same = all(
        np.array_equal(getattr(res[True], k), getattr(res[False], k), equal_nan=True)
        for k in ("theta", "theta_hat", "J", "h", "safety_active")
    )
    r = res[True]
    for i in np.linspace(0, r.n_steps - 1, 50).astype(int):
        ex = plant.exact(r.theta_hat[i], t=float(r.t[i]))
        same &= bool(np.array_equal(ex.J, r.J_exact[i]) and np.array_equal(ex.grad_h, r.grad_h[i]))
    without, with_ = np.array(t[False]), np.array(t[True])
    note = "records equal" if same else "RECORDS DIFFER"
    return [
        Figure("pRad 100 × 2,500 run without exact recording", float(without.min()), "s", None,
               EXACT_CMD),
        Figure("pRad 100 × 2,500 run with exact recording / without", ratio(with_, without), "×",
               1.5, EXACT_CMD, note),
    ], same  # fmt: skip


def start_up(rounds: int) -> list[Figure]:
    """Best wall time of a fresh ``python -c "import cbf_tune"`` and ``cbf-tune --help``,
    and the CPU time (user + system) of that process: on a busy machine the wall time
    waits for a core, the CPU time is what it costs."""
    import resource

    exe = shutil.which("cbf-tune", path=os.path.dirname(sys.executable)) or "cbf-tune"
    cmds = {
        "`import cbf_tune` (fresh process)": [sys.executable, "-c", "import cbf_tune"],
        "`cbf-tune --help` (fresh process)": [exe, "--help"],
        "bare `python -c pass`, for reference": [sys.executable, "-c", "pass"],
    }
    best = dict.fromkeys(cmds, np.inf)
    cpu = dict.fromkeys(cmds, np.inf)
    for _ in range(rounds):
        for k, cmd in cmds.items():
            r0 = resource.getrusage(resource.RUSAGE_CHILDREN)
            t0 = time.perf_counter()
            subprocess.run(cmd, check=True, capture_output=True)
            best[k] = min(best[k], time.perf_counter() - t0)
            r1 = resource.getrusage(resource.RUSAGE_CHILDREN)
            cpu[k] = min(cpu[k], r1.ru_utime - r0.ru_utime + r1.ru_stime - r0.ru_stime)
    return [
        Figure(k, v, "s", None if k.startswith("bare") else 0.25, EXACT_CMD,
               f"CPU {cpu[k]:.2f} s")
        for k, v in best.items()
    ]  # fmt: skip


def epics_output() -> str:
    """bench_epics' own report (a soft IOC in a subprocess), or why it did not run."""
    cmd = [sys.executable, "-m", "cbf_tune.comparisons.bench_epics"]
    try:
        out = subprocess.run(cmd, capture_output=True, text=True, timeout=900)
    except subprocess.TimeoutExpired:
        return "bench_epics: timed out after 900 s"
    return out.stdout + (f"bench_epics failed:\n{out.stderr}" if out.returncode else "")


def write_readme(path: Path, figures: list[Figure], loads: tuple[str, str]) -> None:
    text = path.read_text(encoding="utf-8")
    if BEGIN not in text or END not in text:
        raise SystemExit(f"{path}: no {BEGIN} ... {END} block to replace")
    rows = "\n".join(f.row() for f in figures)
    table = (
        f"{BEGIN}\n"
        f"Written by `python -m cbf_tune.comparisons.bench --readme README.md`, measured in one "
        f"process ({loads[0]} at the start, {loads[1]} at the end):\n\n"
        "| what | measured | target | command |\n|---|---|---|---|\n"
        f"{rows}\n{END}"
    )
    new = re.sub(re.escape(BEGIN) + ".*?" + re.escape(END), lambda _: table, text, flags=re.S)
    path.write_text(new, encoding="utf-8")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--full", action="store_true", help="more rounds (slower, steadier)")
    ap.add_argument("--readme", type=Path, help="write the figures into this README's table")
    ap.add_argument("--no-epics", action="store_true", help="leave out bench_epics")
    args = ap.parse_args(argv)
    quick = not args.full
    from cbf_tune.comparisons import bench_core, bench_plants, bench_qp

    start = load()
    print(f"cbf_tune benchmarks: {start}")
    figures: list[Figure] = []
    parts = [
        ("Safe ES core and in-loop QP solves (bench_core)", lambda: bench_core.figures(quick)),
        ("Safe ES with QP filters, B = 100 (bench_qp)", lambda: bench_qp.figures(quick)),
        ("plants (bench_plants)", lambda: bench_plants.figures(quick)),
        ("exact recording", lambda: exact_recording(2 if quick else 3)[0]),
        ("start-up", lambda: start_up(5 if quick else 10)),
    ]
    for title, run in parts:
        print(f"\n{title}  [{load()}]")
        print(f"{'':66s} {'measured':>11s} {'target':>11s} {'':>8s}")
        got = run()
        for f in got:
            print(f.line() + (f"   ({f.note})" if f.note else ""))
        figures += got
    if not args.no_epics:
        print(f"\nChannel Access (bench_epics, its own report)  [{load()}]")
        print(epics_output())
    end = load()
    missed = [f for f in figures if f.met is False]
    met = sum(f.met is True for f in figures)
    print(f"\n{end} at the end; targets met: {met}, NOT met: {len(missed)}")
    for f in missed:
        print(f"  NOT met: {f.what}")
    if args.readme is not None:
        write_readme(args.readme, figures, (start, end))
        print(f"wrote the speed table of {args.readme}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
