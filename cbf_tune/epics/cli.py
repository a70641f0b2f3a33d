"""``cbf-tune ioc``, ``tune`` and ``restore``: registered by :func:`add_epics_commands`.

``cbf_tune.cli`` imports this module and calls ``add_epics_commands(subparsers,
formatter_class)``.
"""

from __future__ import annotations

import argparse
import logging
import sys
import tempfile
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from ..core.algorithms import SAFE_ALGORITHMS
from ..signals import SignalGuard
from .ioc import IOC_EPILOG, add_ioc_arguments, cmd_ioc

__all__ = ["RESTORE_EPILOG", "TUNE_EPILOG", "add_epics_commands", "cmd_restore", "cmd_tune"]

log = logging.getLogger(__name__)

TUNE_EPILOG = """examples:
  cbf-tune tune --config run.toml --dry-run             read everything, write nothing
  cbf-tune tune --config run.toml --steps 100 --journal runs/lebt.jsonl
  cbf-tune design --config run.toml --probe 500 --limit dip=0.5 --out gains.toml
                                                        gains from a probe
  cbf-tune tune --config run.toml --config gains.toml --steps 150   tune with those gains
  cbf-tune tune --config run.toml --algo newton --steps 150   another controller, same [es]
  cbf-tune tune --config steering.toml --config steering-newton.toml
                                   Newton Safe ES with its designed [es] (examples/)
  cbf-tune tune --config run.toml --no-rollback         keep the tuned values at the end
  cbf-tune plot runs/lebt.jsonl                         figure of the run record
  cbf-tune restore --journal runs/lebt.jsonl            after a kill -9: back to the start

config: a TOML file with [machine], [[parameter]] (setpoint, readback, lower, upper,
max_step, tolerance), [[measurement]] (name, pv), [objective] (J, h, h_floor), [es] and
[filter]; start from a copy of cbf_tune/epics/examples/steering.toml (the paper's LEBT
steerers, with gains designed by cbf-tune design). [es] algo picks "safe" (the paper's),
"compensated" or "newton"; with [scaling] (or a scale per parameter) the gains are in
scaled units θ = ref + scale·u, everything else in the PVs' units. Newton Safe ES filters
its step in its own metric with the bounds and step limits held exactly; it needs
frequencies free of Hessian collisions, or P fixed (omega_r = 0 with hessian0, as
cbf-tune design --algo newton writes for steering-newton.toml).

each step: the proposal is checked (finite, inside the bounds, change <= max_step) before
any write; puts wait for completion and the readbacks are verified; readings that are NaN,
INVALID, stale or disconnected hold the step (retried max_retries times, then the run
stops); MAJOR on a safety signal, or h below h_floor, stops the run. Stopping (the end,
SIGINT (Ctrl-C), SIGTERM, any error) ramps the parameters back to their start values
unless --no-rollback, and says so. Every step is appended (fsync) to the journal, and every
write is journaled before it is sent: after a kill -9, cbf-tune restore --journal J ramps
the machine back to the start values.

Channel Access: set EPICS_CA_ADDR_LIST, EPICS_CA_AUTO_ADDR_LIST and EPICS_CA_SERVER_PORT as
for any CA client; against the soft IOC (cbf-tune ioc steering --port 5070):
  export EPICS_CA_ADDR_LIST=127.0.0.1 EPICS_CA_AUTO_ADDR_LIST=NO EPICS_CA_SERVER_PORT=5070
PVAccess ([machine] protocol = "pva", or per [[parameter]]/[[measurement]]): set
EPICS_PVA_ADDR_LIST, EPICS_PVA_AUTO_ADDR_LIST and EPICS_PVA_BROADCAST_PORT as for any PVA
client; against cbf-tune ioc steering --protocol pva --port 5080:
  export EPICS_PVA_ADDR_LIST=127.0.0.1 EPICS_PVA_AUTO_ADDR_LIST=NO EPICS_PVA_BROADCAST_PORT=5080

exit status: 0 all steps done, 1 the run stopped early (safety, readings, CA), 2 bad config,
130 / 143 interrupted by SIGINT / SIGTERM (128 + the signal, as cbf-tune run)."""


