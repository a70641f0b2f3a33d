r"""A probe of a machine without a model: dither around the current setting with k = 0.

:func:`probe_machine` is what ``cbf-tune design --config machine.toml --probe N`` runs. It
uses :class:`~cbf_tune.epics.tuner.MachineTuner` twice (``purpose = "probe"``), so every
guarantee of tuning holds: each proposal is checked (bounds, step limits) before it is
written, readbacks are verified, bad readings hold the step, a MAJOR alarm on a safety
signal or h below ``h_floor`` stops it, every write is journaled as an intent first, and
each stage ends by rolling back to the start setting (``cbf-tune restore`` works on its
journals). The controller is :class:`~cbf_tune.SafeES` with k = 0 and no warm-up: θ̂ stays
at the machine's setting θ₀ and only the dither θ₀ + a⊙sin(ω t_i) is written.

Stages (N = ``steps``; p = 1 + n + n(n+1)/2 terms of the local quadratic model):

1. N₁ = max(4p, ⌊N/5⌋) steps at a small amplitude a₁ [scaled units, default a fifth of
   the config's ``[es] a``; a config without ``[es]``: a fifth of the largest amplitude
   that fits the step limits and the bounds], to measure ∇h and the noise;
2. N₂ = N − N₁ steps (at least 4p) at a₂ = :func:`~cbf_tune.design.probe.probe_amplitude`
   of stage 1: half the room above ``h_floor`` left after four noise standard deviations,
   per Σ|∂h/∂u| (scaled), capped at ``a_max`` and so that the dither fits inside the bounds
   and the step limits with 10 % to spare (:func:`probe_fit`).

Frequencies: the collision-free integer ratios of
:func:`~cbf_tune.core.demod.non_resonant_ratios` scaled to the config's fastest ω, so the
second harmonic and the cross terms demodulate the Hessian (per-knob curvature on the
diagonal) without mixing. The estimates (:func:`~cbf_tune.design.probe.estimate_from_record`
on stage 2's journal) are in PV units. Nothing tuned is applied: the machine ends where it
started, and the designed gains go to a file for ``cbf-tune tune`` to use.
"""

from __future__ import annotations

import dataclasses
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..core.demod import non_resonant_ratios
from ..core.params import ESParams
from ..design.probe import ProbeEstimate, estimate_from_record, probe_amplitude
from ..errors import ConfigError, EPICSError, ParameterError
from ..validation import integer
from .config import MachineConfig, check_dither
from .setup import QP_MARGIN

__all__ = [
    "ProbeOutcome",
    "probe_config",
    "probe_es_table",
    "probe_fit",
    "probe_machine",
    "probe_omegas",
]

log = logging.getLogger(__name__)

#: Share of the fitting room a probe's dither may use (bounds and step limits).
FIT_SHARE = 0.9
#: Stage 1's amplitude: this share of ``[es] a`` (or, without ``[es]``, of the fit).
FIRST_SHARE = 0.2
#: ω_max·dt of a probe without ``[es]`` (the design's default ``omega_dt``).
OWN_OMEGA_DT = 0.8


def probe_es_table(dt: float, n: int, *, omega_max: float | None = None) -> dict[str, Any]:
    """A stand-in ``[es]`` table for a config without one, so that it loads for a probe.

    Only dt (the machine's step period) and the fastest frequency, ω_max =
    min(:data:`OWN_OMEGA_DT`/dt, ``omega_max``), carry meaning: the probe's frequencies
    are :func:`probe_omegas` scaled to it, and its amplitudes are sized from the step
    limits and the bounds (``probe_machine(own_dither=True)``). a is a placeholder 1e-12
    (it must fit the step limits for the config to load) and k = 0.
    """
    w_top = OWN_OMEGA_DT / float(dt)
    if omega_max is not None:
        w_top = min(w_top, float(omega_max))
    r = np.asarray(non_resonant_ratios(n, hessian=True), dtype=float)
    om = r * (w_top / r.max())
    return {"dt": float(dt), "a": 1e-12, "k": 0.0, "omega_f": float(om.min()) / 2.0,
            "omegas": [float(w) for w in om]}  # fmt: skip


