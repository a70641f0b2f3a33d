"""The ``cbf-tune`` command line.

Run ``cbf-tune --help`` and ``cbf-tune COMMAND --help``; every command's help
ends with examples.
"""

from __future__ import annotations

import argparse
import json
import logging
import shutil
import sys
import tempfile
import tomllib
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from .._version import __version__
from ..comparisons.cli import add_reproduce_command
from ..epics.cli import add_epics_commands
from ..errors import CBFTuneError, ConfigError
from ..sweep.cli import add_plot_sweep_options, add_sweep_command
from ..validation import parse_pairs

log = logging.getLogger("cbf_tune.cli")

EXIT_OK, EXIT_RUN_ERROR, EXIT_USAGE = 0, 1, 2


class _Formatter(argparse.RawDescriptionHelpFormatter, argparse.ArgumentDefaultsHelpFormatter):
    pass


# ------------------------------------------------------------------ commands
def cmd_plants(args: argparse.Namespace) -> int:
    from ..plant_api.registry import make_plant, plant_names

    for name in plant_names():
        try:
            plant = make_plant(name)
        except CBFTuneError as exc:
            print(f"{name}: cannot be built ({exc})")
            continue
        print(plant.describe())
        if plant.es_defaults:
            d = ", ".join(f"{k}={v}" for k, v in plant.es_defaults.items())
            print(f"  defaults: {d}")
        print()
    return EXIT_OK


def _config_from_args(args: argparse.Namespace):
    from ..runs.runner import RunConfig

    base: dict[str, Any] = {}
    if args.config:
        try:
            with open(args.config, "rb") as f:
                base = tomllib.load(f)
        except (OSError, tomllib.TOMLDecodeError) as exc:
            raise ConfigError(f"cannot read config {args.config}: {exc}") from exc
        base.pop("out", None)
    if args.plant is not None:
        base["plant"] = args.plant
    for key in (
        "algo",
        "filter",
        "solver",
        "steps",
        "episodes",
        "seed",
        "start",
        "spread",
        "goal",
        "h_floor",
    ):
        val = getattr(args, key, None)
        if val is not None:
            base[key] = val
    if args.respect_bounds:
        base["respect_bounds"] = True
    if args.no_exact:
        base["record_exact"] = False
    params = dict(base.get("params", {}))
    params.update(parse_pairs(args.set, "--set"))
    base["params"] = params
    popts = dict(base.get("plant_options", {}))
    popts.update(parse_pairs(args.option, "--option"))
    base["plant_options"] = popts
    fopts = dict(base.get("filter_options", {}))
    fopts.update(parse_pairs(args.filter_option, "--filter-option"))
    base["filter_options"] = fopts
    if "plant" not in base:
        raise ConfigError("name a plant (cbf-tune run PLANT) or set plant in the config file")
    return RunConfig.from_mapping(base)


def cmd_run(args: argparse.Namespace) -> int:
    from ..runs import figures
    from ..runs.runner import build, tune

    config = _config_from_args(args)
    plant, ctrl, steps = build(config)  # validates everything before a file is touched
    out = Path(args.out)
    result = tune(
        plant,
        ctrl,
        steps,
        record_exact=config.record_exact,
        goal=config.goal,
        h_floor=config.h_floor,
        progress=False if args.quiet else None,
        config=config.to_dict(),
    )
    summary = result.summary(plant, optimum=plant.has_exact and result.n_episodes <= 10)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", dir=out.parent))
    try:
        result.save(tmp / "record.nc")
        fig = figures.plot_run(result)
        figures.save(fig, tmp / "run")
        (tmp / "summary.txt").write_text(str(summary) + "\n", encoding="utf-8")
        (tmp / "config.json").write_text(
            json.dumps(config.to_dict(), indent=2) + "\n", encoding="utf-8"
        )
        out.mkdir(parents=True, exist_ok=True)
        for f in tmp.iterdir():
            f.replace(out / f.name)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    print(summary)
    print(f"wrote {out / 'record.nc'}, {out / 'run.png'}, {out / 'run.pdf'}, {out / 'summary.txt'}")
    return EXIT_RUN_ERROR if result.error else EXIT_OK


