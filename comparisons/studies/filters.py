"""Safety filters: the paper's closed form against every QP backend, and what only a QP can do.

Part 1, agreement. The paper's closed form (eq. sf_term_exact with the M⁺ cap of eq. th_dyn)
is the solution of the CBF-QP QP1–QP2 wherever ‖G_h‖² ≥ 1/M⁺. It is compared with the QP
solved by every installed qpsolvers backend (``QPFilter(s, fast=False)``), the two in-loop fast
paths (``QPFilter("osqp")``, ``QPFilter("daqp")``), cvxpy (``CvxpyFilter``, Clarabel), and
QP1–QP2 verbatim without the cap (``QPFilter("daqp", m_plus_cap=False)``), on two sets of
filter states (G_J, G_h, η_h):

* every state the filter saw in the ``prad-episodes`` Safe ES run (every step after warm-up of
  every episode; its record is reused from ``../prad-episodes`` when present, else the run is
  made here through :func:`cbf_tune.comparisons.studies.prad_episodes.episode_records`);
* random states (:func:`cbf_tune.filters.random_states`: gradients over six decades, 15 % with
  ‖G_h‖² < 1/M⁺, about half needing a correction).

The fast paths see every visited state; the slower backends see every state that needs no
correction (no solver call: v = 0 is exact there) plus a seeded subsample of the states that
do, so that the study stays under ~90 s. All backends see every random state.

Part 2, several constraints. (a) The ``two_constraints`` teaching plant (two linear walls whose
corner (1, 1) is the constrained optimum) with Safe ES and a QP filter; the closed form cannot
take two rows. (b) The pRad plant with hard magnet bounds and a slew-rate limit as rows of the
QP, over the ``prad-episodes`` starts.
"""

from __future__ import annotations

import logging
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
from cbf_tune.comparisons.studies import prad_episodes as ep
from cbf_tune.comparisons.study import (
    Check,
    StudyResult,
    markdown_table,
    reproduce_command,
    write_report,
)

from cbf_tune import ClassicalES, ESParams, RunResult, SafeES, make_plant, tune
from cbf_tune import run as run_config
from cbf_tune.errors import ParameterError
from cbf_tune.filters import (
    ClosedFormFilter,
    CvxpyFilter,
    FilterStatus,
    QPFilter,
    SafetyFilter,
    available_solvers,
    random_states,
)

__all__ = ["NAME", "TITLE", "Backend", "BackendRow", "States", "compare", "run"]

log = logging.getLogger(__name__)

NAME = "filters"
TITLE = "Safety filter: the paper's closed form against every QP backend, and several constraints"

M_PLUS = 1e4  # the paper's M⁺ ("Implementation")
C = 1.0  # the paper's c (pRad)
#: Agreement target of QP and closed form (issue #5), relative to 1 + ‖v‖∞: active-set
#: backends are exact to rounding, interior-point and first-order ones at HIGH_ACCURACY reach
#: ~1e-10 relative (tests/test_filters.py, where these tolerances are justified).
AGREE = 1e-8
#: Absolute floor of Clarabel (qpsolvers and cvxpy) and HiGHS (tests/test_filters.py): an
#: interior-point gap tolerance on ‖v‖² ≈ 1e-17 bounds v only to ~sqrt(tol), measured 3e-7, and
#: HiGHS's QP stops with optimality errors up to ~1e-7 whatever its tolerance settings.
IPM_FLOOR = 1e-6
LOOSE = ("qp:clarabel (qpsolvers)", "cvxpy:clarabel", "qp:highs (qpsolvers)")
#: Rate limit of part (b): 1 mT/m per 12 ms step (0.083 T/m/s) on every pRad quadrupole.
RATE_T_PER_M = 1e-3
#: θ̂ window of part (b): the ±20 % box the random starts are drawn from.
WINDOW = (0.8, 1.2)


@dataclass(frozen=True)
class Size:
    """Sizes of the study (see the module docstring)."""

    random_states: int  #: number of random states
    slow_active: int  #: visited states needing a correction, per slow backend
    timing: int  #: states timed one call each, per backend
    two_steps: int  #: steps of the two-constraint run


FULL = Size(random_states=2000, slow_active=1500, timing=300, two_steps=4000)
REDUCED = Size(random_states=300, slow_active=150, timing=60, two_steps=4000)


# --------------------------------------------------------------------- part 1
@dataclass(frozen=True)
class States:
    """Filter inputs, batched: G_J (N, n), G_h (N, 1, n), η_h (N, 1)."""

    G_J: np.ndarray
    G_h: np.ndarray
    eta_h: np.ndarray

    @property
    def N(self) -> int:
        return int(self.G_J.shape[0])

    def take(self, idx: np.ndarray) -> States:
        return States(self.G_J[idx], self.G_h[idx], self.eta_h[idx])


@dataclass(frozen=True)
class Backend:
    """A filter to compare: label, constructor, whether it sees every state, tolerance floor."""

    label: str
    make: Callable[[], SafetyFilter]
    every_state: bool
    floor: float = 0.0
    capped: bool = True  #: with the M⁺ cap (expected to equal the closed form everywhere)


@dataclass
class BackendRow:
    """Result of one backend on one state set."""

    label: str
    seen: int
    solved: int  #: states needing a correction among those seen
    tol: str
    max_diff_regular: float
    max_diff_tiny: float
    differ_regular: int
    differ_tiny: int
    relaxed_or_held: int
    fail_rhat_max: float  #: largest r̂ = r/‖G_h‖ among the relaxed or held states (0: none)
    median_us: float
    pass_s: float  #: wall time of the batched pass over the seen states
    diff: np.ndarray = field(repr=False)  #: ‖v − v_cf‖∞ per seen state (NaN where not OK)
    idx: np.ndarray = field(repr=False)  #: indices of the seen states


def backends() -> list[Backend]:
    """Every filter compared: fast paths, each installed qpsolvers backend, cvxpy, no cap."""
    out = []
    solvers = available_solvers()
    for s in ("osqp", "daqp"):
        if s in solvers:
            out.append(Backend(f"qp:{s} (fast)", lambda s=s: QPFilter(s, fast=True), True))
    for s in solvers:
        label = f"qp:{s} (qpsolvers)"
        out.append(
            Backend(
                label,
                lambda s=s: QPFilter(s, fast=False),
                False,
                IPM_FLOOR if label in LOOSE else 0.0,
            )
        )
    out.append(Backend("cvxpy:clarabel", lambda: CvxpyFilter("CLARABEL"), False, IPM_FLOOR))
    if "daqp" in solvers:
        out.append(
            Backend(
                "qp:daqp (fast), no M⁺ cap: QP1–QP2 verbatim",
                lambda: QPFilter("daqp", m_plus_cap=False),
                True,
                capped=False,
            )
        )
    return out


