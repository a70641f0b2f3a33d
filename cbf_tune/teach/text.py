r"""What the teaching page says: the side panel of a step, the narrative, Theorem 2.

:func:`panel_html` works one step of the Safe ES run through the filter's arithmetic (a
:class:`~cbf_tune.teach.step.StepView`). :data:`NARRATIVE` explains the figures with
"try this" prompts, and :data:`THEOREM` with :func:`bound_html` put the paper's
practical-safety statement (Theorem 2, eq. practical_safety_inequality) beside the drawn bound,

.. math:: h(\theta(t)) \ge h(\theta(t_0))\,e^{-c k \omega_f (t-t_0)} + O(\delta),

with what the O(δ) term holds (the dither's O(a), the averaging's O(1/ω)), where the
theorem's assumptions fail, and how this run stands against the bound
(:func:`~cbf_tune.teach.lesson.bound_check`). Equations are written in LaTeX between
``$…$`` for Panel's Markdown pane, which typesets them with MathJax (served by the page's
own server, no network).
"""

from __future__ import annotations

import html
import re

import numpy as np

from .lesson import BoundCheck, Settings
from .step import StepView
from .words import H_EXACT, H_MEASURED

__all__ = ["NARRATIVE", "THEOREM", "THETA_HAT", "bound_html", "panel_html"]

_INLINE = re.compile(r"(?<![$\\])\$([^$]+?)\$(?!\$)")


def markdown_math(text: str) -> str:
    """Inline ``$x$`` as MathJax's ``\\(x\\)`` (escaped for Markdown); ``$$…$$`` stays."""
    return _INLINE.sub(lambda m: "\\\\(" + m.group(1) + "\\\\)", text)


#: θ̂ in HTML with the hat drawn by CSS: fonts without the combining circumflex (U+0302)
#: would show "θ^".
THETA_HAT = (
    "<span style='display:inline-block;position:relative'>θ<span style='position:absolute;"
    "left:0.12em;top:-0.55em;font-size:0.8em'>^</span></span>"
)

_TABLE = (
    "<table style='border-collapse:separate;border-spacing:8px 1px;"
    "font-family:monospace;font-size:12px'>"
)

NARRATIVE_SOURCE = r"""
### What the page shows
**The plane** (left): contours of the cost $J$, the unsafe set (red) bounded by the
barrier $h = 0$, and the paths of the estimate $\hat\theta$ of Safe ES (blue) and
Classical ES (red) from the same start. The machine is given the dithered setting
$\theta = \hat\theta + a\sin(\omega t)$ (faint). The arrows are the filter at the exact
gradients: $-\nabla J$ (grey) and the filtered direction $-\nabla J + v$ (blue).

**h(t)** (right, top): the safety metric along both runs, *exact at θ̂* (solid) and
*measured at θ* (faint), with the barrier bound of Theorem 2 (dotted green).

**G_J, G_h** (right): what the dither estimates. The demodulated estimates, averaged
over one dither period, follow the exact gradients at $\hat\theta$ (dashed).

**The side panel** works the filter through at the step of the player: the estimates, the
correction $v$ and the CBF condition $c\,\eta_h + G_h^\top(-G_J + v) \ge 0$.

### Try this
1. **Lower c** (to 0.2) and watch Safe ES approach the barrier more slowly: the bound
   decays as $e^{-c k \omega_f t}$.
2. **Start unsafe**: click inside the red region (on *quadratic*, at (2, 2)) and watch
   $h$ climb back above 0, along the bound that rises towards 0.
3. **Raise a** (to 0.2) until the faint dithered $\theta$ crosses the barrier: $\theta$
   leaves the safe set by up to $a$ even while $\hat\theta$ stays inside.
4. **Switch the QP on two_constraints**: choose *two_constraints* (QP only) and play the
   run; the side panel marks which of the rows $h_1$, $h_2$ binds.
"""


NARRATIVE = markdown_math(NARRATIVE_SOURCE)


