"""Benchmark of the Safe ES core: controller steps and safety-filter solves.

Run: ``python -m cbf_tune.comparisons.bench_core`` (add ``--quick`` for a short run).

Prints, measured side by side in one run (best of several repeats, so a busy
machine inflates them less):

* µs per ``ask`` + ``tell`` for one episode and per episode-step for B = 100 episodes, on
  the pRad plant's own recorded measurements: a pRad run from the unsafe random start
  (seed 4, the README's main job) is recorded, and its J and h are replayed into a fresh
  controller with the same start, so the controller takes the recorded run's steps, its
  estimates are those of the run and the filter acts where it acted there. J and h are
  handed over as the runner hands them (shapes as ``plant.measure`` returns them: a float
  and a (1,) array for one episode, (B,) and (B, 1) arrays for B). Only ``ask`` and
  ``tell`` are timed;
* µs per filter solve on states where the filter is active: the closed form,
  the in-loop QP paths (the batched exact solver, persistent OSQP, direct DAQP; one state
  per call, and 100 states in one call as for B = 100 episodes; the batched solver in
  the loop: ``comparisons/bench_qp.py``), the solution check alone (the verification every
  in-loop QP solve runs), and plain ``qpsolvers.solve_qp`` for every installed backend,
  with the largest difference to the closed form on the same states.

Targets: closed-form ask+tell ≤ 15 µs single and ≤ 0.5 µs per episode-step at B = 100
(issue 2); in-loop QP ≤ 12 µs with DAQP and ≤ 28 µs with OSQP per solve, and the check
≤ 2 µs (issue 21), at 1e-8 agreement.
"""

from __future__ import annotations

import argparse
import contextlib
import time
import warnings

import numpy as np
from cbf_tune.comparisons.timing import Figure, best_of, load

from cbf_tune.filters import ClosedFormFilter, QPFilter, available_solvers, random_states
from cbf_tune.filters.backends import quiet_stdout
from cbf_tune.filters.qp import HIGH_ACCURACY


def recorded(B: int, steps: int) -> tuple[object, np.ndarray, np.ndarray, float]:
    """A pRad run's measured J (steps, B) and h (steps, B, 1), a fresh controller with the
    same start and parameters, and the fraction of its episode-steps where the filter acted."""
    from cbf_tune.runs.runner import RunConfig, build, tune

    cfg = RunConfig(plant="prad", episodes=B, steps=steps, start="random", seed=4,
                    record_exact=False)  # fmt: skip
    plant, ctrl, _ = build(cfg)
    res = tune(plant, ctrl, steps, record_exact=False, progress=False)
    _, fresh, _ = build(cfg)
    return fresh, res.J, res.h, float(np.mean(res.safety_active[fresh.params.warmup_steps :]))


def bench_controller(B: int, steps: int, repeat: int) -> tuple[float, float]:
    """µs per episode-step of ask + tell replaying a recorded pRad run (module docstring),
    best of ``repeat`` replays; and the fraction of steps where the filter acted."""
    best = np.inf
    active = 0.0
    for _ in range(repeat):
        es, J, h, active = recorded(B, steps)
        Js = [float(J[i, 0]) for i in range(steps)] if B == 1 else list(J)
        hs = [h[i, 0].copy() for i in range(steps)] if B == 1 else list(h)
        clock = time.perf_counter
        t0 = clock()
        for i in range(steps):
            es.ask()
            es.tell(Js[i], hs[i])
        best = min(best, (clock() - t0) / steps)
    return best * 1e6 / B, active


def check_cost(count: int, repeat: int) -> float:
    """µs per solution check of the in-loop path (qp._verified_row) on solved states."""
    from cbf_tune.filters.qp import _verified_row

    G_J, G_h, eta = active_states(4, count, seed=1)
    f = QPFilter("daqp", m_plus=1e4)
    cases = []
    for i in range(count):
        res = f.solve(G_J[i : i + 1], G_h[i : i + 1, None], eta[i : i + 1, None], 1.0, m_plus=1e4)
        g = G_h[i]
        nrm = float(np.sqrt(g @ g))
        rh = float(g @ G_J[i] - eta[i]) / nrm
        cases.append((res.v[0].tolist(), (g / nrm).tolist(), rh))

    def go():
        for x, a, rh in cases:
            _verified_row(x, a, rh, 1e-9, 1e-9)

    return best_of(go, 1, repeat) / count


