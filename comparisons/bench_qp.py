"""Benchmark of the in-loop QP filter: the batched exact solver against the closed form.

Run: ``python comparisons/bench_qp.py`` (``--quick``: fewer steps and rounds).

Part 1, Safe ES with the filter active (n = 4, one safety metric, B episodes advanced
together; ``ask`` + ``tell`` with a cheap objective, J = ‖θ − g‖², h = b − pᵀθ, a goal g
beyond the barrier, so the filter acts in almost every step; only ``ask`` and ``tell`` are
timed, the objective is evaluated between them, outside the timed part). For B = 1, 100
and 1000 it prints µs per episode-step of

* the closed form, evaluated inside the compiled step (``SafeES`` default),
* ``QPFilter()``: the batched exact solver (the default QP filter),
* ``QPFilter("daqp")``: DAQP, one call per episode,
* ``QPFilter("osqp")``: a persistent OSQP problem per episode,
* ``QPFilter("osqp-block")``: one block-diagonal OSQP problem for all episodes,

measured side by side in one process: every round runs a stretch of steps of each
controller in turn, so a busy machine slows them alike; the table gives the best round per
controller, the ratios the median over the rounds of the per-round ratio to the closed
form. Each QP filter is then evaluated on the same recorded states as the closed form (the
filter inputs of the closed-form run): the largest ‖v − v_closed‖∞/(1 + ‖v_closed‖∞).

Part 2, what the closed form cannot do: two and three CBF rows with bounds on θ̂ and a rate
limit (random states, B = 100), and the relaxed (slack) problem of the rate-limited steps;
each backend against DAQP (largest relative difference, statuses), and µs per episode of a
filter solve (no controller; the persistent problems are set up on other states before
each timed round, as a loop sets them up once).

Targets (issues 15, 21), as ratios of the same run: the default ``QPFilter()`` (batched)
≤ 3× the closed form at B = 100; block-diagonal OSQP ≤ 10× the closed form at B = 100;
agreement to 1e-9 with the closed form (one row, no box: the QP *is* the closed form) and
with DAQP (several rows, bounds).
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable

import numpy as np
from cbf_tune.comparisons.timing import Figure, load

from cbf_tune import ESParams, SafeES
from cbf_tune.filters import ClosedFormFilter, FilterStatus, QPFilter, SafetyFilter

N = 4
C = 1.0
M_PLUS = 1e4
PARAMS = ESParams(
    dt=0.005, a=0.02, k=0.1, omega_f=5.0, omegas=[50, 70, 90, 110], c=C, m_plus=M_PLUS,
    warmup_steps=100,
)  # fmt: skip
GOAL = np.array([1.0, 1.0, 1.0, 1.0])  # J's minimum, beyond the barrier
NORMAL = np.array([1.0, 0.5, 0.25, 0.125])  # h = B_H − NORMALᵀθ
B_H = 0.5

FILTERS: dict[str, Callable[[], SafetyFilter | None]] = {
    "closed form (compiled step)": lambda: None,
    "QPFilter() batched": lambda: QPFilter(),
    "QPFilter('daqp')": lambda: QPFilter("daqp"),
    "QPFilter('osqp')": lambda: QPFilter("osqp"),
    "QPFilter('osqp-block')": lambda: QPFilter("osqp-block"),
}


def objective(theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The cheap objective: J = ‖θ − g‖², h = b − pᵀθ (vectorized over episodes)."""
    d = theta - GOAL
    return (d * d).sum(axis=-1), B_H - theta @ NORMAL


def starts(B: int, seed: int) -> np.ndarray:
    """θ̂₀ (B, n): random points on the safe side, h between 0.05 and 0.3."""
    rng = np.random.default_rng(seed)
    th = rng.uniform(-0.3, 0.3, (B, N))
    th += ((B_H - rng.uniform(0.05, 0.3, B) - th @ NORMAL) / (NORMAL @ NORMAL))[:, None] * NORMAL
    return th


