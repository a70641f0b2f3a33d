"""pRad episode runs shared by the ``prad-episodes``, ``prad-trajectory`` and ``filters`` studies.

The paper's experiment ("Simulated pRad Tuning"): start from the default quadrupole settings
perturbed by up to ±20 % (keeping starts with beam remaining b ≥ 0.2), run Safe ES and
Classical ES with the same parameters for 2,500 steps. All episodes of one algorithm advance
together: one controller with θ̂₀ of shape (B, 4), one :func:`cbf_tune.run` per algorithm
(``RunConfig(start="random")``, so the two algorithms get the same starts from the same seed and
each record is replayable with :func:`cbf_tune.replay`).

``prad-episodes`` saves the records (:data:`RECORD_FILES`) in its folder; the other studies
reuse them through :func:`episode_records` when the size and seed agree.

Sizes: full, 100 episodes × 2,500 steps (the paper's); reduced, 12 episodes × 2,500 steps. The
reduced size keeps the episode length because the slowest recoveries from unsafe starts take
most of it (measured at seed 0: after 1,500 steps 2 of 100 Safe ES episodes were still below
h = −0.02, after 2,000 none).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from cbf_tune.comparisons.study import load_or_run

from cbf_tune import RunConfig, RunResult
from cbf_tune.plant_api import Plant

__all__ = [
    "ALGOS",
    "COLORS",
    "EPISODES_STUDY",
    "FULL",
    "LABELS",
    "PRACTICAL_H",
    "RECORD_FILES",
    "REDUCED",
    "EpisodeStats",
    "Size",
    "episode_config",
    "episode_records",
    "episode_stats",
    "study_size",
]

log = logging.getLogger(__name__)

#: The study that makes and saves the episode records (its folder is searched for them).
EPISODES_STUDY = "prad-episodes"
ALGOS = ("safe", "classical")
LABELS = {"safe": "Safe ES", "classical": "Classical ES"}
COLORS = {"safe": "#1f77b4", "classical": "#d62728"}
RECORD_FILES = {"safe": "safe.nc", "classical": "classical.nc"}
#: "Practically safe": h ≥ −0.02, i.e. b ≥ 0.78. The dither alone moves h by up to
#: a·Σ|∂h/∂θᵢ| ≈ 0.005·Σ|∂h/∂θᵢ| (≈ 0.01 near the boundary, where |∇h| ≈ 1 to 2), so a
#: run that holds the barrier dips to about −0.01; −0.02 leaves a factor 2 for that.
PRACTICAL_H = -0.02


@dataclass(frozen=True)
class Size:
    """Number of episodes advanced together and steps per episode (warm-up included)."""

    episodes: int
    steps: int


FULL = Size(episodes=100, steps=2500)
REDUCED = Size(episodes=12, steps=2500)


def study_size(reduced: bool) -> Size:
    """The size of the episode runs (:data:`REDUCED` or :data:`FULL`)."""
    return REDUCED if reduced else FULL


def episode_config(algo: str, *, reduced: bool = False, seed: int = 0) -> RunConfig:
    """The run of one algorithm over all episodes: the plant's paper parameters, random starts.

    Parameters
    ----------
    algo : {"safe", "classical"}
    reduced : bool
        Reduced size (:data:`REDUCED`) instead of :data:`FULL`.
    seed : int
        Seed of the random starts (the same for both algorithms).
    """
    s = study_size(reduced)
    return RunConfig(
        plant="prad",
        algo=algo,  # type: ignore[arg-type]
        steps=s.steps,
        episodes=s.episodes,
        start="random",
        spread=0.2,
        seed=seed,
        record_exact=False,
    )


def episode_records(
    folder: Path | None,
    *,
    reduced: bool = False,
    seed: int = 0,
    algos: tuple[str, ...] = ALGOS,
) -> tuple[dict[str, RunResult], dict[str, str]]:
    """The episode records: loaded from ``folder`` when present and of the same config, else run.

    Parameters
    ----------
    folder : Path or None
        Folder of a ``prad-episodes`` study (``None``: always run).
    reduced, seed
        Size and seed (see :func:`episode_config`).
    algos : tuple of str
        Which algorithms.

    Returns
    -------
    records : dict
        Algorithm → :class:`cbf_tune.RunResult`.
    sources : dict
        Record file (:data:`RECORD_FILES`) → where it came from (``"loaded <path>"`` or
        ``"run here (... s)"``), as in :attr:`cbf_tune.comparisons.study.StudyContext.sources`.
    """
    records: dict[str, RunResult] = {}
    sources: dict[str, str] = {}
    for algo in algos:
        cfg = episode_config(algo, reduced=reduced, seed=seed)
        search = () if folder is None else (Path(folder),)
        fname = RECORD_FILES[algo]
        records[algo], sources[fname] = load_or_run(cfg, fname, search)
        log.info("%s: %d episodes × %d steps %s", algo, cfg.episodes, cfg.steps, sources[fname])
    return records, sources


@dataclass(frozen=True)
class EpisodeStats:
    """Per-episode numbers of one run (arrays of shape (B,)).

    Start and end are the noise-free model at θ̂₀ and at the final θ̂ (after the last step,
    where the tuner leaves the magnets, without the dither); ``h_min`` and ``steps_unsafe`` are
    over the measured h of every step (θ = θ̂ + S, what the machine sees).
    """

    J_start: np.ndarray
    h_start: np.ndarray
    J_end: np.ndarray
    h_end: np.ndarray
    h_min: np.ndarray
    steps_unsafe: np.ndarray
    dtheta: np.ndarray  # ‖θ̂_final − θ̂₀‖∞ [knob units]

    @property
    def b_start(self) -> np.ndarray:
        return self.h_start + 0.8

    @property
    def b_end(self) -> np.ndarray:
        return self.h_end + 0.8


def episode_stats(plant: Plant, rec: RunResult) -> EpisodeStats:
    """Per-episode start/end values (model) and run minima (measured) of a record."""
    th0, th1 = rec.theta_hat[0], rec.theta_hat_final
    J0, h0, _ = plant.values(th0)
    J1, h1, _ = plant.values(th1)
    hm = rec.h[:, :, 0]
    return EpisodeStats(
        J_start=np.asarray(J0, dtype=float),
        h_start=np.asarray(h0, dtype=float)[:, 0],
        J_end=np.asarray(J1, dtype=float),
        h_end=np.asarray(h1, dtype=float)[:, 0],
        h_min=hm.min(axis=0),
        steps_unsafe=(hm < 0).sum(axis=0),
        dtheta=np.abs(th1 - th0).max(axis=1),
    )
