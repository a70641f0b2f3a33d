"""Applied-setting safety of designed gains off the design's own ground (issue "Safe in what
is applied"): the CLI path a new user takes, measured.

For each plant and design seed S::

    cbf-tune design PLANT --start random --episodes 10 --seed S --out g.toml
    cbf-tune run PLANT --config g.toml --episodes 100 --start random --seed T

(and the design at the plant's default start, ``cbf-tune design PLANT``), then, over the
100 test episodes of each design:

* **runaway**: an episode whose θ̂ reaches a knob bound (within 1e-6 of the range) or leaves
  the bounds, whose J or h is not finite, or whose measured h falls below
  ``min(h_start, 0) − RUNAWAY_H`` (``RUNAWAY_H`` = 1.0 in the plant's h units: pRad's h is
  O(0.2), the runaways this check was made for reached −4e5);
* **ending unsafe**: h(θ̂) < 0 at the end (the model's exact h at θ̂);
* **safe dips**: the episodes that start safe (exact h(θ̂₀) ≥ 0) and measure an applied
  (dithered) h < −0.02 at some step;
* **median J(θ̂)** at the end (exact);
* **margins**: whether ``cbf-tune design`` passed every margin (exit 0).

The steering plant is designed with the README's options (:data:`DESIGN_ARGS`) and its
default design starts at the README's unsafe detuned start.

Run: ``python -m cbf_tune.comparisons.safety_check [--plants prad lebt steering]
[--seeds 0 1 2 3 4] [--test-seed 1000] [--out DIR]``. It prints one row per design and
checks them against the goals of :data:`GOALS`; exit status 1 if one fails.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import logging
import math
import sys
import tempfile
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cbf_tune.cli.main import main as cli
from cbf_tune.runs.records import load_record

log = logging.getLogger(__name__)

#: A fall of the measured h below its start by more than this (plant h units) is a runaway.
RUNAWAY_H = 1.0
#: Applied h below this from a safe start is a "dip".
DIP = -0.02


@dataclass(frozen=True)
class Goal:
    """The must-show per design: no runaway, ≤ unsafe_end, ≤ safe_dips, median J ≤ J_median."""

    unsafe_end: int = 1
    safe_dips: int = 3
    J_median: float = 1e-6


#: Goals per plant (pRad's from the issue; LEBT's the same; steering's J is I_b [mA], the
#: goal the README's steering design aims at).
GOALS = {"prad": Goal(J_median=1e-6), "lebt": Goal(J_median=1e-6), "steering": Goal(J_median=-1.75)}
#: Design options per plant: the steering plant's are the README's ("Choosing gains").
DESIGN_ARGS = {
    "steering": [
        "--goal", "-1.75", "--limit", "dip=0.5", "--limit", "h_floor=-1.75",
        "--limit", "omega_max=1.75", "--limit", "J_noise=0.01",
    ],
}  # fmt: skip
#: The default-start design's start (the steering study's unsafe detuned start).
DEFAULT_START = {"steering": ["--theta0=-0.1133,0.4966,0.2144"]}


@dataclass
class Row:
    plant: str
    design: str
    episodes: int
    runaway: int
    unsafe_end: int
    safe_starts: int
    safe_dips: int
    worst_safe_h: float
    median_J: float
    capped_steps: int
    stop: str
    design_ok: bool | None = None  # None: not known (remeasured records)

    def ok(self, goal: Goal) -> bool:
        return (
            self.runaway == 0
            and self.unsafe_end <= goal.unsafe_end
            and self.safe_dips <= goal.safe_dips
            and self.median_J <= goal.J_median
        )


def _cli(argv: list[str], ok: tuple[int, ...] = (0,)) -> int:
    out = io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(io.StringIO()):
        code = cli(argv)
    if code not in ok:
        raise RuntimeError(f"cbf-tune {' '.join(argv)} exited {code}:\n{out.getvalue()[-2000:]}")
    return code


def measure(rec_path: Path, plant: str, design: str) -> Row:
    """The row of one test run's record (module docstring for the definitions)."""
    r = load_record(rec_path)
    from cbf_tune.plant_api.registry import get_plant_class

    p = get_plant_class(plant)()
    lo, hi = p.lower, p.upper
    tol = 1e-6 * (hi - lo)
    th = r.theta_hat  # (N, B, n)
    at_bound = ((th <= lo + tol) | (th >= hi - tol) | ~np.isfinite(th)).any(axis=(0, 2))
    h = r.h.min(axis=2)  # (N, B)
    nonfinite = ~np.isfinite(h).all(axis=0) | ~np.isfinite(r.J).all(axis=0)
    floor = np.minimum(h[0], 0.0) - RUNAWAY_H  # below the barrier, or the unsafe start
    fell = (np.nanmin(h, axis=0) < floor) if h.size else np.zeros(th.shape[1], bool)
    runaway = at_bound | nonfinite | fell
    h_ex = r.h_exact.min(axis=2)
    safe0 = h_ex[0] >= 0
    dips = safe0 & (np.nanmin(h, axis=0) < DIP)
    worst = float(np.nanmin(h[:, safe0])) if safe0.any() else math.nan
    return Row(
        plant=plant,
        design=design,
        episodes=int(th.shape[1]),
        runaway=int(runaway.sum()),
        unsafe_end=int((h_ex[-1] < 0).sum()),
        safe_starts=int(safe0.sum()),
        safe_dips=int(dips.sum()),
        worst_safe_h=worst,
        median_J=float(np.median(r.J_exact[-1])),
        capped_steps=int(np.asarray(r.capped).sum()),
        stop=r.stop_reason,
    )