#: Theorem 2 beside the bound (typeset once: MathJax is the costly part of a redraw).
THEOREM = markdown_math(
    "**Theorem 2 (practical safety).** For $k$, $\\omega_f$, $a$ small enough,\n\n"
    "$$h(\\theta(t)) \\ge h(\\theta(t_w))\\, e^{-c k \\omega_f (t-t_w)} + O(\\delta)$$\n\n"
    "The green curve drops the $O(\\delta)$ term. It holds $O(a)$: $\\theta$ sits up to "
    "$a$ away from $\\hat\\theta$, and the estimates $G_h$, $\\eta_h$ carry a curvature "
    "bias of order $a$; and $O(1/\\omega)$: the estimates are averages over dither periods. "
    "So the bound holds *practically*, within that allowance.\n\n"
    "**Where the assumptions fail:** a vanishing $\\nabla h$ (the filter cannot steer, "
    "$M^+$ caps it), a large $a$ (the dither crosses the barrier), a fast $k$ (the "
    "averaging behind the estimates breaks down)."
)


def bound_html(check: BoundCheck, s: Settings) -> str:
    """How this run stands against the drawn bound, in the words of :data:`THEOREM`."""
    h = f"h {H_EXACT}"
    if check.worst_gap > 0:
        out = (
            f"In this run {h} is below the drawn bound at {100 * check.fraction_below:.0f} % "
            f"of the steps after the warm-up, by up to {check.worst_gap:.3g} (a = {s.a:g})."
        )
    else:
        out = f"In this run {h} stays above the drawn bound at every step."
    if check.start_unsafe:
        out += (
            f" From an unsafe start the bound rises towards 0 and h climbs back with it (to "
            f"{check.end_h:.3g} at the end): the theorem promises the safe side only up to "
            "O(δ)."
        )
    if check.fraction_below > 0.5:
        out += (
            " Most of the run is below the bound: read it as these settings leaving the "
            "theorem's small-parameter conditions (here the bound asks h to recover at "
            f"c·k·ω_f = {s.c * s.k * s.omega_f:.3g} /s, faster than the estimates can follow)."
        )
    return f"<div class='teach-bound-inner' style='font-size:13px'>{html.escape(out)}</div>"


def _vec(x: np.ndarray) -> str:
    return "(" + ", ".join(f"{float(v):.4g}" for v in np.ravel(x)) + ")"


def _estimates(sv: StepView) -> list[str]:
    e = html.escape
    out = [
        _TABLE,
        f"<tr><th></th><th>estimate</th><th>{H_EXACT.replace('θ̂', THETA_HAT)}</th></tr>",
        f"<tr><td>{THETA_HAT} / θ</td><td>{_vec(sv.theta_hat)}</td>"
        f"<td>θ = {_vec(sv.theta)}</td></tr>",
        f"<tr><td>G_J / ∇J</td><td>{_vec(sv.G_J)}</td><td>{_vec(sv.grad_J)}</td></tr>",
    ]
    for j, row in enumerate(sv.rows):
        out.append(
            f"<tr><td>η_h / {e(row.name)}</td><td>{sv.eta_h[j]:.4g}</td><td>{sv.h[j]:.4g}</td></tr>"
            f"<tr><td>G_h / ∇{e(row.name)}</td><td>{_vec(sv.G_h[j])}</td>"
            f"<td>{_vec(sv.grad_h[j])}</td></tr>"
        )
    out.append("</table>")
    return out


def _closed_form(sv: StepView, c: float, m_plus: float) -> list[str]:
    r = -sv.nominal_margin[0]
    inv = m_plus if sv.capped[0] else 1.0 / sv.gh_norm2[0]
    acts = "acts" if sv.active else "is off"
    why = (
        "r > 0: the nominal step −G_J would make h fall faster than −c·h"
        if sv.active
        else "r ≤ 0: the nominal step already keeps ḣ ≥ −c·h"
    )
    return [
        "<h4 style='margin:6px 0 2px'>Closed form (paper): v = A·G_h</h4>",
        "<div style='font-family:monospace;font-size:12px'>",
        f"r = G_JᵀG_h − c·η_h = {r:.4g} &nbsp;(c = {c:g})<br>",
        f"‖G_h‖² = {sv.gh_norm2[0]:.4g}; min{{‖G_h‖⁻², M⁺}} = {inv:.4g}"
        f"{' (capped at M⁺)' if sv.capped[0] else ''}<br>",
        f"A = min{{‖G_h‖⁻², M⁺}}·max{{r, 0}} = {sv.A:.4g}<br>",
        f"v = A·G_h = {_vec(sv.v)}</div>",
        f"<div>The filter <b>{acts}</b>: {html.escape(why)}.</div>",
    ]


