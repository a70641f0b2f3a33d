"""The options of ``cbf-tune``'s own subcommands (``plants``, ``run``, ``plot``, ``teach``,
``crosscheck``, ``check-plant``): one function per subcommand, the run's options a table.

:func:`cbf_tune.cli.main.build_parser` calls them with the command functions; the other
subcommands come from their own packages (``design``, ``tune``/``ioc``/``restore``,
``sweep``) and from the ``cbf_tune.commands`` entry-point group (``reproduce``).
"""

from __future__ import annotations

import argparse
from collections.abc import Callable
from typing import Any

from ..core.algorithms import ALGORITHMS
from ..sweep.cli import add_plot_sweep_options
from ..validation import float_list

__all__ = ["RUN_OPTIONS", "add_own_commands"]

Command = Callable[[argparse.Namespace], int]

#: The options of ``cbf-tune run``: (flags, argparse keywords), in --help order.
RUN_OPTIONS: tuple[tuple[tuple[str, ...], dict[str, Any]], ...] = (
    (("plant",), dict(nargs="?", help="plant name (cbf-tune plants)")),
    (
        ("--algo",),
        dict(
            choices=list(ALGORITHMS),
            help="algorithm (default safe, or the [es] algo of --config): the paper's Safe ES, "
            "Classical ES, Classical ES with a penalty, Γ-compensated or Newton-based Safe ES",
        ),
    ),
    (
        ("--filter",),
        dict(choices=["closed-form", "qp", "cvxpy"], help="safety filter (default closed-form)"),
    ),
    (("--solver",), dict(help="QP backend for --filter qp (osqp, daqp, quadprog, ...) or cvxpy")),
    (("--steps",), dict(type=int, help="number of steps, warm-up included (default: plant's)")),
    (("--episodes",), dict(type=int, help="episodes advanced together (default 1)")),
    (
        ("--start",),
        dict(choices=["default", "random"], help="start at the default or at random starts"),
    ),
    (("--spread",), dict(type=float, help="relative perturbation of random starts (default 0.2)")),
    (("--seed",), dict(type=int, help="seed of noise and random starts (default 0)")),
    (("--set",), dict(action="append", metavar="KEY=VALUE", help="override an ES parameter")),
    (("--option",), dict(action="append", metavar="KEY=VALUE", help="plant constructor option")),
    (
        ("--filter-option",),
        dict(
            action="append",
            metavar="KEY=VALUE",
            help="filter option (max_step, on_infeasible, slack_weight, ...)",
        ),
    ),
    (
        ("--respect-bounds",),
        dict(action="store_true", help="keep θ̂ inside the knob bounds (QP rows)"),
    ),
    (("--goal",), dict(type=float, help="stop when J <= GOAL in every episode")),
    (("--h-floor",), dict(dest="h_floor", type=float, help="stop when any h < H_FLOOR")),
    (("--no-exact",), dict(action="store_true", help="do not record the model's exact gradients")),
    (
        ("--on-nonfinite",),
        dict(
            dest="on_nonfinite",
            choices=["hold", "stop"],
            help="an episode of a batch measures NaN/inf: hold it, the others go on (default), "
            "or stop the run",
        ),
    ),
    (
        ("--scaling",),
        dict(
            choices=["bounds"],
            help="run in scaled units (half each knob's bound range); gains in those units",
        ),
    ),
    (
        ("--theta0",),
        dict(
            type=float_list,
            metavar="X,Y,...",
            help="start θ̂₀ [raw knob units] (default: the plant's default or --start)",
        ),
    ),
    (
        ("--config",),
        dict(
            action="append",
            help="TOML file with the run options, e.g. a gain file of cbf-tune design (repeat "
            "to merge: later files replace earlier tables; flags override them)",
        ),
    ),
    (
        ("--out",),
        dict(help="output directory (default: out in the config file, else runs/latest)"),
    ),
    (
        ("--overwrite",),
        dict(action="store_true", help="replace an earlier run in the --out directory"),
    ),
    (("--quiet",), dict(action="store_true", help="no progress bar")),
    (
        ("--force",),
        dict(
            action="store_true",
            help="run even if the record's arrays would take more than half the available memory",
        ),
    ),
)


def add_own_commands(sub: Any, fmt: type[argparse.HelpFormatter], funcs: dict[str, Command],
                     run_epilog: str) -> None:  # fmt: skip
    """Add the subcommands of this module; ``funcs``: command name → its function."""
    _plants(sub, fmt, funcs["plants"])
    _run(sub, fmt, funcs["run"], run_epilog)
    _plot(sub, fmt, funcs["plot"])
    _teach(sub, fmt, funcs["teach"])
    _crosscheck(sub, fmt, funcs["crosscheck"])
    _check_plant(sub, fmt, funcs["check-plant"])


