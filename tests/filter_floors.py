"""Measure each QP backend's accuracy floor: the numbers behind the filter tolerances.

Run: ``python tests/filter_floors.py [--states N] [--seed S]`` (defaults 3000, 0).

For every backend (the in-loop osqp/daqp paths, each installed qpsolvers solver, cvxpy with
Clarabel), on seeded stress states drawn like the Hypothesis strategy of
``tests/test_filters.py`` (components 0, ±[1e-6, 10] on a log scale or at the ends,
G_h scaled by 1 … 1e-5, c ∈ {0.1, 1, 5}) and on :func:`cbf_tune.filters.random_states`,
the filter runs with verification of optimality switched off (``optimality_tol=1e300``;
feasibility still checked) and the script prints

* ``kkt``: the smallest ``optimality_tol`` on a half-decade grid that verification
  (:mod:`cbf_tune.filters.verify`: stationarity and complementarity) accepts every returned
  v with: what the backend's default must admit;
* ``err``: the largest ‖v − v_closed‖∞/(1 + ‖v_closed‖∞) against the closed form (the
  exact solution of these one-row QPs), and ``abs``: the same without the denominator;
* ``fail``: states where the backend returned no feasible point at all;
* ``relaxed kkt``: the same on relaxed (slack) problems: random
  one-row states with a rate limit that forbids the required step (``rel.fail``: how
  many were not RELAXED);
* ``multi kkt``: the same on two- and three-row states with bounds and a rate limit,
  ``vs daqp`` the largest relative difference to DAQP there and ``differ`` how many
  statuses differ from DAQP's.

``--metric`` prints instead, for every backend of the filter tests (default tolerances),
the episodes of ``tests/test_filter_metric.py``'s metric-and-box cases (slack policy) whose
status differs from the dense reference's, with the verification's residuals: the
expectations of ``RELAXED_MAY_HOLD`` there.
"""

from __future__ import annotations

import argparse
import math
from collections.abc import Callable

import numpy as np

from cbf_tune.filters import (
    ClosedFormFilter,
    CvxpyFilter,
    FilterStatus,
    QPFilter,
    available_solvers,
    random_states,
)
from cbf_tune.filters.problem import build_qp_batch, stack
from cbf_tune.filters.verify import verify

M_PLUS = 1e4
GRID = 10.0 ** np.arange(-14.0, -2.9, 0.5)  # candidate optimality tolerances


def needed_tol(qp, x: np.ndarray) -> float:
    """The smallest tolerance on GRID that verification accepts x with (inf: none)."""
    for tol in GRID:
        if verify(qp, x, feasibility_tol=1e-9, optimality_tol=tol).ok[0]:
            return float(tol)
    return math.inf


def stress_states(count: int, rng: np.random.Generator, n: int = 4):
    """(G_J, G_h, eta, c) drawn like the Hypothesis strategy ``states()`` of test_filters."""

    def element(size):
        kind = rng.integers(0, 4, size)
        mag = np.where(kind == 0, 10 ** rng.uniform(-6, 1, size), 0.0)
        mag = np.where(kind == 1, rng.choice([1e-6, 10.0, 1.0, 2.0, 3.0], size), mag)
        mag = np.where(kind == 2, 10 ** rng.uniform(-6, 1, size), mag)
        return mag * rng.choice([-1.0, 1.0], size)  # kind 3: zero

    G_J = element((count, n))
    G_h = element((count, n)) * rng.choice([1.0, 1e-1, 1e-2, 1e-3, 1e-5], (count, 1))
    eta = element(count)
    c = rng.choice([0.1, 1.0, 5.0], count)
    return G_J, G_h, eta, c


