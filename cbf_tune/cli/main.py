"""The ``cbf-tune`` command line.

Run ``cbf-tune --help`` and ``cbf-tune COMMAND --help``; every command's help
ends with examples.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import signal
import sys
import tempfile
import tomllib
from collections.abc import Mapping, Sequence
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from .._version import __version__
from ..epics.cli import add_epics_commands
from ..errors import CBFTuneError, ConfigError, RecordError
from ..files import write_text_atomic
from ..sweep.cli import add_sweep_command
from ..validation import integer, number, parse_pairs
from .design import add_design_command
from .parser import add_own_commands

log = logging.getLogger("cbf_tune.cli")

EXIT_OK, EXIT_RUN_ERROR, EXIT_USAGE = 0, 1, 2


class _Formatter(argparse.RawDescriptionHelpFormatter, argparse.ArgumentDefaultsHelpFormatter):
    pass


# ------------------------------------------------------------------ commands
def cmd_plants(args: argparse.Namespace) -> int:
    from ..core.scaling import Scaling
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
            print(f"  defaults (raw knob units): {d}")
        sc = Scaling.for_plant(plant)
        print(f'  scales (scaling = "bounds", θ = ref + scale·u): {sc.describe(plant.knob_names)}')
        print()
    return EXIT_OK


def _table(base: Mapping[str, Any], key: str, pairs: list[str] | None, flag: str) -> Any:
    """A config file's table ``key`` updated with ``--flag KEY=VALUE`` pairs."""
    table = base.get(key, {})
    if not isinstance(table, Mapping):
        raise ConfigError(
            f"{key} in the config file must be a table ([{key}] with KEY = VALUE lines), "
            f"got {table!r:.60}"
        )
    return {**table, **parse_pairs(pairs, flag)}


def _read_toml(path: str) -> dict[str, Any]:
    try:
        with open(path, "rb") as f:
            return tomllib.load(f)
    except (OSError, tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise ConfigError(f"cannot read config {path}: {exc}") from exc


def read_configs(paths: Sequence[str] | str | None) -> dict[str, Any]:
    """TOML files merged in order: a later file's keys and tables replace an earlier's.

    So ``--config machine.toml --config gains.toml`` takes the ``[es]`` and ``[scaling]``
    tables of the gain file (``cbf-tune design --out``) and everything else from the first.
    """
    if paths is None:
        return {}
    merged: dict[str, Any] = {}
    for path in [paths] if isinstance(paths, str) else paths:
        merged.update(_read_toml(path))
    return merged


def _config_from_args(args: argparse.Namespace):
    from ..runs.runner import RunConfig
    from .checks import check_run_mapping

    base = read_configs(args.config)
    toml_out = base.pop("out", None)
    if args.out is None:  # the flag wins over the config's out, which wins over the default
        if toml_out is not None and not isinstance(toml_out, str):
            raise ConfigError(f"out in the config file must be a directory name, got "
                              f"{toml_out!r:.60}")  # fmt: skip
        args.out = toml_out or DEFAULT_OUT
    if not str(args.out).strip():
        raise ConfigError("--out is empty; give the directory to write the run into")
    if args.plant is not None:
        base["plant"] = args.plant
    if args.algo is not None and isinstance(base.get("es"), Mapping):
        base["es"] = {k: v for k, v in base["es"].items() if k != "algo"}  # --algo wins
    for key in (
        "scaling",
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
        "on_nonfinite",
        "theta0",
    ):
        val = getattr(args, key, None)
        if val is not None:
            base[key] = val
    if args.respect_bounds:
        base["respect_bounds"] = True
    if args.no_exact:
        base["record_exact"] = False
    base["params"] = _table(base, "params", args.set, "--set")
    base["plant_options"] = _table(base, "plant_options", args.option, "--option")
    base["filter_options"] = _table(base, "filter_options", args.filter_option, "--filter-option")
    if "plant" not in base:
        raise ConfigError("name a plant (cbf-tune run PLANT) or set plant in the config file")
    check_run_mapping(base)
    return RunConfig.from_mapping(base)


#: Where ``cbf-tune run`` writes without ``--out`` (or ``out`` in its config file).
DEFAULT_OUT = "runs/latest"

#: The files ``cbf-tune run`` writes into its ``--out`` directory.
RUN_FILES = ("record.nc", "run.png", "run.pdf", "summary.txt", "config.json")


def _writable_dir(path: Path, what: str) -> None:
    """Create ``path`` (a directory) if needed and check a file can be written in it."""
    if path.exists() and not path.is_dir():
        raise ConfigError(f"{what} {path} is a file, not a directory; choose a directory")
    try:
        path.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=path):
            pass
    except OSError as exc:
        raise ConfigError(f"cannot write into {what} {path}: {exc}") from exc