class Loop:
    """A Safe ES controller over B episodes with one filter, stepped in stretches."""

    def __init__(self, make: Callable[[], SafetyFilter | None], B: int, seed: int) -> None:
        f = make()
        self.es = SafeES(PARAMS, starts(B, seed), **({} if f is None else {"safety_filter": f}))
        self.active = 0
        self.steps = 0
        self.status_bad = 0

    def run(self, steps: int) -> list[float]:
        """Run ``steps`` steps; returns the wall time of each [s]."""
        es = self.es
        clock = time.perf_counter
        out = []
        for _ in range(steps):
            t0 = clock()
            theta = es.ask()
            t1 = clock()
            J, h = objective(theta)  # the plant's part: not timed
            t2 = clock()
            info = es.tell(J, h)
            out.append(t1 - t0 + clock() - t2)
            self.active += int(np.count_nonzero(info.safety_active))
            self.status_bad += int(np.count_nonzero(info.status != FilterStatus.OK))
            self.steps += np.size(info.safety_active)
        return out


def recorded_states(B: int, seed: int, steps: int) -> list[tuple[np.ndarray, ...]]:
    """The filter inputs (G_J, G_h, η_h) of the closed-form run at each of ``steps`` steps."""
    es = SafeES(PARAMS, starts(B, seed))
    out = []
    for i in range(PARAMS.warmup_steps + 200 + steps):
        J, h = objective(es.ask())
        if i >= PARAMS.warmup_steps + 200:
            out.append(
                (
                    np.array(es.G_J, dtype=float).reshape(B, N),
                    np.array(es.G_h, dtype=float).reshape(B, 1, N),
                    np.array(es.eta_h, dtype=float).reshape(B, 1),
                )
            )
        es.tell(J, h)
    return out


def same_state_diff(name: str, states: list[tuple[np.ndarray, ...]]) -> tuple[float, float]:
    """Largest ‖v − v_closed‖∞/(1 + ‖v_closed‖∞) and the fraction of active episode-steps."""
    cf = ClosedFormFilter(m_plus=M_PLUS)
    f = FILTERS[name]()
    worst, active, total = 0.0, 0, 0
    for G_J, G_h, eta in states:
        ref = cf.solve(G_J, G_h, eta, C, m_plus=M_PLUS)
        if f is None:
            continue
        res = f.solve(G_J, G_h, eta, C, m_plus=M_PLUS)
        d = np.abs(res.v - ref.v).max(axis=1) / (1.0 + np.abs(ref.v).max(axis=1))
        worst = max(worst, float(d.max()))
        active += int(ref.active.sum())
        total += ref.active.size
    return worst, active / max(total, 1)


def bench_loop(B: int, steps: int, rounds: int, seed: int) -> tuple[dict[str, np.ndarray], dict]:
    """Per-step times [µs per episode-step] of each filter, (rounds, steps), measured in
    interleaved rounds; and the closed-form run's counts."""
    loops = {nm: Loop(mk, B, seed) for nm, mk in FILTERS.items()}
    for lp in loops.values():  # warm-up (estimators converge, the filter starts acting)
        lp.run(PARAMS.warmup_steps + 200)
        lp.active = lp.steps = lp.status_bad = 0
    times: dict[str, list[list[float]]] = {nm: [] for nm in loops}
    for _ in range(rounds):
        for nm, lp in loops.items():
            times[nm].append(lp.run(steps))
    cf = loops["closed form (compiled step)"]
    counts = {"active": cf.active, "steps": cf.steps}
    counts["bad"] = sum(lp.status_bad for nm, lp in loops.items() if lp is not cf)
    return {nm: np.array(t) * 1e6 / B for nm, t in times.items()}, counts


