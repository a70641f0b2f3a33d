r"""Machine-run configuration: a TOML file → a validated :class:`MachineConfig`.

Everything is checked when the file is loaded, before any PV is connected or written:
unknown keys (typos), missing bounds, step limits or tolerances, expressions that do not
parse or name an unknown measurement, ES parameters, and the dither against the bounds
and the step limit. Every error is a :class:`~cbf_tune.errors.ConfigError` naming the key
and the fix. (Whether the PVs exist is checked by connecting, also before any write:
:meth:`cbf_tune.epics.client.Machine.connect`.)

File format (see ``cbf_tune/epics/examples/steering.toml`` for a commented example)::

    [machine]                 # how to talk to the machine
    prefix = ""               # prepended to every PV name
    protocol = "ca"           # "ca" (Channel Access) or "pva" (PVAccess, EPICS 7); a
                              # [[parameter]] or [[measurement]] may set its own
    settle = 0.2              # s after the readbacks are verified, before reading   (required)
    n_average = 10            # readings of each measurement averaged per step        (required)
    max_age = 1.0             # s: timestamp not advancing for longer = stale         (required)
    max_retries = 3           # retries of a bad reading (each after a fresh update or
                              # max_age) before the run stops
    connect_timeout = 5.0     # s
    write_timeout = 2.0       # s for put completion
    readback_timeout = 2.0    # s for the readback to agree with the setpoint
    rollback = true           # on stop, put the parameters back to their start values
    after_readback = true     # a reading counts only if the IOC took it after the readback
                              # confirmed the write (IOC timestamps; false where the
                              # measurement and readback IOCs' clocks disagree)

    [[parameter]]             # one table per tuned parameter, in the order of θ
    name = "TBSM402P01"       # label in the record (default: the setpoint PV)
    setpoint = "TBSM402P01"   # PV written                                           (required)
    readback = "TBSM402P01:RBV"   # PV read back (default: the setpoint PV itself)
    lower = -1.0              # bounds, in the PV's units                            (required)
    upper = 1.0
    max_step = 0.02           # largest change of the written value per step         (required)
    tolerance = 1e-6          # |readback − setpoint| accepted                        (required)
    unit = "1"
    # scale = 1.0             # PV units per scaled unit (turns scaled coordinates on)
    # protocol = "pva"        # this parameter's setpoint and readback over PVAccess

    [[measurement]]           # one table per measured PV
    name = "I_b"              # the name used in the expressions (a Python identifier)
    pv = "TDCM001102"
    unit = "mA"
    # safety = true           # default: true if an h expression uses it

    [objective]
    J = "I_b"                 # cost to minimize: arithmetic on the measurement names
    h = "10 * (0.5 + I_c)"    # safety metric(s), safe where >= 0 (a string or a list)
    h_floor = -2.0            # hard floor: the run stops when any h < h_floor (-inf: none)

    [es]                      # the gains (cbf-tune design --out writes this table):
    algo = "compensated"      # "safe" (the paper's, default), "compensated", "newton"
    dt = 0.359                # s, also the step period; then a, k, omega_f, omegas (one
    ...                       # per parameter), c, m_plus, warmup_steps (NewtonParams' too)

    [scaling]                 # optional: gains in scaled units θ = ref + scale ⊙ u
    scale = [1.0, 1.0, 1.0]   # default half each bound range; J_scale, h_scale default 1

    [filter]                  # the CBF-QP (cbf_tune.filters.QPFilter)
    solver = "osqp"
    on_infeasible = "slack"

    [run]
    steps = 100               # default number of steps (cbf-tune tune --steps overrides)

J and h are arithmetic on the measurement names, compiled without ``eval``
(:class:`~cbf_tune.epics.expression.Expression`). The gains and the scaled coordinates:
:mod:`cbf_tune.epics.gains`. :func:`load_config` merges several files in order (a later
file's tables replace an earlier one's), so a gain file of ``cbf-tune design`` is used as
it is: ``cbf-tune tune --config machine.toml --config gains.toml``.
"""