def prepare_out(out: Path, *, overwrite: bool) -> None:
    """Check ``--out`` before the run: a writable directory, holding no earlier record
    unless ``overwrite``. Removes the ``*.part`` files a run killed while saving left."""
    if out.is_dir():
        earlier = [f for f in RUN_FILES if (out / f).exists()]
        if earlier and not overwrite:
            raise ConfigError(
                f"--out {out} already holds a run ({', '.join(earlier)}); choose a new "
                f"directory, or pass --overwrite to replace it"
            )
    _writable_dir(out, "--out")
    for f in RUN_FILES:
        (out / (f + ".part")).unlink(missing_ok=True)


def cmd_run(args: argparse.Namespace) -> int:
    from ..runs.runner import build, run
    from ..signals import SignalGuard
    from .checks import check_built, check_record_memory

    config = _config_from_args(args)
    plant, ctrl, steps = build(config)  # validates everything before a file is touched
    check_built(plant, ctrl, config.filter_options)
    check_record_memory(steps, ctrl.B, plant.n, plant.m, exact=config.record_exact
                        and plant.has_exact, force=args.force)  # fmt: skip
    out = Path(args.out)
    prepare_out(out, overwrite=args.overwrite)
    # signals that arrive after the run (while the record is written) wait for the save
    with SignalGuard(armed=False) as guard:
        progress = False if args.quiet else None
        result = run(config, progress=progress, built=(plant, ctrl, steps))
        summary = result.summary(plant, optimum=plant.has_exact and result.n_episodes <= 10)
        if result.n_steps and not _save_run(result, summary, out):
            return EXIT_RUN_ERROR
    signame = result.meta.get("signal")
    if result.n_steps:
        print(summary)
        print(f"wrote {', '.join(str(out / f) for f in RUN_FILES)}")
    if signame is not None or guard.received is not None:
        signum = int(signal.Signals[signame]) if signame else guard.received
        kept = "they are saved" if result.n_steps else "nothing was run or written"
        print(
            f"cbf-tune run: interrupted by {signal.Signals(signum).name} after "
            f"{result.n_steps} completed step(s); {kept}",
            file=sys.stderr,
        )
        return 128 + signum
    if result.error:
        print(f"cbf-tune run: error: {result.error}", file=sys.stderr)
        return EXIT_RUN_ERROR
    return EXIT_OK


def _save_run(result: Any, summary: Any, out: Path) -> bool:
    """Write the run's files into ``out``; if the record cannot be written there, write it
    to a fallback file (named in the error) so no completed step is lost. True: all written."""
    from ..runs import figures

    try:
        result.save(out / "record.nc")
    except RecordError as exc:
        rescue = Path(tempfile.gettempdir()) / (
            f"cbf-tune-rescue-{os.getpid()}-{datetime.now(UTC):%Y%m%d-%H%M%S}.nc"
        )
        try:
            result.save(rescue)
        except RecordError as again:
            print(f"cbf-tune run: error: {exc}; the fallback failed too: {again}",
                  file=sys.stderr)  # fmt: skip
        else:
            print(f"cbf-tune run: error: {exc}; the {result.n_steps} completed step(s) are "
                  f"saved in {rescue} instead", file=sys.stderr)  # fmt: skip
        return False
    write_text_atomic(out / "summary.txt", str(summary) + "\n")
    write_text_atomic(out / "config.json", json.dumps(result.config, indent=2) + "\n")
    figures.save(figures.plot_run(result), out / "run")
    return True


