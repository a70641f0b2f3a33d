"""Safe ES against its peers on the pRad episodes (issue 12: ``cbf-tune reproduce peers``).

The computation is :mod:`cbf_tune.comparisons.peers` (the methods, how their gains are
matched to the paper's descent speed, the table's columns); this module makes it a study:
it runs every available method at both noise settings, keeps one JSON-lines journal per
(method, noise) in the study folder (a rerun resumes where a run stopped and only runs the
missing episodes), checks the claims and writes the table and the figure.

Size. Every method gets the first 100 starts of ``prad-episodes`` and 2,500 evaluations per
episode, except the two methods that run through ``Xopt.step()``: Xopt's own bookkeeping
costs about 5 ms per step (a pandas DataFrame grows by one row per evaluation), 12 s per
episode, so at full size they run on the first :data:`XOPT_EPISODES` starts (stated in the
table: "(N ep.)"). To run them on all 100 (about an hour and a half of CPU), run
``python -m cbf_tune.comparisons.peers --out STUDIES/peers --methods xopt-es xopt-safe``
into the study's folder: the study then takes every episode its journals hold.

Not part of ``cbf-tune reproduce all`` (:data:`IN_ALL`): it needs the extras ``[xopt]`` and
``[peers]`` (methods whose package is missing are skipped and listed) and took 2,447 s on
this machine at full size (at low priority beside other jobs).
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
from cbf_tune.comparisons.peers import (
    FULL,
    METHODS,
    REDUCED,
    REDUCED_VALIDATION,
    Size,
    available_methods,
    describe_settings,
    design_gain_file,
    figure,
    load_results,
    markdown_table,
    run_episodes,
)
from cbf_tune.comparisons.studies.common.prad import PRACTICAL_H
from cbf_tune.comparisons.study import Check, StudyContext

__all__ = [
    "FULL",
    "IN_ALL",
    "NAME",
    "REDUCED",
    "TITLE",
    "XOPT_EPISODES",
    "checks",
    "compute",
    "figures",
    "sections",
]

NAME = "peers"
TITLE = "Safe ES against its peers on the pRad episodes (cernml-ES, Xopt, scipy)"
#: ``reproduce all`` leaves this study out (module docstring).
IN_ALL = False
#: Episodes of the two methods that run through ``Xopt.step()`` at full size.
XOPT_EPISODES = 20
NOISES = (False, True)


def _size(method: str, noise: bool, journal: Path, ctx: StudyContext) -> Size:
    """The study's size; for the Xopt rows at full size :data:`XOPT_EPISODES` episodes, or
    as many as the journal already holds (module docstring)."""
    size = ctx.size
    if method.startswith("xopt") and not ctx.reduced:
        have = 0
        if journal.exists():
            got = load_results(journal, budget=size.steps, seed=ctx.seed).get((method, noise))
            have = 0 if got is None else got.theta0.shape[0]
        return Size(episodes=min(size.episodes, max(XOPT_EPISODES, have)), steps=size.steps)
    return size


def compute(ctx: StudyContext) -> dict[str, Any]:
    """Every available method at both noise settings (journals ``METHOD_clean.jsonl``,
    ``METHOD_noisy.jsonl`` in the study folder). Returns the results by (method, noise),
    the table's rows, the methods skipped (and why) and the settings."""
    skipped = {m: why for m, why in available_methods().items() if why is not None}
    results = {}
    gain_file = ctx.out / "prad-gains.toml"  # the designed row: the CLI's own design
    with ctx.timed("cbf-tune design (the designed row's gains)"):
        command, code = design_gain_file(
            gain_file, seed=ctx.seed, validate=REDUCED_VALIDATION if ctx.reduced else None
        )
    for noise in NOISES:
        for m in METHODS:
            if m in skipped:
                continue
            journal = ctx.out / f"{m}_{'noisy' if noise else 'clean'}.jsonl"
            with ctx.timed(f"{m}, noise {'on' if noise else 'off'}"):
                results[(m, noise)] = run_episodes(
                    m, noise, size=_size(m, noise, journal, ctx), seed=ctx.seed,
                    journal=journal, gain_file=gain_file,
                )  # fmt: skip
    rows = [results[k].row() for k in results]
    return {
        "results": results,
        "rows": rows,
        "skipped": skipped,
        "settings": describe_settings(),
        "design": {"command": command.replace(str(ctx.out) + "/", ""), "exit": code},
    }


def _fmt(v: Any) -> str:
    """A setting for the report: floats to 4 significant digits, lists and dicts inside."""
    if isinstance(v, float):
        return f"{v:.4g}"
    if isinstance(v, list | tuple):
        return "[" + ", ".join(_fmt(x) for x in v) + "]"
    if isinstance(v, dict):
        return ", ".join(f"{k} = {_fmt(x)}" for k, x in v.items())
    return str(v)


def _same_episodes(a: Any, b: Any) -> tuple[np.ndarray, np.ndarray]:
    """The end points of the episodes both results ran (the shorter's count)."""
    k = min(a.theta_end.shape[0], b.theta_end.shape[0])
    return a.theta_end[:k], b.theta_end[:k]