def part1(args: argparse.Namespace) -> dict[int, dict[str, float]]:
    ratios: dict[int, dict[str, float]] = {}
    for B in (1, 100, 1000):
        steps = {1: 400, 100: 40, 1000: 6}[B] // (4 if args.quick else 1)
        times, counts = bench_loop(B, max(steps, 2), args.rounds, args.seed)
        states = recorded_states(B, args.seed, {1: 200, 100: 20, 1000: 4}[B])
        ref = times["closed form (compiled step)"]
        print(f"\nB = {B}: µs per episode-step (median of {ref.size} steps in {args.rounds} "
              f"interleaved rounds; best round's median), ratio of the medians to the closed "
              f"form's (and the range of the per-round ratios), largest relative "
              f"|v − v_closed| on {len(states) * B} recorded states")  # fmt: skip
        print(f"{'filter':30s} {'µs':>9s} {'best':>9s} {'ratio':>7s} {'rounds':>13s} "
              f"{'max diff':>10s} {'active':>7s}")  # fmt: skip
        ratios[B] = {}
        for nm in FILTERS:
            t = times[nm]
            med = float(np.median(t))
            per_round = np.median(t, axis=1) / np.median(ref, axis=1)
            ratio = med / float(np.median(ref))
            diff, act = same_state_diff(nm, states)
            ratios[B][nm] = ratio
            ratios[B][nm + " diff"] = diff
            print(f"{nm:30s} {med:9.3f} {np.median(t, axis=1).min():9.3f} {ratio:7.2f} "
                  f"{per_round.min():6.2f}–{per_round.max():<6.2f} {diff:10.1e} "
                  f"{100 * act:6.0f}%")  # fmt: skip
        print(f"(closed-form run: filter active in "
              f"{100 * counts['active'] / max(counts['steps'], 1):.0f} % of the timed "
              f"episode-steps; QP episode-steps not OK: {counts['bad']})")  # fmt: skip
    return ratios


def random_multi(m: int, B: int, seed: int) -> tuple[np.ndarray, ...]:
    """Random states with m rows: G_J (B, n), G_h (B, m, n), η_h (B, m), θ̂ (B, n)."""
    rng = np.random.default_rng(seed)
    G_J = rng.standard_normal((B, N))
    G_h = rng.standard_normal((B, m, N)) * 10 ** rng.uniform(-2, 1, (B, m, 1))
    eta = rng.standard_normal((B, m))
    th = rng.uniform(-1.0, 1.0, (B, N))
    return G_J, G_h, eta, th


def part2(args: argparse.Namespace) -> dict[str, float]:
    B = 100
    box = {"lower": np.full(N, -1.2), "upper": np.full(N, 1.2), "max_step": np.full(N, 0.05)}
    cases = {
        "2 rows": (2, {}),
        "3 rows": (3, {}),
        "1 row + bounds + rate limit": (1, box),
        "2 rows + bounds + rate limit": (2, box),
        "3 rows + bounds + rate limit": (3, box),
    }
    names = ["QPFilter() batched", "QPFilter('osqp')", "QPFilter('osqp-block')"]
    print(f"\nseveral rows, bounds, rate limits: random states, B = {B} per call, "
          f"{args.calls} calls; vs DAQP: largest |v − v_daqp|/(1 + ‖v_daqp‖∞) over the "
          f"episodes with the same status (OK or RELAXED), and how many statuses differ; "
          f"µs per episode of a solve")  # fmt: skip
    print(f"{'case':30s} {'filter':24s} {'vs daqp':>9s} {'status≠':>7s} {'relaxed':>7s} "
          f"{'µs/ep':>8s} {'daqp µs/ep':>10s}")  # fmt: skip
    worst: dict[str, float] = {}
    for ci, (case, (m, kw)) in enumerate(cases.items()):
        data = [random_multi(m, B, args.seed + 100 * ci + j) for j in range(args.calls)]
        filt = {nm: QPFilter(*({"QPFilter('osqp')": ("osqp",), "QPFilter('osqp-block')":
                ("osqp-block",)}.get(nm, ())), **kw) for nm in names}  # fmt: skip
        filt["daqp"] = QPFilter("daqp", **kw)
        out: dict[str, list] = {nm: [] for nm in filt}
        t: dict[str, float] = dict.fromkeys(filt, np.inf)
        warm = [random_multi(m, B, args.seed + 100 * ci + 50 + j) for j in range(2)]
        for _ in range(args.rounds):
            for nm, f in filt.items():
                # fresh persistent problems, set up on other states outside the timed part
                # (a loop sets them up once; each round then solves new states warm-started)
                f.reset()
                for G_J, G_h, e, th in warm:
                    f.solve(G_J, G_h, e, C, m_plus=M_PLUS, theta_hat=th, gain=0.1)
                t0 = time.perf_counter()
                res = [f.solve(G_J, G_h, e, C, m_plus=M_PLUS, theta_hat=th, gain=0.1)
                       for G_J, G_h, e, th in data]  # fmt: skip
                t[nm] = min(t[nm], (time.perf_counter() - t0) / (B * len(data)) * 1e6)
                out[nm] = res
        for nm in names:
            d, differ, relaxed = 0.0, 0, 0
            for r, ref in zip(out[nm], out["daqp"]):
                both = (r.status == ref.status) & (ref.status != FilterStatus.HELD)
                differ += int((r.status != ref.status).sum())
                relaxed += int((r.status == FilterStatus.RELAXED).sum())
                dv = np.abs(r.v - ref.v).max(axis=1) / (1.0 + np.abs(ref.v).max(axis=1))
                d = max(d, float(dv[both].max(initial=0.0)))
            worst[nm] = max(worst.get(nm, 0.0), d)
            worst[nm + " status"] = worst.get(nm + " status", 0) + differ
            print(f"{case:30s} {nm:24s} {d:9.1e} {differ:7d} {relaxed:7d} {t[nm]:8.2f} "
                  f"{t['daqp']:10.2f}")  # fmt: skip
    return worst