def cmd_plot(args: argparse.Namespace) -> int:
    from ..runs import figures
    from ..runs.bounded import load_bounded
    from ..sweep import cli as sweep_cli
    from ..sweep.store import is_sweep

    if Path(args.record).is_dir() and is_sweep(args.record):
        return sweep_cli.cmd_plot_sweep(args)
    if args.out is not None and not args.out.strip():
        raise ConfigError("--out is empty; give a file name (PNG and PDF are written)")
    out = Path(args.out) if args.out else Path(args.record).with_suffix("")
    if out.is_dir():  # a folder: the figure goes inside it, named after the record
        out = out / Path(args.record).stem
    _writable_dir(out.parent, "the folder of --out")
    # checked, and a damaged file cannot hang the parse; a sweep.nc is told apart there too
    res = load_bounded(args.record, other=is_sweep)
    if res is None:
        return sweep_cli.cmd_plot_sweep(args)
    sweep_cli.check_options(args)
    fig = (figures.plot_machine_run if figures.is_machine_run(res) else figures.plot_run)(res)
    files = figures.save(fig, out)
    print("wrote " + ", ".join(str(f) for f in files))
    return EXIT_OK


def cmd_teach(args: argparse.Namespace) -> int:
    if args.serve:
        return _serve_teach(args)
    if args.config:
        return _teach_config(args)
    if args.plant is None:
        raise ConfigError(
            "name a plant (cbf-tune teach quadratic), or add --serve for the interactive page"
        )
    from ..plant_api.registry import make_plant
    from ..runs import figures
    from ..runs.runner import RunConfig, run
    from ..runs.schema import H_MEASURED

    plant = make_plant(args.plant)
    if plant.n != 2:
        raise ConfigError(
            f"teach draws a 2-knob plant; {plant.name!r} has {plant.n} knobs. Choose "
            f"quadratic, nonconvex or two_constraints"
        )
    _writable_dir(Path(args.out).parent, "the folder of --out")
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
            f"{label:>13}: J {e.J_start:.4g} -> {e.J_end:.4g}, min h {H_MEASURED} "
            f"{e.h_min:.4f}, steps with h<0 ({H_MEASURED}): {e.steps_unsafe}"
        )
    print("wrote " + ", ".join(str(f) for f in files))
    return EXIT_OK


def _teach_config(args: argparse.Namespace) -> int:
    """The teaching page's picture of an exported run config (its Export PNG, redrawn)."""
    from ..teach.export import lesson_png
    from ..teach.lesson import Settings, compute

    if args.plant or args.set or args.steps:
        raise ConfigError(
            "--config draws the exported run as it is: drop the plant, --set, --steps"
        )
    out = Path(args.out)
    _writable_dir(out.parent, "the folder of --out")
    lesson = compute(Settings.load(args.config))
    tmp = out.with_name(out.name + ".part")
    try:
        tmp.write_bytes(lesson_png(lesson))
        os.replace(tmp, out)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        raise RecordError(f"cannot write {out}: {exc}") from exc
    print(f"wrote {out}")
    return EXIT_OK


def _serve_teach(args: argparse.Namespace) -> int:
    from ..errors import UnknownOptionError
    from ..teach import PAGE_STEPS, Settings, serve

    params = parse_pairs(args.set, "--set")
    sliders = ("c", "k", "a", "omega_f", "m_plus", "warmup_steps")
    bad = sorted(set(params) - set(sliders))
    if bad:
        raise UnknownOptionError(
            f"the page's sliders set {', '.join(sliders)}; --set {', '.join(bad)} is not one "
            f"of them (dt and the dither frequencies stay the plant's)"
        )
    if args.port is not None and not 0 <= args.port <= 65535:
        raise ConfigError(f"--port must be 0 (any free port) or 1..65535, got {args.port}")
    if args.config:
        settings = Settings.load(args.config)
    else:
        settings = Settings.for_plant(
            args.plant or "quadratic", steps=args.steps or PAGE_STEPS, **params
        )
    serve(settings, address=args.address, port=args.port or 0, open_browser=not args.no_open)
    return EXIT_OK