@dataclass(frozen=True)
class ProbeOutcome:
    """A finished probe.

    Attributes
    ----------
    estimate : ProbeEstimate
        Of stage 2 (PV units).
    first : ProbeEstimate
        Of stage 1 (the small amplitude).
    journals : tuple of Path
        Stage 1 and stage 2 journals.
    amplitudes : tuple of ndarray
        a₁, a₂ per knob [PV units].
    omegas : ndarray
        The probe's frequencies [rad/s].
    h_min : float
        The lowest measured h of both stages.
    """

    estimate: ProbeEstimate
    first: ProbeEstimate
    journals: tuple[Path, Path]
    amplitudes: tuple[np.ndarray, np.ndarray]
    omegas: np.ndarray
    h_min: float


def probe_omegas(cfg: MachineConfig) -> np.ndarray:
    """Collision-free frequencies for the Hessian, the fastest equal to the config's [rad/s]."""
    r = np.asarray(non_resonant_ratios(cfg.n, hessian=True), dtype=float)
    return r * (float(max(cfg.es.omegas)) / r.max())


def probe_fit(cfg: MachineConfig, theta0: np.ndarray, omegas: np.ndarray) -> np.ndarray:
    """The largest dither amplitude per knob [PV units] that fits, with 10 % to spare.

    θ₀ ± a inside the bounds less the QP margin, and 2a|sin(ω dt/2)| below the step limit.
    """
    lo, hi = cfg.lower, cfg.upper
    room = np.minimum(theta0 - lo, hi - theta0) - 2 * QP_MARGIN * (hi - lo)
    step = cfg.max_step / (2.0 * np.abs(np.sin(omegas * cfg.es.dt / 2.0)))
    return FIT_SHARE * np.maximum(np.minimum(room, step), 0.0)


def probe_config(cfg: MachineConfig, a: np.ndarray, omegas: np.ndarray) -> MachineConfig:
    """The config of one probe stage: SafeES with k = 0, dither a [PV units] at ``omegas``.

    The probe runs in PV units (no scaling: with k = 0 the coordinates change nothing
    but the record's units). Checked like any config (the dither fits).
    """
    es = ESParams(
        dt=cfg.es.dt, a=tuple(float(x) for x in a), k=0.0, omega_f=cfg.es.omega_f,
        omegas=tuple(float(w) for w in omegas), c=cfg.es.c, m_plus=cfg.es.m_plus,
    )  # fmt: skip
    raw = {**cfg.raw, "es": es.to_dict()}
    raw.pop("scaling", None)
    out = dataclasses.replace(cfg, es=es, algo="safe", scaling=None, raw=raw)
    check_dither(out)
    return out


def _stage(cfg: MachineConfig, journal: Path, steps: int, overwrite: bool) -> Any:
    from .tuner import MachineTuner

    with MachineTuner(cfg, journal, overwrite=overwrite, purpose="probe") as tuner:
        res = tuner.run(steps)
    if tuner.stop_reason != "steps":
        raise EPICSError(
            f"the probe stopped at step {res.n_steps} of {steps} ({tuner.stop_reason}: "
            f"{tuner.error}); the machine was rolled back ({res.meta.get('rollback')}). See "
            f"{journal}; no gains were designed"
        )
    rep = tuner.rollback_report
    if rep is not None and not rep.ok:
        raise EPICSError(f"the probe's rollback failed ({rep.error}); see {journal}")
    return res


