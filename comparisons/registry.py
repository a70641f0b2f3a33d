"""The registered studies, by name: light to import (``cbf-tune --help`` lists them)."""

from __future__ import annotations

__all__ = ["STUDIES"]

#: Study name → module (imported on demand), in the order ``reproduce all`` runs them (a
#: study that reuses another's records comes after it).
STUDIES: dict[str, str] = {
    "prad-episodes": "cbf_tune.comparisons.studies.prad_episodes",
    "prad-trajectory": "cbf_tune.comparisons.studies.prad_trajectory",
    "lebt-c": "cbf_tune.comparisons.studies.lebt_c",
    "lebt-w": "cbf_tune.comparisons.studies.lebt_w",
    "lebt-envelope": "cbf_tune.comparisons.studies.lebt_envelope",
    "steering": "cbf_tune.comparisons.studies.steering",
    "tuning": "cbf_tune.comparisons.studies.tuning",
    "gradients": "cbf_tune.comparisons.studies.gradients",
    "filters": "cbf_tune.comparisons.studies.filters",
    "peers": "cbf_tune.comparisons.studies.peers",
    "drift": "cbf_tune.comparisons.studies.drift",
    "ares-ea": "cbf_tune.comparisons.studies.ares_ea",
}
