"""``cbf-tune sweep FILE`` and ``cbf-tune plot SWEEP`` (the sweep case of ``plot``)."""

from __future__ import annotations

import argparse
import logging
import os
import sys
from pathlib import Path
from typing import Any

from ..errors import ConfigError

__all__ = ["add_plot_sweep_options", "add_sweep_command", "cmd_plot_sweep", "cmd_sweep"]

EXIT_OK, EXIT_FAILED, EXIT_INTERRUPTED = 0, 1, 130

EXAMPLES = """examples:
  cbf-tune sweep lebt_c.toml                     local process pool on every core
  cbf-tune sweep lebt_c.toml --processes 1       one cell at a time, in this process
  cbf-tune sweep lebt_c.toml --workers 2         a local Dask cluster of 2 worker processes
  cbf-tune sweep lebt_c.toml --scheduler tcp://head-node:8786   a running Dask cluster
  DASK_SCHEDULER_ADDRESS=tcp://head-node:8786 cbf-tune sweep lebt_c.toml   the same
  cbf-tune sweep lebt_c.toml --dry-run           list the cells and which are finished
  cbf-tune plot lebt_c.sweep                     heat maps / lines of J end, min h, unsafe

a sweep file (TOML):
  traces = false                  # true: also keep every step (the full run records)
  [base]                          # the run every cell starts from (cbf-tune run --config keys)
  plant = "lebt"
  plant_options = { out_of_bounds = "clip" }
  steps = 2000
  episodes = 4
  start = "random"
  spread = 0.05
  [grid]                          # every combination of these values is a cell
  "params.c" = [0.1, 0.5, 1.0, 2.0]          # an ES parameter (dt, a, k, omega_f, c, ...)
  seed = [0, 1]                              # also: algo, filter, steps, "plant_options.X"
  [[cells]]                       # optional variants, each combined with the grid
  label = "Safe ES"
  [[cells]]
  label = "penalty w = 0.07"
  algo = "penalty"
  params = { penalty = 0.0007 }

writes OUT/ (default: beside the file, FILE's name with .sweep): cells/KEY.nc per finished
cell (atomically), failed/KEY.json per failed cell, index.json (the plan), sweep.nc (one
xarray Dataset: dimension cell, the swept values as coordinates, per-episode summaries).
KEY hashes the cell's config, plant version and cbf_tune version: run the same command again
after an interruption (Ctrl-C, a lost node) and only the missing cells run; a changed cell
runs again. Each cell's seed is in its config, so the numbers do not depend on where it runs.
Workers of a cluster need the same cbf_tune (and plants) installed; they send results back,
so no shared disk is needed.
exit status: 0 every cell finished, 1 some cells failed or stopped on an error (run again
to retry them),
2 bad sweep file or option, 130 interrupted (finished cells are kept)."""


def _table(res: Any) -> str:
    import numpy as np

    ds = res.dataset
    axes = list(res.sweep.axes)
    head = [*axes, "status", "J end (median)", "min h", "unsafe steps"]
    rows = []
    for i in range(min(ds.sizes["cell"], 30)):
        c = ds.isel(cell=i)
        vals = [str(c[a].values) for a in axes]
        st = str(c["status"].values)
        if st in ("done", "stopped"):
            nums = [
                f"{np.nanmedian(c['J_end'].values):.4g}",
                f"{np.nanmin(c['h_min'].values):.4g}",
                f"{100 * np.nanmean(c['frac_unsafe'].values):.1f} %",
            ]
        else:
            nums = ["-", "-", "-"]
        rows.append([*vals, st, *nums])
    widths = [max(len(str(r[k])) for r in [head, *rows]) for k in range(len(head))]
    lines = ["  ".join(str(v).rjust(w) for v, w in zip(r, widths)) for r in [head, *rows]]
    if ds.sizes["cell"] > 30:
        lines.append(f"... {ds.sizes['cell'] - 30} more cells (read {res.out}/sweep.nc)")
    return "\n".join(lines)


def _quiet_dask() -> None:
    """Dask logs its clusters' start and stop at INFO (its logging config, applied when it is
    imported): the command shows them only with -vv."""
    try:
        import distributed  # noqa: F401  (configures its loggers; lower them after)
    except ImportError:
        return
    logging.getLogger("distributed").setLevel(logging.WARNING)


def default_out(path: Path) -> Path:
    """``sweeps/lebt_c.toml`` → ``sweeps/lebt_c.sweep``."""
    return path.with_suffix(".sweep")


def cmd_sweep(args: argparse.Namespace) -> int:
    """``cbf-tune sweep``. SIGINT (set explicitly: a background job starts with it ignored)
    and SIGTERM (a batch system's kill) end the sweep the same way: running cells stop,
    finished ones are kept (exit 130/143 by the CLI's convention: 130 here)."""
    from ..signals import SignalGuard

    with SignalGuard() as guard:
        return _sweep(args, guard)


