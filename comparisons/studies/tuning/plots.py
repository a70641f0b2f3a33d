"""The tuning study's figures: steering recovery, pRad final errors, conditioning, Γ rates."""

from __future__ import annotations

from typing import Any

import numpy as np
from cbf_tune.comparisons.study import pyplot

from .cases import I_B_RECOVERED, I_C_TARGET

__all__ = ["conditioning_figure", "gamma_figure", "prad_figure", "steering_figure"]


def steering_figure(st: dict[str, Any]):
    """Median I_b(θ̂) and I_c(θ̂) over the noise seeds, per gain set."""
    plt = pyplot()
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(11, 4), sharex=True)
    for c in st["cases"]:
        ax1.plot(c.Ib_median, label=c.label)
        ax2.plot(c.Ic_median, label=c.label)
    ax1.axhline(I_B_RECOVERED, color="k", ls="--", lw=1)
    ax1.axvline(150, color="0.5", ls=":", lw=1)
    ax2.axhline(I_C_TARGET, color="k", ls="--", lw=1)
    ax1.set(
        xlabel="step",
        ylabel="I_b(θ̂) [mA] (median over seeds)",
        title="steering, 5 mrad unit: beam current",
    )
    ax2.set(
        xlabel="step",
        ylabel="I_c(θ̂) [mA] (median over seeds)",
        title="collimator current (≥ −0.55 targeted)",
    )
    for ax in (ax1, ax2):
        ax.grid(alpha=0.3)
    ax1.legend(fontsize=8)
    fig.tight_layout()
    return fig


def prad_figure(prad: dict[str, Any]):
    """Final J of every episode per method (log scale), noise-free and noisy."""
    plt = pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.6), sharey=True)
    for ax, (label, rows) in zip(axes, prad["rows"].items()):
        names = list(rows)
        data = [np.maximum(np.asarray(rows[n]["J_end"]), 1e-30) for n in names]
        ax.boxplot(data, showfliers=True)
        ax.set_xticks(
            range(1, len(names) + 1),
            [n.replace(", ", "\n").replace(" (", "\n(") for n in names],
            fontsize=7,
        )
        ax.axhline(1e-5, color="k", ls="--", lw=1)
        ax.set_yscale("log")
        ax.set_title(f"pRad, {prad['episodes']} episodes, {label}")
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("final J(θ̂) [m²]")
    fig.tight_layout()
    return fig


def conditioning_figure(cond: dict[str, Any]):
    """I_b along the steps: exact gradient descent against the designed ES runs."""
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(7, 4))
    for fac, path in cond["gd_path"].items():
        ax.plot(path, ls="--", label=f"exact gradient descent, α = {fac:g}/λ_max")
    for name, r in cond["runs"].items():
        ax.plot(r["Ib_median"], label=f"designed {name} (median over seeds)")
    ax.axhline(I_B_RECOVERED, color="k", lw=1)
    ax.set(xlabel="step", ylabel="I_b [mA]", title="steering, flat valley start")
    ax.set_xlim(0, max(len(r["Ib_median"]) for r in cond["runs"].values()))
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    return fig


def gamma_figure(rows: dict[str, Any]):
    """h(θ̂) against t per gain set (log scale): uncompensated, plain compensated and
    compensated with both fixes, with Theorem 2's slope c·k·ω_f from the filter's switch-on."""
    plt = pyplot()
    fig, axes = plt.subplots(1, len(rows), figsize=(4 * len(rows), 3.8))
    for ax, (label, row) in zip(np.atleast_1d(axes), rows.items()):
        for name in ("Safe ES (paper)", "compensated", "+ both"):
            r = row["runs"][name]
            if "refused" in r:
                ax.plot([], [], label=f"compensated {name}: refused (σ_min(R) too small)")
                continue
            h = np.asarray(r["h"])
            tag = f"compensated {name}" if name.startswith("+") else name
            ax.semilogy(r["t"], np.maximum(h, 1e-6), label=f"{tag} ({r['ratio']:.2f}×)")
        r = row["runs"]["Safe ES (paper)"]
        i0 = r["i_on"]
        t, h = np.asarray(r["t"])[i0:], np.asarray(r["h"])[i0:]
        ref = h[0] * np.exp(-row["theory"] * (t - t[0]))
        keep = ref >= 1e-6  # the panels' floor (h(θ̂) is drawn clipped at 1e-6)
        ax.semilogy(t[keep], ref[keep], "k:", lw=1, label="c·k·ω_f from the switch-on")
        # three decades below the switch-on: the fitted range (down to 5 %) with room, not
        # the O(a²) chatter at the barrier
        ax.set_ylim(bottom=max(1e-6, 1e-3 * h[0]))
        # and in time: until Theorem 2's exponential is 1.5 times past those three decades
        ax.set_xlim(0, min(float(r["t"][-1]), t[0] + 1.5 * np.log(1e3) / row["theory"]))
        ax.set(title=label, xlabel="t [s]")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    np.atleast_1d(axes)[0].set_ylabel("h(θ̂)")
    fig.tight_layout()
    return fig
