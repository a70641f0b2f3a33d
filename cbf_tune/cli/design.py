"""``cbf-tune design``: gains from a model, or from a probe of a machine without one.

``cbf_tune.cli`` calls :func:`add_design_command`. Both ways print the margin table
(:meth:`~cbf_tune.design.GainDesign.table`) and, with ``--out``, write an ``[es]`` and a
``[scaling]`` table (:func:`design_file`) that ``cbf-tune run --config`` and ``cbf-tune
tune --config`` read as they are. Nothing designed is applied to a machine: a probe ends
rolled back, and only ``cbf-tune tune`` with the written file uses the gains.
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import shlex
import sys
from datetime import UTC, datetime
from pathlib import Path
from typing import TYPE_CHECKING, Any

from ..errors import ConfigError
from ..validation import parse_pairs, reject_unknown

if TYPE_CHECKING:
    import numpy as np

__all__ = [
    "DESIGN_EPILOG",
    "add_design_command",
    "cmd_design",
    "design_file",
    "limits_from",
    "machine_a_max",
]

log = logging.getLogger(__name__)

DESIGN_EPILOG = """examples:
  cbf-tune design prad                          from the model at the plant's default start
  cbf-tune design prad --start random --episodes 100 --spread 0.2 --seed 0 --out prad.toml
  cbf-tune design steering --theta0=-0.1133,0.4966,0.2144 --goal -1.75 \\
      --limit dip=0.5 --limit h_floor=-1.75 --limit omega_max=1.75 --limit J_noise=0.01 \\
      --out steering-gains.toml       (the gains of cbf_tune/epics/examples/steering.toml)
  cbf-tune run steering --config steering-gains.toml --theta0=-0.1133,0.4966,0.2144
  cbf-tune design --config machine.toml --probe 500 --goal -1.75 --limit dip=0.5 \\
      --out gains.toml                 a machine without a model: probe, design, roll back
  cbf-tune tune --config machine.toml --config gains.toml      then tune with the gains

from a model (PLANT): the margins of the rules (cbf_tune.design.rules) at the starts and
along the averaged loop's path to IPOPT's constrained optimum, the fastest candidate kept
(checked by the real controller on the noise-free model). Then a validation on starts it
did not design on (cbf_tune.design.validate): --validate N starts (100; one design start:
20 noise seeds there) from the same spread with another seed (--validate-seed, default
--seed + 1000), a fifth of them unsafe, run as run --config runs the file, with the
plant's noise; its row: episodes ending safe, safe starts measuring h < -0.02 at an applied
setting, worst h, steps to the goal (with their interval), runaways.

--limit sets a stated margin
(DesignLimits: euler, separation, speed, barrier_damping, dip, h_floor, J_noise, a_max,
omega_dt, omega_max, min_gamma, ripple, settle, m_plus_factor, snr_h, hessian_ripple), in
scaled units; --goal is the raw J the predicted steps count to.