def _sweep(args: argparse.Namespace, guard: Any) -> int:
    from .engine import run_sweep
    from .spec import Sweep
    from .store import SweepStore

    dask = args.workers or args.scheduler or os.environ.get("DASK_SCHEDULER_ADDRESS")
    if dask and args.processes is None and getattr(args, "verbose", 0) < 2:
        _quiet_dask()
    path = Path(args.file)
    sweep = Sweep.from_toml(path)
    if args.traces:
        sweep.traces = True
    out = Path(args.out) if args.out else default_out(path)
    if args.dry_run:
        store = SweepStore(out)
        cells = sweep.expand()
        for c in cells:
            state = "finished" if store.finished(c.key, traces=sweep.traces) else "to run"
            vals = ", ".join(f"{k}={v!r}" for k, v in c.values.items())
            print(f"cell {c.index:4d}  {c.key}  {state:8s}  {vals}")
        todo = sum(store.finished(c.key, traces=sweep.traces) is None for c in cells)
        print(f"{len(cells)} cells, {todo} to run, in {out}")
        return EXIT_OK
    try:
        res = run_sweep(
            sweep,
            out,
            processes=args.processes,
            workers=args.workers,
            scheduler=args.scheduler,
            progress=False if args.quiet else None,
            check=guard.check,
        )
    except KeyboardInterrupt:
        cells = sweep.expand(validate=False)
        store = SweepStore(out)
        done = sum(store.finished(c.key, traces=sweep.traces) is not None for c in cells)
        print(
            f"cbf-tune sweep: interrupted; {done} of {len(cells)} cells are finished in {out}. "
            f"Run the same command again to run the other {len(cells) - done}.",
            file=sys.stderr,
        )
        return EXIT_INTERRUPTED
    print(_table(res))
    print(
        f"{len(res.cells)} cells: {res.ran} run now, {res.reused} finished before; "
        f"{res.done} done, {res.stopped} stopped on an error, {res.failed} failed"
    )
    if res.failed or res.stopped:
        print(f"failed or stopped cells: see {out / 'failed'}/ (run the same command to retry)")
    print(f"wrote {out / 'sweep.nc'}")
    return EXIT_FAILED if res.failed or res.stopped else EXIT_OK


def add_sweep_command(sub: Any, formatter_class: Any) -> None:
    """Register ``cbf-tune sweep`` on the CLI's subparsers."""
    sp = sub.add_parser(
        "sweep",
        help="run a grid or list of configs (one batched run per cell), resumable, on a "
        "local pool or a Dask cluster",
        formatter_class=formatter_class,
        epilog=EXAMPLES,
    )
    sp.add_argument("file", help="sweep file (TOML; see below)")
    sp.add_argument(
        "--out", metavar="DIR", help="sweep folder (default: FILE with the suffix .sweep)"
    )
    where = sp.add_mutually_exclusive_group()
    where.add_argument(
        "--processes",
        type=int,
        metavar="N",
        help="size of the local process pool (default: every core)",
    )
    where.add_argument(
        "--workers", type=int, metavar="N", help="start a local Dask cluster of N worker processes"
    )
    where.add_argument(
        "--scheduler",
        metavar="ADDRESS",
        help="address of a Dask scheduler, tcp://HOST:8786 (default $DASK_SCHEDULER_ADDRESS)",
    )
    sp.add_argument("--traces", action="store_true", help="keep every step of every cell")
    sp.add_argument("--dry-run", action="store_true", help="list the cells; run nothing")
    sp.add_argument("--quiet", action="store_true", help="no progress bar")
    sp.set_defaults(func=cmd_sweep)


def add_plot_sweep_options(sp: argparse.ArgumentParser) -> None:
    """The options of ``cbf-tune plot`` for a sweep."""
    sp.add_argument("--x", help="sweep: the axis along x (default: the first swept axis)")
    sp.add_argument("--y", help="sweep: the axis along y (default: the second; none: lines)")


def cmd_plot_sweep(args: argparse.Namespace) -> int:
    """``cbf-tune plot SWEEP``: the summary figure of a sweep folder or ``sweep.nc``."""
    from ..runs import figures
    from .plot import plot_sweep
    from .store import open_sweep

    path = Path(args.record)
    ds = open_sweep(path, traces=False)
    if args.out:
        out = Path(args.out)
    else:
        out = (path / "summary") if path.is_dir() else path.with_name(path.stem + "_summary")
    fig = plot_sweep(ds, x=args.x, y=args.y)
    files = figures.save(fig, out)
    print("wrote " + ", ".join(str(f) for f in files))
    return EXIT_OK


def check_options(args: argparse.Namespace) -> None:
    """Reject ``--x``/``--y`` on a run record (they are for sweeps)."""
    if getattr(args, "x", None) or getattr(args, "y", None):
        raise ConfigError("--x and --y choose the axes of a sweep's figure; this is a run record")
