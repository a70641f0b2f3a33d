"""Shared helpers of the scratch gain-design experiments (not a library module).

Run the experiments as scripts from the repository root, e.g.
``python comparisons/scratch_gains/steering_recovery.py``; each prints its numbers.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from cbf_tune import tune
from cbf_tune.core.scaling import ScaledController, Scaling

#: The steering study's recovery threshold and safety limit (comparisons/studies/steering.py).
I_B_RECOVERED = -1.75
I_C_TARGET = -0.55


def timed(label: str):
    """Context manager printing the wall time of a block."""

    class _T:
        def __enter__(self):
            self.t0 = time.perf_counter()
            return self

        def __exit__(self, *exc):
            print(f"  [{label}: {time.perf_counter() - self.t0:.1f} s]")

    return _T()


def run_scaled(plant, ctrl_cls, params, theta0, steps, scaling: Scaling, **ctrl_kw):
    """``tune`` a controller built in scaled coordinates on a raw-unit plant."""
    inner = ctrl_cls(params, scaling.to_scaled(np.asarray(theta0, dtype=float)), **ctrl_kw)
    return tune(plant, ScaledController(inner, scaling), steps, progress=False, record_exact=True)


@dataclass
class SteeringStats:
    """Per-episode numbers of a steering run (model values at θ̂ unless 'measured')."""

    first_recovered: np.ndarray  # first step with I_b(θ̂) ≤ −1.75 (−1: never)
    recovered_by_150: int
    Ic_end_warmup: np.ndarray
    Ic_min_after_warmup: np.ndarray
    Ic_min_after_safe: np.ndarray  # after I_c(θ̂) first reaches ≥ −0.55
    below_start: np.ndarray  # steps after warm-up with I_c(θ̂) below its start value
    Ib_end: np.ndarray
    Ic_end: np.ndarray
    h_meas_min: float

    def line(self, label: str) -> str:
        fr = self.first_recovered
        hit = fr[fr >= 0]
        med = f"{np.median(hit):.0f}" if hit.size else "-"
        return (
            f"{label}: I_b ≤ −1.75 by step 150 in {self.recovered_by_150}/{fr.size} seeds "
            f"(first step median {med}, range {fr.min()}–{fr.max()}); I_c(θ̂) end of warm-up "
            f"{self.Ic_end_warmup.min():.3f}; min after warm-up "
            f"{self.Ic_min_after_warmup.min():.3f}; "
            f"min after first reaching −0.55: {np.nanmin(self.Ic_min_after_safe):.3f}; steps below "
            f"the start value {int(self.below_start.sum())}; end I_b {np.median(self.Ib_end):.3f}, "
            f"I_c {np.median(self.Ic_end):.3f} (median); min measured h {self.h_meas_min:.2f}"
        )


def steering_stats(res, warmup: int) -> SteeringStats:
    Ib = res.J_exact
    Ic = res.h_exact[:, :, 0] / 10.0 - 0.5
    rec = Ib <= I_B_RECOVERED
    first = np.where(rec.any(0), rec.argmax(0), -1)
    by150 = int(((first >= 0) & (first < 150)).sum())
    ok = Ic >= I_C_TARGET
    after = []
    for b in range(Ic.shape[1]):
        idx = np.flatnonzero(ok[:, b])
        after.append(float(Ic[idx[0] :, b].min()) if idx.size else np.nan)
    start = Ic[0]
    return SteeringStats(
        first_recovered=first,
        recovered_by_150=by150,
        Ic_end_warmup=Ic[warmup],
        Ic_min_after_warmup=Ic[warmup:].min(axis=0),
        Ic_min_after_safe=np.array(after),
        below_start=(Ic[warmup:] < start[None, :] - 1e-9).sum(axis=0),
        Ib_end=Ib[-1],
        Ic_end=Ic[-1],
        h_meas_min=float(res.h.min()),
    )


def prad_summary(plant, res, starts) -> dict:
    """Final J, h at θ̂ (model), safety of the run (measured), per the issue's pRad targets."""
    th = np.clip(res.theta_hat_final, plant.lower, plant.upper)
    Je, he, _ = plant.values(th)
    h0 = plant.values(starts)[1][:, 0]
    safe0 = h0 >= 0
    hm = res.h[:, :, 0]
    return {
        "median_J": float(np.median(Je)),
        "q90_J": float(np.quantile(Je, 0.9)),
        "end_unsafe": int((he[:, 0] < 0).sum()),
        "min_h_end": float(he[:, 0].min()),
        "safe_starts": int(safe0.sum()),
        "safe_start_min_meas_h": float(hm[:, safe0].min()),
        "safe_starts_below_-0.02": int((hm[:, safe0] < -0.02).any(axis=0).sum()),
    }


def fmt_prad(label: str, s: dict) -> str:
    return (
        f"{label:<34} median J {s['median_J']:.2e}  q90 {s['q90_J']:.2e}  end unsafe "
        f"{s['end_unsafe']:>3}  min h(θ̂) end {s['min_h_end']:+.4f}  safe starts below −0.02: "
        f"{s['safe_starts_below_-0.02']}/{s['safe_starts']} "
        f"(min measured {s['safe_start_min_meas_h']:+.4f})"
    )
