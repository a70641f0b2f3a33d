r"""A design checked where it will be used: validation on starts it was not designed on.

:func:`validate_model_design` runs the designed gains the way ``cbf-tune run PLANT
--config gains.toml`` runs them (the gain file's own ``[es]`` and ``[scaling]`` tables,
:func:`cbf_tune.runs.runner.run`), on a validation set drawn from the same spread as the
design's starts with a different seed, with the plant's noise, and counts what an operator
would see:

* **ended safe**: episodes whose h(θ̂) ≥ −tol (every metric, the model's exact value) at
  the end of the horizon, tol the dip tolerance below (practical safety: where the
  optimum lies on the barrier, θ̂ ends within the noise of h = 0);
* **safe starts that dip**: episodes from a safe start (h(θ̂₀) ≥ 0) whose *measured* h —
  at the applied setting θ̂ + a⊙sin(ωt), what the machine sees — falls below
  −max(:data:`DIP_TOLERANCE`, the design's ``dip``) at any step;
* **worst h**: the lowest measured h of the safe starts' episodes (and of all episodes);
* **steps to the goal**: first step with J(θ̂) ≤ the goal (the model's value; per start
  J* + 5 % of J₀ − J* unless a goal was given), which must still hold at the end;
* **runaways**: episodes whose θ̂ leaves the knob bounds (where ``cbf-tune run`` stops
  the run) or turns non-finite; the validation runs every episode to the end.

The set includes unsafe starts: when the draw has fewer than :data:`UNSAFE_SHARE` of them,
unsafe starts from further draws of the same spread replace safe ones.

A validation fails (``cbf-tune design`` exits 1) when any episode runs away, more than
:data:`MAX_END_UNSAFE` of the episodes end unsafe, more than :data:`MAX_DIPPED` of the safe
starts dip, or the median episode does not reach the goal; each failure names the
margin to relax (:attr:`Validation.failures`).

The predicted interval of steps is the 5th–95th percentile of the validation episodes'
steps to the goal; a run with another seed should have its median inside it.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..plant_api.base import Plant
from .report import GainDesign, step_interval

__all__ = [
    "DIP_TOLERANCE",
    "MAX_DIPPED",
    "MAX_END_UNSAFE",
    "UNSAFE_SHARE",
    "Validation",
    "steps_to_goal",
    "validate_model_design",
    "validation_starts",
]

#: A safe start's measured h may dip this far below 0 [raw units of h] (or the design's
#: ``dip``, when larger) before it counts as a dip.
DIP_TOLERANCE = 0.02
#: Largest share of episodes that may end with h(θ̂) < 0.
MAX_END_UNSAFE = 0.01
#: Largest share of safe starts whose measured h may dip below the tolerance.
MAX_DIPPED = 0.03
#: Smallest share of unsafe starts in a validation set (when the spread yields them).
UNSAFE_SHARE = 0.2
#: Seed offset of the validation set from the design's seed.
SEED_OFFSET = 1000


@dataclass(frozen=True)
class Validation:
    """What the designed gains did on the validation starts (module docstring).

    Attributes
    ----------
    episodes, seed : int
        Size of the set and the seed of its starts and noise.
    unsafe_starts, safe_starts : int
    ended_safe : int
        Episodes with h(θ̂) ≥ −``dip_tolerance`` at the end.
    dipped : int
        Safe starts whose measured h fell below −``dip_tolerance``.
    crossed : int
        Of those, the ones whose h(θ̂) itself (the model's value) fell below it: θ̂ crossed
        the barrier, not only the dither.
    dip_tolerance : float
    worst_h_safe, worst_h : float
        Lowest measured h from safe starts, and over every episode.
    steps : ndarray (B,)
        Steps to the goal (−1: not reached, or lost by the end).
    runaways : int
    interval : tuple of float
        5th and 95th percentile of the steps of the episodes that reached the goal
        (inf when fewer than half did).
    failures : tuple of str
        Each failed criterion with the margin to relax; empty when it passes.
    single_start : bool
        The design had one start: the set is that start with other noise seeds.
    """

    episodes: int
    seed: int
    unsafe_starts: int
    safe_starts: int
    ended_safe: int
    dipped: int
    dip_tolerance: float
    crossed: int
    worst_h_safe: float
    worst_h: float
    steps: np.ndarray
    runaways: int
    interval: tuple[float, float]
    failures: tuple[str, ...] = ()
    single_start: bool = False

    @property
    def ok(self) -> bool:
        return not self.failures

    @property
    def reached(self) -> int:
        return int((self.steps >= 0).sum())

    def row(self) -> str:
        """The validation row (and the failures, one a line)."""
        hit = self.steps[self.steps >= 0]
        med = f"{np.median(hit):.0f}" if hit.size else "-"
        where = (
            "the design start, other noise seeds"
            if self.single_start
            else f"{self.unsafe_starts} unsafe"
        )
        lines = [
            f"validation ({self.episodes} episodes, seed {self.seed}, {where}): "
            f"ended safe (h(θ̂) ≥ {-self.dip_tolerance:g}) {self.ended_safe}/{self.episodes} · "
            f"safe starts measuring h < "
            f"{-self.dip_tolerance:g}: {self.dipped}/{self.safe_starts} · worst measured h "
            f"{_g(self.worst_h_safe)} (safe starts), {_g(self.worst_h)} (all) · goal reached "
            f"{self.reached}/{self.episodes}, median {med} steps, predicted interval "
            f"{_interval(self.interval)} · runaways {self.runaways} · "
            + ("PASS" if self.ok else "FAIL")
        ]
        lines += [f"validation FAILS: {f}" for f in self.failures]
        return "\n".join(lines)


def _g(x: float) -> str:
    return "-" if not math.isfinite(x) else f"{x:.4g}"


def _interval(iv: tuple[float, float]) -> str:
    lo, hi = iv
    if not math.isfinite(lo):
        return "none (fewer than half reach the goal)"
    return f"{lo:.0f}–{hi:.0f}" if math.isfinite(hi) else f"{lo:.0f}–(beyond the horizon)"


def validation_starts(
    plant: Plant, episodes: int, spread: float, seed: int
) -> tuple[np.ndarray, np.ndarray]:
    """(starts (B, n), safe (B,)): B draws of ``plant.random_starts`` with ``seed``, with
    unsafe starts of further draws in place of safe ones up to :data:`UNSAFE_SHARE`."""
    rng = np.random.default_rng(seed + 7919)
    th = plant.random_starts(episodes, rng=rng, spread=spread)
    safe = _safe(plant, th)
    want = math.ceil(UNSAFE_SHARE * episodes) - int((~safe).sum())
    for _ in range(20):  # at most 20 more draws: a spread that never leaves h ≥ 0 has none
        if want <= 0:
            break
        more = plant.random_starts(episodes, rng=rng, spread=spread)
        extra = more[~_safe(plant, more)][:want]
        idx = np.flatnonzero(safe)[: extra.shape[0]]
        th[idx] = extra
        safe[idx] = False
        want -= extra.shape[0]
    return th, safe


def _safe(plant: Plant, th: np.ndarray) -> np.ndarray:
    h = np.asarray(plant.exact(th).h, dtype=float).reshape(th.shape[0], -1)
    return (h >= 0).all(axis=1)


def steps_to_goal(J: np.ndarray, goal: Any) -> np.ndarray:
    """Per episode, the first step (1-based) from which J ≤ goal holds to the end (−1: never).

    ``J`` (T, B); a run that touches the goal and loses it again counts from when it
    last reached it, and not at all if it has lost it at the end.
    """
    J = np.asarray(J, dtype=float)
    B = J.shape[1]
    ok = np.less_equal(J, np.broadcast_to(np.asarray(goal, dtype=float), (B,)))
    out = np.full(B, -1)
    for b in range(B):
        if ok[-1, b]:
            bad = np.flatnonzero(~ok[:, b])
            out[b] = int(bad[-1]) + 2 if bad.size else 1
    return out


def _run_mapping(design: GainDesign, **run: Any) -> dict[str, Any]:
    """The run config ``cbf-tune run --config`` builds from the design's gain file."""
    table = tomllib.loads(design.to_toml())
    es = dict(table["es"])
    algo = es.pop("algo")
    return {"algo": algo, "params": es, "scaling": table["scaling"], **run}


def validate_model_design(
    plant: Plant,
    design: GainDesign,
    *,
    episodes: int,
    spread: float,
    seed: int,
    steps: int,
    J_goal: float | None = None,
    single_start: Any = None,
    plant_options: dict[str, Any] | None = None,
    dip: float = 0.0,
) -> Validation:
    """Run the design on a validation set (module docstring).

    Parameters
    ----------
    plant : Plant
        The model (for the starts, their safety and the goals).
    design : GainDesign
    episodes, spread, seed : int, float, int
        The validation set: ``episodes`` random starts of ``spread`` drawn with ``seed``
        (and the plant's noise seeded with it).
    steps : int
        Horizon of each episode.
    J_goal : float, optional
        Raw J goal (default per start J* + 5 % of J₀ − J*).
    single_start : (n,), optional
        The design's one start: validate there, with other noise seeds.
    plant_options : dict, optional
        The plant's options (out_of_bounds is set to "clip": a runaway is counted, not
        raised).
    dip : float
        The design's dip limit [raw units of h]; the tolerance is max(0.02, dip).
    """
    from ..runs.runner import RunConfig, build, tune

    if single_start is not None:
        th0 = np.repeat(np.asarray(single_start, dtype=float)[None], episodes, axis=0)
        safe = _safe(plant, th0)
    else:
        th0, safe = validation_starts(plant, episodes, spread, seed)
    opts = {**(plant_options or {}), "out_of_bounds": "clip"}
    cfg = _run_mapping(
        design, plant=plant.name, plant_options=opts, episodes=episodes, seed=seed,
        theta0=th0.tolist(), steps=steps, record_exact=True,
    )  # fmt: skip
    rc = RunConfig.from_mapping(cfg)
    built = build(rc)
    # every episode to the end: a θ̂ leaving the bounds (where `cbf-tune run` stops the
    # run) is counted as that episode's runaway, the others go on
    res = tune(*built, record_exact=True, progress=False, stop_outside=False)
    if J_goal is None:
        Js = np.array([plant.optimum(t).J for t in th0])
        J0 = np.asarray(plant.exact(th0).J, dtype=float).reshape(-1)
        goal = Js + 0.05 * (J0 - Js)
    else:
        goal = np.full(episodes, float(J_goal))
    return summarize(plant, res, th0, safe, goal, seed, dip, single_start is not None)


def summarize(plant, res, th0, safe, goal, seed, dip, single) -> Validation:
    """A :class:`Validation` from a run record of the validation set."""
    B = th0.shape[0]
    hm = np.asarray(res.h, dtype=float).reshape(res.n_steps, B, -1).min(axis=2)  # measured
    th = np.asarray(res.theta_hat, dtype=float)
    out = ~((th >= plant.lower) & (th <= plant.upper))  # NaN counts as outside
    runaway = out.any(axis=(0, 2))
    Jx = np.asarray(res.J_exact, dtype=float).reshape(res.n_steps, B)
    hx = np.asarray(res.h_exact, dtype=float).reshape(res.n_steps, B, -1).min(axis=2)
    tol = max(DIP_TOLERANCE, float(dip))
    with np.errstate(invalid="ignore"):
        dipped = safe & (np.nanmin(hm, axis=0) < -tol)
        crossed = dipped & (np.nanmin(hx, axis=0) < -tol)
        ended_safe = (hx[-1] >= -tol) & ~runaway
    st = np.where(runaway, -1, steps_to_goal(Jx, goal))
    worst_safe = float(np.nanmin(hm[:, safe])) if safe.any() else math.nan
    v = Validation(
        episodes=B, seed=seed, unsafe_starts=int((~safe).sum()), safe_starts=int(safe.sum()),
        ended_safe=int(ended_safe.sum()), dipped=int(dipped.sum()), dip_tolerance=tol,
        crossed=int(crossed.sum()),
        worst_h_safe=worst_safe, worst_h=float(np.nanmin(hm)), steps=st,
        runaways=int(runaway.sum()), interval=step_interval(st), single_start=single,
    )  # fmt: skip
    return _with_failures(v)


def _with_failures(v: Validation) -> Validation:
    from dataclasses import replace

    f = []
    if v.runaways:
        f.append(
            f"{v.runaways} episode(s) ran away (θ̂ left the bounds): relax the speed margin "
            f"(--limit speed=1, half the default) or lower --limit m_plus_factor"
        )
    unsafe_end = v.episodes - v.ended_safe - v.runaways
    if unsafe_end > MAX_END_UNSAFE * v.episodes:
        f.append(
            f"{unsafe_end} episode(s) end with h(θ̂) < {-v.dip_tolerance:g} (more than "
            f"{MAX_END_UNSAFE:.0%}): "
            f"raise --limit barrier_damping (a faster recovery, ≤ 0.5) or --horizon"
        )
    if v.dipped > MAX_DIPPED * max(v.safe_starts, 1):
        fix = (
            f"lower --limit barrier_damping (a slower approach to the barrier; {v.crossed} of "
            f"them took θ̂ itself below it)"
            if v.crossed > v.dipped - v.crossed
            else "lower --limit dip (a smaller dither)"
        )
        f.append(
            f"{v.dipped} of {v.safe_starts} safe starts measure h < {-v.dip_tolerance:g} (more "
            f"than {MAX_DIPPED:.0%}): {fix}"
        )
    if not math.isfinite(v.interval[0]):
        f.append(
            f"the goal is reached in only {v.reached} of {v.episodes} episodes: relax --goal "
            f"or raise --horizon"
        )
    return replace(v, failures=tuple(f))