def filters_under_test() -> list[tuple[str, Callable[..., object]]]:
    """(label, factory) of every backend; the factory takes extra filter options."""
    inf = 1e300  # verification of optimality off (feasibility still checked)
    out: list[tuple[str, Callable[..., object]]] = [
        (f"qp:{s} (fast)", lambda s=s, **kw: QPFilter(s, fast=True, optimality_tol=inf, **kw))
        for s in ("osqp", "daqp")
    ]
    out += [
        (
            f"qp:{s} (qpsolvers)",
            lambda s=s, **kw: QPFilter(s, fast=False, optimality_tol=inf, **kw),
        )
        for s in available_solvers()
    ]
    out.append(("cvxpy:clarabel", lambda **kw: CvxpyFilter("CLARABEL", optimality_tol=inf, **kw)))
    return out


def measure_hard(f, G_J, G_h, eta, c) -> tuple[float, float, float, int]:
    dual = err = abs_err = 0.0
    fails = 0
    cf = ClosedFormFilter(m_plus=M_PLUS)
    for b in range(G_J.shape[0]):
        args = (G_J[b : b + 1], G_h[b : b + 1, None], eta[b : b + 1, None], float(c[b]))
        v_cf = cf.solve(*args, m_plus=M_PLUS).v[0]
        res = f.solve(*args, m_plus=M_PLUS)
        if res.status[0] != FilterStatus.OK:
            fails += 1
            continue
        q = build_qp_batch(*args, m_plus=M_PLUS)
        if not q.zero_ok[0]:
            qp = stack(q, np.array([0]))
            dual = max(dual, needed_tol(qp, res.v))
        d = float(np.abs(res.v[0] - v_cf).max())
        abs_err = max(abs_err, d)
        err = max(err, d / (1.0 + float(np.abs(v_cf).max())))
    return dual, err, abs_err, fails


def measure_relaxed(make, rng: np.random.Generator, count: int) -> tuple[float, int]:
    """Largest stationarity residual of relaxed solutions, and how many were not RELAXED."""
    dual, fails = 0.0, 0
    for _ in range(count):
        n = 2 + int(rng.integers(0, 3))
        G_h = rng.standard_normal((1, 1, n))
        G_J = rng.standard_normal((1, n)) * 0.1
        eta = np.array([[-1.0 - 3 * rng.random()]])  # unsafe: the row demands a large step
        step = np.full(n, 10 ** rng.uniform(-5, -2))  # ... that the rate limit forbids
        f = make(max_step=step)
        th = np.zeros((1, n))
        res = f.solve(G_J, G_h, eta, 1.0, m_plus=M_PLUS, theta_hat=th, gain=0.1)
        if res.status[0] != FilterStatus.RELAXED:
            fails += 1
            continue
        q = build_qp_batch(G_J, G_h, eta, 1.0, m_plus=M_PLUS, theta_hat=th, gain=0.1, max_step=step)
        qp = stack(q, np.array([0]), slack_weight=f.slack_weight)
        s = np.maximum(qp.rhs[0] - qp.A[0, :, :n] @ res.v[0], 0.0)
        x = np.concatenate([res.v[0], s])[None]
        dual = max(dual, needed_tol(qp, x))
    return dual, fails


def measure_multi(make, rng: np.random.Generator, count: int) -> tuple[float, float, int]:
    """Two or three rows and a box (bounds and a rate limit), feasible or not: the
    largest tolerance verification needs, the largest difference to DAQP (relative to
    1 + ‖v‖∞; DAQP is exact to rounding where both return OK), and how many statuses
    differ from DAQP's."""
    need = diff = 0.0
    differ = 0
    for _ in range(count):
        n, m = 2 + int(rng.integers(0, 4)), 2 + int(rng.integers(0, 2))
        G_h = rng.standard_normal((1, m, n)) * 10 ** rng.uniform(-2, 1, (1, m, 1))
        G_J = rng.standard_normal((1, n))
        eta = rng.standard_normal((1, m))
        th = rng.uniform(-1, 1, (1, n))
        opts = dict(lower=np.full(n, -1.0), upper=np.full(n, 1.0), max_step=np.full(n, 0.05))
        f, ref = make(**opts), QPFilter("daqp", **opts)
        args = (G_J, G_h, eta, 1.0)
        res = f.solve(*args, m_plus=M_PLUS, theta_hat=th, gain=0.1)
        rr = ref.solve(*args, m_plus=M_PLUS, theta_hat=th, gain=0.1)
        if res.status[0] != rr.status[0]:
            differ += 1
            continue
        d = float(np.abs(res.v[0] - rr.v[0]).max() / (1.0 + np.abs(rr.v[0]).max()))
        diff = max(diff, d)
        if res.status[0] == FilterStatus.OK:
            q = build_qp_batch(*args, m_plus=M_PLUS, theta_hat=th, gain=0.1, **opts)
            if not q.zero_ok[0]:
                need = max(need, needed_tol(stack(q, np.array([0])), res.v))
    return need, diff, differ