def _qp(sv: StepView) -> list[str]:
    e = html.escape
    names = [r.name for r in sv.rows if r.binding]
    out = [
        f"<h4 style='margin:6px 0 2px'>CBF-QP ({e(sv.filter_name[3:])}): "
        "min ‖v‖² s.t. ĝⱼᵀv ≥ r̂ⱼ</h4>",
        "<div style='font-size:12px'>Row j is the CBF condition of h<sub>j</sub> divided by "
        "‖G_h,j‖: ĝⱼ = G_h,j/‖G_h,j‖ (the unit direction in which h<sub>j</sub> grows) and "
        "r̂ⱼ = (G_JᵀG_h,j − c·η_h,j)/‖G_h,j‖ (how much of v that direction needs; where it "
        "is positive, ‖G_h,j‖⁻² is capped at M⁺ as in the closed form; a row with G_h,j = 0 "
        "is dropped).</div>",
        _TABLE,
        "<tr><th>row</th><th>ĝⱼ</th><th>r̂ⱼ</th><th>ĝⱼᵀv − r̂ⱼ</th><th>active</th></tr>",
    ]
    for row in sv.rows:
        mark = "binds" if row.binding else ("dropped" if row.dropped else "slack")
        out.append(
            f"<tr><td>{e(row.name)}</td><td>{_vec(row.g_hat)}</td><td>{row.r_hat:.4g}</td>"
            f"<td>{row.margin:.3g}</td><td>{mark}</td></tr>"
        )
    return out + [
        "</table>",
        f"<div><b>active rows: {e(', '.join(names)) if names else 'none'}</b>; "
        f"status {e(sv.status)}</div>",
        f"<div style='font-family:monospace;font-size:12px'>v = {_vec(sv.v)}</div>",
    ]


def _condition(sv: StepView) -> list[str]:
    rows = "".join(
        f"<tr><td>{html.escape(row.name)}</td><td>{sv.nominal_margin[j]:.4g}</td>"
        f"<td>{sv.margin[j]:.4g}</td><td>{'binds (= 0)' if row.binding else 'holds'}</td></tr>"
        for j, row in enumerate(sv.rows)
    )
    applied = _vec(sv.v_recorded) if sv.adapting else "none (warm-up)"
    return [
        "<h4 style='margin:6px 0 2px'>CBF condition c·η_h + G_hᵀ(−G_J + v) ≥ 0</h4>",
        _TABLE,
        "<tr><th></th><th>at v = 0</th><th>with v</th><th></th></tr>",
        rows,
        "</table>",
        f"<div>correction the run applied at this step: <b>{applied}</b></div>",
    ]


def panel_html(
    sv: StepView, *, c: float, m_plus: float, warmup: int, a: float | None = None
) -> str:
    """The side panel: the estimates at the step, and what the filter did with them
    (with the dither amplitude ``a``: the dither's tightening of the barrier too)."""
    e = html.escape
    phase = "adapting" if sv.adapting else f"warm-up (k = 0 for the first {warmup} steps)"
    out = [
        f'<div class="teach-panel" data-filter="{e(sv.filter_name)}" data-step="{sv.step}" '
        f'data-active-rows="{",".join(str(j) for j in sv.active_rows)}" '
        'style="font-size:13px;line-height:1.35">',
        f"<h3 style='margin:2px 0'>Step {sv.step} &nbsp; t = {sv.t:.2f} s</h3>",
        f"<div>{e(phase)}; h {H_MEASURED} at this step enters η_h</div>",
        *_estimates(sv),
    ]
    if a is not None:  # the dither's first-order effect on h (cbf_tune.core.trust)
        dip = a * float(np.abs(sv.G_h[0]).sum())
        out.append(
            f"<div data-tightening='{dip:.6g}'>dither tightening a·Σᵢ|G_h,ᵢ| = {dip:.4g}: "
            f"the measured θ stays safe if η_h ≥ {dip:.4g} (this page runs the paper's "
            f"untightened law)</div>"
        )
    if sv.filter_name.startswith("qp"):
        out += _qp(sv)
    else:
        out += _closed_form(sv, c, m_plus)
    out += _condition(sv)
    out.append("</div>")
    return "".join(out)
