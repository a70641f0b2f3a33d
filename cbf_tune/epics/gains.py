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
            raise ConfigError(
                "the knob scales are given twice, in [[parameter]] scale and in [scaling] scale; "
                "keep one (a gain file's [scaling] table, or each parameter's scale)"
            )
        table["scale"] = list(parameter_scales)
    sc = Scaling.from_option(table, lower, upper, where="[scaling]")
    assert sc is not None
    return algo, params, sc


def raw_amplitudes(params: ESParams, scaling: Scaling | None, n: int) -> np.ndarray:
    """The dither amplitude of each knob in PV units: scale ⊙ a (a itself without scaling)."""
    a = params.amplitudes(n)
    return a if scaling is None else scaling.s * a
