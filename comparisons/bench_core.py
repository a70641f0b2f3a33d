"""Benchmark of the Safe ES core: controller steps and safety-filter solves.

Run: ``python comparisons/bench_core.py`` (add ``--quick`` for a short run).

Prints, measured side by side in one run (best of several repeats, so a busy
machine inflates them less):

* µs per ``ask`` + ``tell`` for one episode (n = 4 and 6), closed-form filter;
* µs per episode-step for B = 100 episodes advanced together;
* µs per filter solve on states where the filter is active: the closed form,
  the in-loop QP paths (the batched exact solver, persistent OSQP, direct DAQP; one state
  per call, and 100 states in one call as for B = 100 episodes; the batched solver in
  the loop: ``comparisons/bench_qp.py``), and plain
  ``qpsolvers.solve_qp`` for every installed backend, with the largest
  difference to the closed form on the same states.

Targets (issue #2): closed-form ask+tell ≤ 15 µs single and ≤ 0.5 µs per
episode-step at B = 100; in-loop QP ≤ 40 µs with OSQP and ≤ 20 µs with a dense
backend, at 1e-8 agreement.
"""

from __future__ import annotations

import argparse
import contextlib
import warnings

import numpy as np
from cbf_tune.comparisons.timing import best_of

from cbf_tune import ESParams, SafeES
from cbf_tune.filters import ClosedFormFilter, QPFilter, available_solvers, random_states
from cbf_tune.filters.backends import quiet_stdout
from cbf_tune.filters.qp import HIGH_ACCURACY


def bench_controller(n: int, B: int, number: int, repeat: int) -> float:
    omegas = [5, 7, 11, 13, 17, 19, 23, 29][:n]
    p = ESParams(dt=0.005, a=0.01, k=0.04, omega_f=10.0, omegas=omegas)
    es = SafeES(p, np.zeros(n) if B == 1 else np.zeros((B, n)))
    J = 0.1 if B == 1 else np.full(B, 0.1)
    h = 0.2 if B == 1 else np.full(B, 0.2)
    es.tell(J, h)  # builds (and compiles) the step kernel

    def step():
        es.ask()
        es.tell(J, h)

    return best_of(step, number, repeat) / B


def active_states(n: int, count: int, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    G_J, G_h, eta = random_states(n, 4 * count, rng=seed, tiny_fraction=0.0)
    r = np.einsum("bi,bi->b", G_J, G_h) - eta
    gg = np.einsum("bi,bi->b", G_h, G_h)
    # active (the QP is solved) and regular (‖G_h‖² ≥ 1/M⁺: the plain QP1–QP2 posed
    # through qpsolvers below is then the same problem as the capped closed form)
    keep = np.flatnonzero((r > 1e-3) & (gg >= 1e-4))[:count]
    return G_J[keep], G_h[keep], eta[keep]


def bench_filters(n: int, count: int, repeat: int) -> list[tuple[str, float, float]]:
    G_J, G_h, eta = active_states(n, count, seed=1)
    cf = ClosedFormFilter(m_plus=1e4)
    ref = np.array([cf.correction(G_J[i], G_h[i], eta[i], 1.0) for i in range(count)])
    rows = []

    def per_state(f):
        out = np.zeros_like(G_J)

        def go():
            for i in range(count):
                out[i] = f(i)

        us = best_of(go, 1, repeat) / count
        return us, float(np.abs(out - ref).max())

    # the in-loop call: Filter.solve on batched (1, ...) arrays, as SafeES makes it
    gj, gh, eh = G_J[:, None, :].copy(), G_h[:, None, None, :].copy(), eta[:, None, None].copy()
    rows.append(
        (
            "closed form, ClosedFormFilter.solve (numpy)",
            *per_state(lambda i: cf.solve(gj[i], gh[i], eh[i], 1.0, m_plus=1e4).v[0]),
        )
    )
    rows.append(
        (
            "closed form, public correction() (validates input)",
            *per_state(lambda i: cf.correction(G_J[i], G_h[i], eta[i], 1.0)),
        )
    )
    in_loop = ["batched"] + [s for s in ("osqp", "daqp") if s in available_solvers()]
    for name in in_loop:
        f = QPFilter(name, m_plus=1e4)
        rows.append(
            (
                f"QPFilter({name!r}).solve, in-loop path",
                *per_state(lambda i, f=f: f.solve(gj[i], gh[i], eh[i], 1.0, m_plus=1e4).v[0]),
            )
        )
    # B = 100 episodes in one call (as SafeES makes it with theta0 of shape (100, n))
    B = min(100, count)
    bj, bh, be = G_J[:B], G_h[:B, None, :], eta[:B, None]
    for name in in_loop:
        f = QPFilter(name, m_plus=1e4)
        us = best_of(lambda f=f: f.solve(bj, bh, be, 1.0, m_plus=1e4), 1, repeat) / B
        v = f.solve(bj, bh, be, 1.0, m_plus=1e4).v
        rows.append(
            (f"QPFilter({name!r}).solve, B={B} in one call, per episode", us,
             float(np.abs(v - ref[:B]).max()))
        )  # fmt: skip
    import qpsolvers
    import scipy.sparse as sp

    P = 2.0 * np.eye(n)
    q = np.zeros(n)
    for name in available_solvers():
        sparse = name in qpsolvers.sparse_solvers and name not in qpsolvers.dense_solvers
        Pm = sp.csc_matrix(P) if sparse else P
        opts = HIGH_ACCURACY.get(name, {})

        # HiGHS and OSQP print from C / Python: silenced as the library does (the few µs
        # this costs are below these solvers' timing noise)
        quiet = quiet_stdout if name in ("highs", "osqp") else contextlib.nullcontext

        def solve(i, name=name, Pm=Pm, opts=opts, sparse=sparse, quiet=quiet):
            g = G_h[i]
            r = g @ G_J[i] - eta[i]
            G = -g[None, :] / np.linalg.norm(g)
            h = np.array([-r / np.linalg.norm(g)])
            with warnings.catch_warnings(), quiet():
                warnings.simplefilter("ignore")
                x = qpsolvers.solve_qp(
                    Pm, q, sp.csc_matrix(G) if sparse else G, h, solver=name, **opts
                )
            return np.full(n, np.nan) if x is None else x

        rows.append((f"qpsolvers.solve_qp(solver={name!r})", *per_state(solve)))
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--quick", action="store_true", help="fewer repeats")
    args = ap.parse_args()
    number, repeat = (2000, 3) if args.quick else (20000, 5)
    print(f"Safe ES controller, closed-form filter (best of {repeat} rounds)")
    print(f"{'case':45s} {'µs':>9s} {'target':>8s}")
    for n in (4, 6):
        us = bench_controller(n, 1, number, repeat)
        print(f"{f'ask+tell, one episode, n={n}':45s} {us:9.2f} {'<= 15':>8s}")
    for n in (4, 6):
        us = bench_controller(n, 100, max(number // 20, 100), repeat)
        print(f"{f'per episode-step, B=100, n={n}':45s} {us:9.3f} {'<= 0.5':>8s}")
    count = 100 if args.quick else 300
    for n in (4, 6):
        print(
            f"\nsafety filter solves, n={n}, {count} active states (median state, best of {repeat})"
        )
        print(f"{'backend':55s} {'µs/solve':>9s} {'max |v - v_closed|':>19s}")
        for name, us, diff in bench_filters(n, count, repeat):
            print(f"{name:55s} {us:9.1f} {diff:19.2e}")
    print("\ntargets: in-loop QP <= 40 µs (OSQP), <= 20 µs (dense backend), agreement 1e-8")


if __name__ == "__main__":
    main()
