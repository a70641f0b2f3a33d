"""The CLI's validation pass: every command's inputs checked before any connection, file or
allocation.

One set of rules serves every way a value reaches a command — ``--set``, a TOML config,
``--limit``, ``--option`` and ``--filter-option``:

* a number is a real number (not a bool, not a string), finite unless the key allows inf,
  and inside the key's range (:func:`check_number`);
* a flag is ``true``/``false`` (TOML, unquoted; the same on the command line), never a
  truthy string such as ``"no"`` (:func:`check_flag`);
* a list of numbers has the right length and finite entries (:func:`check_vector`);
* the memory the run's record will take is estimated and refused above
  :data:`MEMORY_FRACTION` of the available memory unless ``--force``
  (:func:`check_record_memory`).

Every refusal is a :class:`~cbf_tune.errors.ConfigError` naming the flag or key, the value,
the expected form and the fix (exit status 2, nothing touched).
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping
from typing import Any

import numpy as np

from ..errors import ConfigError

__all__ = [
    "MEMORY_FRACTION",
    "available_memory",
    "check_flag",
    "check_number",
    "check_record_memory",
    "check_vector",
    "record_bytes",
]

#: A run whose record would take more than this fraction of the available memory is
#: refused (``--force`` runs it anyway).
MEMORY_FRACTION = 0.5


def check_number(
    where: str,
    value: Any,
    *,
    low: float | None = None,
    high: float | None = None,
    low_open: bool = False,
    allow_inf: bool = False,
    fix: str = "",
) -> float:
    """``value`` as a float in ``[low, high]`` (``(low, high]`` with ``low_open``); finite
    unless ``allow_inf``. ``where`` names it (``--limit omega_max``, ``[es] c``, ...)."""
    tail = f"; {fix}" if fix else ""
    if isinstance(value, bool) or not isinstance(value, int | float | np.integer | np.floating):
        raise ConfigError(f"{where} must be a number, got {value!r:.60}{tail}")
    x = float(value)
    if math.isnan(x) or (math.isinf(x) and not allow_inf):
        raise ConfigError(f"{where} must be finite, got {value!r}{tail}")
    if low is not None and (x <= low if low_open else x < low):
        rel = ">" if low_open else ">="
        raise ConfigError(f"{where} must be {rel} {low:g}, got {value!r}{tail}")
    if high is not None and x > high:
        raise ConfigError(f"{where} must be <= {high:g}, got {value!r}{tail}")
    return x


def check_flag(where: str, value: Any) -> bool:
    """``value`` as a bool: TOML ``true`` or ``false`` (unquoted, also on the command line:
    ``--filter-option fast=false``). ``"no"``, ``1`` or NaN is refused, never read as True."""
    if isinstance(value, bool | np.bool_):
        return bool(value)
    raise ConfigError(
        f"{where} is a flag: give true or false (unquoted), got {value!r:.60}; a string such "
        f"as no, or a number, is not read as a flag"
    )


def check_vector(where: str, value: Any, n: int | None = None) -> np.ndarray:
    """``value`` as a 1-D float array of ``n`` finite numbers (any length if ``n`` is None)."""
    items = list(value) if isinstance(value, list | tuple | np.ndarray) else None
    if items is None or any(
        isinstance(v, bool) or not isinstance(v, int | float | np.integer | np.floating)
        for v in items
    ):
        raise ConfigError(f"{where} must be a list of numbers, got {value!r:.60}")
    arr = np.asarray(items, dtype=float)
    if not np.all(np.isfinite(arr)):
        raise ConfigError(f"{where} must hold finite numbers, got {value!r:.60}")
    if n is not None and arr.size != n:
        raise ConfigError(f"{where} must hold {n} numbers (one per knob), got {arr.size}")
    return arr


def check_table(where: str, table: Any) -> Mapping[str, Any]:
    """A TOML table (a mapping with string keys)."""
    if not isinstance(table, Mapping) or not all(isinstance(k, str) for k in table):
        raise ConfigError(f"{where} must be a table of KEY = VALUE, got {table!r:.60}")
    return table


# ---------------------------------------------------------------- memory
def record_bytes(steps: int, B: int, n: int, m: int, *, exact: bool) -> int:
    """Bytes of the per-step arrays :func:`cbf_tune.runs.schema.allocate` makes for a run."""
    from ..runs.schema import SCHEMA, STEP_ARRAYS

    sizes = {"episode": B, "knob": n, "constraint": m}
    total = steps * 8  # t
    for name in STEP_ARRAYS:
        spec = SCHEMA[name]
        if spec.optional and not exact:
            continue
        total += steps * math.prod(sizes[d] for d in spec.dims) * np.dtype(spec.dtype).itemsize
    return int(total)


def available_memory() -> int | None:
    """Available memory in bytes (Linux ``MemAvailable``, else free pages), None if unknown."""
    try:
        with open("/proc/meminfo", encoding="ascii") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    try:
        return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError, AttributeError):
        return None


def check_record_memory(
    steps: int, B: int, n: int, m: int, *, exact: bool, force: bool = False
) -> int:
    """Refuse a run whose record would take more than :data:`MEMORY_FRACTION` of the
    available memory (unless ``force``); return the estimate in bytes."""
    need = record_bytes(steps, B, n, m, exact=exact)
    have = available_memory()
    if not force and have is not None and need > MEMORY_FRACTION * have:
        raise ConfigError(
            f"the record of {steps} step(s) x {B} episode(s) would take {need / 2**30:.3g} GiB, "
            f"more than {MEMORY_FRACTION:.0%} of the {have / 2**30:.3g} GiB available; run "
            f"fewer --steps or --episodes (or --no-exact), or pass --force to run it anyway"
        )
    return need


# ---------------------------------------------------------------- cbf-tune run
#: ``filter_options`` rules: flags, positive numbers, per-knob vectors.
_FILTER_FLAGS = ("m_plus_cap", "fast")
_FILTER_POSITIVE = ("m_plus", "slack_weight", "feasibility_tol", "optimality_tol")
_FILTER_VECTORS = ("lower", "upper", "max_step")
_ON_INFEASIBLE = ("slack", "hold", "raise")


def check_filter_options(opts: Mapping[str, Any], *, n: int | None = None) -> None:
    """The values of ``filter_options`` (``--filter-option``, ``[filter_options]``): flags
    are booleans, tolerances and weights finite > 0, bounds and ``max_step`` a number or
    ``n`` numbers (``max_step`` > 0)."""
    check_table("filter_options", opts)
    for key, v in opts.items():
        where = f"filter option {key}"
        if v is None:
            continue
        if key in _FILTER_FLAGS:
            check_flag(where, v)
        elif key in _FILTER_POSITIVE:
            check_number(where, v, low=0.0, low_open=True)
        elif key in _FILTER_VECTORS:
            arr = (
                np.array([check_number(where, v)])
                if not isinstance(v, list | tuple)
                else check_vector(where, v, n)
            )
            if key == "max_step" and not (arr > 0).all():
                raise ConfigError(f"{where} must be > 0 (per knob), got {v!r}")
        elif key == "on_infeasible" and v not in _ON_INFEASIBLE:
            raise ConfigError(f"{where} must be one of {', '.join(_ON_INFEASIBLE)}, got {v!r}")
        elif key == "solver_options":
            check_table(where, v)


def check_theta0(value: Any) -> None:
    """``theta0``: a list of numbers, or a list of equally long lists of numbers."""
    if value is None:
        return
    if (
        isinstance(value, list | tuple)
        and value
        and all(isinstance(r, list | tuple) for r in value)
    ):
        lengths = {len(r) for r in value}
        if len(lengths) != 1:
            raise ConfigError(
                f"theta0 lists starts of different lengths {sorted(lengths)}; give one list "
                f"of n numbers per start, all of the same length"
            )
        for i, r in enumerate(value):
            check_vector(f"theta0[{i}]", r)
    else:
        check_vector("theta0", value)


def check_run_mapping(base: Mapping[str, Any]) -> None:
    """The merged run options (TOML files, then flags) before a :class:`RunConfig` is made."""
    check_theta0(base.get("theta0"))
    if isinstance(base.get("filter_options"), Mapping):
        check_filter_options(base["filter_options"])
    for key in ("goal", "h_floor"):
        if base.get(key) is not None:
            check_number(key, base[key])


def check_built(plant: Any, ctrl: Any, filter_options: Mapping[str, Any]) -> None:
    """What needs the plant: per-knob filter options of the plant's length, and a start
    whose dither stays inside the bounds (else the run would fail at step 0)."""
    check_filter_options(filter_options, n=plant.n)
    if getattr(plant, "out_of_bounds", "raise") != "raise":
        return
    a = np.asarray(ctrl.params.amplitudes(plant.n), dtype=float)
    sc = getattr(ctrl, "scaling", None)
    if sc is not None:
        a = a * np.asarray(sc.s, dtype=float)
    th = np.atleast_2d(np.asarray(ctrl.theta_hat, dtype=float))
    lo, hi = np.asarray(plant.lower, dtype=float), np.asarray(plant.upper, dtype=float)
    bad = (th - a < lo) | (th + a > hi)
    if bad.any():
        ep, j = (int(x) for x in np.argwhere(bad)[0])
        raise ConfigError(
            f"the start θ̂₀[{ep}] = {th[ep].tolist()} leaves no room for the dither a = "
            f"{a[j]:.4g} of knob {plant.knob_names[j]} inside its bounds [{lo[j]:g}, "
            f"{hi[j]:g}] (the first step would be out of bounds); start at least a inside "
            f"the bounds"
        )


# ---------------------------------------------------------------- cbf-tune design
#: The longest prediction horizon [steps] ``design --horizon`` takes (the averaged loop is
#: simulated step by step over it: 10⁷ steps are minutes, 10¹² would never end).
MAX_HORIZON = 10_000_000

#: ``--limit`` rules (:class:`~cbf_tune.design.rules.DesignLimits`, scaled units):
#: name -> (low, low_open, high, allow_inf). h_floor may be −inf (no floor), never +inf.
LIMIT_RULES: dict[str, tuple[float | None, bool, float | None, bool]] = {
    "euler": (0.0, True, 1.0, False),
    "separation": (0.0, True, None, False),
    "speed": (0.0, True, None, False),
    "barrier_damping": (0.0, True, None, False),
    "dip": (0.0, True, None, False),
    "h_floor": (None, False, None, True),
    "J_noise": (0.0, True, None, False),
    "a_max": (0.0, True, None, False),
    "omega_dt": (0.0, True, math.pi / 2, False),
    "omega_max": (0.0, True, None, False),
    "min_gamma": (0.0, True, 1.0, False),
    "ripple": (0.0, True, None, False),
    "settle": (0.0, True, 1.0, False),
    "m_plus_factor": (0.0, True, None, False),
    "snr_h": (0.0, True, None, False),
    "hessian_ripple": (0.0, True, None, False),
}


def check_limits(given: Mapping[str, Any]) -> None:
    """``--limit KEY=VALUE`` values by :data:`LIMIT_RULES` (unknown keys are left to
    :func:`~cbf_tune.cli.design.limits_from`, which lists the valid ones)."""
    for key, v in given.items():
        if key not in LIMIT_RULES:
            continue
        low, low_open, high, allow_inf = LIMIT_RULES[key]
        where = f"--limit {key}"
        if key == "h_floor" and isinstance(v, int | float) and v == math.inf:
            raise ConfigError(f"{where} must be finite or -inf (no floor), got {v!r}")
        check_number(where, v, low=low, low_open=low_open, high=high, allow_inf=allow_inf)


def check_design_args(args: Any) -> None:
    """``cbf-tune design``'s flags, before a plant is built or a machine connected."""
    from ..validation import parse_pairs

    check_limits(parse_pairs(args.limit, "--limit"))
    if args.goal is not None:
        check_number("--goal", args.goal, fix="the raw J the predicted steps count to")
    if args.horizon is not None:
        h = args.horizon
        if not 1 <= h <= MAX_HORIZON:
            raise ConfigError(f"--horizon must be 1..{MAX_HORIZON} steps, got {h}")
    for flag, v in (("--J-scale", args.J_scale), ("--h-scale", args.h_scale)):
        if v is not None:
            check_number(flag, v, low=0.0, low_open=True, fix="a scale is > 0")
    if args.episodes is not None and args.episodes < 1:
        raise ConfigError(f"--episodes must be >= 1, got {args.episodes}")
    if args.spread is not None:
        check_number("--spread", args.spread, low=0.0)
    if args.probe is not None and args.probe < 1:
        raise ConfigError(f"--probe must be a number of steps >= 1, got {args.probe}")
    if args.probe_amplitude is not None:
        check_number(
            "--probe-amplitude", args.probe_amplitude, low=0.0, low_open=True,
            fix="the stage-1 dither amplitude in the config's scaled units",
        )  # fmt: skip
    for flag, v in (("--theta0", args.theta0), ("--scale", args.scale)):
        if v is not None:
            arr = check_vector(flag, v)
            if flag == "--scale" and not (arr > 0).all():
                raise ConfigError(f"--scale must be > 0 per knob, got {v}")


