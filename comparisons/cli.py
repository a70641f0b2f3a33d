"""``cbf-tune reproduce``: run the studies of :mod:`cbf_tune.comparisons.studies` through
:func:`cbf_tune.comparisons.study.run_study`.

Several studies run as **chains** (:func:`chains`): a study that reuses another's records
(its ``REUSES``) runs after it, in the same chain; chains share nothing, so with
``--jobs N`` (default: as many as there are CPUs and chains) up to N of them run at once,
each in its own ``cbf-tune reproduce`` process. Every study is seeded and computes the same
numbers either way; only its measured run time depends on what else runs beside it.
SIGINT or SIGTERM ends the worker processes (SIGTERM, then SIGKILL) before the command
exits with 128 + the signal number.
"""

from __future__ import annotations

import argparse
import os
import queue
import subprocess
import sys
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from typing import IO

from cbf_tune.signals import SignalGuard, signal_name, terminate

from .registry import STUDIES

EXAMPLES = (
    """examples:
  cbf-tune reproduce prad-episodes --out studies/
  cbf-tune reproduce all --out studies/
  cbf-tune reproduce lebt-c lebt-w --out studies/   (several: lebt-w reuses lebt-c's records)
  cbf-tune reproduce lebt-c --reduced          (small size, as in CI)
  cbf-tune reproduce all --reduced --strict    (exit status 1 if a claim does not hold)
  cbf-tune reproduce all --jobs 1              (one study at a time, in this process)

studies: """
    + ", ".join(STUDIES)
    + """
each writes figures (PNG and PDF) and report.md into OUT/NAME/; a study that reuses another's
records (prad-trajectory and filters: prad-episodes'; lebt-w and lebt-envelope: lebt-c's)
looks for them in OUT/OTHER/ and runs them itself when they are not there. Run together,
a study runs after those it reuses; independent chains run side by side (--jobs).
all runs every study but the two long ones, which run by name: peers (needs the extras
[xopt,peers]; about 40 min) and tuning (about 10 min):
  cbf-tune reproduce peers --out studies/
  cbf-tune reproduce tuning --out studies/
to check that a change keeps every number of the reports:
  python -m cbf_tune.comparisons.diff_reports OLD_OUT NEW_OUT"""
)

#: Seconds a worker gets to exit after SIGTERM before SIGKILL.
TERMINATE_TIMEOUT_S = 10.0


def study_names(name: str | Sequence[str]) -> list[str]:
    """The studies ``cbf-tune reproduce NAME...`` runs, in :data:`STUDIES` order (a study
    after those it reuses): ``all`` is every study but those that set ``IN_ALL = False``
    (they run only by name)."""
    from .study import load_study

    names = [name] if isinstance(name, str) else list(name)
    if "all" in names:
        names = [n for n in STUDIES if getattr(load_study(n), "IN_ALL", True)] + names
    wanted = set(names) - {"all"}
    return [n for n in STUDIES if n in wanted]


def chains(names: Sequence[str]) -> list[list[str]]:
    """``names`` grouped so that a study and those it reuses (``REUSES``, as far as they
    are among ``names``) share a chain, each chain in the order of ``names``; the longest
    chains first (ties: in the order of ``names``)."""
    from .study import load_study

    group = {n: {n} for n in names}
    for n in names:
        for other in getattr(load_study(n), "REUSES", ()):
            if other in group and group[other] is not group[n]:
                merged = group[n] | group[other]
                for m in merged:
                    group[m] = merged
    out: list[list[str]] = []
    for n in names:
        if not any(n in c for c in out):
            out.append([m for m in names if m in group[n]])
    return sorted(out, key=len, reverse=True)


def _run_here(names: Sequence[str], args: argparse.Namespace) -> list[str]:
    """Run ``names`` one after the other in this process; the studies whose claims failed."""
    from .study import load_study, run_study

    out = Path(args.out)
    failed = []
    for name in names:
        res = run_study(load_study(name), out / name, reduced=args.reduced, seed=args.seed)
        flag = (
            "all claims hold"
            if res.ok
            else f"{sum(not c.ok for c in res.checks)} claim(s) do not hold"
        )
        print(f"{name:16s} {res.elapsed_s:7.1f} s  {flag:28s} {res.report}", flush=True)
        for c in res.checks:
            if not c.ok:
                print(f"{'':16s}   not reproduced: {c.claim} ({c.detail})", flush=True)
        if not res.ok:
            failed.append(name)
    return failed


def _worker_command(chain: Sequence[str], args: argparse.Namespace) -> list[str]:
    cmd = [sys.executable, "-m", "cbf_tune.cli"]
    cmd += ["-v"] * min(int(getattr(args, "verbose", 0) or 0), 2)
    cmd += ["reproduce", *chain, "--out", str(args.out), "--seed", str(args.seed)]
    cmd += ["--jobs", "1", "--as-worker"]  # a worker's status 1: a claim did not hold
    return cmd + (["--reduced"] if args.reduced else [])