def active_states(n: int, count: int, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    G_J, G_h, eta = random_states(n, 4 * count, rng=seed, tiny_fraction=0.0)
    r = np.einsum("bi,bi->b", G_J, G_h) - eta
    gg = np.einsum("bi,bi->b", G_h, G_h)
    # active (the QP is solved) and regular (‖G_h‖² ≥ 1/M⁺: the plain QP1–QP2 posed
    # through qpsolvers below is then the same problem as the capped closed form)
    keep = np.flatnonzero((r > 1e-3) & (gg >= 1e-4))[:count]
    return G_J[keep], G_h[keep], eta[keep]


def bench_filters(
    n: int, count: int, repeat: int, *, qpsolvers_too: bool = True
) -> list[tuple[str, float, float]]:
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
    if not qpsolvers_too:
        return rows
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


CMD = "python -m cbf_tune.comparisons.bench_core"


def figures(quick: bool = True) -> list[Figure]:
    """The figures with targets (for ``python -m cbf_tune.comparisons.bench``)."""
    repeat = 3 if quick else 5
    one, act1 = bench_controller(1, 1500 if quick else 2500, repeat)
    many, act100 = bench_controller(100, 600 if quick else 1000, repeat)
    count = 100 if quick else 300
    rows = {name: us for name, us, _ in bench_filters(4, count, repeat, qpsolvers_too=False)}
    return [
        Figure("Safe ES `ask`+`tell`, one episode, n = 4 (replayed pRad run)", one, "µs", 15.0,
               CMD, f"filter active in {100 * act1:.0f} % of steps"),
        Figure("per episode-step, B = 100 (replayed pRad run)", many, "µs", 0.5, CMD,
               f"filter active in {100 * act100:.0f} %"),
        Figure("in-loop QP solve, DAQP, verified", rows["QPFilter('daqp').solve, in-loop path"],
               "µs", 12.0, CMD),
        Figure("in-loop QP solve, OSQP, verified", rows["QPFilter('osqp').solve, in-loop path"],
               "µs", 28.0, CMD),
        Figure("the solution check of an in-loop solve", check_cost(count, repeat), "µs", 2.0,
               CMD),
    ]  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--quick", action="store_true", help="fewer repeats")
    args = ap.parse_args()
    repeat = 3 if args.quick else 5
    print(f"bench_core: {load()}")
    print(f"Safe ES controller replaying a recorded pRad run (best of {repeat} replays)")
    print(f"{'case':45s} {'µs':>9s} {'target':>8s} {'filter active':>14s}")
    us, act = bench_controller(1, 1500 if args.quick else 2500, repeat)
    print(f"{'ask+tell, one episode, n=4':45s} {us:9.2f} {'<= 15':>8s} {100 * act:13.0f}%")
    us, act = bench_controller(100, 600 if args.quick else 1000, repeat)
    print(f"{'per episode-step, B=100, n=4':45s} {us:9.3f} {'<= 0.5':>8s} {100 * act:13.0f}%")
    count = 100 if args.quick else 300
    for n in (4, 6):
        print(
            f"\nsafety filter solves, n={n}, {count} active states (median state, best of {repeat})"
        )
        print(f"{'backend':55s} {'µs/solve':>9s} {'max |v - v_closed|':>19s}")
        for name, us, diff in bench_filters(n, count, repeat):
            print(f"{name:55s} {us:9.1f} {diff:19.2e}")
    print(f"\nsolution check of an in-loop solve: {check_cost(count, repeat):.2f} µs (<= 2)")
    print("targets: in-loop QP <= 12 µs (DAQP), <= 28 µs (OSQP), check <= 2 µs, agreement 1e-8")


if __name__ == "__main__":
    main()