def cmd_plot(args: argparse.Namespace) -> int:
    from ..runs import figures
    from ..runs.records import load_record
    from ..sweep import cli as sweep_cli

    if sweep_cli.is_sweep(args.record):
        return sweep_cli.cmd_plot_sweep(args)
    sweep_cli.check_options(args)
    res = load_record(args.record)
    fig = figures.plot_run(res)
    out = Path(args.out) if args.out else Path(args.record).with_suffix("")
    files = figures.save(fig, out)
    print("wrote " + ", ".join(str(f) for f in files))
    return EXIT_OK


def cmd_teach(args: argparse.Namespace) -> int:
    from ..plant_api.registry import make_plant
    from ..runs import figures
    from ..runs.runner import RunConfig, run

    plant = make_plant(args.plant)
    results = {}
    params = parse_pairs(args.set, "--set")
    for algo, label in (("safe", "Safe ES"), ("classical", "Classical ES")):
        results[label] = run(
            RunConfig(plant=args.plant, algo=algo, params=params, steps=args.steps,
                      filter="qp" if plant.m > 1 and algo == "safe" else "closed-form"),
            progress=False,
        )  # fmt: skip
    fig = figures.plot_teaching(
        plant, results, c=float(params.get("c", plant.es_defaults.get("c", 1.0)))
    )
    files = figures.save(fig, Path(args.out))
    for label, r in results.items():
        s = r.summary()
        e = s.episodes[0]
        print(
            f"{label:>13}: J {e.J_start:.4g} -> {e.J_end:.4g}, min h {e.h_min:.4f}, "
            f"steps with h<0: {e.steps_unsafe}"
        )
    print("wrote " + ", ".join(str(f) for f in files))
    return EXIT_OK


def cmd_crosscheck(args: argparse.Namespace) -> int:
    import numpy as np

    from ..filters import cross_check, random_states

    if args.record:
        from ..runs.records import load_record

        res = load_record(args.record)
        if res.G_h.shape[2] != 1:
            raise ConfigError(
                f"{args.record} has {res.G_h.shape[2]} safety metrics; the closed form (the "
                f"reference) handles one"
            )
        evaluated = res.filter_status != 3  # WARMUP: the filter was not evaluated
        G_J = res.G_J[evaluated]
        G_h = res.G_h[evaluated][:, 0, :]
        eta = res.eta_h[evaluated][:, 0]
        if G_J.shape[0] > args.states:
            pick = np.random.default_rng(args.seed).choice(G_J.shape[0], args.states, replace=False)
            G_J, G_h, eta = G_J[pick], G_h[pick], eta[pick]
        es = res.meta.get("es_params", {})
        c, m_plus = float(es.get("c", args.c)), float(es.get("m_plus", args.m_plus))
        print(f"{G_J.shape[0]} states visited by {args.record} (after warm-up), c = {c:g}")
        rep = cross_check(G_J, G_h, eta, c=c, m_plus=m_plus)
    else:
        states = random_states(args.n, args.states, rng=args.seed)
        rep = cross_check(*states, c=args.c, m_plus=args.m_plus)
    print(rep)
    return EXIT_OK


def cmd_check_plant(args: argparse.Namespace) -> int:
    from ..plant_api.conformance import check_plant
    from ..plant_api.registry import make_plant

    rep = check_plant(make_plant(args.plant), raise_on_failure=False)
    print(rep)
    return EXIT_OK if rep.ok else EXIT_RUN_ERROR