# ---------------------------------------------------------------- tune, restore, ioc
def check_journal_path(journal: Any, *, overwrite: bool, flag: str = "--journal") -> None:
    """A journal to write: a ``.jsonl`` name in a writable folder, new unless ``overwrite``."""
    from pathlib import Path

    path = Path(journal)
    if path.suffix != ".jsonl":
        raise ConfigError(f"{flag} {path}: a journal is a .jsonl file; name it e.g. run.jsonl")
    if path.is_dir():
        raise ConfigError(f"{flag} {path} is a directory; give a file name such as run.jsonl")
    if path.exists() and not overwrite:
        raise ConfigError(
            f"{flag} {path} exists (an earlier run's journal); choose a new name, or pass "
            f"--overwrite to replace it"
        )
    import tempfile

    try:  # the folder is made now (the journal's first line comes after the connection)
        path.parent.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=path.parent):
            pass
    except OSError as exc:
        raise ConfigError(
            f"{flag} {path}: cannot write into its folder {path.parent} ({exc.strerror}); "
            f"choose another"
        ) from None


def check_tune_args(args: Any) -> None:
    """``cbf-tune tune``'s flags, before the machine is connected."""
    if args.steps is not None and args.steps < 1:
        raise ConfigError(f"--steps must be >= 1, got {args.steps}")
    if args.journal is not None:
        check_journal_path(args.journal, overwrite=args.overwrite)


