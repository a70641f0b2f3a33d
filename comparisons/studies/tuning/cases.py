"""The tuning study's experiments: designed gains, Newton Safe ES, COBYLA, Γ compensation.

Each function runs one experiment of issue 11's "Must show" list and returns plain numbers
(and the few trajectories the figures draw). Gains designed by :mod:`cbf_tune.design` are
in scaled knob units (:class:`~cbf_tune.core.scaling.Scaling`); the controllers built from
them run on the raw-unit plants through :class:`~cbf_tune.core.scaling.ScaledController`.
"""

from __future__ import annotations

import shlex
from dataclasses import dataclass
from typing import Any

import numpy as np
from cbf_tune.comparisons.studies.common.lebt import B_MIN, W_H, choose_start
from cbf_tune.comparisons.studies.common.steering import detuned_start
from cbf_tune.plants.steering import I_C_LIMIT, SteeringPlant
from cbf_tune.plants.steering import W_H as W_H_STEER
from scipy.optimize import minimize

from cbf_tune import SafeES, default_params, make_plant, tune
from cbf_tune.core.fast_es import CompensatedSafeES, NewtonSafeES
from cbf_tune.core.scaling import ScaledController, Scaling
from cbf_tune.design import DesignLimits, design_from_model, hessians
from cbf_tune.design.probe import (
    design_from_probe,
    estimate_from_record,
    probe_amplitude,
    simulate_probe,
)

from .gamma import decay_rate, gamma_rates

__all__ = [
    "I_B_RECOVERED",
    "I_C_TARGET",
    "NOISE",
    "conditioning",
    "decay_rate",
    "gamma_rates",
    "lebt_compare",
    "prad_compare",
    "steering_recovery",
]

#: The steering targets of issue 11 [mA]: I_b(θ̂) ≤ −1.75, I_c(θ̂) ≥ −0.55.
I_B_RECOVERED = -1.75
I_C_TARGET = -0.55
#: pRad noise of issue 11 (σ_J [m²], σ_h per measurement).
NOISE = {"noise-free": {}, "noisy": {"noise_J": 1e-5, "noise_h": 2e-3}}
#: pRad: a safe start may measure h ≥ −0.01 from the dither (half the target's −0.02; the
#: other half covers noise, 4σ_h = 0.008); noise may cost at most 2e-6 m² of J.
PRAD_LIMITS = {"noise-free": DesignLimits(dip=0.01), "noisy": DesignLimits(dip=0.01, J_noise=2e-6)}
#: COBYLA's first trust radius [knob units] (scipy's default 1.0 probes far beyond the
#: barrier: every safe start then measures h < −0.02).
RHOBEG = 0.05
#: Steering: the measured h may dip 0.5 (I_c −0.55 mA) below the barrier on a safe path,
#: must stay above the example config's floor h = −2 with 4σ_h to spare; ω ≤ 1.75 rad/s
#: (the paper's); noise may cost at most 0.01 mA of I_b.
STEER_LIMITS = DesignLimits(dip=0.5, h_floor=-1.75, omega_max=1.75, J_noise=0.01)
#: The probe's frequencies: (4, 5, 7)·0.25, collision-free for the Hessian too.
PROBE_OMEGAS = (1.0, 1.25, 1.75)
#: Conditioning: the start is the minimum-norm setting with the centroid at y = 1.12 mm.
Y_VALLEY = 1.12
COND_LIMITS = DesignLimits(dip=0.5, omega_max=1.75, J_noise=0.03)


def _run_scaled(plant, ctrl_cls, params, theta0, steps, scaling: Scaling, **kw):
    """``tune`` a controller built in scaled coordinates on a raw-unit plant."""
    inner = ctrl_cls(params, scaling.to_scaled(np.asarray(theta0, dtype=float)), **kw)
    return tune(plant, ScaledController(inner, scaling), steps, progress=False, record_exact=True)


def _first(mask: np.ndarray) -> np.ndarray:
    """First step (per episode) where ``mask`` (steps, B) holds; −1: never."""
    return np.where(mask.any(0), mask.argmax(0), -1)