from __future__ import annotations

import os
import tomllib
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import CBFTuneError, ConfigError
from ..validation import integer, number, reject_unknown
from .expression import FUNCTIONS, Expression
from .gains import parse_gains
from .specs import MachineConfig, MachineSettings, MeasurementSpec, ParameterSpec

__all__ = [
    "PROTOCOLS",
    "MachineConfig",
    "MachineSettings",
    "MeasurementSpec",
    "ParameterSpec",
    "config_from_record",
    "load_config",
    "merged_toml",
    "parse_config",
]


# ------------------------------------------------------------------ parsing
_SECTIONS = ("machine", "parameter", "measurement", "objective", "es", "scaling", "filter", "run")
_MACHINE_KEYS = tuple(
    sorted(
        {
            "prefix",
            "settle",
            "n_average",
            "max_age",
            "max_retries",
            "connect_timeout",
            "write_timeout",
            "readback_timeout",
            "rollback",
            "after_readback",
            "protocol",
        }
    )
)
_PARAM_KEYS = tuple(
    sorted(
        {
            "name",
            "setpoint",
            "readback",
            "lower",
            "upper",
            "max_step",
            "tolerance",
            "unit",
            "scale",
            "protocol",
        }
    )
)
_MEAS_KEYS = tuple(sorted({"name", "pv", "unit", "safety", "protocol"}))
#: The protocols a PV can be reached over.
PROTOCOLS = ("ca", "pva")
_OBJ_KEYS = tuple(sorted({"J", "h", "h_names", "h_floor", "J_unit", "h_unit"}))
_FILTER_KEYS = tuple(sorted({"solver", "on_infeasible", "slack_weight"}))
_RUN_KEYS = tuple(sorted({"steps"}))


def _pv_name(where: str, value: Any, prefix: str) -> str:
    if not isinstance(value, str) or not value.strip() or any(c.isspace() for c in value):
        raise ConfigError(f"{where} must be a PV name (a string without spaces), got {value!r}")
    return prefix + value


def _protocol(where: str, table: Mapping[str, Any], default: str) -> str:
    value = table.get("protocol", default)
    if value not in PROTOCOLS:
        raise ConfigError(
            f'{where} protocol = {value!r}: give "ca" (Channel Access) or "pva" (PVAccess)'
        )
    return value


def _require(where: str, table: Mapping[str, Any], key: str, fix: str) -> Any:
    if key not in table:
        raise ConfigError(f"{where}: missing {key!r}; {fix}")
    return table[key]


def _table(raw: Mapping[str, Any], key: str, *, required: bool) -> dict[str, Any]:
    val = raw.get(key)
    if val is None:
        if required:
            raise ConfigError(f"missing section [{key}]; see cbf_tune/epics/examples/steering.toml")
        return {}
    if not isinstance(val, Mapping):
        raise ConfigError(f"[{key}] must be a table (a [{key}] section), got {type(val).__name__}")
    return dict(val)


def _array_of_tables(raw: Mapping[str, Any], key: str) -> list[dict[str, Any]]:
    val = raw.get(key)
    if val is None:
        raise ConfigError(
            f"no [[{key}]] table; add one per {key} (see cbf_tune/epics/examples/steering.toml)"
        )
    if isinstance(val, Mapping):
        raise ConfigError(f"write [[{key}]] (double brackets: one table per {key}), not [{key}]")
    if not isinstance(val, list) or not val or not all(isinstance(t, Mapping) for t in val):
        raise ConfigError(f"[[{key}]] must be one or more tables")
    return [dict(t) for t in val]