def checks(data: dict[str, Any], ctx: StudyContext) -> list[Check]:
    """Safe ES is safe where its peers are not; the Xopt generator is the same algorithm."""
    res = data["results"]
    out: list[Check] = []
    for noise in NOISES:
        tag = f"noise {'on' if noise else 'off'}"
        safe = res[("safe", noise)]
        out.append(
            Check(
                f"cbf_tune Safe ES ends every episode safe, h(θ̂) ≥ 0 ({tag})",
                bool((safe.h_end >= 0).all()),
                f"{int((safe.h_end < 0).sum())} of {safe.h_end.size} end with h < 0; "
                f"worst end h {safe.h_end.min():.4f}",
            )
        )
        probes = safe.h_meas_min[safe.safe_start]
        out.append(
            Check(
                f"cbf_tune Safe ES: no safe start ever measures h < −0.02 ({tag})",
                bool((probes >= PRACTICAL_H).all()) if probes.size else True,
                f"worst measured h of the {probes.size} safe starts: "
                + (f"{probes.min():.4f}" if probes.size else "–"),
            )
        )
        unconstrained = ("classical", "cernml", "xopt-es", "nelder-mead")
        ended = {
            m: int((res[(m, noise)].h_end < 0).sum()) for m in unconstrained if (m, noise) in res
        }
        out.append(
            Check(
                f"the methods without a constraint on h end some episodes unsafe ({tag})",
                all(v > 0 for v in ended.values()) if not ctx.reduced else True,
                ", ".join(
                    f"{METHODS[m]}: {v} of {res[(m, noise)].h_end.size}" for m, v in ended.items()
                )
                + (" (not required at reduced size: 2 episodes)" if ctx.reduced else ""),
            )
        )
        if ("cobyla", noise) in res:
            c = res[("cobyla", noise)]
            bad = c.h_meas_min[c.safe_start] < PRACTICAL_H
            out.append(
                Check(
                    f"COBYLA (h ≥ 0 as its constraint) probes the unsafe side from safe "
                    f"starts, Safe ES does not ({tag})",
                    bool(bad.any()) if not ctx.reduced else True,
                    f"{int(bad.sum())} of {int(c.safe_start.sum())} safe starts measure "
                    f"h < −0.02 (worst {c.h_meas_min[c.safe_start].min():.3f}); median final "
                    f"J {np.median(c.J_end):.3g} against Safe ES's {np.median(safe.J_end):.3g}"
                    + (" (not required at reduced size)" if ctx.reduced else ""),
                )
            )
    if ("xopt-safe", False) in res:
        a, b = _same_episodes(res[("xopt-safe", False)], res[("safe", False)])
        diff = float(np.abs(a - b).max())
        # the same algorithm with the exactly equivalent parameters on Xopt's [−3, 3]⁴ box
        # (peers.gains): only the rounding of the unit change (×3, /9) separates them, and
        # the loop carries it along. Measured: 2.2e-16 over 320 steps (reduced), 9.7e-10
        # over 2,500 steps (20 episodes, full size); 1e-8 leaves ten times that.
        out.append(
            Check(
                "SafeESGenerator through Xopt.step() ends where cbf_tune Safe ES ends "
                "(noise off; the same algorithm)",
                diff <= 1e-8,
                f"largest difference in θ̂ (any knob) over {a.shape[0]} episodes: {diff:.2e}",
            )
        )
    return out


def sections(data: dict[str, Any], ctx: StudyContext) -> list[tuple[str, str]]:
    """Settings, how the gains were matched, the table, the figure, what was skipped."""
    s = data["settings"]
    g = s["gains"]
    size = ctx.size
    skipped = data["skipped"]
    gains = "\n".join(f"* `{k}`: {_fmt(v)}" for k, v in g.items())
    text = [
        (
            "Setup",
            f"The first {size.episodes} starts of `prad-episodes` (seed {ctx.seed}), "
            f"{size.steps} evaluations per episode (one evaluation: J and h measured "
            "together at one setting), one episode at a time, noise off and on "
            f"(σ_J = {s['noise']['on'][0]:g} m², σ_h = {s['noise']['on'][1]:g} per "
            "evaluation). The methods through `Xopt.step()` ran "
            + (
                "the first episodes given in the table's 'end unsafe' column (module "
                "docstring: Xopt's own cost per step)."
                if not ctx.reduced
                else "every episode."
            )
            + " End values are the noise-free model at the final setting: θ̂ for the ES of "
            "cbf_tune, the last point for the bounded-update ES peers, `res.x` for scipy. "
            "µs per evaluation is the method's own CPU time (the plant's subtracted).",
        ),
        (
            "How the gains were matched",
            "The paper's pRad parameters for cbf_tune; for the bounded-update ES of cernml "
            "and Xopt, amplitude and gain matched to the paper's mean per-step descent rate "
            "(derivation in `cbf_tune.comparisons.peers.gains`; the peers have no warm-up):\n\n"
            + gains
            + f"\n\nscipy: {s['scipy']}.",
        ),
        (
            "Designed gains",
            "The row 'designed gains' runs the gain file of the CLI's own design, from random "
            "pRad starts that are not the episodes' starts (seed + 1), run as `cbf-tune run "
            "prad --config prad-gains.toml` builds it:\n\n"
            f"    {data['design']['command']}\n\n"
            f"(exit {data['design']['exit']}: "
            + (
                "every margin and the design's validation pass"
                if data["design"]["exit"] == 0
                else "written, but a margin or the design's own validation fails; its "
                "header says which"
            )
            + "). 'evaluated points with h < −0.02' counts every setting a method had "
            "measured on an episode from a safe start (the applied settings, dither "
            "included), over all such evaluations.",
        ),
        ("Results", markdown_table(data["rows"])),
        (
            "Figure",
            "![peers](peers.png)\n\nLeft: the final (J, h) of every episode; right: the "
            "lowest h each safe start measured (the dashed line is the study's practical "
            "margin h = −0.02).",
        ),
    ]
    if skipped:
        text.append(
            (
                "Not run here",
                "\n".join(f"* {METHODS[m]}: {why}" for m, why in skipped.items()),
            )
        )
    return text


def figures(data: dict[str, Any], ctx: StudyContext) -> Iterator[tuple[str, Any]]:
    """The final (J, h) and the lowest measured h of every method (both noise settings)."""
    yield "peers", figure(data["results"])
