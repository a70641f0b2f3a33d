"""The steering study's figures: recovery, the knob-unit scan, the drift case."""

from __future__ import annotations

from typing import Any

import numpy as np
from cbf_tune.comparisons.studies.common.steering import DETUNE_MRAD
from cbf_tune.comparisons.study import pyplot
from cbf_tune.plants.steering import I_C_LIMIT, W_H, SteeringPlant

from cbf_tune import RunResult

from . import cases

__all__ = ["drift_figure", "recovery_figure", "scan_figure"]


def _band(ax, x, y, color, label, *, measured=None):
    """Median line and min–max band over episodes (axis 1); optional measured median."""
    if measured is not None:
        ax.plot(x, np.median(measured, axis=1), color=color, lw=0.6, alpha=0.45)
    ax.fill_between(x, y.min(axis=1), y.max(axis=1), color=color, alpha=0.2, lw=0)
    ax.plot(x, np.median(y, axis=1), color=color, lw=1.6, label=label)


def recovery_figure(
    runs: dict[str, tuple[SteeringPlant, RunResult]], kind: str, warmup: int, B: int
) -> Any:
    """I_b, I_c and the three kicks against step, (a) and (b) side by side.

    Legends are drawn in the right column only (the left one is full of data); the entries
    mean the same in both columns.
    """
    plt = pyplot()
    fig, axes = plt.subplots(3, 2, figsize=(12, 9.5), sharex=True)
    for col, (case, (plant, res)) in enumerate(runs.items()):
        N = res.n_steps
        x = np.arange(N)
        c = cases.CASE_COLOR[case]
        Ib = res.J_exact
        Ic = res.h_exact[:, :, 0] / W_H - I_C_LIMIT
        ax = axes[0, col]
        _band(ax, x, Ib, c, "model at θ̂ (median; band: min–max)", measured=res.signals["I_b"])
        ax.plot([], [], color=c, lw=0.6, alpha=0.45, label="measured at θ̂ + S (median)")
        ax.axhline(cases.I_B_OPT, color="k", lw=1.0, ls="--", label="optimum −1.8 mA")
        ax.axhline(cases.I_B_RECOVERED, color="0.4", lw=0.8, ls=":", label="recovered: −1.75 mA")
        ax.set_ylabel("I_b [mA]")
        ax.set_ylim(min(-1.9, float(Ib.min()) - 0.05), max(-0.9, float(Ib.max()) + 0.05))
        ax.set_title(f"{cases.CASE_LABEL[case]}: beam current I_b")
        ax = axes[1, col]
        _band(ax, x, Ic, c, "model at θ̂ (median; band: min–max)", measured=res.signals["I_c"])
        ax.plot([], [], color=c, lw=0.6, alpha=0.45, label="measured at θ̂ + S (median)")
        ax.axhline(-I_C_LIMIT, color="k", lw=1.0, ls="--", label="limit −0.5 mA (h = 0)")
        lo = min(-0.7, float(Ic.min()) - 0.05)
        ax.axhspan(lo, -I_C_LIMIT, color="#d62728", alpha=0.08, lw=0, label="unsafe (h < 0)")
        ax.set_ylim(lo, max(-0.2, float(Ic.max()) + 0.05))
        ax.set_ylabel("I_c [mA]")
        ax.set_title(f"{cases.CASE_LABEL[case]}: collimator current I_c")
        ax = axes[2, col]
        kick = res.theta_hat * plant.kick_per_unit  # [mrad]
        for j, k in enumerate(plant.knob_names):
            ax.fill_between(
                x, kick[:, :, j].min(axis=1), kick[:, :, j].max(axis=1), color=f"C{j}", alpha=0.2
            )
            ax.plot(x, np.median(kick[:, :, j], axis=1), color=f"C{j}", lw=1.4, label=k)
        ax.set_ylabel("setpoint θ̂ [mrad]")
        ax.set_xlabel("step (dt = 0.359 s)")
        ax.set_title(f"{cases.CASE_LABEL[case]}: steerer kicks (without the dither)")
        for a in axes[:, col]:
            a.axvline(warmup, color="0.5", lw=0.8, ls="-.", label=f"end of warm-up ({warmup})")
            a.axvline(
                cases.PAPER_STEPS,
                color="#9467bd",
                lw=0.9,
                ls=":",
                label=f"step {cases.PAPER_STEPS} (paper)",
            )
            a.grid(alpha=0.3)
    for a in axes[:2, 1]:
        a.legend(loc="best", fontsize=7)
    axes[2, 1].legend(loc="center right", fontsize=7)
    d = DETUNE_MRAD[kind]
    fig.suptitle(
        f"Detuned start ({kind}: TBSM502P01 {d:+.1f} mrad from the manual optimum), Safe ES "
        f"with the paper's parameters, {B} noise seeds",
        fontsize=10,
    )
    fig.tight_layout()
    return fig


