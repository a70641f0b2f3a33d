"""Overhead of the Channel Access path per Safe ES step, against the paper's 0.359 s step.

Starts the soft IOC (``cbf-tune ioc steering``) on a free loopback port, runs N Safe ES
steps through :class:`cbf_tune.epics.MachineTuner` with ``settle = 0`` and
``n_average = 1``, and prints, from the run's own journal (each step times its phases):

write
    the three setpoint puts, each waiting for put completion;
readback
    until the three readbacks (monitored) agree with the written values;
delivery
    CA latency of the reading used: client receipt time − the IOC's timestamp of the
    sample (one host, one clock);
CA overhead = write + readback + delivery
    what the Channel Access path adds to a step;
read wait
    from asking for a fresh reading to having it: delivery plus the wait for the IOC's
    next scan (up to one scan period: the machine's pace, not CA's);
intent
    the journal's intent line (written and fsync'ed before the puts are sent, so that a
    ``kill -9`` leaves the values that may be on the machine in the journal): not CA,
    but on the step's critical path, so also printed as CA total + intent.

Usage::

    python comparisons/bench_epics.py                 # 300 steps, IOC scan 10 ms
    python comparisons/bench_epics.py --steps 1000 --scan 0.005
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


def stats(x: np.ndarray) -> str:
    return f"median {np.median(x):7.3f} ms   p95 {np.percentile(x, 95):7.3f} ms"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--steps", type=int, default=300, help="Safe ES steps to time")
    p.add_argument("--scan", type=float, default=0.01, help="IOC scan period [s]")
    args = p.parse_args(argv)

    from cbf_tune.epics import MachineTuner, parse_config
    from cbf_tune.epics.testing import SoftIOC, steering_config

    with tempfile.TemporaryDirectory(prefix="bench_epics.") as tmp:
        ioc_args = ["--scan", str(args.scan), "--option", "n_average=10", "--seed", "0"]
        with SoftIOC("steering", args=ioc_args, log=Path(tmp) / "ioc.log") as ioc:
            os.environ.update(ioc.env())
            journal = Path(tmp) / "bench.jsonl"
            # the test suite's run (stable gains), settle 0 and n_average 1
            cfg = parse_config(steering_config(n_average=1))
            with MachineTuner(cfg, journal) as tuner:
                res = tuner.run(steps=args.steps)
            lines = [json.loads(x) for x in journal.read_text().splitlines()]
    steps = [x for x in lines if x["kind"] == "step"]
    if res.stop_reason != "steps":
        print(f"warning: the run stopped early: {res.stop_reason} ({res.meta.get('error')})")
    ms = {k: np.array([s["timing"][k] for s in steps]) * 1e3 for k in ("write", "readback")}
    ms["read wait"] = np.array([s["timing"]["read"] for s in steps]) * 1e3
    # per step, the slowest-arriving reading used: receipt − the IOC's timestamp (one clock)
    ms["delivery"] = (
        np.array([max(r["received"] - r["timestamp"] for r in s["readings"]) for s in steps]) * 1e3
    )
    ca = ms["write"] + ms["readback"] + ms["delivery"]
    ms["intent"] = np.array([s["timing"].get("intent", np.nan) for s in steps]) * 1e3
    print(
        f"CA path per Safe ES step, {len(steps)} steps, soft IOC on loopback (scan "
        f"{args.scan * 1e3:g} ms), settle 0, n_average 1, 3 setpoints + 3 readbacks + 2 readings"
    )
    load = os.getloadavg()
    print(f"  load average {load[0]:.2f} on {os.cpu_count()} CPUs (CPU contention inflates this)")
    for k in ("write", "readback", "delivery", "read wait", "intent"):
        print(f"  {k:<10} {stats(ms[k])}")
    print(f"  {'CA total':<10} {stats(ca)}   (write + readback + delivery, per step)")
    print(f"  {'+ intent':<10} {stats(ca + ms['intent'])}   (CA total + the intent line)")
    r50, r95 = np.median(ca) / (PAPER_STEP * 1e3), np.percentile(ca, 95) / (PAPER_STEP * 1e3)
    print(
        f"  against the paper's {PAPER_STEP:g} s step: {100 * r50:.2f} % (median), "
        f"{100 * r95:.2f} % (p95)"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