def check_pause(pause: Any) -> None:
    """``restore --pause``: seconds between ramp increments, finite, 0..3600."""
    if pause is not None:
        check_number("--pause", pause, low=0.0, high=3600.0, fix="seconds between increments")


def check_ioc_args(args: Any) -> tuple[list[str], int | None]:
    """``cbf-tune ioc``: the interfaces and port (valid, and the TCP port free on each
    interface: a second IOC on a held port would share its UDP searches and answer on a
    random TCP port, so reads would alternate between the two) and the write log writable.
    Returns (interfaces, port)."""
    import ipaddress
    import socket

    interfaces = args.interface or ["127.0.0.1"]
    for addr in interfaces:
        try:
            ipaddress.ip_address(addr)
        except ValueError:
            raise ConfigError(
                f"--interface {addr!r} is not an IP address (e.g. 127.0.0.1, or 0.0.0.0 for all)"
            ) from None
    port = args.port
    env = os.environ.get("EPICS_CA_SERVER_PORT")
    where = "--port"
    if port is None and env is not None and getattr(args, "protocol", "ca") != "pva":
        where = "EPICS_CA_SERVER_PORT"
        try:
            port = int(env)
        except ValueError:
            raise ConfigError(f"EPICS_CA_SERVER_PORT = {env!r} is not a port number") from None
    if port is not None and not 0 <= port <= 65535:
        raise ConfigError(f"{where} must be 0..65535, got {port}")
    for addr in interfaces if port else []:
        family = socket.AF_INET6 if ":" in addr else socket.AF_INET
        with socket.socket(family, socket.SOCK_STREAM) as sock:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            try:
                sock.bind((addr, port))
            except OSError as exc:
                raise ConfigError(
                    f"cannot serve on {addr} port {port}: {exc.strerror} (another IOC holds "
                    f"it?); choose another --port, or stop the other server"
                ) from None
    if args.write_log:
        try:
            with open(args.write_log, "a", encoding="utf-8"):
                pass
        except OSError as exc:
            raise ConfigError(f"--write-log {args.write_log}: cannot write it ({exc})") from None
    return interfaces, port


def check_ioc_aliases(args: Any, ioc: Any) -> None:
    """No ``--alias`` channel of ``cbf-tune ioc`` is another PV of the IOC."""
    from ..validation import parse_pairs

    aliases = parse_pairs(args.alias, "--alias")
    if aliases:
        # the PV names that are not signals (setpoints, readbacks, FAULT, ...), and the
        # channels of the signals not renamed: an alias may take none of them
        signal_pvs = {ioc.pv(ch) for ch in ioc.channels.values()}
        taken = {p for p in ioc.pvdb if p not in signal_pvs}
        counts: dict[str, int] = {}
        for ch in ioc.channels.values():
            counts[ch] = counts.get(ch, 0) + 1
        base = type(ioc)(args.plant, prefix=args.prefix,
                         plant_options=parse_pairs(args.option, "--option"))  # fmt: skip
        taken |= {p for p in base.pvdb if p not in {base.pv(c) for c in base.channels.values()}}
        for sig, ch in aliases.items():
            if ioc.pv(str(ch)) in taken or counts.get(str(ch), 0) > 1:
                raise ConfigError(
                    f"--alias {sig}={ch}: {ch!r} is already a PV of this IOC (a setpoint, a "
                    f"readback or another signal); choose a channel name that is not served"
                )