def parse_config(raw: Mapping[str, Any], *, source: str = "<mapping>") -> MachineConfig:
    """Validate a config mapping (a parsed TOML file) into a :class:`MachineConfig`.

    Raises
    ------
    ConfigError
        Naming the offending key and the fix.
    """
    if not isinstance(raw, Mapping):
        raise ConfigError(f"a machine config must be a mapping, got {type(raw).__name__}")
    reject_unknown("key in the config file (top level)", raw, _SECTIONS, error=ConfigError)
    settings = _parse_machine(_table(raw, "machine", required=True))
    params = [
        _parse_parameter(f"[[parameter]] #{i + 1}", t, settings)
        for i, t in enumerate(_array_of_tables(raw, "parameter"))
    ]
    _no_duplicates("[[parameter]] name", [p.name for p in params])
    _no_duplicates("[[parameter]] setpoint", [p.setpoint for p in params])
    meas_tables = _array_of_tables(raw, "measurement")
    names = _measurement_names(meas_tables)
    obj = _parse_objective(_table(raw, "objective", required=True), names)
    safety_used = {nm for e in obj["h"] for nm in e.names}
    measurements = [
        _parse_measurement(f"[[measurement]] #{i + 1} ({t['name']})", t, settings, safety_used)
        for i, t in enumerate(meas_tables)
    ]
    algo, es, scaling = _parse_es(raw, params, len(obj["h"]))
    run = _table(raw, "run", required=False)
    reject_unknown("key in [run]", run, _RUN_KEYS, error=ConfigError)
    steps = (
        integer("[run] steps", run["steps"], minimum=1, error=ConfigError)
        if "steps" in run
        else None
    )
    cfg = MachineConfig(
        machine=settings,
        parameters=tuple(params),
        measurements=tuple(measurements),
        es=es,
        filter=_parse_filter(raw),
        steps=steps,
        source=source,
        raw=dict(raw),
        algo=algo,
        scaling=scaling,
        **obj,
    )
    check_dither(cfg)
    return cfg


def _required_number(label: str, where: str, table: Mapping[str, Any], key: str, fix: str,
                     **options: Any) -> float:  # fmt: skip
    """``table[key]`` as a number (``number(label, ...)``), or a ConfigError saying to add it."""
    return number(label, _require(where, table, key, fix), error=ConfigError, **options)


def _parse_machine(m: dict[str, Any]) -> MachineSettings:
    """The [machine] table."""
    reject_unknown("key in [machine]", m, _MACHINE_KEYS, error=ConfigError)
    prefix = m.get("prefix", "")
    if not isinstance(prefix, str) or any(c.isspace() for c in prefix):
        raise ConfigError(f"[machine] prefix must be a string without spaces, got {prefix!r}")
    fix = {
        "settle": "add settle = <seconds to wait after a write>",
        "max_age": "add max_age = <seconds without a new timestamp after which a reading is stale>",
    }
    settings = MachineSettings(
        settle=_required_number("[machine] settle", "[machine]", m, "settle", fix["settle"],
                                nonneg=True),
        n_average=integer(
            "[machine] n_average",
            _require("[machine]", m, "n_average", "add n_average = <readings averaged per step>"),
            minimum=1,
            error=ConfigError,
        ),
        max_age=_required_number("[machine] max_age", "[machine]", m, "max_age", fix["max_age"],
                                 positive=True),
        prefix=prefix,
        max_retries=integer(
            "[machine] max_retries", m.get("max_retries", 3), minimum=0, error=ConfigError
        ),
        **{
            key: number(f"[machine] {key}", m.get(key, default), positive=True, error=ConfigError)
            for key, default in (
                ("connect_timeout", 5.0), ("write_timeout", 2.0), ("readback_timeout", 2.0)
            )
        },
        rollback=m.get("rollback", True),
        after_readback=m.get("after_readback", True),
        protocol=_protocol("[machine]", m, "ca"),
    )  # fmt: skip
    for key in ("rollback", "after_readback"):
        if not isinstance(getattr(settings, key), bool):
            raise ConfigError(f"[machine] {key} must be true or false, got {m[key]!r}")
    return settings