from a probe (--config machine.toml --probe N): the machine is dithered around its current
setting with k = 0 in two stages (a small one sizes the second), inside the bounds, the
step limits and the h floor, with the tuner's checks, holds, stop and rollback and its own
journals (--journal X.jsonl: X-1.jsonl, X-2.jsonl); ∇J, ∇h, the Hessian (second-harmonic
demodulation) and the noise are estimated, the same rules run on the local quadratic
model, and the machine is rolled back. Defaults for a probe: h_floor = the config's floor
+ 4σ_h (measured), omega_max = the config's fastest ω, speed = 1 (a probe sees ∇h at θ₀
only; half the model default keeps θ̂ slow enough for the barrier's estimate), a_max =
the largest a whose dither takes at most half of each knob's max_step and of its room to
the bounds (so tune accepts the file). The probe's curvature is used only where its
interval (± 2 se) excludes 0, else the first-order rules (said in a note); Newton gets a
positive-definite P or is refused (exit 1, nothing written); the predicted steps carry an
interval (64 noisy runs on models drawn from the probe's errors). Without [es] in the
config, give --dt SECONDS: the probe sizes its own dither from the step limits and the
bounds.

gains are in scaled units θ = ref + scale·u (default: half each bound range; the machine's
[scaling] and scale keys, or --scale). Units: every --limit in scaled units of J and h
(J_scale = h_scale = 1 unless --J-scale/--h-scale).
exit status: 0 designed (and written), every margin and the validation hold; 1 written
but a margin or the validation fails (the output says which margin to relax), or the probe
stopped or refused Newton (rolled back, nothing written); 2 bad input (nothing run or
written)."""


def limits_from(pairs: list[str] | None, **defaults: Any) -> Any:
    """:class:`~cbf_tune.design.rules.DesignLimits` from ``--limit KEY=VALUE`` over ``defaults``."""
    from ..design.rules import DesignLimits

    given = parse_pairs(pairs, "--limit")
    names = [f.name for f in dataclasses.fields(DesignLimits)]
    reject_unknown("design limit (--limit)", given, names, error=ConfigError)
    return DesignLimits(**{**defaults, **given})


#: The speed margin of a probe design (the model design's default is 2). A probe sees ∇h
#: at θ₀ only; on the steering soft IOC from the unsafe start, speed 2 moved θ̂ faster than
#: the low-passed η_h follows h: the filter kept correcting after h had crossed 0 (h
#: overshot to +0.5, I_b fell back from −1.72 to −1.06 mA), and the goal held only from
#: step 134–150 or not in 150 steps (3 IOC seeds); with 1 it held from step 58 (seed 0).
PROBE_SPEED = 1.0

#: Share of a machine's step limit (and of the room to its bounds) the designed dither may
#: take; the rest is left for θ̂ to move.
DITHER_SHARE = 0.5


def machine_a_max(cfg: Any, theta0: np.ndarray, scaling: Any, limits: Any) -> float:
    """The largest designed a [scaled units] whose dither fits the machine with room to spare.

    At the fastest frequency the design may choose, ω_top = min(omega_dt/dt, omega_max), the
    dither changes a setpoint by up to 2a·s_i·sin(ω_top·dt/2) per step: that must stay within
    :data:`DITHER_SHARE` of each knob's ``max_step``, and a·s_i within that share of the room
    from θ₀ to the nearer bound. Without this cap, ``cbf-tune tune`` would refuse the file
    (the dither alone would leave θ̂ no step to move).
    """
    import numpy as np

    dt = float(cfg.es.dt)
    w_top = limits.omega_dt / dt
    if limits.omega_max is not None:
        w_top = min(w_top, float(limits.omega_max))
    s = np.asarray(scaling.s, dtype=float)
    per_step = 2.0 * s * abs(np.sin(w_top * dt / 2.0))
    room = np.minimum(theta0 - cfg.lower, cfg.upper - theta0) / s
    return float(DITHER_SHARE * min(np.min(cfg.max_step / per_step), np.min(room)))


def design_file(design: Any, header: list[str]) -> str:
    """A gain file: comments (how it was made, the margin table), ``[es]``, ``[scaling]``."""
    from .._version import __version__

    stamp = datetime.now(UTC).isoformat(timespec="seconds")
    lines = [*header, f"# cbf_tune {__version__}, {stamp}; the margin table:"]
    lines += ["#   " + row for row in design.table().splitlines()]
    return "\n".join(lines) + "\n\n" + design.to_toml()


def _check_out(out: str | None, overwrite: bool) -> Path | None:
    if out is None:
        return None
    path = Path(out)
    if path.is_dir():
        raise ConfigError(f"--out {path} is a directory; give a file name such as gains.toml")
    if path.exists() and not overwrite:
        raise ConfigError(f"--out {path} exists; choose another name or pass --overwrite")
    if not path.parent.exists():
        raise ConfigError(f"the folder of --out {path} does not exist")
    return path


def _command(args: argparse.Namespace) -> str:
    """The command line that reproduces this design (for the file's header)."""
    parts = ["cbf-tune", "design"]
    if args.plant:
        parts.append(args.plant)
    for c in args.config or []:
        parts += ["--config", c]
    flags = (("probe", "--probe"), ("algo", "--algo"), ("start", "--start"),
             ("episodes", "--episodes"), ("spread", "--spread"), ("seed", "--seed"),
             ("goal", "--goal"), ("horizon", "--horizon"), ("J_scale", "--J-scale"),
             ("h_scale", "--h-scale"))  # fmt: skip
    for key, flag in flags:
        v = getattr(args, key, None)
        if v is not None:
            parts += [flag, str(v)]
    for key, flag in (("theta0", "--theta0"), ("scale", "--scale")):
        v = getattr(args, key, None)
        if v is not None:
            parts.append(f"{flag}=" + ",".join(f"{x:g}" for x in v))
    for flag, items in (("--option", args.option), ("--limit", args.limit)):
        for item in items or []:
            parts += [flag, item]
    return " ".join(shlex.quote(p) for p in parts)


def _model_design(args: argparse.Namespace) -> Any:
    import numpy as np

    from ..core.scaling import Scaling
    from ..design.designer import design_from_model
    from ..plant_api.registry import make_plant
    from ..runs.build import starts
    from ..runs.config import RunConfig

    if args.journal or args.probe_amplitude is not None:
        raise ConfigError("--journal and --probe-amplitude are for a probe (--config --probe N)")
    rc = RunConfig(
        plant=args.plant, plant_options=parse_pairs(args.option, "--option"),
        start=args.start or "default", spread=0.2 if args.spread is None else args.spread,
        episodes=args.episodes or 1, seed=0 if args.seed is None else args.seed,
        theta0=args.theta0,
    )  # fmt: skip
    plant = make_plant(rc.plant, **{"seed": rc.seed, **rc.plant_options})
    th0 = np.atleast_2d(starts(plant, rc))
    sc = Scaling.for_plant(
        plant, scale=args.scale, J_scale=args.J_scale or 1.0, h_scale=args.h_scale or 1.0
    )
    newton_h0 = "per-start" if th0.shape[0] == 1 else "mean"  # one hessian0 in the file
    print(f"designing {args.algo} gains for {plant.name!r} from its model at {th0.shape[0]} "
          f"start(s): IPOPT's optimum, then the averaged loop's path (this can take a few "
          f"minutes for a large plant)...", file=sys.stderr, flush=True)  # fmt: skip
    spread = None
    if rc.start == "random" and args.theta0 is None:  # 400 more starts, another seed
        spread = starts(plant, dataclasses.replace(rc, episodes=400, seed=rc.seed + 104729))
    design = design_from_model(
        plant, th0, algo=args.algo, scaling=sc, limits=limits_from(args.limit),
        horizon=args.horizon, J_goal=args.goal, newton_hessian0=newton_h0,
        spread_starts=spread,
    )  # fmt: skip
    design = _validate(args, plant, rc, th0, design, sc)
    print(design.table())
    # the run's floor, not the design's h_floor limit (the dither's floor on unsafe paths)
    floor = default_h_floor(plant, th0)
    head = [
        "# Safe ES gains designed from the model of plant "
        f"{plant.name!r} ({th0.shape[0]} start(s)) by:",
        f"#   {_command(args)}",
        f"# use: cbf-tune run {plant.name} --config THIS_FILE (same start(s))",
        f"# h_floor: a run stops when a measured h < {floor:.4g} (--h-floor overrides)",
        "",
        f"h_floor = {floor!r}",
    ]
    return design, head


def _validate(args, plant, rc, th0, design, sc) -> Any:
    """The design checked on starts it was not designed on (:mod:`cbf_tune.design.validate`)."""
    import numpy as np

    from ..design.validate import SEED_OFFSET, validate_model_design

    single = np.unique(np.atleast_2d(th0), axis=0).shape[0] == 1
    if single:
        at = np.round(np.atleast_2d(th0)[0], 6).tolist()
        print(
            f"note: designed from one start, {at}: the gains are valid only near it; for gains "
            f"that hold over a spread of starts: cbf-tune design {plant.name} --start random "
            f"--episodes N"
        )
    n = args.validate if args.validate is not None else (20 if single else 100)
    if n == 0:
        print("validation: skipped (--validate 0); the gains are checked at the design starts only")
        return design
    seed = rc.seed + SEED_OFFSET if args.validate_seed is None else args.validate_seed
    steps = args.horizon or int(plant.es_defaults.get("steps", 1000))
    v = validate_model_design(
        plant, design, episodes=n, spread=rc.spread, seed=seed, steps=steps, J_goal=args.goal,
        single_start=np.atleast_2d(th0)[0] if single else None, plant_options=rc.plant_options,
        dip=_dip_raw(args, sc),
    )  # fmt: skip
    return dataclasses.replace(design, validation=v, step_interval=v.interval)


def _dip_raw(args: argparse.Namespace, sc: Any) -> float:
    """The design's dip limit in raw units of h (the largest h scale)."""
    import numpy as np

    return float(limits_from(args.limit).dip * np.max(np.atleast_1d(sc.h_scale)))


def _machine_raw(paths: list[str]) -> dict[str, Any]:
    """The merged TOML of machine config files (as :func:`~cbf_tune.epics.load_config`)."""
    from ..epics.config import merged_toml

    return merged_toml(paths)


def _load_for_probe(args: argparse.Namespace) -> tuple[Any, bool]:
    """The machine config to probe, and whether the probe sizes its own dither (no [es])."""
    from ..epics.config import load_config, parse_config
    from ..epics.probe import probe_es_table

    raw = _machine_raw(args.config)
    if "es" in raw:
        if args.dt is not None:
            raise ConfigError("--dt is for a config without [es]; the config's [es] dt is used")
        return load_config(args.config), False
    if args.dt is None:
        raise ConfigError(
            "the config has no [es] table: give the machine's step period, --dt SECONDS (the "
            "probe then sizes its own dither from the step limits and the bounds)"
        )
    n = len(raw.get("parameter", []) or [])
    om = parse_pairs(args.limit, "--limit").get("omega_max")
    raw["es"] = probe_es_table(args.dt, max(n, 1), omega_max=om)
    source = " + ".join(str(p) for p in args.config) + " (no [es]: the probe's own dither)"
    return parse_config(raw, source=source), True


def default_h_floor(plant: Any, theta0: np.ndarray) -> float:
    """The h floor a model design writes for its runs: −10·max(0.1, max|h(θ₀)|) over the
    design's starts (raw h units; over every metric). A run stops, with its record, when a
    measured h falls below it: far below anything the design's starts measure (their
    dither dips included), so it catches an episode running away, not a start. Starts far
    from the design's may need their own ``cbf-tune run --h-floor``."""
    import numpy as np

    h0 = np.asarray(plant.values(theta0)[1], dtype=float)
    return -10.0 * max(0.1, float(np.max(np.abs(h0))))


def _probe_design(args: argparse.Namespace) -> Any:
    import numpy as np

    from ..design.probe import DesignRefused, design_from_probe
    from ..epics.probe import probe_machine
    from ..signals import SignalGuard

    if args.plant:
        raise ConfigError("give either PLANT (a model) or --config with --probe (a machine)")
    for flag, v in (("--start", args.start), ("--theta0", args.theta0),
                    ("--episodes", args.episodes), ("--option", args.option),
                    ("--scale", args.scale)):  # fmt: skip
        if v is not None:
            raise ConfigError(f"{flag} is for a model design; a probe starts where the machine is")
    cfg, own = _load_for_probe(args)
    stamp = datetime.now(UTC).strftime("%Y%m%d-%H%M%S")
    journal = Path(args.journal) if args.journal else Path("runs") / f"probe-{stamp}.jsonl"
    journal.parent.mkdir(parents=True, exist_ok=True)
    limits_from(args.limit)  # a bad --limit is refused before the machine is touched
    print(f"probing {', '.join(cfg.knob_names)} for {args.probe} steps of {cfg.es.dt:g} s "
          f"with k = 0; journals {journal.stem}-1/-2; the machine is rolled back after "
          f"each stage", flush=True)  # fmt: skip
    with SignalGuard(once=False):
        pr = probe_machine(
            cfg, args.probe, journal, first_amplitude=args.probe_amplitude,
            overwrite=args.overwrite, own_dither=own,
        )  # fmt: skip
    est = pr.estimate
    print(est.summary())
    sc = cfg.scaling
    hs = 1.0 if sc is None else float(np.min(sc.h_scale))
    defaults = {
        "h_floor": (cfg.h_floor + 4.0 * float(np.max(est.noise_h))) / hs,
        "omega_max": float(max(cfg.es.omegas)),
        "speed": PROBE_SPEED,
    }
    from ..core.scaling import Scaling

    sc = sc or Scaling.from_bounds(cfg.lower, cfg.upper)
    limits = limits_from(args.limit, **defaults)
    if "a_max" not in parse_pairs(args.limit, "--limit"):
        fit = machine_a_max(cfg, est.theta, sc, limits)
        if not fit > 0:
            raise ConfigError(
                f"no dither fits at θ₀ = {est.theta.tolist()}: a knob is at a bound or its "
                f"max_step is 0; move the machine inside its bounds (nothing was designed)"
            )
        limits = dataclasses.replace(limits, a_max=min(limits.a_max, fit))
    try:
        design = design_from_probe(
            est, lower=cfg.lower, upper=cfg.upper, algo=args.algo, scaling=sc, limits=limits,
            horizon=args.horizon or 1000, J_goal=args.goal, names=cfg.knob_names,
        )  # fmt: skip
    except DesignRefused as exc:
        print(f"cbf-tune design: {exc}; nothing was written", file=sys.stderr)
        return None, []
    print(design.table())
    head = [
        f"# Safe ES gains designed from a probe of {cfg.source} by:",
        f"#   {_command(args)}",
        f"# probe: {args.probe} steps at θ₀ = {np.round(est.theta, 6).tolist()}, "
        f"a = {np.round(pr.amplitudes[1], 6).tolist()} [PV units], ω = "
        f"{np.round(pr.omegas, 4).tolist()} rad/s; lowest measured h {pr.h_min:.4g}; "
        f"journals {pr.journals[0]}, {pr.journals[1]}; the machine was rolled back",
        f"# use: cbf-tune tune --config {cfg.source.split(' + ')[0]} --config THIS_FILE",
    ]
    return design, head


def _drift_design(args: argparse.Namespace) -> int:
    """``--drift-rate``: size k and the dither for tracking (cbf_tune.design.drift)."""
    from ..design.drift import drift_design_from_model
    from ..plant_api.registry import make_plant

    if not args.plant:
        raise ConfigError("--drift-rate designs from a model: name a plant (cbf-tune plants)")
    plant = make_plant(args.plant, **parse_pairs(args.option, "--option"))
    d = drift_design_from_model(
        plant, args.drift_rate, lag=args.drift_lag, max_margin=args.drift_margin
    )
    print(d.summary())
    print(f"  gains: {d.params}")
    return 0 if d.feasible else 1


def cmd_design(args: argparse.Namespace) -> int:
    """``cbf-tune design``: print the margin table, write the gain file (module docstring)."""
    from ..files import write_text_atomic
    from .checks import check_design_args

    check_design_args(args)  # before a plant is built or a machine connected
    if args.drift_rate is not None:
        return _drift_design(args)
    out = _check_out(args.out, args.overwrite)
    if args.probe is not None:
        if not args.config:
            raise ConfigError("--probe N needs --config machine.toml (the machine to probe)")
        design, head = _probe_design(args)
        if design is None:  # refused (the reason is printed); the machine was rolled back
            return 1
    else:
        if not args.plant:
            raise ConfigError(
                "name a plant (cbf-tune design steering: from its model), or probe a machine "
                "(cbf-tune design --config machine.toml --probe 500)"
            )
        if args.config:
            raise ConfigError("--config is for a probe: add --probe N (or drop --config)")
        design, head = _model_design(args)
    if out is not None:
        write_text_atomic(out, design_file(design, head))
        print(f"wrote {out}: [es] algo = {design.algo!r} and [scaling]; nothing was applied")
    failed = [m.name for m in design.margins if not m.ok]
    if failed:
        print(f"cbf-tune design: margins that FAIL: {'; '.join(failed)}", file=sys.stderr)
    v = design.validation
    if v is not None and not v.ok:
        for f in v.failures:
            print(f"cbf-tune design: validation FAILS: {f}", file=sys.stderr)
    return 1 if failed or (v is not None and not v.ok) else 0


def add_design_command(sub: Any, formatter_class: type[argparse.HelpFormatter]) -> None:
    """Add ``cbf-tune design`` to the ``cbf-tune`` subcommands."""
    from ..validation import float_list as floats

    sp = sub.add_parser(
        "design",
        help="design Safe ES gains (margin table, [es] TOML) from a model or a machine probe",
        description="Recommend Safe ES gains (a, k, ω, ω_f, c, M⁺, warm-up) that meet stated "
        "margins, from a plant's model or from a probe (k = 0) of a machine without one; "
        "print each margin (value, limit, pass/fail, which binds) and write an [es] table.",
        formatter_class=formatter_class,
        epilog=DESIGN_EPILOG,
    )
    sp.add_argument("plant", nargs="?", help="plant with a model (cbf-tune plants)")
    sp.add_argument(
        "--algo", choices=["safe", "compensated", "newton"], default="compensated",
        help="controller the gains are for: the paper's Safe ES, Γ-compensated, Newton-based",
    )  # fmt: skip
    sp.add_argument("--start", choices=["default", "random"], help="model: the start(s)")
    sp.add_argument("--theta0", type=floats, metavar="X,Y,...", help="model: an explicit start")
    sp.add_argument("--episodes", type=int, help="model: number of random starts (default 1)")
    sp.add_argument("--spread", type=float, help="model: spread of random starts (0.2)")
    sp.add_argument("--seed", type=int, help="model: seed of the random starts (0)")
    sp.add_argument("--option", action="append", metavar="KEY=VALUE", help="plant option")
    sp.add_argument("--limit", action="append", metavar="KEY=VALUE", help="a stated margin")
    sp.add_argument("--goal", type=float, help="raw J the predicted steps count to")
    sp.add_argument("--horizon", type=int, help="prediction horizon [steps]")
    sp.add_argument("--scale", type=floats, metavar="S1,S2,...", help="model: knob scales")
    sp.add_argument("--J-scale", dest="J_scale", type=float, help="model: scale of J")
    sp.add_argument("--h-scale", dest="h_scale", type=float, help="model: scale of h")
    sp.add_argument("--config", action="append", help="probe: TOML machine config(s), merged")
    sp.add_argument("--probe", type=int, metavar="N", help="probe the machine for N steps")
    sp.add_argument("--probe-amplitude", dest="probe_amplitude", type=float,
                    help="probe: stage-1 amplitude [scaled units] (a fifth of [es] a)")  # fmt: skip
    sp.add_argument("--journal", help="probe: journal name X.jsonl (X-1, X-2 are written)")
    sp.add_argument("--dt", type=float, help="probe: step period [s] of a config without [es]")
    sp.add_argument(
        "--validate", type=int, metavar="N",
        help="model: validation episodes on new starts (100; one start: 20; 0: none)",
    )  # fmt: skip
    sp.add_argument(
        "--validate-seed", dest="validate_seed", type=int,
        help="model: seed of the validation starts and noise (--seed + 1000)",
    )  # fmt: skip
    sp.add_argument("--out", help="write the [es] and [scaling] tables to this TOML file")
    sp.add_argument("--overwrite", action="store_true", help="replace --out (and journals)")
    sp.add_argument(
        "--drift-rate",
        dest="drift_rate",
        type=float,
        metavar="PCT",
        help="model: size k and the dither to track an optimum moving PCT %% of a knob's "
        "range per 1,000 steps; exit 1 if no gains track and stay safe",
    )
    sp.add_argument(
        "--drift-lag",
        dest="drift_lag",
        type=float,
        default=1.0,
        metavar="PCT",
        help="with --drift-rate: the allowed lag, %% of the knob range (1)",
    )
    sp.add_argument(
        "--drift-margin",
        dest="drift_margin",
        type=float,
        default=float("inf"),
        help="with --drift-rate: the largest barrier back-off accepted [h units]",
    )
    sp.set_defaults(func=cmd_design)
