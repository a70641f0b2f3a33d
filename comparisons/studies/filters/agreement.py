"""Part 1 of the filters study: the closed form against every QP backend on sets of states.

A state is a filter input (G_J, G_h, η_h); :func:`compare` solves every state with each
:class:`Backend` and compares v with the closed form's, splitting the states where
‖G_h‖² ≥ 1/M⁺ (regular, where the capped closed form is the QP's solution) from the tiny ones.
"""

from __future__ import annotations

import logging
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from cbf_tune.comparisons.study import markdown_table

from cbf_tune import RunResult
from cbf_tune.filters import (
    ClosedFormFilter,
    CvxpyFilter,
    FilterStatus,
    QPFilter,
    SafetyFilter,
    available_solvers,
)

__all__ = [
    "AGREE",
    "IPM_FLOOR",
    "LOOSE",
    "M_PLUS",
    "Backend",
    "BackendRow",
    "C",
    "States",
    "agreement_table",
    "backends",
    "compare",
    "row_dict",
    "solve_all",
    "time_calls",
    "visited_states",
]

log = logging.getLogger(__name__)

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
    #: A solve does not depend on earlier ones (no warm start): the timed single calls
    #: give the same v as the batched pass would, and are used for those states.
    stateless: bool = True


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
    pass_s: float  #: wall time of solving the seen states (batches and the timed calls)
    diff: np.ndarray = field(repr=False)  #: ‖v − v_cf‖∞ per seen state (NaN where not OK)
    idx: np.ndarray = field(repr=False)  #: indices of the seen states


def backends() -> list[Backend]:
    """Every filter compared: the batched exact solver (QPFilter's default), block-diagonal
    OSQP, the per-episode fast paths, each installed qpsolvers backend, cvxpy, no cap."""
    out = [
        Backend("qp:batched (default)", lambda: QPFilter(), True),
        Backend("qp:osqp-block", lambda: QPFilter("osqp-block"), True, stateless=False),
    ]
    solvers = available_solvers()
    for s in ("osqp", "daqp"):
        if s in solvers:
            out.append(
                Backend(
                    f"qp:{s} (fast)",
                    lambda s=s: QPFilter(s, fast=True),
                    True,
                    stateless=s != "osqp",  # persistent OSQP problems, warm-started
                )
            )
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
    # cvxpy keeps the solver between solves of its parametrized problem: its answer depends
    # (at 1e-12) on what it solved before, so it is not treated as stateless
    out.append(
        Backend(
            "cvxpy:clarabel", lambda: CvxpyFilter("CLARABEL"), False, IPM_FLOOR, stateless=False
        )
    )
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


def solve_all(f: SafetyFilter, s: States, chunk: int) -> tuple[np.ndarray, np.ndarray, float]:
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


def time_calls(
    f: SafetyFilter, s: States, idx: np.ndarray
) -> tuple[float, np.ndarray, np.ndarray, float]:
    """One ``solve`` call per state ``idx``: the median time [µs], v, status, and the
    total wall time [s]."""
    f.reset()
    ts = []
    v = np.empty((idx.size, s.G_J.shape[1]))
    st = np.empty(idx.size, dtype=np.int8)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for j, b in enumerate(idx.tolist()):
            sl = slice(b, b + 1)
            t0 = time.perf_counter()
            r = f.solve(s.G_J[sl], s.G_h[sl], s.eta_h[sl], C, m_plus=M_PLUS)
            ts.append(time.perf_counter() - t0)
            v[j], st[j] = r.v[0], r.status[0]
    med = float(np.median(ts) * 1e6) if ts else float("nan")
    return med, v, st, float(np.sum(ts))


def _solve_seen(
    bk: Backend, s: States, idx: np.ndarray, t_idx: np.ndarray, chunk: int
) -> tuple[np.ndarray, np.ndarray, float, float]:
    """v and status of the states ``idx`` (in batches of ``chunk``), the median time of a
    single call on the states ``t_idx`` (a subset of ``idx``), and the time of it all.

    A stateless backend's single calls are those states' solutions (the same v as in a
    batch); a warm-started one solves every state in batches and the timed states once
    more, one by one, from a fresh filter."""
    if not bk.stateless:
        v, st, elapsed = solve_all(bk.make(), s.take(idx), chunk)
        return v, st, time_calls(bk.make(), s, t_idx)[0], elapsed
    f = bk.make()
    med, v_t, st_t, t_single = time_calls(f, s, t_idx)
    timed = np.isin(idx, t_idx)
    v_r, st_r, t_rest = solve_all(f, s.take(idx[~timed]), chunk)
    v = np.empty((idx.size, s.G_J.shape[1]))
    st = np.empty(idx.size, dtype=np.int8)
    pos = np.searchsorted(t_idx, idx[timed])
    v[timed], st[timed] = v_t[pos], st_t[pos]
    v[~timed], st[~timed] = v_r, st_r
    return v, st, med, t_single + t_rest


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
        "cf_call_us": time_calls(cf, s, t_idx)[0],
        "v_max": float(np.abs(ref.v).max(initial=0.0)),
    }
    rows = []
    for bk in bks:
        idx = np.arange(s.N) if bk.every_state else slow_idx
        v, st, med_us, elapsed = _solve_seen(bk, s, idx, t_idx, chunk)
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
                median_us=med_us,
                pass_s=elapsed,
                diff=d_ok,
                idx=idx,
            )
        )
        log.info("%s: %d states (%d solved) in %.1f s", bk.label, idx.size, n_solved, elapsed)
    return info, rows


def agreement_table(rows: list[BackendRow]) -> str:
    """The Markdown table of a :func:`compare`."""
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
            "time to solve the seen states [s]",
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


def visited_states(rec: RunResult) -> States:
    """The filter inputs of every adapting step of every episode of a record."""
    mask = rec.filter_status != FilterStatus.WARMUP
    return States(rec.G_J[mask], rec.G_h[mask], rec.eta_h[mask])


def row_dict(r: BackendRow) -> dict[str, Any]:
    """The numbers of a row (without its per-state arrays)."""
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