RESTORE_EPILOG = """examples:
  cbf-tune restore --journal runs/lebt.jsonl --dry-run   check, show the ramp, write nothing
  cbf-tune restore --journal runs/lebt.jsonl             ramp back to the run's start values
  cbf-tune restore --journal runs/lebt.jsonl --config my.toml    check my.toml against it too

when: a tuner that stops rolls back itself; after one was killed (kill -9, a power cut), or
its rollback failed or was interrupted, the setpoints stay where the step in flight put
them. The journal has the config, the start values and an intent line for every write
(written before the write was sent), so restore knows where the machine can be.

it refuses, writing nothing, when a PV does not connect, the IOC's drive limits are
narrower than the bounds, --config differs from the journal's parameters, the run's process
is still running, or a setpoint is neither at the run's last two intended values nor at its
start (something else moved it: set it by hand). Otherwise it ramps in equal increments
within every max_step, one step period apart, each journaled, written with put completion
and read back, and appends a restore event to the journal.

exit status: 0 at the start values (restored, or already there; or a dry run), 1 refused or
failed (the message says which and what to set by hand), 2 a bad journal or config."""


def cmd_restore(args: argparse.Namespace) -> int:
    """``cbf-tune restore``: ramp a killed run's machine back to its start values."""
    from ..cli.checks import check_pause
    from ..errors import EPICSError, RecordError
    from .restore import restore_from_journal

    check_pause(args.pause)
    try:
        with SignalGuard(once=False):
            res = restore_from_journal(
                args.journal, config=args.config, dry_run=args.dry_run, pause=args.pause
            )
    except RecordError as exc:
        print(f"cbf-tune restore: error: {exc}", file=sys.stderr)
        return 2
    except EPICSError as exc:  # a PV does not connect (the IOC is down): refused, exit 1
        print(f"cbf-tune restore: error: {exc}", file=sys.stderr)
        return 1
    print(res.message, flush=True)
    if args.dry_run:
        for j, v in enumerate(res.increments, start=1):
            print(f"  {j:4d}  " + "  ".join(f"{x:+.6g}" for x in v))
        return 0
    return 0 if res.ok else 1


def _default_journal() -> Path:
    stamp = datetime.now(UTC).strftime("%Y%m%d-%H%M%S")
    return Path("runs") / f"tune-{stamp}.jsonl"


def cmd_tune(args: argparse.Namespace) -> int:
    """``cbf-tune tune``: Safe ES on the machine described by ``--config`` (merged files)."""
    from ..cli.checks import check_journal_path, check_tune_args
    from ..runs.stop import EXIT_ERROR
    from .config import load_config, parse_config
    from .report import summarize
    from .source import PrintSteps
    from .tuner import MachineTuner

    check_tune_args(args)  # before the config's PVs are connected
    cfg = load_config(args.config)
    if args.algo is not None and args.algo != cfg.algo:  # --algo wins over [es] algo
        raw = dict(cfg.raw)
        raw["es"] = {**raw.get("es", {}), "algo": args.algo}
        cfg = parse_config(raw, source=f"{cfg.source} + --algo {args.algo}")
    steps = args.steps if args.steps is not None else cfg.steps
    if steps is None:
        print(
            "cbf-tune tune: error: give --steps N (or [run] steps in the config)",
            file=sys.stderr,
        )
        return 2
    if args.journal:
        journal = Path(args.journal)
    elif args.dry_run:  # a dry run writes nothing: its journal lives in a temporary folder
        scratch = tempfile.TemporaryDirectory(prefix="cbf-tune-dry-run-")
        journal = Path(scratch.name) / "dry-run.jsonl"
    else:
        journal = _default_journal()
        check_journal_path(journal, overwrite=args.overwrite)
    tuner = MachineTuner(
        cfg,
        journal,
        dry_run=args.dry_run,
        rollback=False if args.no_rollback else None,
        overwrite=args.overwrite,
        hooks=[] if args.quiet else [PrintSteps()],
    )

    # a signal at any point (also between start and run) closes the tuner: rollback
    with SignalGuard(once=False), tuner:
        names = cfg.knob_names
        start = tuner.machine.initial
        mode = "DRY RUN (nothing is written)" if args.dry_run else "tuning"
        print(
            f"{mode}: {', '.join(f'{n}={v:.6g}' for n, v in zip(names, start))}; "
            f"{steps} steps of {cfg.es.dt:g} s; journal {journal}\n{tuner.rollback_note()}",
            flush=True,
        )
        result = tuner.run(steps)
    print(summarize(result, journal=journal), flush=True)
    rep = tuner.rollback_report
    if rep is not None and rep.error and not rep.ok:
        print(
            f"WARNING: rollback failed ({rep.error}); parameters may NOT be at their start "
            f"values: set by hand {result.meta.get('set_by_hand')}, or once the machine "
            f"answers: cbf-tune restore --journal {journal}",
            file=sys.stderr,
        )
    print("journal: none (a dry run writes nothing)" if not args.journal and args.dry_run
          else f"journal: {journal}")  # fmt: skip
    return tuner.stop.exit_code if tuner.stop is not None else EXIT_ERROR


