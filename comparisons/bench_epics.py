"""Overhead of the machine path per Safe ES step, Channel Access and PVAccess side by side,
against the paper's 0.359 s step.

For each protocol (``--protocol ca pva``, default both, in one run) it starts the soft IOC
(``cbf-tune ioc steering [--protocol pva]``) on a free loopback port, runs N Safe ES steps
through :class:`cbf_tune.epics.MachineTuner` with ``settle = 0`` and ``n_average = 1`` (the
same config but ``[machine] protocol``), and prints, from the run's own journal (each step
times its phases), one column per protocol and their ratio PVA/CA:

write
    the three setpoint puts, each waiting for put completion;
readback
    until the three readbacks (monitored) agree with the written values;
delivery
    latency of the reading used: client receipt time − the IOC's timestamp of the
    sample (one host, one clock);
total = write + readback + delivery
    what the protocol's path adds to a step;
read wait
    from asking for a fresh reading to having it: delivery plus the wait for the IOC's
    next scan (up to one scan period: the machine's pace, not the protocol's);
intent
    the journal's intent line (written and fsync'ed before the puts are sent, so that a
    ``kill -9`` leaves the values that may be on the machine in the journal): not the
    protocol, but on the step's critical path, so also printed as total + intent.

The two soft IOCs are different servers (caproto's pure-Python CA server, PVXS's C++
PVA server through p4p), so the ratio compares the two whole paths on loopback, server
included, not the wire protocols alone.

Usage::

    python comparisons/bench_epics.py                 # 300 steps, IOC scan 10 ms, CA and PVA
    python comparisons/bench_epics.py --steps 1000 --scan 0.005
    python comparisons/bench_epics.py --protocol ca   # CA only
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
from pathlib import Path

import numpy as np

PAPER_STEP = 0.359  # s, the paper's dt on the machine


KEYS = ("write", "readback", "delivery", "read wait", "intent", "total", "+ intent")


def stats(x: np.ndarray) -> str:
    return f"{np.median(x):7.3f} / {np.percentile(x, 95):7.3f}"


def measure(protocol: str, steps: int, scan: float) -> tuple[dict[str, np.ndarray], str]:
    """Run ``steps`` Safe ES steps over ``protocol``; per-step times [ms] and the stop."""
    from cbf_tune.epics import MachineTuner, parse_config
    from cbf_tune.epics.testing import SoftIOC, steering_config

    with tempfile.TemporaryDirectory(prefix="bench_epics.") as tmp:
        ioc_args = ["--scan", str(scan), "--option", "n_average=10", "--seed", "0"]
        log = Path(tmp) / "ioc.log"
        with SoftIOC("steering", args=ioc_args, log=log, protocol=protocol) as ioc:
            saved = dict(os.environ)
            os.environ.update(ioc.env())
            try:
                journal = Path(tmp) / "bench.jsonl"
                # the test suite's run (stable gains), settle 0 and n_average 1
                cfg = parse_config(steering_config(n_average=1, protocol=protocol))
                with MachineTuner(cfg, journal) as tuner:
                    res = tuner.run(steps=steps)
            finally:
                os.environ.clear()
                os.environ.update(saved)
            lines = [json.loads(x) for x in journal.read_text().splitlines()]
    rows = [x for x in lines if x["kind"] == "step"]
    ms = {k: np.array([s["timing"][k] for s in rows]) * 1e3 for k in ("write", "readback")}
    ms["read wait"] = np.array([s["timing"]["read"] for s in rows]) * 1e3
    # per step, the slowest-arriving reading used: receipt − the IOC's timestamp (one clock)
    ms["delivery"] = (
        np.array([max(r["received"] - r["timestamp"] for r in s["readings"]) for s in rows]) * 1e3
    )
    ms["intent"] = np.array([s["timing"].get("intent", np.nan) for s in rows]) * 1e3
    ms["total"] = ms["write"] + ms["readback"] + ms["delivery"]
    ms["+ intent"] = ms["total"] + ms["intent"]
    stop = res.stop_reason if res.stop_reason == "steps" else f"{res.stop_reason}: {res.meta}"
    return ms, stop


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--steps", type=int, default=300, help="Safe ES steps to time")
    p.add_argument("--scan", type=float, default=0.01, help="IOC scan period [s]")
    p.add_argument(
        "--protocol", nargs="+", choices=("ca", "pva"), default=["ca", "pva"],
        help="protocols to time, one after the other (default both)",
    )  # fmt: skip
    args = p.parse_args(argv)

    runs = {}
    for proto in args.protocol:
        runs[proto], stop = measure(proto, args.steps, args.scan)
        if stop != "steps":
            print(f"warning: the {proto} run stopped early: {stop}")
    print(
        f"machine path per Safe ES step, {args.steps} steps, soft IOC on loopback (scan "
        f"{args.scan * 1e3:g} ms), settle 0, n_average 1, 3 setpoints + 3 readbacks + 2 readings"
    )
    load = os.getloadavg()
    print(f"  load average {load[0]:.2f} on {os.cpu_count()} CPUs (CPU contention inflates this)")
    names = list(runs)
    header = "".join(f"  {n.upper() + ' median / p95 [ms]':>24}" for n in names)
    both = "ca" in runs and "pva" in runs
    print(f"  {'':<10}{header}" + ("   PVA/CA (median)" if both else ""))
    for k in KEYS:
        row = "".join(f"  {stats(runs[n][k]):>24}" for n in names)
        if both:
            row += f"   {np.median(runs['pva'][k]) / np.median(runs['ca'][k]):8.2f}"
        print(f"  {k:<10}{row}")
    for n in names:
        tot = runs[n]["total"]
        r50, r95 = np.median(tot) / (PAPER_STEP * 1e3), np.percentile(tot, 95) / (PAPER_STEP * 1e3)
        print(
            f"  {n.upper()} total against the paper's {PAPER_STEP:g} s step: {100 * r50:.2f} % "
            f"(median), {100 * r95:.2f} % (p95)"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
