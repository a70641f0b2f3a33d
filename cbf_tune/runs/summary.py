"""Summaries of a run: per-episode start and end values, the minimum h, QP steps relaxed or
held, steps capped by the trust radius, and steps held for a NaN/inf measurement (over the
finite measurements).

:meth:`cbf_tune.runs.records.RunResult.summary` builds a :class:`RunSummary`; ``str()`` of it
is the table ``cbf-tune run`` prints, :meth:`RunSummary.to_pandas` a DataFrame.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from .schema import H_MEASURED

__all__ = ["EpisodeSummary", "RunSummary"]


@dataclass
class EpisodeSummary:
    episode: int
    J_start: float
    J_end: float
    h_start: float
    h_end: float
    h_min: float
    steps_unsafe: int
    dist_to_optimum: float | None = None
    steps_relaxed: int = 0
    steps_held: int = 0
    steps_nonfinite: int = 0
    steps_capped: int = 0


@dataclass
class RunSummary:
    """Start and end J, h, the minimum h over the run, unsafe steps, distance to θ*."""

    plant: str
    algo: str
    steps: int
    stop_reason: str
    episodes: list[EpisodeSummary]
    wall_time_s: float
    error: str | None = None

    def to_pandas(self):
        import pandas as pd

        return pd.DataFrame([dataclasses.asdict(e) for e in self.episodes]).set_index("episode")

    def aggregate(self) -> dict[str, float]:
        """Batch aggregates: median end J, worst min h, episodes ending safe (over the
        episodes with a finite measurement: one held at every step has none)."""
        hmin = np.array([e.h_min for e in self.episodes])
        hend = np.array([e.h_end for e in self.episodes])
        jend = np.array([e.J_end for e in self.episodes])
        jend, hmin = jend[np.isfinite(jend)], hmin[np.isfinite(hmin)]
        return {
            "median_J_end": float(np.median(jend)) if jend.size else float("nan"),
            "worst_h_min": float(hmin.min()) if hmin.size else float("nan"),
            "ending_safe": int((hend >= 0).sum()),
            "ending_safe_2pct": int((hend >= -0.02).sum()),
            "episodes": len(self.episodes),
            "steps_capped": int(sum(e.steps_capped for e in self.episodes)),
        }

    def __str__(self) -> str:
        lines = [
            f"{self.plant} · {self.algo} · {self.steps} steps · stop: {self.stop_reason}"
            f" · {self.wall_time_s:.2f} s"
        ]
        if self.error:
            lines.append(f"error: {self.error}")
        head = (
            f"{'ep':>3} {'J start':>11} {'J end':>11} {'h start':>9} {'h end':>9} "
            f"{'min h':>9} {'h<0':>5} {'|θ̂−θ*|':>9}"
        )
        lines.append(head)
        for e in self.episodes[:20]:
            d = "" if e.dist_to_optimum is None else f"{e.dist_to_optimum:9.4f}"
            lines.append(
                f"{e.episode:>3} {e.J_start:11.4g} {e.J_end:11.4g} {e.h_start:9.4f} "
                f"{e.h_end:9.4f} {e.h_min:9.4f} {e.steps_unsafe:5d} {d}"
            )
        if len(self.episodes) > 20:
            lines.append(f"... {len(self.episodes) - 20} more episodes")
        lines.append(f"(h start, h end, min h, h<0: h {H_MEASURED})")
        relaxed = sum(e.steps_relaxed for e in self.episodes)
        held = sum(e.steps_held for e in self.episodes)
        if relaxed or held:
            lines.append(
                f"safety QP: {relaxed} step(s) relaxed (infeasible: slack used), {held} held "
                f"(no admissible step: θ̂ kept); see filter_status in the record"
            )
        capped = [e for e in self.episodes if e.steps_capped]
        if capped:
            lines.append(
                f"trust region: {sum(e.steps_capped for e in capped)} step(s) capped at "
                f"trust_radius in {len(capped)} of {len(self.episodes)} episode(s) (capped in "
                f"the record)"
            )
        bad = [e for e in self.episodes if e.steps_nonfinite]
        if bad:
            which = ", ".join(f"{e.episode} ({e.steps_nonfinite})" for e in bad[:10])
            more = f" and {len(bad) - 10} more" if len(bad) > 10 else ""
            lines.append(
                f"NaN/inf measurements: {sum(e.steps_nonfinite for e in bad)} step(s) held in "
                f"{len(bad)} episode(s), episode (steps): {which}{more}; θ̂ and the estimators "
                f"were kept at those steps and the others went on (nonfinite in the record)"
            )
        if len(self.episodes) > 1:
            agg = self.aggregate()
            lines.append(
                f"median J end {agg['median_J_end']:.4g} · worst min h {agg['worst_h_min']:.4f} · "
                f"ending safe {agg['ending_safe']}/{agg['episodes']} "
                f"(h >= -0.02: {agg['ending_safe_2pct']})"
            )
        return "\n".join(lines)