def metric_box_statuses() -> None:
    """The metric-and-box cases of test_filter_metric (slack policy): per backend, the
    episodes whose status differs from the reference's, and why (the policy's log)."""
    import logging

    import test_filter_metric as t

    class Grab(logging.Handler):
        def __init__(self):
            super().__init__(logging.WARNING)
            self.lines: list[str] = []

        def emit(self, record):
            self.lines.append(record.getMessage())

    grab = Grab()
    logging.getLogger("cbf_tune.filters").addHandler(grab)
    for name, make in t.BACKENDS:
        f = make(**t.BOX, on_infeasible="slack")
        differ = []
        for seed, m in t.CASES:
            P, d, G_h, eta, th = t._batch(seed, 30, m)
            grab.lines.clear()
            res = f.solve(d, G_h, eta, 1.0, m_plus=t.M_PLUS, theta_hat=th, gain=t.GAIN, metric=P)
            for b, (_, st) in enumerate(t._reference(seed, m, "slack")):
                st = FilterStatus(st)
                if int(res.status[b]) != st:
                    why = [ln for ln in grab.lines if f"episode {b}:" in ln]
                    got = FilterStatus(int(res.status[b])).name
                    text = "; ".join(why)[-160:]
                    differ.append(f"seed {seed} episode {b}: {got} for {st.name} ({text})")
        print(f"{name:24s} {len(differ)} differ" + "".join(f"\n    {x}" for x in differ))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--states", type=int, default=3000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--metric", action="store_true", help="the metric-and-box statuses only")
    args = ap.parse_args()
    if args.metric:
        metric_box_statuses()
        return
    rng = np.random.default_rng(args.seed)
    G_J, G_h, eta, c = stress_states(args.states, rng)
    rj, rh, re = random_states(4, args.states, rng=args.seed + 1)
    G_J = np.vstack([G_J, rj])
    G_h = np.vstack([G_h, rh])
    eta = np.concatenate([eta, re])
    c = np.concatenate([c, np.ones(args.states)])
    print(
        f"{2 * args.states} one-row states (seed {args.seed}); "
        f"{args.states // 10} relaxed and multi-row"
    )
    print(f"{'backend':32s} {'kkt':>9s} {'err':>9s} {'abs':>9s} {'fail':>5s} "
          f"{'relaxed kkt':>12s} {'rel.fail':>8s} {'multi kkt':>9s} {'vs daqp':>9s} "
          f"{'differ':>6s}")  # fmt: skip
    for name, make in filters_under_test():
        dual, err, abs_err, fails = measure_hard(make(), G_J, G_h, eta, c)
        rng_r = np.random.default_rng(args.seed + 2)
        rdual, rfails = measure_relaxed(make, rng_r, args.states // 10)
        mneed, mdiff, mdiffer = measure_multi(
            make, np.random.default_rng(args.seed + 3), args.states // 10
        )
        print(
            f"{name:32s} {dual:9.2e} {err:9.2e} {abs_err:9.2e} {fails:5d} "
            f"{rdual:12.2e} {rfails:8d} {mneed:9.2e} {mdiff:9.2e} {mdiffer:6d}"
        )


if __name__ == "__main__":
    main()