#: The required numbers of a [[parameter]]: key, what to add, and the check.
_PARAMETER_NUMBERS: tuple[tuple[str, str, dict[str, bool]], ...] = (
    ("lower", "add lower = <lowest allowed setpoint, PV units>", {}),
    ("upper", "add upper = <highest allowed setpoint, PV units>", {}),
    ("max_step", "add max_step = <largest change per step, PV units>", {"positive": True}),
    (
        "tolerance",
        "add tolerance = <largest accepted |readback - setpoint|, PV units>",
        {"nonneg": True},
    ),
)


def _parse_parameter(where: str, t: dict[str, Any], settings: MachineSettings) -> ParameterSpec:
    """One [[parameter]] table (``where``: "[[parameter]] #i")."""
    prefix = settings.prefix
    reject_unknown(f"key in {where}", t, _PARAM_KEYS, error=ConfigError)
    sp_raw = _require(where, t, "setpoint", 'add setpoint = "<PV name>"')
    sp = _pv_name(f"{where} setpoint", sp_raw, prefix)
    name = t.get("name", sp_raw)
    if not isinstance(name, str) or not name:
        raise ConfigError(f"{where} name must be a non-empty string, got {name!r}")
    where = f"{where} ({name})"
    rb = _pv_name(f"{where} readback", t["readback"], prefix) if "readback" in t else sp
    val = {}
    for key, fix, checks in _PARAMETER_NUMBERS:
        val[key] = _required_number(f"{where} {key}", where, t, key, fix, **checks)
        if key == "upper" and not val["lower"] < val["upper"]:
            raise ConfigError(
                f"{where}: lower = {val['lower']:g} must be below upper = {val['upper']:g}"
            )
    unit = t.get("unit", "")
    if not isinstance(unit, str):
        raise ConfigError(f"{where} unit must be a string, got {unit!r}")
    scale = None
    if "scale" in t:
        scale = number(f"{where} scale", t["scale"], positive=True, error=ConfigError)
    proto = _protocol(where, t, settings.protocol)
    return ParameterSpec(name, sp, rb, *val.values(), unit, scale, proto)


def _measurement_names(meas_tables: list[dict[str, Any]]) -> list[str]:
    """The names of the [[measurement]] tables (identifiers used in J and h)."""
    names = []
    for i, t in enumerate(meas_tables):
        where = f"[[measurement]] #{i + 1}"
        reject_unknown(f"key in {where}", t, _MEAS_KEYS, error=ConfigError)
        nm = _require(where, t, "name", 'add name = "<identifier used in J and h>"')
        if not isinstance(nm, str) or not nm.isidentifier() or nm in FUNCTIONS:
            raise ConfigError(
                f"{where} name = {nm!r} must be a Python identifier (letters, digits, _) and "
                f"not one of the functions {', '.join(FUNCTIONS)}: it is used in J and h"
            )
        names.append(nm)
    _no_duplicates("[[measurement]] name", names)
    return names


def _parse_measurement(
    where: str, t: dict[str, Any], settings: MachineSettings, safety_used: set[str]
) -> MeasurementSpec:
    pv = _require(where, t, "pv", 'add pv = "<PV name>"')
    pv = _pv_name(f"{where} pv", pv, settings.prefix)
    safety = t.get("safety", t["name"] in safety_used)
    if not isinstance(safety, bool):
        raise ConfigError(f"{where} safety must be true or false, got {safety!r}")
    proto = _protocol(where, t, settings.protocol)
    return MeasurementSpec(t["name"], pv, str(t.get("unit", "")), safety, proto)