def _run(sub: Any, fmt: type[argparse.HelpFormatter], func: Command, epilog: str) -> None:
    sp = sub.add_parser(
        "run",
        help="tune a plant and write a record, a figure and a summary",
        formatter_class=fmt,
        epilog=epilog,
    )
    for flags, kw in RUN_OPTIONS:
        sp.add_argument(*flags, **kw)
    sp.set_defaults(func=func)


def _plants(sub: Any, fmt: type[argparse.HelpFormatter], func: Command) -> None:
    sp = sub.add_parser(
        "plants",
        help="list the registered plants, their knobs, units and defaults",
        formatter_class=fmt,
        epilog="example:\n  cbf-tune plants",
    )
    sp.set_defaults(func=func)


def _plot(sub: Any, fmt: type[argparse.HelpFormatter], func: Command) -> None:
    sp = sub.add_parser(
        "plot",
        help="redraw the figure of a record, or draw a sweep's summary",
        formatter_class=fmt,
        epilog="examples:\n  cbf-tune plot runs/quad/record.nc --out quad.png\n"
        "  cbf-tune plot lebt_c.sweep --x params.c --y seed    (a sweep folder or sweep.nc)",
    )
    sp.add_argument("record", help="record file (.nc or .jsonl), or a sweep (folder, sweep.nc)")
    sp.add_argument(
        "--out", help="output file (PNG and PDF are written); default beside the record"
    )
    add_plot_sweep_options(sp)
    sp.set_defaults(func=func)


def _teach(sub: Any, fmt: type[argparse.HelpFormatter], func: Command) -> None:
    sp = sub.add_parser(
        "teach",
        help="teaching picture of a 2-D plant: contours, barrier, "
        "Safe vs Classical ES, the filter as a vector field (--serve: interactive page)",
        formatter_class=fmt,
        epilog="examples:\n  cbf-tune teach quadratic --out quad.png\n"
        "  cbf-tune teach two_constraints --set c=5 --out two.png\n"
        "  cbf-tune teach --serve                   (interactive page, opens the browser)\n"
        "  cbf-tune teach --serve nonconvex --port 5006 --no-open\n"
        "  cbf-tune teach --config cbf_tune_teach.toml --out fig.png   (the page's PNG)\n\n"
        "--serve: a local web page (loopback only unless --address) with sliders for c, k,\n"
        "a, omega_f, M+ and the warm-up; a click sets the start; play/scrub the run; the\n"
        "closed form or the QP; export PNG and the run config (TOML for cbf-tune run\n"
        "--config). Needs the teach extra: pip install 'cbf-tune[teach]'.",
    )
    sp.add_argument(
        "plant",
        nargs="?",
        help="a 2-knob plant: quadratic, nonconvex, two_constraints (--serve: default quadratic)",
    )
    sp.add_argument("--set", action="append", metavar="KEY=VALUE", help="override an ES parameter")
    sp.add_argument("--steps", type=int, help="steps of each run (default: plant's; --serve 2000)")
    sp.add_argument("--out", default="teaching.png", help="output file (PNG and PDF)")
    sp.add_argument("--serve", action="store_true", help="serve the interactive teaching page")
    sp.add_argument(
        "--config",
        metavar="TOML",
        help="a run config the page exported: draw its PNG (the page's Export PNG) to --out, "
        "or with --serve start the page from it",
    )
    sp.add_argument("--port", type=int, help="--serve: TCP port (default: any free port)")
    sp.add_argument(
        "--address", default="127.0.0.1", help="--serve: interface to listen on (loopback)"
    )
    sp.add_argument("--no-open", action="store_true", help="--serve: do not open a browser")
    sp.set_defaults(func=func)


def _crosscheck(sub: Any, fmt: type[argparse.HelpFormatter], func: Command) -> None:
    sp = sub.add_parser(
        "crosscheck",
        help="closed-form filter vs every installed QP backend",
        formatter_class=fmt,
        epilog="examples:\n  cbf-tune crosscheck --states 2000 --n 6\n"
        "  cbf-tune crosscheck --record runs/prad/record.nc     (the states a run visited)",
    )
    sp.add_argument("--states", type=int, default=500, help="number of states (at most)")
    sp.add_argument("--record", help="use the filter states visited by this run record")
    sp.add_argument("--n", type=int, default=4, help="number of parameters")
    sp.add_argument("--c", type=float, default=1.0, help="CBF rate c")
    sp.add_argument("--m-plus", dest="m_plus", type=float, default=1e4, help="M⁺")
    sp.add_argument("--seed", type=int, default=0)
    sp.set_defaults(func=func)


def _check_plant(sub: Any, fmt: type[argparse.HelpFormatter], func: Command) -> None:
    sp = sub.add_parser(
        "check-plant",
        help="run a plant through the conformance checker",
        formatter_class=fmt,
        epilog="example:\n  cbf-tune check-plant prad",
    )
    sp.add_argument("plant")
    sp.set_defaults(func=func)