def probe_machine(
    cfg: MachineConfig,
    steps: int,
    journal: str | Path,
    *,
    first_amplitude: float | None = None,
    a_max: float = 0.05,
    overwrite: bool = False,
    own_dither: bool = False,
) -> ProbeOutcome:
    """Probe the machine of ``cfg`` in two stages (module docstring); it ends rolled back.

    Parameters
    ----------
    cfg : MachineConfig
    steps : int
        N, both stages.
    journal : path
        ``X.jsonl`` → the stages' journals ``X-1.jsonl`` and ``X-2.jsonl``.
    first_amplitude : float, optional
        a₁ [scaled units of the config, PV units without scaling]; default a fifth of the
        largest ``[es] a``.
    a_max : float
        Largest a₂ [scaled units].
    overwrite : bool
        Replace existing journals.
    own_dither : bool
        The config has no gains (no ``[es]``; :func:`probe_es_table` stood in): a₁ is a
        fifth of the largest amplitude that fits each knob's step limit and bounds
        (:func:`probe_fit`) instead of a fifth of ``[es] a``.

    Raises
    ------
    ConfigError
        N too small, or no amplitude fits.
    EPICSError, MachineSafetyError
        A stage stopped (h floor, violation, bad readings, ...): the machine was rolled back.
    """
    from .client import Machine

    n = cfg.n
    p = 1 + n + n * (n + 1) // 2
    N = integer("--probe", steps, minimum=8 * p, error=ConfigError,
                fix=f"a probe needs two stages of at least {4 * p} steps")  # fmt: skip
    n1 = max(4 * p, N // 5)
    n2 = N - n1
    base = Path(journal)
    j1 = base.with_name(f"{base.stem}-1{base.suffix or '.jsonl'}")
    j2 = base.with_name(f"{base.stem}-2{base.suffix or '.jsonl'}")
    w = probe_omegas(cfg)
    s = np.ones(n) if cfg.scaling is None else cfg.scaling.s
    # where the machine is now (connect and read only: the tuner reads it again)
    m = Machine(cfg, dry_run=True)
    m.connect()
    try:
        theta0 = np.asarray(m.initial, dtype=float).copy()
    finally:
        m.close()
    fit = probe_fit(cfg, theta0, w)
    if first_amplitude is not None and (s * first_amplitude > fit).any():  # refused, never clamped
        raise ConfigError(
            f"--probe-amplitude {first_amplitude:g} is a dither of "
            f"{(s * first_amplitude).tolist()} [PV units] at θ₀ = {theta0.tolist()}; the "
            f"bounds and step limits allow at most "
            f"{fit.tolist()}: give at most {float(np.min(fit / s)):.4g} (nothing was written)"
        )
    if first_amplitude is not None:
        a1 = np.minimum(s * first_amplitude, fit)
    elif own_dither:
        a1 = FIRST_SHARE * fit
    else:
        a1 = np.minimum(s * FIRST_SHARE * float(np.max(cfg.es.amplitudes(n))), fit)
    if not (a1 > 0).all():
        raise ConfigError(
            f"no probe amplitude fits at θ₀ = {theta0.tolist()} (bounds, step limits): move the "
            f"machine away from the bounds or raise max_step"
        )
    log.info("probe stage 1: %d steps, a = %s", n1, a1.tolist())
    r1 = _stage(probe_config(cfg, a1, w), j1, n1, overwrite)
    e1 = estimate_from_record(r1)
    a2_u = min(probe_amplitude(e1, h_floor=cfg.h_floor, scale=s), a_max)
    a2 = np.minimum(s * a2_u, fit)
    log.info("probe stage 2: %d steps, a = %s", n2, a2.tolist())
    try:
        r2 = _stage(probe_config(cfg, a2, w), j2, n2, overwrite)
    except ParameterError as exc:  # pragma: no cover - the amplitude was fitted above
        raise ConfigError(f"the second probe does not fit: {exc}") from exc
    e2 = estimate_from_record(r2)
    h_min = float(min(np.nanmin(r1.h), np.nanmin(r2.h)))
    return ProbeOutcome(e2, e1, (j1, j2), (a1, a2), w, h_min)