# ------------------------------------------------------------------ steering
@dataclass
class SteeringCase:
    """Per-seed numbers of one steering run (model values at θ̂)."""

    label: str
    params: Any
    first_recovered: np.ndarray  # first step with I_b(θ̂) ≤ −1.75 (−1: never)
    Ic_min_after_warmup: np.ndarray
    Ic_min_after_safe: np.ndarray  # after I_c(θ̂) first reaches ≥ −0.55 (nan: never)
    below_start: np.ndarray  # steps after warm-up with I_c(θ̂) below its start value
    Ib_end: np.ndarray
    Ic_end: np.ndarray
    h_meas_min: float
    Ib_median: np.ndarray  # (steps,) median over seeds, for the figure
    Ic_median: np.ndarray

    def recovered_by(self, step: int) -> int:
        fr = self.first_recovered
        return int(((fr >= 0) & (fr < step)).sum())


def _steering_case(label: str, res, params) -> SteeringCase:
    w = params.warmup_steps
    Ib = res.J_exact
    Ic = res.h_exact[:, :, 0] / W_H_STEER - I_C_LIMIT
    ok = Ic >= I_C_TARGET
    after = [
        float(Ic[np.flatnonzero(ok[:, b])[0] :, b].min()) if ok[:, b].any() else np.nan
        for b in range(Ic.shape[1])
    ]
    return SteeringCase(
        label=label,
        params=params,
        first_recovered=_first(Ib <= I_B_RECOVERED),
        Ic_min_after_warmup=Ic[w:].min(axis=0),
        Ic_min_after_safe=np.array(after),
        below_start=(Ic[w:] < Ic[0][None, :] - 1e-9).sum(axis=0),
        Ib_end=Ib[-1],
        Ic_end=Ic[-1],
        h_meas_min=float(res.h.min()),
        Ib_median=np.median(Ib, axis=1),
        Ic_median=np.median(Ic, axis=1),
    )


def steering_recovery(*, episodes: int, steps: int, seed: int) -> dict[str, Any]:
    """Steering, 5 mrad unit, the steering study's unsafe detuned start, noise on.

    Paper's gains (reference), gains designed from the model, gains designed from a
    simulated probe of the plant (a small probe sizes a second one, both at the start,
    k = 0, on their own noise seeds). Returns the cases and the probe's numbers.
    """
    u0 = detuned_start("unsafe")
    th0 = np.repeat(u0[None], episodes, axis=0)

    def plant(s=seed):
        return SteeringPlant(noise=True, seed=s, out_of_bounds="clip")

    sc = Scaling.for_plant(plant())
    par = default_params(plant())
    cases = [
        _steering_case("paper's gains", _run_scaled(plant(), SafeES, par, th0, steps, sc), par)
    ]
    d = design_from_model(
        plant(), u0, algo="compensated", limits=STEER_LIMITS, J_goal=I_B_RECOVERED, horizon=steps
    )
    res = _run_scaled(plant(), CompensatedSafeES, d.params, th0, steps, d.scaling)
    cases.append(_steering_case("designed from the model", res, d.params))
    small = estimate_from_record(
        simulate_probe(plant(seed + 101), u0, a=0.002, omegas=PROBE_OMEGAS, dt=par.dt, steps=100)
    )
    a_probe = probe_amplitude(small, h_floor=STEER_LIMITS.h_floor)
    rec = simulate_probe(
        plant(seed + 102), u0, a=a_probe, omegas=PROBE_OMEGAS, dt=par.dt, steps=400
    )
    est = estimate_from_record(rec)
    p = plant()
    dp = design_from_probe(
        est,
        lower=p.lower,
        upper=p.upper,
        algo="compensated",
        limits=STEER_LIMITS,
        horizon=steps,
        J_goal=I_B_RECOVERED,
        names=p.knob_names,
    )
    res = _run_scaled(plant(), CompensatedSafeES, dp.params, th0, steps, dp.scaling)
    cases.append(_steering_case("designed from a probe", res, dp.params))
    Ic0 = float(SteeringPlant(noise=False).values(u0)[1][0]) / W_H_STEER - I_C_LIMIT
    return {
        "cases": cases,
        "Ic_start": Ic0,
        "Ib_start": float(SteeringPlant(noise=False).values(u0)[0]),
        "probe_a": float(a_probe),
        "probe_h_min": float(rec.h.min()),
        "tables": {"model": d.table(), "probe": dp.table()},
    }