def cmd_crosscheck(args: argparse.Namespace) -> int:
    import numpy as np

    from ..filters import cross_check, random_states

    states = integer("--states", args.states, minimum=1, error=ConfigError)
    n = integer("--n", args.n, minimum=1, error=ConfigError)
    c = number("--c", args.c, positive=True, fix="c is the CBF rate > 0", error=ConfigError)
    m_plus = number("--m-plus", args.m_plus, positive=True, error=ConfigError)
    if args.record:
        from ..runs.bounded import load_bounded

        res = load_bounded(args.record)
        if res.G_h.shape[2] != 1:
            raise ConfigError(
                f"{args.record} has {res.G_h.shape[2]} safety metrics; the closed form (the "
                f"reference) handles one"
            )
        evaluated = res.filter_status != 3  # WARMUP: the filter was not evaluated
        G_J = res.G_J[evaluated]
        G_h = res.G_h[evaluated][:, 0, :]
        eta = res.eta_h[evaluated][:, 0]
        if G_J.shape[0] > states:
            pick = np.random.default_rng(args.seed).choice(G_J.shape[0], states, replace=False)
            G_J, G_h, eta = G_J[pick], G_h[pick], eta[pick]
        es = res.meta.get("es_params", {})
        c, m_plus = float(es.get("c", c)), float(es.get("m_plus", m_plus))
        print(f"{G_J.shape[0]} states visited by {args.record} (after warm-up), c = {c:g}")
        rep = cross_check(G_J, G_h, eta, c=c, m_plus=m_plus)
    else:
        rep = cross_check(*random_states(n, states, rng=args.seed), c=c, m_plus=m_plus)
    print(rep)
    return EXIT_OK


def cmd_check_plant(args: argparse.Namespace) -> int:
    from ..plant_api.conformance import check_plant
    from ..plant_api.registry import make_plant

    rep = check_plant(make_plant(args.plant), raise_on_failure=False)
    print(rep)
    return EXIT_OK if rep.ok else EXIT_RUN_ERROR


# ------------------------------------------------------- registered commands
#: Entry-point group of further ``cbf-tune`` subcommands: ``name = "module:add"``, with
#: ``add(subparsers, formatter_class)``. The studies' ``reproduce`` registers this way (as
#: plants do in ``cbf_tune.plants``), so the library and its CLI import without the studies.
COMMANDS_GROUP = "cbf_tune.commands"
#: The repository's own entries, used when the installed metadata predates the group.
_BUILTIN_COMMANDS = {"reproduce": "cbf_tune.comparisons.cli:add_reproduce_command"}


def add_registered_commands(sub: Any, formatter_class: type[argparse.HelpFormatter]) -> None:
    """Add the subcommands registered under :data:`COMMANDS_GROUP` (skipping any whose
    package is not installed)."""
    from importlib import metadata, util

    found = {ep.name: ep for ep in metadata.entry_points(group=COMMANDS_GROUP)}
    for name, spec in _BUILTIN_COMMANDS.items():
        module = spec.split(":")[0]
        if name not in found and util.find_spec(module.rsplit(".", 1)[0]) is not None:
            found[name] = metadata.EntryPoint(name, spec, COMMANDS_GROUP)
    for name in sorted(found):
        try:
            add = found[name].load()
        except ImportError as exc:  # its package is not installed: no such command
            log.debug("cbf-tune %s is not available: %s", name, exc)
            continue
        add(sub, formatter_class)