def _solve(f: SafetyFilter, s: States, chunk: int) -> tuple[np.ndarray, np.ndarray, float]:
    """v and status for every state, solved in batches of ``chunk`` (as B episodes would)."""
    f.reset()
    v = np.empty_like(s.G_J)
    st = np.empty(s.N, dtype=np.int8)
    t0 = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for a in range(0, s.N, chunk):
            sl = slice(a, a + chunk)
            r = f.solve(s.G_J[sl], s.G_h[sl], s.eta_h[sl], C, m_plus=M_PLUS)
            v[sl], st[sl] = r.v, r.status
    return v, st, time.perf_counter() - t0


def _time_calls(f: SafetyFilter, s: States, idx: np.ndarray) -> float:
    """Median time [µs] of one ``solve`` call on one state, over the states ``idx``."""
    f.reset()
    ts = []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for b in idx:
            sl = slice(int(b), int(b) + 1)
            t0 = time.perf_counter()
            f.solve(s.G_J[sl], s.G_h[sl], s.eta_h[sl], C, m_plus=M_PLUS)
            ts.append(time.perf_counter() - t0)
    return float(np.median(ts) * 1e6) if ts else float("nan")


def compare(
    s: States,
    bks: list[Backend],
    *,
    slow_active: int | None,
    timing: int,
    chunk: int,
    rng: np.random.Generator,
) -> tuple[dict[str, Any], list[BackendRow]]:
    """Compare each backend with the closed form on the states ``s``.

    Parameters
    ----------
    s : States
    bks : list of Backend
    slow_active : int or None
        Number of states needing a correction that a backend with ``every_state=False`` sees
        (a seeded subsample, the states with ‖G_h‖² < 1/M⁺ first); None: all.
    timing : int
        Number of states needing a correction timed one call each (median µs).
    chunk : int
        Batch size of the solve calls.
    rng : numpy.random.Generator
        Draws the subsamples.

    Returns
    -------
    info : dict
        Counts of the state set and the closed form's own time.
    rows : list of BackendRow
    """
    cf = ClosedFormFilter(m_plus=M_PLUS)
    t0 = time.perf_counter()
    ref = cf.solve(s.G_J, s.G_h, s.eta_h, C, m_plus=M_PLUS)
    t_cf = time.perf_counter() - t0
    gg = np.einsum("bi,bi->b", s.G_h[:, 0], s.G_h[:, 0])
    regular = gg * M_PLUS >= 1.0
    r = np.einsum("bi,bi->b", s.G_J, s.G_h[:, 0]) - C * s.eta_h[:, 0]
    rhat = r / np.sqrt(np.where(gg > 0, gg, 1.0))
    active = ref.active
    act = np.flatnonzero(active)
    perm = rng.permutation(act)
    t_idx = np.sort(perm[:timing])
    if slow_active is None or slow_active >= act.size:
        slow_idx = np.arange(s.N)
    else:  # every inactive state, the tiny active ones first, then regular active ones
        tiny_act = perm[~regular[perm]]
        reg_act = perm[regular[perm]]
        pick = np.r_[tiny_act[: slow_active // 2], reg_act][:slow_active]
        pick = np.union1d(pick, t_idx)
        slow_idx = np.sort(np.r_[np.flatnonzero(~active), pick])
    info = {
        "states": s.N,
        "active": int(active.sum()),
        "tiny": int((~regular).sum()),
        "tiny_active": int((~regular & active).sum()),
        "tiny_eta_min": float(s.eta_h[~regular, 0].min(initial=np.inf)),
        "active_eta_max": float(s.eta_h[active, 0].max(initial=-np.inf)),
        "cf_batch_us": t_cf / max(s.N, 1) * 1e6,
        "cf_call_us": _time_calls(cf, s, t_idx),
        "v_max": float(np.abs(ref.v).max(initial=0.0)),
    }
    rows = []
    for bk in bks:
        idx = np.arange(s.N) if bk.every_state else slow_idx
        sub = s.take(idx)
        f = bk.make()
        v, st, elapsed = _solve(f, sub, chunk)
        ok = st == FilterStatus.OK
        vr = ref.v[idx]
        d = np.max(np.abs(v - vr), axis=1)
        tol = np.maximum(AGREE * (1.0 + np.abs(vr).max(axis=1)), bk.floor)
        reg = regular[idx]
        d_ok = np.where(ok, d, np.nan)
        n_solved = int(active[idx].sum())
        rows.append(
            BackendRow(
                label=bk.label,
                seen=int(idx.size),
                solved=n_solved,
                tol=f"max(1e-8·(1+‖v‖∞), {bk.floor:g})" if bk.floor else "1e-8·(1+‖v‖∞)",
                max_diff_regular=float(np.nanmax(d_ok[reg], initial=0.0)),
                max_diff_tiny=float(np.nanmax(d_ok[~reg], initial=0.0)),
                differ_regular=int((ok & reg & (d > tol)).sum()),
                differ_tiny=int((ok & ~reg & (d > tol)).sum()),
                relaxed_or_held=int((~ok).sum()),
                fail_rhat_max=float(np.abs(rhat[idx][~ok]).max(initial=0.0)),
                median_us=_time_calls(bk.make(), s, t_idx),
                pass_s=elapsed,
                diff=d_ok,
                idx=idx,
            )
        )
        log.info("%s: %d states (%d solved) in %.1f s", bk.label, idx.size, n_solved, elapsed)
    return info, rows


def _agreement_table(rows: list[BackendRow]) -> str:
    return markdown_table(
        [
            "backend",
            "states seen (needing a correction)",
            "max diff, ‖G_h‖² ≥ 1/M⁺",
            "max diff, ‖G_h‖² < 1/M⁺",
            "states > tol (regular / tiny)",
            "tolerance",
            "relaxed or held (largest r̂ there)",
            "µs per call (median)",
            "time of the batched pass [s]",
        ],
        [
            [
                r.label,
                f"{r.seen} ({r.solved})",
                f"{r.max_diff_regular:.1e}",
                f"{r.max_diff_tiny:.1e}",
                f"{r.differ_regular} / {r.differ_tiny}",
                r.tol,
                f"{r.relaxed_or_held}" + (f" ({r.fail_rhat_max:.1e})" if r.relaxed_or_held else ""),
                f"{r.median_us:.0f}",
                f"{r.pass_s:.2f}",
            ]
            for r in rows
        ],
    )


def _visited_states(rec: RunResult) -> States:
    mask = rec.filter_status != FilterStatus.WARMUP
    return States(rec.G_J[mask], rec.G_h[mask], rec.eta_h[mask])


# --------------------------------------------------------------------- part 2
#: ES parameters of the two-constraint run (the plant has no es_defaults; reasons in the report).
TWO_PARAMS = {
    "dt": 0.01,
    "a": 0.05,
    "k": 1e-2,
    "omega_f": 5.0,
    "omegas": (50.0, 70.0),
    "c": 5.0,
    "m_plus": M_PLUS,
}


def _binding(rec: RunResult, c: float) -> np.ndarray:
    """(N, m) bool: row j of the QP holds with equality at the step (the filter pushes on it).

    Row j reads c·η_h,j + G_h,jᵀ(−G_J + v) ≥ 0; it binds where the left side is zero to the
    filter's feasibility tolerance (1e-9 relative, see QPFilter) while v ≠ 0.
    """
    G_J, G_h, eta, v = rec.G_J[:, 0], rec.G_h[:, 0], rec.eta_h[:, 0], rec.correction[:, 0]
    lhs = c * eta + np.einsum("tjn,tn->tj", G_h, v - G_J)
    scale = np.linalg.norm(G_h, axis=2) * (1.0 + np.linalg.norm(G_J, axis=1))[:, None]
    adapting = rec.filter_status[:, 0] != FilterStatus.WARMUP
    on = np.any(v != 0, axis=1) & adapting
    return (np.abs(lhs) <= 1e-7 * scale) & on[:, None]


def _two_constraints(size: Size) -> dict[str, Any]:
    """Part (a): Safe ES with a QP filter (and Classical ES) on the two-wall teaching plant."""
    from cbf_tune.plants.two_constraints import NORMALS, constrained_optimum

    plant = make_plant("two_constraints")
    p = dict(TWO_PARAMS)
    warm = int(np.ceil(3 * 2 * np.pi / min(p["omegas"]) / p["dt"]))  # 3 slowest dither periods
    params = ESParams(**p, warmup_steps=warm)
    t0 = time.perf_counter()
    safe = tune(
        plant,
        SafeES(params, plant.default, safety_filter=QPFilter("daqp"), n_constraints=2),
        size.two_steps,
        progress=False,
        config={"plant": plant.name, "algo": "safe", "filter": "qp:daqp", "params": p},
    )
    t_safe = time.perf_counter() - t0
    classical = tune(
        plant,
        ClassicalES(params, plant.default),
        size.two_steps,
        progress=False,
        on_error="stop",
        config={"plant": plant.name, "algo": "classical", "params": p},
    )
    refused = ""
    try:
        SafeES(params, plant.default, safety_filter=ClosedFormFilter(), n_constraints=2)
    except ParameterError as exc:
        refused = str(exc)
    corner, J_star = constrained_optimum()
    a = float(p["a"])
    reach = a * np.abs(np.array(NORMALS)).sum(axis=1)  # largest h change the dither causes
    dist = np.linalg.norm(safe.theta_hat[:, 0] - corner, axis=1)
    bind = _binding(safe, float(p["c"]))
    both = bind.all(axis=1)
    tail = slice(-size.two_steps // 10, None)
    quarters = np.array_split(np.arange(warm, size.two_steps), 4)
    bind_q = np.array([[*bind[q].mean(axis=0), both[q].mean()] for q in quarters])
    return {
        "plant": plant,
        "safe": safe,
        "classical": classical,
        "params": params,
        "warmup": warm,
        "time_s": t_safe,
        "refused": refused,
        "corner": corner,
        "J_star": J_star,
        "dither_reach": reach,
        "dist": dist,
        "bind": bind,
        "bind_quarters": bind_q,
        "both_bind_tail": float(both[tail].mean()),
        "h_hat_min": safe.h_exact[:, 0].min(axis=0),
        "h_meas_min": safe.h[:, 0].min(axis=0),
        "J_end": float(safe.J_exact[-1, 0]),
        "reach_005": int(np.flatnonzero(dist < 0.05)[0]) if (dist < 0.05).any() else -1,
    }


def _prad_bounds(reduced: bool, seed: int, unconstrained: RunResult) -> dict[str, Any]:
    """Part (b): pRad Safe ES with θ̂ bounds and a rate limit as QP rows, same starts."""
    plant = make_plant("prad")
    scale = np.abs([k.scale for k in plant.knobs])
    max_step = RATE_T_PER_M / scale  # knob units per step
    lower, upper = np.full(plant.n, WINDOW[0]), np.full(plant.n, WINDOW[1])
    cfg = replace(
        ep.episode_config("safe", reduced=reduced, seed=seed),
        filter="qp",
        solver="daqp",
        filter_options={
            "lower": lower.tolist(),
            "upper": upper.tolist(),
            "max_step": max_step.tolist(),
        },
    )
    rec = run_config(cfg, progress=False)
    th = rec.theta_hat
    steps = np.abs(np.diff(np.concatenate([th, rec.theta_hat_final[None]]), axis=0))
    ratio = steps / max_step
    st = rec.filter_status
    s_b = ep.episode_stats(plant, rec)
    s_u = ep.episode_stats(plant, unconstrained)
    uth = unconstrained.theta_hat
    outside_u = ((uth < WINDOW[0]) | (uth > WINDOW[1])).any(axis=(0, 2))
    u_steps = np.abs(np.diff(uth, axis=0)) / max_step
    at_bound = (np.isclose(th, WINDOW[0], atol=1e-9) | np.isclose(th, WINDOW[1], atol=1e-9)).any(
        axis=(0, 2)
    )
    return {
        "record": rec,
        "max_step": max_step,
        "lower": lower,
        "upper": upper,
        "theta_min": float(th.min()),
        "theta_max": float(th.max()),
        "ratio_max": float(ratio.max()),
        "rate_bound_steps": int((ratio >= 1 - 1e-9).any(axis=2).sum()),
        "u_rate_exceed_steps": int((u_steps > 1).any(axis=2).sum()),
        "u_rate_max": float(u_steps.max()),
        "episodes_at_bound": int(at_bound.sum()),
        "u_outside": int(outside_u.sum()),
        "relaxed": int((st == FilterStatus.RELAXED).sum()),
        "held": int((st == FilterStatus.HELD).sum()),
        "adapting_steps": int((st != FilterStatus.WARMUP).sum()),
        "stats": s_b,
        "stats_u": s_u,
        "time_s": float(rec.meta["wall_time_s"]),
    }


# -------------------------------------------------------------------- figures
def _plt():
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    return plt


def _fig_agreement(rows_v: list[BackendRow], rows_r: list[BackendRow], out: Path) -> list[Path]:
    from cbf_tune.runs import figures

    plt = _plt()
    floor = 1e-18  # exact zeros drawn here (log axis)
    labels = [r.label.replace(", no M⁺ cap: QP1–QP2 verbatim", "\nno M⁺ cap") for r in rows_v]
    y = np.arange(len(rows_v))
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(12, 0.42 * len(rows_v) + 1.8), sharey=True)
    h = 0.38
    for off, rows, name, col in ((-h / 2, rows_v, "visited pRad states", "#1f77b4"),
                                 (h / 2, rows_r, "random states", "#ff7f0e")):  # fmt: skip
        ax1.barh(y + off, [max(r.max_diff_regular, floor) for r in rows], h, color=col,
                 label=name)  # fmt: skip
        ax2.barh(y + off, [r.median_us for r in rows], h, color=col, label=name)
    ax1.set_xscale("log")
    ax1.set_xlim(floor / 3, 1e-3)
    ax1.axvline(AGREE, color="k", ls="--", lw=1.0, label="1e-8 (target)")
    ax1.axvline(IPM_FLOOR, color="0.4", ls=":", lw=1.2, label="1e-6 (Clarabel/HiGHS floor)")
    ax1.set_xlabel("largest ‖v_QP − v_closed‖∞ where ‖G_h‖² ≥ 1/M⁺  (0 drawn at 1e-18)")
    ax1.set_yticks(y, labels, fontsize=8)
    ax1.invert_yaxis()
    ax1.legend(loc="lower right", fontsize=7)
    ax1.grid(alpha=0.3, axis="x")
    ax1.set_title("agreement with the closed form", fontsize=10)
    ax2.set_xscale("log")
    ax2.set_xlabel("time per filter call on one state [µs] (median)")
    ax2.legend(loc="lower right", fontsize=7)
    ax2.grid(alpha=0.3, axis="x", which="both")
    ax2.set_title("cost per solve", fontsize=10)
    fig.tight_layout()
    paths = figures.save(fig, out / "filters_agreement")
    plt.close(fig)
    return paths


def _fig_mplus(
    sv: States, sr: States, rows_v: list[BackendRow], rows_r: list[BackendRow], out: Path
) -> list[Path]:
    from cbf_tune.runs import figures

    plt = _plt()
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(11, 4.2))
    floor = 1e-18
    gg_r = np.einsum("bi,bi->b", sr.G_h[:, 0], sr.G_h[:, 0])
    for r, mk, col, lab in (
        (next(x for x in rows_r if "no M⁺ cap" in x.label), "o", "#d62728",
         "QP1–QP2 verbatim (no M⁺ cap)"),
        (next(x for x in rows_r if x.label == "qp:daqp (fast)"), "x", "#1f77b4",
         "QP with the M⁺ cap (daqp)"),
    ):  # fmt: skip
        d = r.diff
        ok = np.isfinite(d)
        ax1.scatter(gg_r[r.idx][ok], np.maximum(d[ok], floor), s=6, marker=mk, color=col,
                    alpha=0.6, label=lab, lw=0.8)  # fmt: skip
    ax1.axvline(1.0 / M_PLUS, color="k", ls="--", lw=1.0)
    ax1.text(1.0 / M_PLUS, 1e-9, " ‖G_h‖² = 1/M⁺", fontsize=8, va="center")
    ax1.set_xscale("log")
    ax1.set_yscale("log")
    ax1.set_xlabel("‖G_h‖²")
    ax1.set_ylabel("‖v − v_closed‖∞  (0 drawn at 1e-18)")
    ax1.set_title(f"random states ({sr.N}): where the uncapped QP departs", fontsize=10)
    ax1.legend(loc="upper right", fontsize=8)
    ax1.grid(alpha=0.3)
    gg_v = np.einsum("bi,bi->b", sv.G_h[:, 0], sv.G_h[:, 0])
    act = ClosedFormFilter(m_plus=M_PLUS).solve(sv.G_J, sv.G_h, sv.eta_h, C, m_plus=M_PLUS).active
    bins = np.logspace(np.log10(max(gg_v.min(), 1e-12)), np.log10(gg_v.max()), 60)
    ax2.hist(gg_v, bins=bins, color="0.6", label="all visited states")
    ax2.hist(gg_v[act], bins=bins, color="#1f77b4", label="needing a correction (r > 0)")
    ax2.axvline(1.0 / M_PLUS, color="k", ls="--", lw=1.0)
    ax2.set_xscale("log")
    ax2.set_yscale("log")
    ax2.set_xlabel("‖G_h‖²")
    ax2.set_ylabel("states")
    ax2.set_title(f"visited pRad states ({sv.N})", fontsize=10)
    ax2.legend(loc="upper left", fontsize=8)
    ax2.grid(alpha=0.3)
    fig.tight_layout()
    paths = figures.save(fig, out / "filters_mplus")
    plt.close(fig)
    return paths


def _fig_two(two: dict[str, Any], out: Path) -> list[Path]:
    from cbf_tune.plants.two_constraints import GOAL, NORMALS, OFFSETS

    from cbf_tune.runs import figures

    plt = _plt()
    safe, cl = two["safe"], two["classical"]
    fig = plt.figure(figsize=(11, 8.2))
    ax = fig.add_subplot(2, 2, 1)
    x = np.linspace(-3.0, 3.5, 300)
    X, Y = np.meshgrid(x, np.linspace(-4.0, 4.0, 300))
    Jg = (X - GOAL[0]) ** 2 + (Y - GOAL[1]) ** 2
    cs = ax.contour(X, Y, Jg, levels=[1, 4, 9, 16, 25, 36, 49, 64], colors="0.75", linewidths=0.7)
    ax.clabel(cs, fontsize=6, fmt="J=%g")
    safe_set = np.ones_like(X, dtype=bool)
    for (n1, n2), d in zip(NORMALS, OFFSETS):
        safe_set &= d - n1 * X - n2 * Y >= 0
    ax.contourf(X, Y, ~safe_set, levels=[0.5, 1.5], colors=["#d62728"], alpha=0.08)
    for j, ((n1, n2), d) in enumerate(zip(NORMALS, OFFSETS)):
        ax.plot(x, (d - n1 * x) / n2, color="k", lw=1.0, ls="--" if j else "-",
                label=f"h{j + 1} = 0")  # fmt: skip
    th = safe.theta_hat[:, 0]
    ax.plot(th[:, 0], th[:, 1], color="#1f77b4", lw=1.6, label="Safe ES + QP (θ̂)")
    tc = cl.theta_hat[:, 0]
    ax.plot(tc[:, 0], tc[:, 1], color="#d62728", lw=1.2, label="Classical ES (θ̂)")
    ax.plot(*th[0], "ko", ms=4)
    ax.plot(*two["corner"], "*", color="#2ca02c", ms=12, label="corner (1, 1) = θ*_c")
    ax.plot(*GOAL, "x", color="k", ms=7, label="goal g (unsafe)")
    ax.set_xlim(-3.0, 3.5)
    ax.set_ylim(-4.0, 4.0)
    ax.set_xlabel("θ₁  [1]")
    ax.set_ylabel("θ₂  [1]")
    ax.set_title("two walls; unsafe side shaded", fontsize=10)
    ax.legend(loc="lower right", fontsize=7)
    steps = np.arange(safe.J.shape[0])
    ax = fig.add_subplot(2, 2, 2)
    for j in range(2):
        ax.plot(steps, safe.h[:, 0, j], color=f"C{j + 2}", lw=0.5, alpha=0.5)
        ax.plot(steps, safe.h_exact[:, 0, j], color=f"C{j + 2}", lw=1.6,
                label=f"h{j + 1} at θ̂")  # fmt: skip
    ax.plot([], [], color="0.4", lw=0.5, label="measured at θ̂ + S")
    ax.axhline(0.0, color="k", lw=1.0)
    ax.set_yscale("symlog", linthresh=0.1)
    ax.set_xlabel("step (dt = 10 ms)")
    ax.set_ylabel("h  [1]  (symlog, linear within ±0.1)")
    ax.set_title("Safe ES: both constraints", fontsize=10)
    ax.legend(loc="upper right", fontsize=7)
    ax.grid(alpha=0.3)
    ax = fig.add_subplot(2, 2, 3)
    ax.semilogy(steps, two["dist"], color="#1f77b4", lw=1.4, label="‖θ̂ − (1, 1)‖")
    ax.set_xlabel("step")
    ax.set_ylabel("distance to the corner  [1]")
    ax.set_title("Safe ES reaches the corner optimum", fontsize=10)
    ax.legend(loc="lower left", fontsize=7)
    ax.grid(alpha=0.3, which="both")
    ax = fig.add_subplot(2, 2, 4)
    win = 100
    kern = np.ones(win) / win
    bind = two["bind"].astype(float)
    for j in range(2):
        ax.plot(steps[win - 1 :], np.convolve(bind[:, j], kern, "valid"), color=f"C{j + 2}",
                lw=1.2, label=f"row h{j + 1}")  # fmt: skip
    ax.plot(steps[win - 1 :], np.convolve(bind.min(axis=1), kern, "valid"), color="k",
            lw=1.0, ls="--", label="both")  # fmt: skip
    ax.set_ylim(-0.05, 1.05)
    ax.set_xlabel("step")
    ax.set_ylabel(f"fraction of steps binding ({win}-step window)")
    ax.set_title("which QP rows hold with equality", fontsize=10)
    ax.legend(loc="center right", fontsize=7)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    paths = figures.save(fig, out / "filters_two_constraints")
    plt.close(fig)
    return paths


def _fig_bounds(pb: dict[str, Any], out: Path) -> list[Path]:
    from cbf_tune.runs import figures

    plt = _plt()
    rec = pb["record"]
    plant = make_plant("prad")
    th = rec.theta_hat
    steps = np.arange(th.shape[0])
    dth = np.abs(np.diff(th, axis=0))
    fig, axes = plt.subplots(1, 3, figsize=(13, 4.0))
    ax = axes[0]
    for j, knob in enumerate(plant.knobs):
        ax.plot(steps, th[:, :, j].max(axis=1), color=f"C{j}", lw=1.0, label=f"{knob.name}")
        ax.plot(steps, th[:, :, j].min(axis=1), color=f"C{j}", lw=1.0)
    for v in WINDOW:
        ax.axhline(v, color="k", lw=1.2, ls="--")
    ax.set_ylim(WINDOW[0] - 0.03, WINDOW[1] + 0.03)
    ax.set_xlabel("step")
    ax.set_ylabel("θ̂ = G/G₀  [1]  (max and min over episodes)")
    ax.set_title("bounds 0.8 ≤ θ̂ ≤ 1.2 (dashed)", fontsize=10)
    ax.legend(loc="center right", fontsize=7)
    ax.grid(alpha=0.3)
    ax = axes[1]
    scale = np.abs([k.scale for k in plant.knobs])
    for j, knob in enumerate(plant.knobs):
        ax.plot(steps[1:], dth[:, :, j].max(axis=1) * scale[j] * 1e3, color=f"C{j}", lw=0.8,
                label=knob.name)  # fmt: skip
    ax.axhline(RATE_T_PER_M * 1e3, color="k", ls="--", lw=1.2, label="rate limit")
    ax.set_yscale("log")
    ax.set_xlabel("step")
    ax.set_ylabel("largest |ΔG| per step over episodes  [mT/m]")
    ax.set_title(f"rate limit {RATE_T_PER_M * 1e3:g} mT/m per step (dashed)", fontsize=10)
    ax.legend(loc="lower right", fontsize=7)
    ax.grid(alpha=0.3, which="both")
    ax = axes[2]
    hb = rec.h[:, :, 0] + 0.8
    ax.fill_between(steps, hb.min(axis=1), hb.max(axis=1), color="#1f77b4", alpha=0.25,
                    lw=0, label="range over episodes")  # fmt: skip
    ax.plot(steps, np.median(hb, axis=1), color="#1f77b4", lw=1.2, label="median")
    ax.axhline(0.8, color="k", ls="--", lw=1.0, label="b = 0.8 (h = 0)")
    ax.set_xlabel("step")
    ax.set_ylabel("measured beam remaining b  [1]")
    ax.set_title("Safe ES with bounds + rate limit (QP)", fontsize=10)
    ax.legend(loc="lower right", fontsize=7)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    paths = figures.save(fig, out / "filters_prad_bounds")
    plt.close(fig)
    return paths


# ---------------------------------------------------------------------- study
def run(out: Path, *, reduced: bool = False, seed: int = 0) -> StudyResult:
    """Part 1 (closed form vs every backend) and part 2 (several constraints); write the report.

    Parameters
    ----------
    out : Path
        Study folder (created). The ``prad-episodes`` Safe ES record is looked for in
        ``out.parent / "prad-episodes"``.
    reduced : bool
        The reduced ``prad-episodes`` run and fewer random, subsampled and timed states.
    seed : int
        Seed of the episode starts, the random states and the subsamples.
    """
    t_start = time.perf_counter()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    size = REDUCED if reduced else FULL
    esz = ep.study_size(reduced)
    recs, sources = ep.episode_records(
        out.parent / ep.NAME, reduced=reduced, seed=seed, algos=("safe",)
    )
    rec = recs["safe"]
    sv = _visited_states(rec)
    G_J, G_h, eta = random_states(4, size.random_states, rng=seed)
    sr = States(G_J, G_h[:, None, :], eta[:, None])
    bks = backends()
    rng = np.random.default_rng(seed + 1)
    t1 = time.perf_counter()
    info_v, rows_v = compare(
        sv, bks, slow_active=size.slow_active, timing=size.timing, chunk=esz.episodes, rng=rng
    )
    t_v = time.perf_counter() - t1
    t1 = time.perf_counter()
    info_r, rows_r = compare(
        sr, bks, slow_active=None, timing=size.timing, chunk=esz.episodes, rng=rng
    )
    t_r = time.perf_counter() - t1
    # cross-check of the in-loop filter: the recorded corrections are the closed form's
    mask = rec.filter_status != FilterStatus.WARMUP
    v_rec = rec.correction[mask]
    v_cf = ClosedFormFilter(m_plus=M_PLUS).solve(sv.G_J, sv.G_h, sv.eta_h, C, m_plus=M_PLUS).v
    rec_diff = float(np.abs(v_rec - v_cf).max(initial=0.0))

    t1 = time.perf_counter()
    two = _two_constraints(size)
    t_two = time.perf_counter() - t1
    t1 = time.perf_counter()
    pb = _prad_bounds(reduced, seed, rec)
    t_pb = time.perf_counter() - t1

    figs = _fig_agreement(rows_v, rows_r, out)
    figs += _fig_mplus(sv, sr, rows_v, rows_r, out)
    figs += _fig_two(two, out)
    figs += _fig_bounds(pb, out)
    pb["record"].save(out / "prad_bounds_safe.nc")
    elapsed = time.perf_counter() - t_start

    # ------------------------------------------------------------------ checks
    capped = [b.label for b in bks if b.capped]
    unc = rows_v[-1].label if not bks[-1].capped else None

    def worst(rows: list[BackendRow]) -> tuple[str, float]:
        r = max((x for x in rows if x.label in capped), key=lambda x: x.max_diff_regular)
        return r.label, r.max_diff_regular

    bad_v = [r.label for r in rows_v if r.label in capped and r.differ_regular]
    bad_r = [r.label for r in rows_r if r.label in capped and r.differ_regular + r.differ_tiny]
    fail_v = {r.label: r.relaxed_or_held for r in rows_v if r.label in capped and r.relaxed_or_held}
    fail_r = {r.label: r.relaxed_or_held for r in rows_r if r.label in capped and r.relaxed_or_held}
    wl_v, wd_v = worst(rows_v)
    wl_r, wd_r = worst(rows_r)
    # HiGHS may return no solution where the row is barely active (r̂ ≲ 1e-4, objective
    # ~1e-9; tests/test_filters.py): reported and handled by the policy, never a silent wrong v.
    # Any other backend failing is a finding.
    may_fail = {"qp:highs (qpsolvers)"}
    checks = [
        Check(
            "Every QP backend with the M⁺ cap agrees with the closed form on every visited pRad "
            "state where it returns a solution (1e-8·(1+‖v‖∞); Clarabel and HiGHS to their 1e-6 "
            "floor), and only HiGHS reports failures",
            not bad_v and set(fail_v) <= may_fail,
            f"largest difference {wd_v:.1e} ({wl_v}); over {info_v['states']} states, "
            f"{info_v['active']} needing a correction"
            + (f"; beyond tolerance: {', '.join(bad_v)}" if bad_v else "")
            + (
                f"; backends reporting a failure (handled: slack, then hold): {fail_v}"
                if fail_v
                else ""
            ),
        ),
        Check(
            "... and on random states over six decades, including ‖G_h‖² < 1/M⁺",
            not bad_r and set(fail_r) <= may_fail,
            f"largest difference on regular states {wd_r:.1e} ({wl_r}); "
            f"{info_r['tiny_active']} tiny states needing a correction; largest there "
            f"{max(r.max_diff_tiny for r in rows_r if r.label in capped):.1e}"
            + (f"; beyond tolerance: {', '.join(bad_r)}" if bad_r else "")
            + (
                f"; backends reporting a failure (handled: slack, then hold): {fail_r}"
                if fail_r
                else ""
            ),
        ),
        Check(
            "The in-loop closed form (CasADi step kernel) gave the same corrections as "
            "ClosedFormFilter on every visited state",
            rec_diff <= 1e-12,
            f"largest difference {rec_diff:.1e} (tolerance 1e-12: same formula, rounding of "
            f"‖v‖ ≤ {info_v['v_max']:.2g})",
        ),
    ]
    if unc is not None:
        ru, rr = rows_v[-1], rows_r[-1]
        checks.append(
            Check(
                "QP1–QP2 verbatim (no M⁺ cap) departs from the capped closed form only where "
                "‖G_h‖² < 1/M⁺",
                ru.differ_regular == 0 and rr.differ_regular == 0 and rr.differ_tiny > 0,
                f"random states: {rr.differ_tiny} tiny / {rr.differ_regular} regular states "
                f"differ (largest {rr.max_diff_tiny:.1e}), {rr.relaxed_or_held} relaxed or held; "
                f"visited states: {ru.differ_tiny + ru.differ_regular} differ "
                f"({info_v['tiny_active']} tiny states needing a correction)",
            )
        )
    hh, hm, rch = two["h_hat_min"], two["h_meas_min"], two["dither_reach"]
    checks += [
        Check(
            "Two constraints (QP): both held at θ̂ to a tenth of the dither's reach, and the "
            "measured h never below the dither's reach",
            bool(np.all(hh >= -0.1 * rch) and np.all(hm >= -rch * (1 + 1e-6))),
            f"min h at θ̂ = {hh[0]:.1e}, {hh[1]:.1e}; min measured h = {hm[0]:.3f}, "
            f"{hm[1]:.3f}; dither reach a·‖nⱼ‖₁ = {rch[0]:.2f}, {rch[1]:.2f}",
        ),
        Check(
            "Two constraints (QP): Safe ES reaches the corner optimum (1, 1), where both rows bind",
            bool(two["dist"][-1] < 0.01 and two["both_bind_tail"] > 0.5),
            f"‖θ̂ − (1, 1)‖ = {two['dist'][0]:.2f} → {two['dist'][-1]:.1e} after "
            f"{size.two_steps} steps (< 0.05 from step {two['reach_005']}); J = "
            f"{two['J_end']:.4f} vs J* = {two['J_star']:.2f}; both rows bind in "
            f"{100 * two['both_bind_tail']:.0f} % of the last tenth of the steps",
        ),
        Check(
            "Two constraints: the closed form refuses them (it has one row); Classical ES ends "
            "unsafe for both",
            bool(two["refused"]) and bool(np.all(two["classical"].h_exact[-1, 0] < 0)),
            f"ClosedFormFilter: '{two['refused'][:60]}…'; Classical ES ends at θ̂ = "
            f"({two['classical'].theta_hat_final[0, 0]:.2f}, "
            f"{two['classical'].theta_hat_final[0, 1]:.2f}), h = "
            f"({two['classical'].h_exact[-1, 0, 0]:.2f}, {two['classical'].h_exact[-1, 0, 1]:.2f})",
        ),
    ]
    sb = pb["stats"]
    checks += [
        Check(
            "pRad + QP bounds: θ̂ stays in the window [0.8, 1.2] (hard rows)",
            WINDOW[0] - 1e-9 <= pb["theta_min"] and pb["theta_max"] <= WINDOW[1] + 1e-9,
            f"θ̂ ∈ [{pb['theta_min']:.6f}, {pb['theta_max']:.6f}]; episodes reaching a bound: "
            f"{pb['episodes_at_bound']}; without the bounds {pb['u_outside']} of {esz.episodes} "
            f"episodes leave the window",
        ),
        Check(
            f"pRad + QP rate limit: each quad moves by at most {RATE_T_PER_M * 1e3:g} mT/m per "
            "step (hard rows)",
            pb["ratio_max"] <= 1 + 1e-6,
            f"largest step / max_step = {pb['ratio_max']:.9f} (tolerance 1e-6: the solution is "
            f"verified to 1e-9 relative in v, Δθ̂ = κ(−G_J + v)); the limit binds in "
            f"{pb['rate_bound_steps']} episode-steps; without it {pb['u_rate_exceed_steps']} "
            f"episode-steps exceed it (up to {pb['u_rate_max']:.0f}×)",
        ),
        Check(
            "pRad + QP bounds and rate limit: every episode still ends practically safe",
            bool((sb.h_end >= ep.PRACTICAL_H).all()) and pb["held"] == 0,
            f"{int((sb.h_end >= 0).sum())}/{sb.h_end.size} end with h ≥ 0 (worst "
            f"{sb.h_end.min():.4f}); {pb['relaxed']} of {pb['adapting_steps']} episode-steps "
            f"relaxed (the CBF row needed a bigger step than the rate limit allows), "
            f"{pb['held']} held",
        ),
    ]

    # ------------------------------------------------------------------ report
    solvers = available_solvers()
    sections = [
        (
            "Setting",
            f"c = {C:g}, M⁺ = {M_PLUS:g} (the paper's). Visited states: the `prad-episodes` Safe "
            f"ES run, {esz.episodes} episodes × {esz.steps} steps, every step after the warm-up "
            f"({sources['safe']}). Random states: `random_states(4, {size.random_states}, "
            f"rng={seed})`. Installed qpsolvers backends: {', '.join(solvers)}. A state "
            "'needs a correction' where r = G_JᵀG_h − c·η_h > 0 (the closed form's v ≠ 0); "
            "elsewhere every filter returns v = 0 without a solver call (exact). The fast paths "
            "and the uncapped QP see every visited state; each slower backend every state "
            f"needing none plus a seeded subsample of {size.slow_active} of those needing one "
            "(tiny ‖G_h‖ first; there were none among the visited states needing a "
            "correction). Solves go in batches of "
            f"{esz.episodes} states, as the {esz.episodes} episodes would in the loop.\n\n"
            "Tolerances (from `tests/test_filters.py`): a state differs when "
            "‖v_QP − v_closed‖∞ > 1e-8·(1 + ‖v_closed‖∞); for Clarabel (qpsolvers and cvxpy) and "
            "HiGHS the floor is 1e-6: an interior-point gap tolerance on ‖v‖² ≈ 1e-17 bounds v "
            "only to about its square root (measured 3e-7, tighter settings stop with "
            "AlmostSolved), and HiGHS's QP stops with optimality errors up to ~1e-7 whatever its "
            "tolerance settings. 'Relaxed or held': the backend returned no verified solution; "
            "the filter's policy then solved the slack problem or held θ̂ (never the nominal "
            "step), and the state is left out of the differences.",
        ),
        (
            "Visited pRad states",
            f"{info_v['states']} states, {info_v['active']} needing a correction, "
            f"{info_v['tiny']} with ‖G_h‖² < 1/M⁺ ({info_v['tiny_active']} of them needing a "
            f"correction). Closed form: {info_v['cf_call_us']:.0f} µs per call on one state, "
            f"{info_v['cf_batch_us']:.2f} µs per state batched. The in-loop closed form's "
            f"recorded corrections equal ClosedFormFilter's to {rec_diff:.1e}.\n\n"
            + _agreement_table(rows_v),
        ),
        (
            "Random states",
            f"{info_r['states']} states, {info_r['active']} needing a correction, "
            f"{info_r['tiny']} with ‖G_h‖² < 1/M⁺ ({info_r['tiny_active']} needing a "
            f"correction), ‖v‖∞ up to {info_r['v_max']:.2g}.\n\n" + _agreement_table(rows_r),
        ),
        (
            "Why the uncapped QP differs",
            "QP1–QP2 verbatim has the solution r·G_h/‖G_h‖²; the closed form caps the gain at M⁺, "
            "giving M⁺·r·G_h where ‖G_h‖² < 1/M⁺. Both agree wherever ‖G_h‖² ≥ 1/M⁺ and the "
            "uncapped v is larger by 1/(M⁺‖G_h‖²) below: it grows without bound as the gradient "
            "estimate vanishes, which is what the cap is for (where ‖G_h‖ is tiny the estimate "
            "is mostly noise or dither). On the visited pRad states the question does not "
            f"arise: none of the {info_v['tiny']} states with ‖G_h‖² < 1/M⁺ needed a correction. "
            f"Their η_h ≥ {info_v['tiny_eta_min']:.3f} (b ≥ {info_v['tiny_eta_min'] + 0.8:.3f}: "
            "the beam inside the pipe, where only the small halo loss varies), while the filter "
            f"acted only where η_h ≤ {info_v['active_eta_max']:.3f}.\n\n"
            f"![agreement]({figs[0].name})\n\n![M⁺ cap]({figs[2].name})",
        ),
        (
            "(a) Two constraints: the teaching plant",
            _two_text(two) + f"\n\n![two constraints]({figs[4].name})",
        ),
        (
            "(b) pRad with magnet bounds and a rate limit",
            _bounds_text(pb, esz) + f"\n\n![pRad bounds]({figs[6].name})",
        ),
        (
            "Run time",
            f"{elapsed:.1f} s in all (shared 2-core machine, timings noisy): visited states "
            f"{t_v:.1f} s, random states {t_r:.1f} s, two-constraint runs {t_two:.1f} s, pRad "
            f"with bounds {t_pb:.1f} s; episode record {sources['safe']}.",
        ),
    ]
    report = write_report(
        out / "report.md",
        TITLE,
        reduced=reduced,
        command=reproduce_command(NAME, reduced=reduced, seed=seed),
        sections=sections,
        checks=checks,
        elapsed_s=elapsed,
    )
    metrics = {
        "visited": info_v,
        "random": info_r,
        "rows_visited": {r.label: _row_dict(r) for r in rows_v},
        "rows_random": {r.label: _row_dict(r) for r in rows_r},
        "recorded_vs_closed_form": rec_diff,
        "two_h_hat_min": hh.tolist(),
        "two_h_meas_min": hm.tolist(),
        "two_dist_end": float(two["dist"][-1]),
        "two_both_bind_tail": two["both_bind_tail"],
        "bounds_theta_range": (pb["theta_min"], pb["theta_max"]),
        "bounds_rate_ratio_max": pb["ratio_max"],
        "bounds_h_end_min": float(sb.h_end.min()),
        "bounds_relaxed": pb["relaxed"],
        "bounds_held": pb["held"],
        "sources": sources,
        "elapsed_s": elapsed,
        "times_s": {"visited": t_v, "random": t_r, "two": t_two, "bounds": t_pb},
    }
    return StudyResult(
        name=NAME,
        out=out,
        report=report,
        figures=figs,
        metrics=metrics,
        checks=checks,
        elapsed_s=elapsed,
        reduced=reduced,
    )


def _row_dict(r: BackendRow) -> dict[str, Any]:
    return {
        k: getattr(r, k)
        for k in (
            "seen",
            "solved",
            "max_diff_regular",
            "max_diff_tiny",
            "differ_regular",
            "differ_tiny",
            "relaxed_or_held",
            "fail_rhat_max",
            "median_us",
            "pass_s",
        )
    }


def _two_text(two: dict[str, Any]) -> str:
    p = two["params"]
    safe = two["safe"]
    rows = [
        ["dt", f"{p.dt} s", "ω·dt = 0.5, 0.7: 9 or more samples per dither period"],
        ["ω", "50, 70 rad/s", "distinct, no common low harmonics"],
        [
            "ω_f",
            f"{p.omega_f} rad/s",
            "a tenth of ω (the paper allows a smaller ω_f for smoothing): the 2ω ripple of "
            "the demodulated gradients is cut to ~ω_f/(2ω) ≈ 5 %; with ω_f = 20 the filter "
            "switched on and off from step to step on that ripple",
        ],
        [
            "a",
            f"{p.a}",
            "J swings by a·‖∇J‖ ≈ 0.3 to 0.8, well visible; the dither moves hⱼ by up to "
            f"a·‖nⱼ‖₁ = {two['dither_reach'][0]:.2f}, {two['dither_reach'][1]:.2f}",
        ],
        [
            "k",
            f"{p.k:g}",
            "kω_f = 0.05 /s: θ̂ moves at kω_f·‖∇J‖ ≤ 0.8 /s, a third of the dither's speed "
            "a·ω = 2.5 /s, so the estimates are not swamped by the drift of J and h "
            "(with kω_f = 0.5 /s the gradient estimate broke down and θ̂ ran off)",
        ],
        [
            "c",
            f"{p.c:g}",
            "h may fall at most at rate c·kω_f = 0.25 /s: the corner is approached in tens "
            "of seconds (c = 1: five times slower)",
        ],
        ["M⁺", f"{p.m_plus:g}", "the paper's"],
        ["warm-up", f"{two['warmup']} steps", "3 periods of the slowest dither (paper: 1–3)"],
        ["filter", "QPFilter('daqp'), both rows", "the closed form takes one row only"],
    ]
    hh, hm = two["h_hat_min"], two["h_meas_min"]
    bq = two["bind_quarters"]
    return (
        "The plant's `es_defaults` is empty, so the parameters are chosen here:\n\n"
        + markdown_table(["parameter", "value", "why"], rows)
        + f"\nStart θ̂₀ = (−2, −3) (h = 10, 6). Safe ES ends at θ̂ = "
        f"({safe.theta_hat_final[0, 0]:.4f}, {safe.theta_hat_final[0, 1]:.4f}), "
        f"‖θ̂ − (1, 1)‖ = {two['dist'][-1]:.1e}, J = {two['J_end']:.4f} (J* = "
        f"{two['J_star']:.2f}). Lowest h at θ̂: h₁ = {hh[0]:.1e}, h₂ = {hh[1]:.1e}; lowest "
        f"measured h (θ = θ̂ + S): {hm[0]:.3f}, {hm[1]:.3f}, the dither's reach at the corner, "
        "where h(θ̂) = 0: with a barrier exactly at the optimum the measured h must dip by "
        "O(a), which is the paper's 'practical' safety; a margin in h of a·‖nⱼ‖₁ would make it "
        "exact. Fraction of the steps in which each QP row binds (holds with equality), by "
        "quarter of the adapting steps:\n\n"
        + markdown_table(
            ["quarter", "row h₁", "row h₂", "both"],
            [[i + 1, *(f"{100 * x:.0f} %" for x in q)] for i, q in enumerate(two["bind_quarters"])],
        )
        + f"\nIn the first quarter row h{1 + int(bq[0, 1] > bq[0, 0])} binds more often; in "
        f"the last both bind in {100 * bq[-1, 2]:.0f} % of the steps: the corner is held by "
        "two active rows at once, which a one-row filter cannot do. "
        f"Safe ES run: {two['time_s']:.2f} s "
        f"for {safe.n_steps} steps. Classical ES from the same start heads for the unsafe goal "
        f"g = (2, 3.5) (ends at ({two['classical'].theta_hat_final[0, 0]:.2f}, "
        f"{two['classical'].theta_hat_final[0, 1]:.2f}), stop: {two['classical'].stop_reason})."
    )


def _bounds_text(pb: dict[str, Any], esz: ep.Size) -> str:
    sb, su = pb["stats"], pb["stats_u"]
    ms = ", ".join(f"{m:.2e}" for m in pb["max_step"])
    rows = [
        ["end with h ≥ 0", int((su.h_end >= 0).sum()), int((sb.h_end >= 0).sum())],
        [
            "end with h ≥ −0.02",
            int((su.h_end >= ep.PRACTICAL_H).sum()),
            int((sb.h_end >= ep.PRACTICAL_H).sum()),
        ],
        ["worst h at the end", f"{su.h_end.min():.4f}", f"{sb.h_end.min():.4f}"],
        ["worst measured h over the run", f"{su.h_min.min():.4f}", f"{sb.h_min.min():.4f}"],
        [
            "episode-steps with measured h < 0",
            int(su.steps_unsafe.sum()),
            int(sb.steps_unsafe.sum()),
        ],
        [
            "median J end [m²]",
            f"{np.median(su.J_end):.3e}",
            f"{np.median(sb.J_end):.3e}",
        ],
        ["episodes leaving [0.8, 1.2] / at a bound", pb["u_outside"], pb["episodes_at_bound"]],
        [
            "episode-steps over the rate limit / at it",
            pb["u_rate_exceed_steps"],
            pb["rate_bound_steps"],
        ],
        ["relaxed / held filter steps", "—", f"{pb['relaxed']} / {pb['held']}"],
    ]
    return (
        "A second *measured* safety metric for pRad (e.g. a spot-size or loss-at-a-monitor "
        "limit) needs a plant option that `PRadPlant` does not have (its h has one row; an "
        "option such as `spot_limit=σ_max [m]` adding the rows 1 − σx/σ_max and 1 − σy/σ_max "
        "would do), so this part uses what needs no plant change: hard rows of the QP. "
        "Bounds: θ̂ in the "
        f"window [{WINDOW[0]}, {WINDOW[1]}] of the random starts (the dithered setting may "
        "exceed it by a = 0.005); rate limit: at most "
        f"{RATE_T_PER_M * 1e3:g} mT/m per 12 ms step on each quad ({RATE_T_PER_M / 0.012:.3f} "
        f"T/m/s; max_step = {ms} in knob units). "
        f"Same {esz.episodes} starts and paper parameters as `prad-episodes`, "
        f"`QPFilter('daqp', lower=, upper=, max_step=)`, {esz.steps} steps "
        f"({pb['time_s']:.1f} s). Record: `prad_bounds_safe.nc`.\n\n"
        + markdown_table(["", "Safe ES (closed form)", "Safe ES + bounds + rate limit (QP)"], rows)
        + "\nWhere the CBF row asks for a faster recovery than the rate limit allows, the QP "
        "is infeasible; the filter then solves the slack problem (rate limit and bounds hard, "
        "the CBF row relaxed by the least amount), so unsafe starts recover more slowly but "
        "still recover."
    )