# ------------------------------------------------------------------------ pRad
def _prad_summary(Je: np.ndarray, he: np.ndarray, hmeas: np.ndarray, safe0) -> dict[str, Any]:
    """Final J and h (model at θ̂), and the safety of the measured h over the run.

    ``hmeas`` (steps, B) or a list of per-episode arrays (COBYLA)."""
    if isinstance(hmeas, list):
        hmin = np.array([x.min() for x in hmeas])
    else:
        hmin = hmeas.min(axis=0)
    pts = [np.asarray(x) for x in hmeas] if isinstance(hmeas, list) else list(hmeas.T)
    below = sum(int((pts[b] < -0.02).sum()) for b in np.flatnonzero(safe0))
    total = sum(pts[b].size for b in np.flatnonzero(safe0))
    return {
        "J_end": Je,
        "safe_points_below": below / max(total, 1),
        "median_J": float(np.median(Je)),
        "q90_J": float(np.quantile(Je, 0.9)),
        "end_unsafe": int((he < 0).sum()),
        "min_h_end": float(he.min()),
        "safe_starts": int(safe0.sum()),
        "safe_min_meas_h": float(hmin[safe0].min()),
        "safe_below": int((hmin[safe0] < -0.02).sum()),
    }


def _cobyla(plant, starts, budget):
    """COBYLA per episode (h ≥ 0 its constraint); final θ and the measured h of each call."""
    finals, hs = [], []
    for th0 in starts:
        seen: list[float] = []
        cache: dict[bytes, tuple[float, float]] = {}

        def meas(x, seen=seen, cache=cache):
            key = x.tobytes()
            if key not in cache:
                m = plant.measure(np.clip(x, plant.lower, plant.upper))
                seen.append(float(m.h[0]))
                cache[key] = (float(m.J), float(m.h[0]))
            return cache[key]

        res = minimize(
            lambda x, meas=meas: meas(x)[0],
            th0,
            method="COBYLA",
            constraints=[{"type": "ineq", "fun": lambda x, meas=meas: meas(x)[1]}],
            options={"maxiter": budget, "rhobeg": RHOBEG},
        )
        finals.append(np.clip(res.x, plant.lower, plant.upper))
        hs.append(np.array(seen))
    return np.array(finals), hs


#: The pRad rows' design, by the CLI (:func:`prad_design_command`): the margins of
#: :data:`PRAD_LIMITS` as ``--limit`` options, the noise as plant options.
PRAD_DESIGN = (
    "cbf-tune design prad --algo {algo} --start random --episodes {n} --seed {seed} "
    "--goal 1e-6 --horizon {steps} {limits}{options}--out {out}"
)


def prad_design_command(
    algo: str, label: str, *, n: int, seed: int, steps: int, out, validate: int | None = None
) -> str:
    """The ``cbf-tune design`` command of one designed pRad row (a user reproduces it);
    ``validate``: ``--validate N`` (fewer validation episodes, for a reduced run)."""
    lim = PRAD_LIMITS[label]
    limits = f"--limit dip={lim.dip:g} " + (
        f"--limit J_noise={lim.J_noise:g} " if lim.J_noise is not None else ""
    )
    options = "".join(f"--option {k}={v:g} " for k, v in NOISE[label].items())
    if validate is not None:
        options += f"--validate {int(validate)} "
    return PRAD_DESIGN.format(
        algo=algo, n=n, seed=seed, steps=steps, limits=limits, options=options,
        out=shlex.quote(str(out)),
    )  # fmt: skip


def _cli_design(command: str) -> tuple[dict[str, Any], int]:
    """Run a ``cbf-tune design`` command in-process; (its gain file's tables, exit status)."""
    import contextlib
    import io
    import tomllib

    from cbf_tune.cli.main import main

    argv = shlex.split(command)[1:]
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf), contextlib.redirect_stderr(buf):
        code = main([*argv, "--overwrite"])
    out = argv[argv.index("--out") + 1]
    try:
        with open(out, "rb") as f:
            return tomllib.load(f), code
    except OSError as exc:
        msg = f"{command} wrote no gain file (exit {code}):\n{buf.getvalue()}"
        raise RuntimeError(msg) from exc


