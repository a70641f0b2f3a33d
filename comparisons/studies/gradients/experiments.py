"""The gradients study's experiments (parts 1–4 of :mod:`cbf_tune.comparisons.studies.gradients`).

Each function runs Safe ES (or its estimator alone) on a model plant and measures the estimates
against the exact values at θ̂ (``record_exact``); :class:`Size` sets how much of each is run.

The parts made of Safe ES runs of registered plants (:func:`along_runs`, :func:`omega_f_sweep`,
:func:`set_errors`, :func:`warmup_effect`) return their run configs and their measurement
(:class:`~cbf_tune.comparisons.studies.common.sweeps.Deferred`): the study runs them all as the
cells of one sweep. The others are not runs of a :class:`~cbf_tune.RunConfig`: the frozen-θ̂
estimates (:func:`a_sweep`, :func:`small_gradient`) run the estimator alone at fixed settings
(:func:`~.estimators.frozen_estimate`), and the open-loop ramp (:func:`ramp_lag`) runs on a plant
object seen through a moving setting (:class:`Shifted`), which no registered plant name builds.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from cbf_tune.comparisons.studies.common.steering import (
    SCALED_UNIT_MRAD,
    detuned_start,
    steering_plant,
    to_units,
)
from cbf_tune.comparisons.studies.common.sweeps import Deferred
from cbf_tune.comparisons.study import sizes
from cbf_tune.plants.steering import COLL_OFFSET, SteeringPlant

from cbf_tune import (
    ESParams,
    RunConfig,
    RunResult,
    SafeES,
    default_params,
    make_plant,
    plant_names,
    tune,
)
from cbf_tune.plant_api import Exact, Measurement, Plant

from .estimators import (
    Frozen,
    cos_err,
    demod_gain,
    frozen_estimate,
    log_slope,
    mag_err,
    rel_err,
    third_derivatives,
)

__all__ = [
    "FULL",
    "PRAD_SETS",
    "REDUCED",
    "SET_LABEL",
    "PlantSetup",
    "RunErrors",
    "Shifted",
    "Size",
    "Sweep",
    "a_sweep",
    "along_runs",
    "omega_f_sweep",
    "paper_value",
    "ramp_lag",
    "run_errors",
    "set_errors",
    "small_gradient",
    "steering_setup",
    "tune_run",
    "warmup_effect",
]


@dataclass(frozen=True)
class Size:
    """Sizes of the parts (steps include warm-up unless stated)."""

    prad_episodes: int
    prad_steps: int
    steering_episodes: int
    steering_steps: int
    quadratic_steps: int
    lebt_episodes: int
    lebt_steps: int
    a_factors: tuple[float, ...]
    prad_points: int
    window_periods: int
    prad_sets: tuple[str, ...]
    omega_f_factors: tuple[float, ...]
    omega_f_adapt_steps: dict[str, int]
    ramp_factors: tuple[float, ...]
    warmup_periods: tuple[float, ...]


FULL, REDUCED = sizes(
    Size,
    {  # field: (full, reduced)
        "prad_episodes": (10, 4),
        "prad_steps": (2500, 800),
        "steering_episodes": (10, 4),
        "steering_steps": (600, 300),
        "quadratic_steps": (8000, 3000),
        "lebt_episodes": (4, 1),
        "lebt_steps": (2000, 800),
        "a_factors": ((0.125, 0.25, 0.5, 1.0, 2.0, 4.0), (0.125, 0.25, 0.5, 1.0, 2.0)),
        "prad_points": (6, 4),
        "window_periods": (10, 5),
        "prad_sets": (("paper", "double", "resonant"), ("paper", "resonant")),
        "omega_f_factors": ((0.1, 0.25, 0.5, 1.0, 2.0, 4.0), (0.25, 1.0, 4.0)),
        "omega_f_adapt_steps": (
            {"prad": 2500, "quadratic": 3000},
            {"prad": 500, "quadratic": 1000},
        ),
        "ramp_factors": ((0.125, 0.25, 0.5, 1.0, 2.0, 4.0), (0.25, 1.0, 4.0)),
        "warmup_periods": ((0.0, 0.25, 0.5, 1.0, 2.0, 3.0), (0.0, 1.0, 3.0)),
    },
)


#: pRad frequency sets [rad/s]: the paper's, doubled (Γ closer to 1, less ripple), and one with
#: a second-order resonance 12 = 5 + 7 (an O(a) bias).
PRAD_SETS = {
    "paper": (5.0, 7.0, 11.0, 13.0),
    "double": (10.0, 14.0, 22.0, 26.0),
    "resonant": (5.0, 7.0, 12.0, 13.0),
}
SET_LABEL = {
    "paper": "ω = 5, 7, 11, 13 (paper)",
    "double": "ω = 10, 14, 22, 26",
    "resonant": "ω = 5, 7, 12, 13 (12 = 5 + 7)",
}


# --------------------------------------------------------------- part 1: runs
@dataclass
class RunErrors:
    """Errors of one run after the warm-up, arrays (N_adapt, B)."""

    label: str
    res: RunResult
    warmup: int
    gain: np.ndarray
    cosJ: np.ndarray
    magJ: np.ndarray
    cosh: np.ndarray
    magh: np.ndarray
    cosJ_c: np.ndarray
    magJ_c: np.ndarray
    cosh_c: np.ndarray
    magh_c: np.ndarray
    etaJ: np.ndarray
    etah: np.ndarray
    normJ: np.ndarray
    normh: np.ndarray
    units: tuple[str, str]


def run_errors(label: str, res: RunResult, params: ESParams, units: tuple[str, str]) -> RunErrors:
    """Cosine and magnitude errors of G_J, G_h against ∇J, ∇h (raw and Γ-corrected)."""
    w = params.warmup_steps
    n = res.G_J.shape[2]
    gam = demod_gain(params.frequencies(n), params.omega_f, params.dt)
    GJ, gJ = res.G_J[w:], res.grad_J[w:]
    Gh, gh = res.G_h[w:, :, 0, :], res.grad_h[w:, :, 0, :]
    return RunErrors(
        label=label,
        res=res,
        warmup=w,
        gain=gam,
        cosJ=cos_err(GJ, gJ),
        magJ=mag_err(GJ, gJ),
        cosh=cos_err(Gh, gh),
        magh=mag_err(Gh, gh),
        cosJ_c=cos_err(GJ, gam * gJ),
        magJ_c=mag_err(GJ, gam * gJ),
        cosh_c=cos_err(Gh, gam * gh),
        magh_c=mag_err(Gh, gam * gh),
        etaJ=np.abs(res.eta_J[w:] - res.J_exact[w:]),
        etah=np.abs(res.eta_h[w:, :, 0] - res.h_exact[w:, :, 0]),
        normJ=np.linalg.norm(gJ, axis=-1),
        normh=np.linalg.norm(gh, axis=-1),
        units=units,
    )


def tune_run(plant: Plant, params: ESParams, theta0: np.ndarray, steps: int) -> RunResult:
    """A recorded Safe ES run of a plant object (the open-loop ramp's :class:`Shifted`, which
    is no registered plant); a run that stops early (a setting out of bounds) raises."""
    return tune(
        plant, SafeES(params, theta0), steps, record_exact=True, progress=False, on_error="raise"
    )


@dataclass(frozen=True)
class PlantSetup:
    """A plant of the study by name and options, so that its runs are run configs (cells of
    the study's sweep, :func:`cbf_tune.comparisons.studies.common.sweeps.run_parts`)."""

    name: str
    options: dict[str, Any]
    seed: int = 0

    def make(self) -> Plant:
        """The plant, as :func:`cbf_tune.runs.runner.build` makes it for a config."""
        return make_plant(self.name, **{"seed": self.seed, **self.options})

    def config(self, theta0: np.ndarray, steps: int, **params: Any) -> RunConfig:
        """Safe ES (closed-form filter) from ``theta0`` for ``steps`` steps, recording the
        exact values at θ̂; ``params`` override the plant's ES parameters."""
        th = np.asarray(theta0, dtype=float)
        return RunConfig(
            plant=self.name,
            plant_options=dict(self.options),
            params={k: (list(v) if isinstance(v, tuple) else v) for k, v in params.items()},
            steps=int(steps),
            episodes=th.shape[0] if th.ndim == 2 else 1,
            theta0=th.tolist(),
            seed=self.seed,
            record_exact=True,
        )


def steering_setup(noise: bool, seed: int) -> PlantSetup:
    """:func:`~cbf_tune.comparisons.studies.common.steering.steering_plant` in 1 mrad/unit."""
    opts = {"noise": noise, "out_of_bounds": "clip", "kick_per_unit": SCALED_UNIT_MRAD}
    return PlantSetup("steering", opts, seed)


def along_runs(size: Size, seed: int) -> Deferred[tuple[dict[str, RunErrors], dict[str, str]]]:
    """Safe ES runs with the paper's (plant's) parameters on each model plant (deferred: run
    as cells of the study's sweep)."""
    rng = np.random.default_rng(seed)
    plan: list[tuple[str, str, tuple[str, str], str, RunConfig, ESParams]] = []
    prad = PlantSetup("prad", {"out_of_bounds": "clip"}, seed)
    par = default_params(prad.make())
    th = prad.make().random_starts(size.prad_episodes, rng=rng)
    note = f"{size.prad_episodes} random starts (±20 %, b ≥ 0.2), {size.prad_steps} steps"
    plan.append(("prad", "pRad", ("m²", "1"), note, prad.config(th, size.prad_steps), par))
    for noise in (False, True):
        key = f"steering_noise_{'on' if noise else 'off'}"
        st = steering_setup(noise, seed)
        par = default_params(st.make())
        th = np.repeat(
            to_units(detuned_start("unsafe"), SCALED_UNIT_MRAD)[None], size.steering_episodes, 0
        )
        note = (
            f"1 mrad/unit, unsafe detuned start, {size.steering_episodes} episodes, "
            f"{size.steering_steps} steps"
        )
        label = f"steering, noise {'on' if noise else 'off'}"
        plan.append((key, label, ("mA", "1"), note, st.config(th, size.steering_steps), par))
    q = PlantSetup("quadratic", {}, seed)
    qp = q.make()
    note = f"default start, {size.quadratic_steps} steps"
    cfg = q.config(qp.default, size.quadratic_steps)
    plan.append(("quadratic", "quadratic", ("1", "1"), note, cfg, default_params(qp)))
    notes: dict[str, str] = {}
    if "lebt" in plant_names():
        lebt = PlantSetup("lebt", {"out_of_bounds": "clip"}, seed)
        lp = lebt.make()
        B = size.lebt_episodes
        th = (
            lp.default
            if B == 1
            else np.vstack([lp.default[None], lp.random_starts(B - 1, rng=rng, spread=0.05)])
        )
        note = (
            f"default start{' and ' + str(B - 1) + ' random ±5 % starts' if B > 1 else ''}, "
            f"{size.lebt_steps} steps"
        )
        plan.append(
            ("lebt", "LEBT", ("1", "1"), note, lebt.config(th, size.lebt_steps), default_params(lp))
        )
    else:
        notes["lebt"] = "not registered in this installation (cbf_tune.plant_names()): skipped"

    def analyze(recs: list[RunResult]) -> tuple[dict[str, RunErrors], dict[str, str]]:
        out: dict[str, RunErrors] = {}
        for (key, label, units, note, _, par), rec in zip(plan, recs):
            out[key] = run_errors(label, rec, par, units)
            notes[key] = f"{note}, {float(rec.meta.get('wall_time_s', math.nan)):.1f} s"
        order = [p[0] for p in plan] + [k for k in notes if k not in out]
        return out, {k: notes[k] for k in order}

    return Deferred([p[4] for p in plan], analyze)


# ---------------------------------------------------------------- part 2: a
@dataclass
class Sweep:
    """Errors of the window-averaged estimate at frozen θ̂ against a (median over points)."""

    label: str
    a: np.ndarray
    J: np.ndarray  # vs Γ∇J
    h: np.ndarray
    J2: np.ndarray | None  # vs Γ(∇J + a²c)
    h2: np.ndarray | None
    J_raw: np.ndarray  # vs ∇J (no gain correction)
    a_paper: float
    gain: np.ndarray
    frozen_paper: Frozen | None = None
    grad_paper: np.ndarray | None = None

    def exponent(self, which: str = "J") -> float:
        sel = self.a <= self.a_paper * (1 + 1e-9)
        return log_slope(self.a[sel], getattr(self, which)[sel])


def a_sweep(
    label: str,
    plant: Plant,
    theta: np.ndarray,
    params: ESParams,
    factors: tuple[float, ...],
    n_periods: int,
    *,
    second_order: bool = True,
) -> Sweep:
    """Frozen-θ̂ estimates for a = factor·a_paper; errors against the theory's terms."""
    a0 = float(params.a)
    ex = plant.exact(theta)
    gJ, gh = ex.grad_J, ex.grad_h[:, 0, :]
    n = theta.shape[1]
    gam = demod_gain(params.frequencies(n), params.omega_f, params.dt)
    T = third_derivatives(plant, theta) if second_order else None
    rows: dict[str, list[float]] = {k: [] for k in ("J", "h", "J2", "h2", "J_raw")}
    a_list = []
    frozen_paper = None
    for f in factors:
        a = a0 * f
        fr = frozen_estimate(plant, theta, params.replace(a=a), n_periods)
        if f == 1.0:
            frozen_paper = fr
        a_list.append(a)
        rows["J"].append(float(np.nanmedian(rel_err(fr.G_J, gam * gJ))))
        rows["h"].append(float(np.nanmedian(rel_err(fr.G_h, gam * gh))))
        rows["J_raw"].append(float(np.nanmedian(rel_err(fr.G_J, gJ))))
        if T is not None:
            cJ = np.einsum("bjkl,ijkl->bi", T[:, 0], fr.E4) / 3.0
            ch = np.einsum("bjkl,ijkl->bi", T[:, 1], fr.E4) / 3.0
            rows["J2"].append(float(np.nanmedian(rel_err(fr.G_J, gam * (gJ + a * a * cJ)))))
            rows["h2"].append(float(np.nanmedian(rel_err(fr.G_h, gam * (gh + a * a * ch)))))
    return Sweep(
        label=label,
        a=np.array(a_list),
        J=np.array(rows["J"]),
        h=np.array(rows["h"]),
        J2=np.array(rows["J2"]) if T is not None else None,
        h2=np.array(rows["h2"]) if T is not None else None,
        J_raw=np.array(rows["J_raw"]),
        a_paper=a0,
        gain=gam,
        frozen_paper=frozen_paper,
        grad_paper=gJ,
    )


# ------------------------------------------------------------- part 3: ω_f
def omega_f_sweep(
    setup: PlantSetup, params: ESParams, theta0: np.ndarray, factors: tuple[float, ...], steps: int
) -> Deferred[dict[str, np.ndarray]]:
    """Closed-loop errors against ω_f at the paper's adaptation rate k·ω_f (deferred).

    The warm-up is max(paper's, 10/ω_f s) so the start-up transient (e^{−ω_f t}) is gone for
    every ω_f; ``steps`` adapting steps follow. A plant made with ``out_of_bounds="clip"``
    keeps running when a slow filter (large k) overshoots to the knob bounds; ``clipped``
    counts those settings (steps × episodes).
    """
    kw = params.k * params.omega_f
    n = np.asarray(theta0).shape[-1]
    plan: list[tuple[float, int, ESParams]] = []
    configs = []
    for f in factors:
        wf = params.omega_f * f
        warm = max(params.warmup_steps, math.ceil(10.0 / (wf * params.dt)))
        plan.append((wf, warm, params.replace(omega_f=wf, k=kw / wf, warmup_steps=warm)))
        configs.append(setup.config(theta0, warm + steps, omega_f=wf, k=kw / wf, warmup_steps=warm))

    def analyze(recs: list[RunResult]) -> dict[str, np.ndarray]:
        plant = setup.make()
        keys = ("omega_f", "rel", "rel_c", "cos", "cos_c", "gain_min", "lag_pred", "clipped")
        out: dict[str, list[float]] = {k: [] for k in keys}
        for (wf, warm, par), res in zip(plan, recs):
            gam = demod_gain(par.frequencies(n), wf, par.dt)
            G, g = res.G_J[warm:], res.grad_J[warm:]
            out["omega_f"].append(wf)
            out["rel"].append(float(np.nanmedian(rel_err(G, g))))
            out["rel_c"].append(float(np.nanmedian(rel_err(G, gam * g))))
            out["cos"].append(float(np.nanmedian(cos_err(G, g))))
            out["cos_c"].append(float(np.nanmedian(cos_err(G, gam * g))))
            out["gain_min"].append(float(gam.min()))
            # error a lag of 1/ω_f alone would cause: (1/ω_f)·‖d∇J/dt‖/‖∇J‖ along the run
            dg = np.diff(res.grad_J[warm:], axis=0) / par.dt
            out["lag_pred"].append(float(np.nanmedian(rel_err(g[:-1] + dg / wf, g[:-1]))))
            outside = (res.theta < plant.lower) | (res.theta > plant.upper)
            out["clipped"].append(float(outside.any(axis=-1).sum()))
        return {k: np.array(v) for k, v in out.items()}

    return Deferred(configs, analyze)


def set_errors(
    setup: PlantSetup, params: ESParams, theta0: np.ndarray, keys: tuple[str, ...], steps: int
) -> Deferred[dict[str, RunErrors]]:
    """Errors along runs with each frequency set of :data:`PRAD_SETS` (deferred)."""
    pars = {key: params.replace(omegas=PRAD_SETS[key]) for key in keys}
    configs = [setup.config(theta0, steps, omegas=PRAD_SETS[key]) for key in keys]

    def analyze(recs: list[RunResult]) -> dict[str, RunErrors]:
        return {k: run_errors(k, r, pars[k], ("m²", "1")) for k, r in zip(keys, recs)}

    return Deferred(configs, analyze)


class Shifted(Plant):
    """``base`` seen through a moving setting: measure(θ, t) = base.measure(θ + offset(t), t).

    An open-loop ramp of θ̂ (no feedback), to measure the estimator's lag.
    """

    def __init__(self, base: Plant, offset: Callable[[float], np.ndarray]) -> None:
        super().__init__(out_of_bounds=base.out_of_bounds)
        self.base = base
        self.offset = offset
        self.name = base.name
        self.knobs = base.knobs
        self.cost = base.cost
        self.safety = base.safety

    def measure(self, theta: Any, *, t: float = 0.0) -> Measurement:
        return self.base.measure(np.asarray(theta) + self.offset(t), t=t)

    def exact(self, theta: Any, *, t: float = 0.0) -> Exact:
        return self.base.exact(np.asarray(theta) + self.offset(t), t=t)


def ramp_lag(
    plant: Plant, params: ESParams, theta0: np.ndarray, rate: np.ndarray, factors: tuple[float, ...]
) -> dict[str, np.ndarray]:
    """Lag of G_J behind Γ⊙∇J on an open-loop ramp of θ (k = 0), against ω_f.

    The estimator starts at θ₀ − rate·t_mid and runs 16/ω_f s before a 20 s window (its
    start-up transient has decayed to e^{−16}); the setting ramps at ``rate`` from 8/ω_f s
    before the window (the ramp's own transient decays to e^{−8}) and passes θ₀ at the
    window's middle t_mid. The lag τ is the least-squares fit, Hann-weighted, of
    G_J − Γ⊙∇J = −τ·Γ⊙d∇J/dt (no intercept: exact for the quadratic, whose gradient is linear
    and has no a² bias).
    """
    out: dict[str, list[float]] = {"omega_f": [], "tau": []}
    window = 20.0
    n = theta0.shape[-1]
    for f in factors:
        wf = params.omega_f * f
        par = params.replace(omega_f=wf, k=0.0, warmup_steps=0)
        t_w0 = 16.0 / wf
        t_ramp = t_w0 - 8.0 / wf
        t_mid = t_w0 + 0.5 * window
        n_w0 = math.ceil(t_w0 / par.dt)
        N = n_w0 + math.ceil(window / par.dt)

        def offset(t: float, t_ramp: float = t_ramp, t_mid: float = t_mid) -> np.ndarray:
            return rate * (max(t, t_ramp) - t_mid)

        res = tune_run(Shifted(plant, offset), par, theta0, N)
        gam = demod_gain(par.frequencies(n), wf, par.dt)
        sl = slice(n_w0, N)
        G = res.G_J[sl, 0]
        g = gam * res.grad_J[sl, 0]
        eps = 1e-3
        th = theta0[None, :] + np.array([offset(t) for t in res.t[sl]])
        # d∇J/dt = (∇J(θ + ε·r) − ∇J(θ − ε·r)) / (2ε), exact for a linear gradient
        dg = (
            gam
            * (plant.exact(th + eps * rate).grad_J - plant.exact(th - eps * rate).grad_J)
            / (2 * eps)
        )
        w = np.hanning(G.shape[0])[:, None]
        y = (G - g) * np.sqrt(w)
        x = -dg * np.sqrt(w)
        out["omega_f"].append(wf)
        out["tau"].append(float(np.sum(x * y) / np.sum(x * x)))
    return {k: np.array(v) for k, v in out.items()}


# ----------------------------------------------------------- part 4: warm-up
def warmup_effect(
    setup: PlantSetup, params: ESParams, theta0: np.ndarray, periods: tuple[float, ...]
) -> Deferred[dict[str, np.ndarray]]:
    """The first adapting dither period after a warm-up of W slowest periods (W in ``periods``;
    deferred).

    Measured over the first slowest period after the warm-up: median 1 − cos(G_J, ∇J), the
    largest single step of θ̂ (a poor G_h with h < 0 is amplified by min{‖G_h‖⁻², M⁺}), and the
    lowest h(θ̂) over two periods relative to the start.

    Each run is a cell of its own with the setup's seed, so on a noisy plant every W sees the
    same noise draws (before the runs were cells of a sweep they drew, one after the other,
    from one plant's noise stream: the runs after the first saw other draws).
    """
    T = round(2 * math.pi / min(params.omegas) / params.dt)
    ws = [round(W * T) for W in periods]
    configs = [setup.config(theta0, w + 2 * T, warmup_steps=w) for w in ws]

    def analyze(recs: list[RunResult]) -> dict[str, np.ndarray]:
        h0 = np.asarray(setup.make().exact(theta0).h)[:, 0]
        out: dict[str, list[float]] = {k: [] for k in ("W", "cos", "step", "dh", "h0_min")}
        for W, w, res in zip(periods, ws, recs):
            s = slice(w, w + T)
            out["W"].append(W)
            out["cos"].append(float(np.nanmedian(cos_err(res.G_J[s], res.grad_J[s]))))
            steps = np.linalg.norm(np.diff(res.theta_hat[w : w + T + 1], axis=0), axis=-1)
            out["step"].append(float(steps.max()))
            out["dh"].append(float((res.h_exact[w:, :, 0].min(axis=0) - h0).min()))
            out["h0_min"].append(float(h0.min()))
        return {k: np.array(v) for k, v in out.items()}

    return Deferred(configs, analyze)


def small_gradient(noise: bool, seed: int, n_periods: int) -> dict[str, np.ndarray]:
    """G_h near a point where ∇h = 0 (steering, frozen θ̂, k = 0).

    h depends on the centroid y only, through the collimator loss F_c(y), which is smallest
    (h largest) with the beam centred in the collimator, y = d = 2.88 mm: there ∇h = 0. The
    settings put the centroid at y = d − δ, y' = 0, for δ from 0.01 mm to 2.2 mm (near the
    barrier, y* = 0.64 mm), so ‖∇h‖ spans two decades. Measured: the instantaneous error of
    G_h (median and 90 % over the window) and the error of its window average, against Γ⊙∇h.
    """
    st = steering_plant(SCALED_UNIT_MRAD, noise=noise, seed=seed)
    par = default_params(st)
    deltas = np.logspace(-2.0, math.log10(2.2), 10)
    sheet = SteeringPlant(noise=False)  # the data sheet's unit: min_norm_setting as in it
    th = np.array(
        [to_units(sheet.min_norm_setting(COLL_OFFSET - d, 0.0), SCALED_UNIT_MRAD) for d in deltas]
    )
    fr = frozen_estimate(st, th, par, n_periods)
    gam = demod_gain(par.frequencies(3), par.omega_f, par.dt)
    gh = gam * st.exact(th).grad_h[:, 0, :]
    inst = rel_err(fr.G_h_steps[fr.n_transient :], gh[None])
    return {
        "delta": deltas,
        "norm": np.linalg.norm(gh / gam, axis=1),
        "inst_med": np.nanmedian(inst, axis=0),
        "inst_q90": np.nanquantile(inst, 0.9, axis=0),
        "avg": rel_err(fr.G_h, gh),
        "cos_med": np.nanmedian(cos_err(fr.G_h_steps[fr.n_transient :], gh[None]), axis=0),
    }


def paper_value(s: Sweep, which: str, factor: float = 1.0) -> float:
    """A sweep's error at a = factor·a_paper (NaN if that amplitude was not run)."""
    sel = np.isclose(s.a, factor * s.a_paper)
    arr = getattr(s, which)
    return float(arr[sel][0]) if arr is not None and sel.any() else math.nan