def _relay(idx: int, stream: IO[str], lines: queue.Queue) -> None:
    for line in stream:
        lines.put((idx, line))
    lines.put((idx, None))


def _run_chains(groups: list[list[str]], jobs: int, args: argparse.Namespace) -> int:
    """Run the chains in worker processes, up to ``jobs`` at once; relay their lines.

    Returns 0, 1 (``--strict`` and a claim failed, printed by the worker), the status of
    a worker that failed otherwise, or 128 + signal number (interrupted)."""
    print(
        f"{len(groups)} chains on {jobs} processes: " + "; ".join(" → ".join(c) for c in groups),
        flush=True,
    )
    lines: queue.Queue = queue.Queue()
    todo = list(enumerate(groups))
    running: dict[int, subprocess.Popen] = {}
    status: dict[int, int] = {}
    env = {**os.environ, "PYTHONUNBUFFERED": "1", "PYTHONIOENCODING": "utf-8"}
    guard = SignalGuard()
    try:
        with guard:
            while todo or running:
                while todo and len(running) < jobs:
                    idx, chain = todo.pop(0)
                    proc = subprocess.Popen(
                        _worker_command(chain, args),
                        stdout=subprocess.PIPE,
                        text=True,
                        encoding="utf-8",
                        env=env,
                    )
                    running[idx] = proc
                    threading.Thread(
                        target=_relay, args=(idx, proc.stdout, lines), daemon=True
                    ).start()
                try:
                    idx, line = lines.get(timeout=0.5)
                except queue.Empty:
                    guard.check()
                    continue
                if line is not None:
                    print(line, end="", flush=True)
                    continue
                status[idx] = running.pop(idx).wait()
                if status[idx] not in (0, 1):
                    print(
                        f"the worker of {' → '.join(groups[idx])} exited with status {status[idx]}",
                        flush=True,
                    )
                guard.check()
    except KeyboardInterrupt:
        signum = guard.received or 2
        for proc in running.values():
            terminate(proc, timeout=TERMINATE_TIMEOUT_S)
        print(f"interrupted ({signal_name(signum)}): the workers were ended", flush=True)
        return 128 + signum
    bad = [s for s in status.values() if s not in (0, 1)]
    if bad:
        return bad[0]
    failed = [n for i, s in sorted(status.items()) if s == 1 for n in groups[i]]
    if failed and args.strict:
        print(f"--strict: claims not reproduced in the chains of {', '.join(failed)}", flush=True)
    return 1 if failed else 0


def cmd_reproduce(args: argparse.Namespace) -> int:
    from .study import load_study

    names = study_names(args.name)
    for n in names:  # unknown or broken study modules fail before any work
        load_study(n)
    groups = chains(names)
    jobs = min(args.jobs or os.cpu_count() or 1, len(groups))
    total = time.perf_counter()
    if jobs > 1:
        code = _run_chains(groups, jobs, args)
    else:
        failed = _run_here(names, args)
        code = 1 if failed else 0
        if failed and args.strict:
            print(f"--strict: claims not reproduced in {', '.join(failed)}", flush=True)
    if args.as_worker:
        return code
    print(f"{'total':16s} {time.perf_counter() - total:7.1f} s", flush=True)
    return code if (args.strict or code not in (0, 1)) else 0


def _jobs(text: str) -> int:
    n = int(text)
    if n < 0:
        raise argparse.ArgumentTypeError(f"must be ≥ 0 (0: automatic), got {n}")
    return n


def add_reproduce_command(sub, formatter_class) -> None:
    sp = sub.add_parser(
        "reproduce",
        help="reproduce the paper's studies, gradient accuracy and filter cross-checks",
        formatter_class=formatter_class,
        epilog=EXAMPLES,
    )
    sp.add_argument(
        "name", nargs="+", choices=[*STUDIES, "all"], metavar="NAME", help="studies to run, or all"
    )
    sp.add_argument("--out", default="studies", help="output folder (one subfolder per study)")
    sp.add_argument("--reduced", action="store_true", help="reduced size (fast; what CI runs)")
    sp.add_argument("--seed", type=int, default=0, help="seed of random starts and noise")
    sp.add_argument(
        "--strict", action="store_true", help="exit with status 1 if any claim is not reproduced"
    )
    sp.add_argument(
        "--jobs",
        type=_jobs,
        default=0,
        help="independent chains of studies run at once, each in its own process (0: as many "
        "as CPUs and chains; 1: one study at a time in this process)",
    )
    sp.add_argument("--as-worker", action="store_true", help=argparse.SUPPRESS)
    sp.set_defaults(func=cmd_reproduce)