def prad_compare(
    *, episodes: int, steps: int, seed: int, design_starts: int = 10, validate: int | None = None
) -> dict[str, Any]:
    """pRad, the ``prad-episodes`` starts: paper's gains, designed Safe ES / compensated /
    Newton, COBYLA with the same evaluation budget; noise-free and noisy.

    Starts as the ``prad-episodes`` study (``random_starts(B, rng=default_rng(seed + 7919))``).
    The designed rows' gains are made by the CLI (:func:`prad_design_command`: ``cbf-tune
    design prad --start random --episodes design_starts --seed seed + 1``, whose starts are
    not the episodes'), and run as ``cbf-tune run prad --config FILE`` runs them (the gain
    file's ``[es]`` and ``[scaling]``; Newton with the file's one ``hessian0``), so a user's
    two commands reproduce each row.
    """
    import tempfile

    from cbf_tune.runs.runner import run

    base = make_plant("prad", out_of_bounds="clip")
    starts = base.random_starts(episodes, rng=np.random.default_rng(seed + 7919), spread=0.2)
    h0 = base.values(starts)[1][:, 0]
    safe0 = h0 >= 0
    out: dict[str, Any] = {"episodes": episodes, "safe_starts": int(safe0.sum()), "rows": {}}
    out["commands"] = {}

    def summary(res):
        th = np.clip(res.theta_hat_final, base.lower, base.upper)
        Je, he, _ = base.values(th)
        return _prad_summary(np.asarray(Je), he[:, 0], res.h[:, :, 0], safe0)

    for label, noise in NOISE.items():
        rows: dict[str, dict[str, Any]] = {}

        def plant(noise=noise):
            return make_plant("prad", out_of_bounds="clip", seed=seed + 5, **noise)

        res = tune(
            plant(), SafeES(default_params(base), starts), steps, progress=False, record_exact=False
        )
        rows["paper's gains, Safe ES"] = summary(res)
        for algo, name in (
            ("safe", "SafeES"),
            ("compensated", "CompensatedSafeES"),
            ("newton", "NewtonSafeES"),
        ):
            with tempfile.TemporaryDirectory() as tmp:
                cmd = prad_design_command(
                    algo, label, n=design_starts, seed=seed + 1, steps=steps,
                    out=f"{tmp}/prad-{algo}.toml", validate=validate,
                )  # fmt: skip
                table, code = _cli_design(cmd)
            es = dict(table["es"])
            es.pop("algo")
            res = run(
                {
                    "plant": "prad", "algo": algo, "params": es, "scaling": table["scaling"],
                    "plant_options": {"out_of_bounds": "clip", "seed": seed + 5, **noise},
                    "theta0": starts.tolist(), "episodes": episodes, "steps": steps,
                    "record_exact": False,
                },
                progress=False,
            )  # fmt: skip
            out["commands"][f"{label}, {name}"] = cmd.replace(f"{tmp}/", "")
            rows[f"designed, {name}"] = {**summary(res), "params": es, "design_exit": code}
        fin, hs = _cobyla(plant(), starts, steps)
        Je, he, _ = base.values(fin)
        rows[f"COBYLA (≤ {steps} evaluations)"] = {
            **_prad_summary(np.asarray(Je), he[:, 0], hs, safe0),
            "evaluations": int(np.median([x.size for x in hs])),
        }
        out["rows"][label] = rows
    return out