# ------------------------------------------------------------------ parser
RUN_EXAMPLES = """examples:
  cbf-tune run quadratic --out runs/quad
  cbf-tune run prad --algo classical --steps 2500 --out runs/prad-classical
  cbf-tune run prad --episodes 100 --start random --spread 0.2 --no-exact --out runs/prad100
  cbf-tune run lebt --set c=0.5 --set k=0.05 --out runs/lebt-c05
  cbf-tune run lebt --algo penalty --set penalty=0.0007 --out runs/lebt-w
  cbf-tune run two_constraints --filter qp --solver daqp --out runs/two
  cbf-tune run steering --filter qp --respect-bounds --filter-option max_step=0.02 --out runs/steer
  cbf-tune run --config run.toml            (keys: plant, algo, filter, solver, steps, episodes,
                                             seed, start, spread, [params], [plant_options], ...)

defaults: the paper's parameters for that plant (cbf-tune plants lists them); --set overrides
one ES parameter (dt, a, k, omega_f, omegas, c, m_plus, warmup_steps, penalty).
writes DIR/record.nc (NetCDF), DIR/run.png and run.pdf, DIR/summary.txt, DIR/config.json.
exit status: 0 done, 1 the run stopped on an error (its record is still written), 2 bad usage."""


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="cbf-tune",
        description=(
            "Safe Extremum Seeking: model-free tuning of a machine's parameters that minimizes a\n"
            "measured cost J while a control-barrier-function filter keeps a measured safety\n"
            "metric h practically positive (Williams et al., Experimental Safe ES for\n"
            "Accelerators)."
        ),
        epilog=(
            "examples:\n  cbf-tune plants\n  cbf-tune run quadratic --out runs/quad\n"
            "  cbf-tune plot runs/quad/record.nc\n  cbf-tune teach nonconvex --out nonconvex.png\n"
            "  cbf-tune crosscheck --states 1000\n  cbf-tune reproduce prad-episodes --out studies/"
        ),
        formatter_class=_Formatter,
    )
    p.add_argument("--version", action="version", version=f"cbf-tune {__version__}")
    p.add_argument(
        "-v", "--verbose", action="count", default=0, help="more log output (-vv: debug)"
    )
    sub = p.add_subparsers(dest="command", metavar="COMMAND", required=True)

    sp = sub.add_parser(
        "plants",
        help="list the registered plants, their knobs, units and defaults",
        formatter_class=_Formatter,
        epilog="example:\n  cbf-tune plants",
    )
    sp.set_defaults(func=cmd_plants)

    sp = sub.add_parser(
        "run",
        help="tune a plant and write a record, a figure and a summary",
        formatter_class=_Formatter,
        epilog=RUN_EXAMPLES,
    )
    sp.add_argument("plant", nargs="?", help="plant name (cbf-tune plants)")
    sp.add_argument(
        "--algo", choices=["safe", "classical", "penalty"], help="algorithm (default safe)"
    )
    sp.add_argument(
        "--filter",
        choices=["closed-form", "qp", "cvxpy"],
        help="safety filter (default closed-form)",
    )
    sp.add_argument(
        "--solver", help="QP backend for --filter qp (osqp, daqp, quadprog, ...) or cvxpy"
    )
    sp.add_argument(
        "--steps", type=int, help="number of steps, warm-up included (default: plant's)"
    )
    sp.add_argument("--episodes", type=int, help="episodes advanced together (default 1)")
    sp.add_argument(
        "--start", choices=["default", "random"], help="start at the default or at random starts"
    )
    sp.add_argument(
        "--spread", type=float, help="relative perturbation of random starts (default 0.2)"
    )
    sp.add_argument("--seed", type=int, help="seed of noise and random starts (default 0)")
    sp.add_argument("--set", action="append", metavar="KEY=VALUE", help="override an ES parameter")
    sp.add_argument(
        "--option", action="append", metavar="KEY=VALUE", help="plant constructor option"
    )
    sp.add_argument(
        "--filter-option",
        action="append",
        metavar="KEY=VALUE",
        help="filter option (max_step, on_infeasible, slack_weight, ...)",
    )
    sp.add_argument(
        "--respect-bounds", action="store_true", help="keep θ̂ inside the knob bounds (QP rows)"
    )
    sp.add_argument("--goal", type=float, help="stop when J <= GOAL in every episode")
    sp.add_argument("--h-floor", dest="h_floor", type=float, help="stop when any h < H_FLOOR")
    sp.add_argument(
        "--no-exact", action="store_true", help="do not record the model's exact gradients"
    )
    sp.add_argument("--config", help="TOML file with the run options (flags override it)")
    sp.add_argument("--out", default="runs/latest", help="output directory")
    sp.add_argument("--quiet", action="store_true", help="no progress bar")
    sp.set_defaults(func=cmd_run)

    sp = sub.add_parser(
        "plot",
        help="redraw the figure of a record, or draw a sweep's summary",
        formatter_class=_Formatter,
        epilog="examples:\n  cbf-tune plot runs/quad/record.nc --out quad.png\n"
        "  cbf-tune plot lebt_c.sweep --x params.c --y seed    (a sweep folder or sweep.nc)",
    )
    sp.add_argument("record", help="record file (.nc or .jsonl), or a sweep (folder, sweep.nc)")
    sp.add_argument(
        "--out", help="output file (PNG and PDF are written); default beside the record"
    )
    add_plot_sweep_options(sp)
    sp.set_defaults(func=cmd_plot)

    sp = sub.add_parser(
        "teach",
        help="teaching picture of a 2-D plant: contours, barrier, "
        "Safe vs Classical ES, the filter as a vector field",
        formatter_class=_Formatter,
        epilog="examples:\n  cbf-tune teach quadratic --out quad.png\n"
        "  cbf-tune teach two_constraints --set c=5 --out two.png",
    )
    sp.add_argument("plant", help="a 2-knob plant: quadratic, nonconvex, two_constraints")
    sp.add_argument("--set", action="append", metavar="KEY=VALUE", help="override an ES parameter")
    sp.add_argument("--steps", type=int, help="steps of each run (default: plant's)")
    sp.add_argument("--out", default="teaching.png", help="output file (PNG and PDF)")
    sp.set_defaults(func=cmd_teach)

    sp = sub.add_parser(
        "crosscheck",
        help="closed-form filter vs every installed QP backend",
        formatter_class=_Formatter,
        epilog="examples:\n  cbf-tune crosscheck --states 2000 --n 6\n"
        "  cbf-tune crosscheck --record runs/prad/record.nc     (the states a run visited)",
    )
    sp.add_argument("--states", type=int, default=500, help="number of states (at most)")
    sp.add_argument("--record", help="use the filter states visited by this run record")
    sp.add_argument("--n", type=int, default=4, help="number of parameters")
    sp.add_argument("--c", type=float, default=1.0, help="CBF rate c")
    sp.add_argument("--m-plus", dest="m_plus", type=float, default=1e4, help="M⁺")
    sp.add_argument("--seed", type=int, default=0)
    sp.set_defaults(func=cmd_crosscheck)

    sp = sub.add_parser(
        "check-plant",
        help="run a plant through the conformance checker",
        formatter_class=_Formatter,
        epilog="example:\n  cbf-tune check-plant prad",
    )
    sp.add_argument("plant")
    sp.set_defaults(func=cmd_check_plant)

    add_reproduce_command(sub, _Formatter)
    add_epics_commands(sub, _Formatter)
    add_sweep_command(sub, _Formatter)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    level = logging.WARNING - 10 * min(args.verbose, 2)
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s")
    try:
        return int(args.func(args) or 0)
    except CBFTuneError as exc:
        print(f"cbf-tune {args.command}: error: {exc}", file=sys.stderr)
        usage = (ConfigError, ValueError, TypeError, LookupError, ImportError)
        return EXIT_USAGE if isinstance(exc, usage) else EXIT_RUN_ERROR
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