def add_epics_commands(sub: Any, formatter_class: type[argparse.HelpFormatter]) -> None:
    """Add the ``ioc``, ``tune`` and ``restore`` subcommands to ``cbf-tune``."""
    sp = sub.add_parser(
        "ioc",
        help="serve a simulated plant as an EPICS soft IOC (CA, or PVA with --protocol pva)",
        description="Serve a registered plant as an EPICS soft IOC on Channel Access (or "
        "PVAccess with --protocol pva: NTScalar PVs of the same names): one "
        "writable PV per knob (with drive limits), read-only readbacks and measurements "
        "with noise, alarm severity and timestamps, and a FAULT PV to inject faults.",
        formatter_class=formatter_class,
        epilog=IOC_EPILOG,
    )
    add_ioc_arguments(sp)
    sp.set_defaults(func=cmd_ioc)

    sp = sub.add_parser(
        "tune",
        help="run Safe ES on a machine over EPICS Channel Access (with rollback)",
        description="Run Safe ES on a real machine (or the soft IOC) over EPICS Channel "
        "Access, with an operator's safety layer, a crash-safe journal and a rollback.",
        formatter_class=formatter_class,
        epilog=TUNE_EPILOG,
    )
    sp.add_argument(
        "--config",
        required=True,
        action="append",
        help="TOML machine config; repeat to merge (e.g. --config machine.toml --config "
        "gains.toml: the gain file's [es] and [scaling] replace the machine file's)",
    )
    sp.add_argument(
        "--algo",
        choices=list(SAFE_ALGORITHMS),
        help="the controller (default: the config's [es] algo, else safe): the paper's Safe "
        "ES, Γ-compensated or Newton-based Safe ES; the [es] gains are used as they are",
    )
    sp.add_argument("--dry-run", dest="dry_run", action="store_true", help="write nothing")
    sp.add_argument("--steps", type=int, help="number of steps (default: [run] steps)")
    sp.add_argument(
        "--journal", help="run journal to create (.jsonl; default runs/tune-<UTC time>.jsonl)"
    )
    sp.add_argument("--overwrite", action="store_true", help="replace an existing journal")
    sp.add_argument(
        "--no-rollback",
        dest="no_rollback",
        action="store_true",
        help="leave the parameters where the run ends",
    )
    sp.add_argument("--quiet", action="store_true", help="no line per step")
    sp.set_defaults(func=cmd_tune)

    sp = sub.add_parser(
        "restore",
        help="ramp a machine back to the start values of a run, from its journal",
        description="After a tuner was killed (kill -9) or its rollback failed: check that "
        "the machine matches the run's journal, then ramp the setpoints back to the run's "
        "start values within the step limits, with readback checks.",
        formatter_class=formatter_class,
        epilog=RESTORE_EPILOG,
    )
    sp.add_argument("--journal", required=True, help="the run's journal (.jsonl)")
    sp.add_argument("--config", help="the run's TOML config, checked against the journal's")
    sp.add_argument("--dry-run", dest="dry_run", action="store_true", help="write nothing")
    sp.add_argument(
        "--pause", type=float, help="seconds between increments (None: the run's step dt)"
    )
    sp.set_defaults(func=cmd_restore)