def scan_figure(units: list[float], scan: dict[str, np.ndarray], s_max: float, steps: int) -> Any:
    plt = pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2))
    u = np.asarray(units)
    for ax, (q, what, title) in zip(axes, (("Ib", "I_b", "beam current"), ("h", "h", "safety"))):
        for key, lab, mk in (
            (f"{q}100", f"step {cases.PAPER_STEPS}", "o"),
            (f"{q}_end", f"step {steps}", "s"),
        ):
            v = scan[key]
            med = np.median(v, axis=1)
            ax.errorbar(
                u, med, yerr=[med - v.min(1), v.max(1) - med],
                marker=mk, ms=4, capsize=3, lw=1.2, label=f"{what}(θ̂) at {lab}",
            )  # fmt: skip
        ax.set_title(f"{title} after the recovery")
    ax = axes[0]
    ax.axhline(cases.I_B_OPT, color="k", lw=1.0, ls="--", label="optimum −1.8 mA")
    ax.set_ylabel("I_b [mA] (median, bars: min–max)")
    ax = axes[1]
    ax.axhline(0.0, color="k", lw=1.0, label="h = 0 (I_c = −0.5 mA)")
    ax.set_ylabel("h [1] (median, bars: min–max)")
    for ax in axes:
        ax.axvline(
            s_max, color="#d62728", lw=1.0, ls=":",
            label=f"stability bound {s_max:.2f} mrad: λ_max = 1/(k ω_f dt)",
        )  # fmt: skip
        ax.set_xscale("log")
        ax.set_xticks(u)
        ax.set_xticklabels([f"{x:g}" for x in u])
        ax.minorticks_off()
        ax.set_xlabel("knob unit [mrad per unit] (same a, k, c, M⁺ in that unit)")
        ax.grid(alpha=0.3)
        ax.legend(loc="best", fontsize=7)
    fig.suptitle(
        "Paper's parameters in different knob units, unsafe detuned start (TBSM502P01 +0.5 mrad)",
        fontsize=10,
    )
    fig.tight_layout()
    return fig


def drift_figure(
    res: RunResult, frozen: dict[str, np.ndarray], drift_y0: np.ndarray, B: int
) -> Any:
    plt = pyplot()
    fig, axes = plt.subplots(3, 1, figsize=(10, 8.5), sharex=True)
    x = np.arange(res.n_steps)
    c = cases.CASE_COLOR["scaled"]
    ax = axes[0]
    _band(ax, x, res.J_exact, c, "Safe ES, model at θ̂ (median, min–max)")
    ax.plot(x, frozen["Ib"], color="0.3", lw=1.2, ls="--", label="setting frozen at u*")
    ax.axhline(cases.I_B_OPT, color="k", lw=0.8, ls=":", label="optimum −1.8 mA (any drift)")
    ax.set_ylabel("I_b [mA]")
    ax.legend(loc="lower left", fontsize=7)
    ax = axes[1]
    _band(ax, x, res.h_exact[:, :, 0], c, "Safe ES, model at θ̂")
    ax.plot(x, frozen["h"], color="0.3", lw=1.2, ls="--", label="setting frozen at u*")
    ax.axhline(0.0, color="k", lw=0.8)
    ax.axhline(
        frozen["pred"], color="#ff7f0e", lw=1.0, ls="-.",
        label="CBF lag estimate −max|ḣ_drift|/(c k ω_f)",
    )  # fmt: skip
    ax.set_ylabel("h [1]")
    ax.legend(loc="lower left", fontsize=7)
    ax = axes[2]
    ax.plot(x, drift_y0, color="k", lw=1.2)
    ax.set_ylabel("orbit error y₀ [mm]")
    ax.set_xlabel("step (dt = 0.359 s)")
    for a in axes:
        a.grid(alpha=0.3)
    fig.suptitle(
        f"Drift: y₀ = 1.5 mm + {cases.DRIFT_Y0_MM:g} mm·sin(2π t / "
        f"{cases.DRIFT_PERIOD_STEPS} steps), "
        f"Safe ES in {cases.UNIT_MRAD:g} mrad units from u*, {B} noise seeds",
        fontsize=10,
    )
    fig.tight_layout()
    return fig