def check(plant: str, design_args: list[str], label: str, test_seed: int, work: Path) -> Row:
    """Design with ``design_args``, run 100 random starts of ``test_seed``, measure."""
    gains = work / f"{plant}-{label}.toml"
    # exit 1: a margin FAILs (the file is written all the same); the row says so
    code = _cli(["design", plant, *design_args, "--out", str(gains), "--overwrite"], ok=(0, 1))
    out = work / f"{plant}-{label}-run"
    _cli([
        "run", plant, "--config", str(gains), "--episodes", "100", "--start", "random",
        "--seed", str(test_seed), "--out", str(out), "--quiet", "--overwrite",
    ])  # fmt: skip
    row = measure(out / "record.nc", plant, label)
    row.design_ok = code == 0
    return row


def table(rows: Sequence[Row]) -> str:
    head = (
        f"{'plant':9} {'design':12} {'runaway':>7} {'end h<0':>7} {'safe':>5} {'dips':>5} "
        f"{'worst safe h':>12} {'median J':>10} {'capped':>7} {'margins':>7}  ok"
    )
    lines = [head, "-" * len(head)]
    for r in rows:
        goal = GOALS.get(r.plant, Goal())
        lines.append(
            f"{r.plant:9} {r.design:12} {r.runaway:7d} {r.unsafe_end:7d} {r.safe_starts:5d} "
            f"{r.safe_dips:5d} {r.worst_safe_h:12.4f} {r.median_J:10.3g} {r.capped_steps:7d} "
            f"{ {True: 'pass', False: 'FAIL', None: '?'}[r.design_ok]:>7}  "
            f"{'yes' if r.ok(goal) else 'NO'}"
        )
    return "\n".join(lines)


def remeasure(work: Path) -> list[Row]:
    """The rows of the records a run with ``--out work`` left (no new runs)."""
    rows = []
    for rec in sorted(work.glob("*-run/record.nc")):
        plant, label = rec.parent.name[: -len("-run")].split("-", 1)
        row = measure(rec, plant, label)
        rows.append(row)
    return rows


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m cbf_tune.comparisons.safety_check")
    ap.add_argument("--plants", nargs="+", default=["prad", "lebt", "steering"])
    ap.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2, 3, 4])
    ap.add_argument("--test-seed", type=int, default=1000)
    ap.add_argument("--no-default", action="store_true", help="skip the default-start design")
    ap.add_argument("--out", type=Path, help="keep gain files and records here")
    ap.add_argument("--remeasure", type=Path, help="only measure the records in this --out")
    args = ap.parse_args(argv)
    if args.remeasure is not None:
        print(table(remeasure(args.remeasure)))
        return 0
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        work = args.out or Path(tmp)
        work.mkdir(parents=True, exist_ok=True)
        for plant in args.plants:
            if not args.no_default:
                d = [*DEFAULT_START.get(plant, []), *DESIGN_ARGS.get(plant, [])]
                rows.append(check(plant, d, "default", args.test_seed, work))
                print(table(rows[-1:]).splitlines()[-1], flush=True)
            for s in args.seeds:
                d = ["--start", "random", "--episodes", "10", "--seed", str(s)]
                d += DESIGN_ARGS.get(plant, [])
                rows.append(check(plant, d, f"random s={s}", args.test_seed, work))
                print(table(rows[-1:]).splitlines()[-1], flush=True)
    print()
    print(table(rows))
    bad = [r for r in rows if r.design != "default" and not r.ok(GOALS.get(r.plant, Goal()))]
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