def _parse_objective(obj: dict[str, Any], names: list[str]) -> dict[str, Any]:
    """The [objective] table: J, h, h_names, h_floor, J_unit, h_unit (MachineConfig fields)."""
    reject_unknown("key in [objective]", obj, _OBJ_KEYS, error=ConfigError)
    J = Expression.compile(
        _require("[objective]", obj, "J", 'add J = "<expression of the measurements>"'),
        names,
        "objective.J",
    )
    h_raw = _require("[objective]", obj, "h", 'add h = "<safety expression, safe where >= 0>"')
    h_list = [h_raw] if isinstance(h_raw, str) else h_raw
    if not isinstance(h_list, list) or not h_list:
        raise ConfigError(f"objective.h must be an expression or a list of them, got {h_raw!r}")
    h = tuple(
        Expression.compile(src, names, f"objective.h[{i}]" if len(h_list) > 1 else "objective.h")
        for i, src in enumerate(h_list)
    )
    default_names = ["h"] if len(h) == 1 else [f"h{i}" for i in range(len(h))]
    h_names = obj.get("h_names", default_names)
    if (
        not isinstance(h_names, list)
        or len(h_names) != len(h)
        or not all(isinstance(s, str) and s for s in h_names)
    ):
        raise ConfigError(f"objective.h_names must be a list of {len(h)} names, got {h_names!r}")
    _no_duplicates("objective.h_names", h_names)
    fix = "add h_floor = <hard floor on h: the run stops below it> (-inf to disable)"
    h_floor = _required_number("objective.h_floor", "[objective]", obj, "h_floor", fix,
                               allow_inf=True)  # fmt: skip
    if h_floor > 0:
        raise ConfigError(f"objective.h_floor = {h_floor:g} must be <= 0 (h >= 0 is safe)")
    return {
        "J": J,
        "h": h,
        "h_names": tuple(h_names),
        "h_floor": h_floor,
        "J_unit": str(obj.get("J_unit", "")),
        "h_unit": str(obj.get("h_unit", "")),
    }


def _parse_es(raw: Mapping[str, Any], params: list[ParameterSpec], m: int) -> tuple[Any, ...]:
    """(algo, ESParams, Scaling or None) of the [es] and [scaling] tables."""
    es_raw = _table(raw, "es", required=True)
    lows, highs = [p.lower for p in params], [p.upper for p in params]
    algo, es, scaling = parse_gains(
        es_raw, raw.get("scaling"), [p.scale for p in params], lows, highs
    )
    n = len(params)
    if "trust_radius" not in es_raw:  # half the smallest step limit, in the gains' units
        units = np.ones(n) if scaling is None else np.broadcast_to(scaling.scale, (n,))
        steps_u = np.array([p.max_step for p in params], dtype=float) / units
        es = es.replace(trust_radius=0.5 * float(steps_u.min()))
    try:
        es.amplitudes(n)
        es.frequencies(n)
        if scaling is not None:
            scaling.h_to_scaled(np.zeros(m))
    except CBFTuneError as exc:
        raise ConfigError(f"[es]/[scaling]: {exc}") from exc
    return algo, es, scaling


def _parse_filter(raw: Mapping[str, Any]) -> dict[str, Any]:
    filt = _table(raw, "filter", required=False)
    reject_unknown("key in [filter]", filt, _FILTER_KEYS, error=ConfigError)
    filt.setdefault("solver", "osqp")
    filt.setdefault("on_infeasible", "slack")
    if filt["on_infeasible"] not in ("slack", "hold"):
        raise ConfigError(
            f"[filter] on_infeasible must be 'slack' or 'hold' on a machine, got "
            f"{filt['on_infeasible']!r}"
        )
    return filt


def _no_duplicates(what: str, values: Sequence[str]) -> None:
    seen = set()
    for v in values:
        if v in seen:
            raise ConfigError(f"{what} {v!r} appears twice; each must be unique")
        seen.add(v)