def figures(quick: bool = True) -> list[Figure]:
    """The B = 100 ratios with targets (for ``python -m cbf_tune.comparisons.bench``)."""
    B = 100
    times, _ = bench_loop(B, 10 if quick else 40, 3 if quick else 7, 0)
    ref = times["closed form (compiled step)"]
    cmd = "python -m cbf_tune.comparisons.bench_qp"

    def r(nm):
        return float(np.median(np.median(times[nm], axis=1) / np.median(ref, axis=1)))

    return [
        Figure("Safe ES + closed form, B = 100, per episode-step", float(np.median(ref)), "µs",
               None, cmd),
        Figure("Safe ES + `QPFilter()` / closed form, B = 100", r("QPFilter() batched"), "×",
               3.0, cmd),
        Figure("Safe ES + `QPFilter(\"osqp-block\")` / closed form, B = 100",
               r("QPFilter('osqp-block')"), "×", 10.0, cmd),
        Figure("Safe ES + `QPFilter(\"daqp\")` / closed form, B = 100", r("QPFilter('daqp')"),
               "×", None, cmd),
    ]  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--quick", action="store_true", help="fewer steps and rounds")
    ap.add_argument("--seed", type=int, default=0, help="seed of the starts and states")
    args = ap.parse_args()
    args.rounds = 3 if args.quick else 7
    args.calls = 3 if args.quick else 10
    print(f"bench_qp: n = {N}, {load()} at the start")
    r1 = part1(args)
    w2 = part2(args)
    print(f"\n{load()} at the end")
    rb = r1[100]["QPFilter() batched"]
    ro = r1[100]["QPFilter('osqp-block')"]
    d1 = max(r1[B][nm + " diff"] for B in r1 for nm in FILTERS if nm.startswith("QPFilter"))
    print("targets (issue 15):")
    print(f"  batched / closed form at B = 100:         {rb:6.2f}  (<= 3)   "
          f"{'met' if rb <= 3 else 'NOT met'}")  # fmt: skip
    print(f"  osqp-block / closed form at B = 100:      {ro:6.2f}  (<= 10)  "
          f"{'met' if ro <= 10 else 'NOT met'}")  # fmt: skip
    print(f"  agreement with the closed form (1 row):   {d1:8.1e} (<= 1e-9) "
          f"{'met' if d1 <= 1e-9 else 'NOT met'}")  # fmt: skip
    for nm in ("QPFilter() batched", "QPFilter('osqp-block')", "QPFilter('osqp')"):
        d2, s2 = w2[nm], w2[nm + " status"]
        ok = d2 <= 1e-9 and s2 == 0
        print(f"  agreement with DAQP (rows, bounds), {nm + ':':24s} {d2:8.1e} (<= 1e-9), "
              f"{s2} statuses differ  {'met' if ok else 'NOT met'}")  # fmt: skip


if __name__ == "__main__":
    main()
