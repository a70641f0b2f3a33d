r"""The gains of a machine config: ``[es]`` (with ``algo``), ``[scaling]`` and each ``scale``.

``[es]`` holds the ES parameters and ``algo``, one of ``"safe"`` (the paper's Safe ES, the
default), ``"compensated"`` (Γ-compensated) or ``"newton"`` (Newton-based Safe ES, whose
extra keys are those of :class:`~cbf_tune.core.fast_es.NewtonParams`); the keys are checked
against the algorithm's parameters (unknown keys: did you mean).

Scaled coordinates (:class:`~cbf_tune.core.scaling.Scaling`): θ = ref + scale ⊙ u,
J_u = J/J_scale, h_u = h/h_scale. They are on when the config has a ``[scaling]`` table or
any ``[[parameter]]`` has a ``scale``; then every gain in ``[es]`` (a, k, m_plus, ...) is in
scaled units, while bounds, step limits, tolerances and the h floor stay in the PVs' units.
Each knob's scale is its ``[[parameter]] scale``, else the ``[scaling] scale`` entry, else
half its bound range; ``ref`` is the box centre unless ``[scaling] ref`` says otherwise.
``cbf-tune design --out`` writes ``[es]`` and ``[scaling]`` tables in exactly this form.
Without either, the gains are in the PVs' units (no scaling), as before.

Two safety defaults differ from the paper's law on a machine (:mod:`cbf_tune.core.trust`):
``dither_margin`` = 1 (the barrier counts the dither, so the setting written, θ̂ plus the
dither, is kept safe, not only θ̂) and, unless ``[es] trust_radius`` is given, a trust
radius of half the smallest ``max_step``, in the gains' units (``max_step_i/scale_i`` when
scaled): a step of θ̂ then never takes the proposal past the checker's step limit.
``dither_margin = 0`` and ``trust_radius = inf`` in ``[es]`` give the paper's law.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from ..core.controllers import SAFE_ALGORITHMS, params_from_mapping
from ..core.params import ESParams
from ..core.scaling import Scaling
from ..errors import CBFTuneError, ConfigError

__all__ = ["parse_gains"]


def parse_gains(
    es_raw: Mapping[str, Any],
    scaling_raw: Any,
    parameter_scales: Sequence[float | None],
    lower: Any,
    upper: Any,
) -> tuple[str, ESParams, Scaling | None]:
    """``(algo, params, scaling)`` from the ``[es]`` and ``[scaling]`` tables (module docstring).

    Parameters
    ----------
    es_raw : mapping
        The ``[es]`` table.
    scaling_raw : mapping, "bounds" or None
        The ``[scaling]`` table, or ``scaling = "bounds"`` (None: absent).
    parameter_scales : sequence of float or None
        Each ``[[parameter]] scale`` (None where not given), already checked > 0.
    lower, upper : array_like (n,)
        The bounds [PV units].

    Raises
    ------
    ConfigError
        Naming the table, the key and the fix.
    """
    es = dict(es_raw)
    es.setdefault("dither_margin", 1.0)  # the machine sees θ̂ + dither (module docstring)
    algo = es.pop("algo", "safe")
    if algo not in SAFE_ALGORITHMS:
        raise ConfigError(
            f"[es] algo = {algo!r}: a machine is tuned by a safe algorithm, one of "
            f"{', '.join(repr(a) for a in SAFE_ALGORITHMS)}"
        )
    try:
        params = params_from_mapping(algo, es)
    except CBFTuneError as exc:
        raise ConfigError(f"[es]: {exc}") from exc
    except TypeError as exc:  # a required ES parameter is missing
        raise ConfigError(
            f"[es]: {exc}; give dt [s], a, k, omega_f [rad/s] and omegas (one per parameter)"
        ) from exc
    given = [s for s in parameter_scales if s is not None]
    if scaling_raw is None and not given:
        return algo, params, None
    if scaling_raw is None or scaling_raw == "bounds":
        table: dict[str, Any] = {}
    elif isinstance(scaling_raw, Mapping):
        table = dict(scaling_raw)
    else:
        return algo, params, Scaling.from_option(scaling_raw, lower, upper, where="[scaling]")
    if given:
        if "scale" in table:
            _check_same_scales(table["scale"], parameter_scales)
        table["scale"] = list(parameter_scales)
    sc = Scaling.from_option(table, lower, upper, where="[scaling]")
    assert sc is not None
    return algo, params, sc


def _check_same_scales(table_scale: Any, parameter_scales: Sequence[float | None]) -> None:
    """A ``[scaling] scale`` beside ``[[parameter]] scale`` keys must say the same.

    A gain file of ``cbf-tune design`` writes every knob's scale as it used it, so with a
    machine config that sets ``scale`` per parameter the two agree (to rounding, 1e-12
    relative); a disagreement would put the gains in other units than they were made for.
    """
    n = len(parameter_scales)
    try:
        tab = np.broadcast_to(np.asarray(table_scale, dtype=float), (n,))
    except (TypeError, ValueError) as exc:
        raise ConfigError(
            f"[scaling] scale = {table_scale!r}: give a number or one per parameter ({n})"
        ) from exc
    bad = [
        f"parameter {i + 1}: scale {s:g}, [scaling] scale {t:g}"
        for i, (s, t) in enumerate(zip(parameter_scales, tab))
        if s is not None and not np.isclose(s, t, rtol=1e-12, atol=0.0)
    ]
    if bad:
        raise ConfigError(
            "the knob scales are given twice and differ ("
            + "; ".join(bad)
            + "): the gains of [es] are in the units of [scaling]; keep one (redesign the "
            "gains with these scales, or drop the [[parameter]] scale keys)"
        )


def raw_amplitudes(params: ESParams, scaling: Scaling | None, n: int) -> np.ndarray:
    """The dither amplitude of each knob in PV units: scale ⊙ a (a itself without scaling)."""
    a = params.amplitudes(n)
    return a if scaling is None else scaling.s * a