# ------------------------------------------------------------------------ LEBT
def lebt_compare(*, steps: int, seed: int) -> dict[str, Any]:
    """LEBT, the LEBT studies' start: the paper's gains against designed Safe ES (J, b).

    Designed from the model at that start (Hessians by differences of the exact gradient:
    the CasADi Hessian of the LEBT's integrator graph is too large to build quickly).
    """
    plant = make_plant("lebt", out_of_bounds="clip")
    st = choose_start(plant, seed=seed)
    opt = plant.optimum(st.theta)

    def end(res):
        th = np.clip(np.asarray(res.theta_hat_final).reshape(-1, plant.n), plant.lower, plant.upper)
        J, h, _ = plant.values(th)
        bm = res.h[:, 0, 0] / W_H + B_MIN
        return {
            "J": float(np.ravel(J)[0]),
            "b": float(np.ravel(h)[0] / W_H + B_MIN),
            "b_meas_min": float(bm.min()),
        }

    rows = {
        "paper's gains": end(
            tune(
                plant,
                SafeES(default_params(plant), st.theta),
                steps,
                progress=False,
                record_exact=False,
            )
        )
    }
    d = design_from_model(
        plant,
        st.theta,
        algo="safe",
        limits=DesignLimits(dip=0.5),
        horizon=steps,
        hessian_method="fd",
        search_frequencies=False,
        path_points=6,
    )
    res = _run_scaled(plant, SafeES, d.params, st.theta, steps, d.scaling)
    rows["designed (Safe ES)"] = {**end(res), "params": d.params}
    return {
        "start": {"J": float(st.J), "b": float(st.b)},
        "rows": rows,
        "optimum": {"J": float(opt.J), "b": float(opt.h[0]) / W_H + B_MIN},
    }


# ---------------------------------------------------------------- conditioning
def _gradient_descent(plant, u0, alpha, max_steps=20_000) -> tuple[int, np.ndarray]:
    u, path = u0.copy(), []
    for i in range(max_steps + 1):
        e = plant.exact(u)
        path.append(float(e.J))
        if float(e.J) <= I_B_RECOVERED:
            return i, np.array(path)
        u = np.clip(u - alpha * e.grad_J, plant.lower, plant.upper)
    return -1, np.array(path)


def conditioning(*, episodes: int, steps: int, seed: int) -> dict[str, Any]:
    """Steering from a setting suboptimal only along the flat valley (module docstring of
    the study): exact-gradient descent at the Euler limit against designed Newton Safe ES
    (and the designed compensated gradient Safe ES), steps to I_b ≤ −1.75 mA.

    Euler limit: the ES loop's dt·k·ω_f·λ_max = 1 is α = 1/λ_max for descent θ ← θ − α∇J,
    λ_max the largest eigenvalue of ∇²J met on the straight path to the constrained
    optimum; descent's own stability limit α < 2/λ_max is shown at α = 1.9/λ_max too.
    """
    exact = SteeringPlant(noise=False)
    u0 = exact.min_norm_setting(Y_VALLEY, 0.0)
    lam0 = np.linalg.eigvalsh(hessians(exact, u0)[0][0])
    u_opt = exact.min_norm_setting(0.6367, 0.0)
    path = u0 + np.linspace(0, 1, 21)[:, None] * (u_opt - u0)
    lam_max = float(np.linalg.eigvalsh(hessians(exact, path)[0]).max())
    gd = {fac: _gradient_descent(exact, u0, fac / lam_max) for fac in (1.0, 1.9)}
    th0 = np.repeat(u0[None], episodes, axis=0)
    runs = {}
    for algo, cls in (("newton", NewtonSafeES), ("compensated", CompensatedSafeES)):
        d = design_from_model(
            SteeringPlant(noise=True),
            u0,
            algo=algo,
            limits=COND_LIMITS,
            J_goal=I_B_RECOVERED,
            horizon=steps,
        )
        plant = SteeringPlant(noise=True, seed=seed, out_of_bounds="clip")
        res = _run_scaled(plant, cls, d.params, th0, steps, d.scaling)
        runs[cls.__name__] = {
            "first": _first(res.J_exact <= I_B_RECOVERED),
            "Ib_median": np.median(res.J_exact, axis=1),
            "Ic_min": float((res.h_exact[:, :, 0] / W_H_STEER - I_C_LIMIT).min()),
            "params": d.params,
        }
    return {
        "u0": u0,
        "Ib_start": float(exact.exact(u0).J),
        "eig_start": lam0,
        "lam_max": lam_max,
        "gd_steps": {fac: n for fac, (n, _) in gd.items()},
        "gd_path": {fac: p for fac, (_, p) in gd.items()},
        "runs": runs,
    }