# ------------------------------------------------------------------ parser
RUN_EXAMPLES = """examples:
  cbf-tune run quadratic --out runs/quad
  cbf-tune run prad --algo classical --steps 2500 --out runs/prad-classical
  cbf-tune run prad --episodes 100 --start random --spread 0.2 --no-exact --out runs/prad100
  cbf-tune run lebt --set c=0.5 --set k=0.05 --out runs/lebt-c05
  cbf-tune run lebt --algo penalty --set penalty=0.0007 --out runs/lebt-w
  cbf-tune run two_constraints --filter qp --solver daqp --out runs/two
  cbf-tune run steering --filter qp --respect-bounds --filter-option max_step=0.02 --out runs/steer
  cbf-tune design steering --theta0=-0.1133,0.4966,0.2144 --out gains.toml
  cbf-tune run steering --config gains.toml --theta0=-0.1133,0.4966,0.2144 --out runs/designed
  cbf-tune run --config run.toml            (keys: plant, algo, filter, solver, steps, episodes,
                                             seed, start, spread, scaling, [params],
                                             [plant_options], [es], [scaling], ...)

gains: the recommended way is cbf-tune design PLANT --out gains.toml (the margins it meets
are printed), then --config gains.toml: its [es] table sets algo and the gains, in the
scaled units of its [scaling] table. Without it: the paper's parameters for that plant, in
its raw units (cbf-tune plants lists them); --set overrides one ES parameter (dt, a, k,
omega_f, omegas, c, m_plus, warmup_steps, penalty; newton also omega_h, omega_r,
curvature_floor, max_condition, curvature_cap, hessian0).
--scaling bounds: run in scaled units u = (θ − centre)/(half range) per knob.
writes DIR/record.nc (NetCDF), DIR/run.png and run.pdf, DIR/summary.txt, DIR/config.json;
DIR is checked before the run, and a DIR holding an earlier run needs --overwrite.
exit status: 0 done; 1 the run stopped on an error (the completed steps are written);
2 bad usage (nothing is run or written); 130 / 143 interrupted by SIGINT / SIGTERM (the
completed steps are written, config.json has steps = the completed steps)."""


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

    add_own_commands(
        sub,
        _Formatter,
        {
            "plants": cmd_plants,
            "run": cmd_run,
            "plot": cmd_plot,
            "teach": cmd_teach,
            "crosscheck": cmd_crosscheck,
            "check-plant": cmd_check_plant,
        },
        RUN_EXAMPLES,
    )
    add_design_command(sub, _Formatter)
    add_registered_commands(sub, _Formatter)
    add_epics_commands(sub, _Formatter)
    add_sweep_command(sub, _Formatter)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """The ``cbf-tune`` command: SIGINT and SIGTERM are owned from this line to the last
    (:mod:`cbf_tune.signals`: a signal before a run's own guard is armed is handed on to
    it, so the run stops before its first step; one at start-up exits 128 + signal)."""
    from ..signals import RunInterrupted, SignalGuard

    guard = SignalGuard()
    old_hook = sys.unraisablehook
    sys.unraisablehook = _unraisable  # a library's noisy __del__ is not printed as a traceback
    try:
        with guard:
            return _main(argv)
    except RunInterrupted as exc:
        print(f"cbf-tune: interrupted by {signal.Signals(exc.signum).name}", file=sys.stderr)
        return 128 + exc.signum
    except KeyboardInterrupt:
        print("cbf-tune: interrupted", file=sys.stderr)
        return 128 + (guard.received or signal.SIGINT)
    finally:
        sys.unraisablehook = old_hook


def _unraisable(u: Any) -> None:
    """An exception Python could not raise (in a ``__del__``, e.g. h5netcdf closing a file
    it failed to open): logged at debug level (-vv), not printed as "Exception ignored"."""
    log.debug("ignored %s in %r: %s", type(u.exc_value).__name__, u.object, u.exc_value)


def _main(argv: Sequence[str] | None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    level = logging.WARNING - 10 * min(args.verbose, 2)
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s")
    try:
        return int(args.func(args) or 0)
    except CBFTuneError as exc:
        print(f"cbf-tune {args.command}: error: {exc}", file=sys.stderr)
        usage = (ConfigError, ValueError, TypeError, LookupError, ImportError)
        if isinstance(exc, RecordError) and args.command in _READS_RECORDS:
            return EXIT_USAGE  # the record given on the command line cannot be read
        return EXIT_USAGE if isinstance(exc, usage) else EXIT_RUN_ERROR
    except KeyboardInterrupt:
        raise
    except Exception as exc:  # a bug: one line here, the traceback with -vv
        log.debug("traceback", exc_info=True)
        print(
            f"cbf-tune {args.command}: internal error: {type(exc).__name__}: {exc} (this is a "
            f"bug in cbf_tune or in a plant; run with -vv for the traceback)",
            file=sys.stderr,
        )
        return EXIT_RUN_ERROR


#: Commands whose RecordError means the record named on the command line is unreadable.
_READS_RECORDS = ("plot", "crosscheck")


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