def check_dither(cfg: MachineConfig) -> None:
    """The dither must fit in the bounds and, per step, in the step limit (ConfigError)."""
    a = cfg.dither_amplitude()
    for i, p in enumerate(cfg.parameters):
        if 2 * a[i] >= p.upper - p.lower:
            raise ConfigError(
                f"[[parameter]] {p.name}: the dither amplitude a = {a[i]:g} does not fit in the "
                f"bounds [{p.lower:g}, {p.upper:g}] (need 2a < upper - lower); lower [es] a"
            )
    ds = cfg.dither_step()
    for i, p in enumerate(cfg.parameters):
        if not ds[i] < p.max_step:
            raise ConfigError(
                f"[[parameter]] {p.name}: max_step = {p.max_step:g} leaves no room for θ̂ to move: "
                f"the dither alone changes the setpoint by up to 2a·|sin(ω·dt/2)| = {ds[i]:.4g} "
                f"per step; raise max_step or lower a"
            )


def load_config(path: str | os.PathLike | Sequence[str | os.PathLike]) -> MachineConfig:
    """Read and validate a TOML machine config, or several merged in order.

    A later file's top-level keys and tables replace an earlier file's (so
    ``[machine.toml, gains.toml]`` takes ``[es]`` and ``[scaling]`` from the gain file).

    Raises
    ------
    ConfigError
        A file cannot be read, is not TOML, or the result fails validation.
    """
    paths = [path] if isinstance(path, str | os.PathLike) else list(path)
    return parse_config(merged_toml(paths), source=" + ".join(str(p) for p in paths))


def merged_toml(paths: Sequence[str | os.PathLike]) -> dict[str, Any]:
    """The top-level tables of TOML files merged in order (a later file's keys win), not
    validated: what :func:`load_config` reads before :func:`parse_config`.

    Raises
    ------
    ConfigError
        A file cannot be read or is not TOML (the message names the file).
    """
    raw: dict[str, Any] = {}
    for p in map(Path, paths):
        try:
            with open(p, "rb") as f:
                raw.update(tomllib.load(f))
        except OSError as exc:
            raise ConfigError(f"cannot read config {p}: {exc.strerror or exc}") from exc
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError(f"{p} is not valid TOML: {exc}") from exc
    return raw


def config_from_record(record: Mapping[str, Any]) -> MachineConfig:
    """The config a run journal was made with, from its header (``MachineConfig.to_dict``).

    The inverse of :meth:`MachineConfig.to_dict`: the result's ``to_dict()`` equals the
    one stored (up to ``source``), and it is validated like a file, so a journal whose
    config would not load today is refused the same way.

    Raises
    ------
    ConfigError
        The mapping is not a stored machine config, or it does not validate.
    """
    try:
        machine = dict(record["machine"])
        prefix = str(machine.get("prefix", ""))

        def local(pv: str) -> str:  # the stored names include the prefix
            return pv[len(prefix) :] if prefix and pv.startswith(prefix) else pv

        params = [
            {
                **{k: p[k] for k in ("name", "lower", "upper", "max_step", "tolerance", "unit")},
                "setpoint": local(p["setpoint"]),
                "readback": local(p["readback"]),
                **({} if p.get("scale") is None else {"scale": p["scale"]}),
                **({} if "protocol" not in p else {"protocol": p["protocol"]}),
            }
            for p in record["parameters"]
        ]
        meas = [{**m, "pv": local(m["pv"])} for m in record["measurements"]]
        obj = dict(record["objective"])
        raw: dict[str, Any] = {
            "machine": machine,
            "parameter": params,
            "measurement": meas,
            "objective": obj,
            "es": {k: v for k, v in record["es"].items() if v is not None},
            "filter": dict(record.get("filter") or {}),
        }
        if record.get("scaling") is not None:  # the scales as used (each knob's, resolved)
            raw["scaling"] = dict(record["scaling"])
            for p in raw["parameter"]:
                p.pop("scale", None)
    except (KeyError, TypeError, AttributeError) as exc:
        raise ConfigError(
            f"not the config of a machine run (MachineConfig.to_dict), missing or bad {exc}"
        ) from exc
    if record.get("steps") is not None:
        raw["run"] = {"steps": record["steps"]}
    return parse_config(raw, source=str(record.get("source", "<journal>")))
