r"""Safe ES against its peers on the pRad episodes (compute code of ``reproduce peers``).

On the 100 random pRad starts of the ``prad-episodes`` study (its
:func:`episode_config` (in ``studies/common/prad.py`` after the study refactor) with
:func:`cbf_tune.runs.runner.starts`), each method gets the same budget of 2,500
evaluations per episode, noise-free and with noise (σ_J = 1e-5 m², σ_h = 2e-3 per
evaluation), one episode at a time:

* cbf_tune Safe ES and Classical ES (the paper's pRad parameters);
* cbf_tune Safe ES with designed gains, made by the CLI's own design path from random
  starts (:data:`DESIGN_COMMAND`, :func:`design_gain_file`) and run as ``cbf-tune run prad
  --config FILE`` builds them, so a user's command reproduces the row;
* cernml-extremum-seeking and Xopt's ``ExtremumSeekingGenerator`` (through ``Xopt.step()``),
  with amplitude and gain matched to the paper's descent speed (:mod:`.gains`);
* cbf_tune's :class:`~cbf_tune.xopt.SafeESGenerator` through ``Xopt.step()`` (the exactly
  equivalent parameters on its [−3, 3]⁴ box);
* scipy Nelder–Mead on J with the knob bounds, and COBYLA with h ≥ 0 as its constraint.

Columns (:meth:`MethodResult.row`): the fraction of episodes ending unsafe (the noise-free
model's h < 0 at the final setting: θ̂ for the ES of cbf_tune, the last point for the
bounded-ES peers, ``res.x`` for scipy); of the starts that are safe (model h ≥ 0), how many
ever *measure* h < −0.02 (the study's practical-safety margin) and the worst measured h;
the share of all evaluated points of those episodes that measured h < −0.02 (the
applied-setting safety: every setting written to the machine counts);
the median final J (model); the evaluations used (median); and the method's own time per
evaluation, µs (CPU time of the process minus the time inside the plant; this machine).

Results are plain dataclasses; :func:`run_episodes` also appends every episode to a JSON
lines file so a long run can be split across processes and assembled with
:func:`load_results`. :func:`figure` draws the comparison.
"""

from __future__ import annotations

import json
import logging
import shlex
import tempfile
import time
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from cbf_tune import default_params, make_plant
from cbf_tune.plant_api import Plant
from cbf_tune.runs.runner import starts

from .gains import PeerGains, match_gains
from .methods import METHODS, SCIPY_OPTIONS, Episode, run_episode

try:  # the pRad episodes' shared definitions, after the study refactor (studies/common/)
    from cbf_tune.comparisons.studies.common import prad as prad_episodes
except ImportError:  # before it, in the prad-episodes study itself
    from cbf_tune.comparisons.studies import prad_episodes  # type: ignore[no-redef]

PRACTICAL_H = prad_episodes.PRACTICAL_H
Size = prad_episodes.Size

__all__ = [
    "DESIGN_COMMAND",
    "FULL",
    "METHODS",
    "NOISE",
    "REDUCED",
    "REDUCED_VALIDATION",
    "MethodResult",
    "Size",
    "available_methods",
    "design_gain_file",
    "figure",
    "load_results",
    "markdown_table",
    "prad_starts",
    "run_episodes",
    "run_peers",
]

log = logging.getLogger(__name__)

#: The design of the "designed" row: the CLI, from 10 random starts of the default spread
#: (the prad-episodes starts use seed 0; the design seed is the study's seed + 1, so the
#: design never sees the episodes' starts), written with ``--out FILE``.
DESIGN_COMMAND = "cbf-tune design prad --start random --episodes 10 --seed {seed} --out {out}"


def design_gain_file(path: Path, *, seed: int = 0, validate: int | None = None) -> tuple[str, int]:
    """Design the "designed" row's gains with the CLI (:data:`DESIGN_COMMAND`, design seed
    ``seed + 1``; ``validate``: ``--validate N``, fewer validation episodes than the
    default 100, for a reduced run) into ``path``; return the command and its exit status
    (1: written, but a margin or the validation fails; the report says so)."""
    import contextlib
    import io

    from cbf_tune.cli.main import main

    cmd = DESIGN_COMMAND.format(seed=seed + 1, out=shlex.quote(str(path)))
    if validate is not None:
        cmd += f" --validate {int(validate)}"
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf), contextlib.redirect_stderr(buf):
        code = main([*shlex.split(cmd)[1:], "--overwrite"])
    log.info("%s: exit %d\n%s", cmd, code, buf.getvalue())
    if not Path(path).exists():
        raise RuntimeError(f"{cmd} wrote no gain file (exit {code}):\n{buf.getvalue()}")
    return cmd, code


#: Per-evaluation noise (σ_J [m²], σ_h [1]) of the noisy runs.
NOISE = {False: (0.0, 0.0), True: (1e-5, 2e-3)}
#: The study's full size (100 episodes × 2,500 evaluations); in the peers, a step is one
#: evaluation of the plant (``Size.steps`` is the budget).
FULL = prad_episodes.FULL
#: A few episodes and steps: enough to run every method end to end in a test.
REDUCED = Size(episodes=2, steps=320)
#: Validation episodes of the designed row's design at reduced size (default 100).
REDUCED_VALIDATION = 10


def prad_starts(episodes: int = 100, *, seed: int = 0) -> np.ndarray:
    """The first ``episodes`` starts of the ``prad-episodes`` study (shape (episodes, 4))."""
    cfg = prad_episodes.episode_config("safe", reduced=False, seed=seed)
    th = starts(make_plant("prad"), cfg)
    if episodes > th.shape[0]:
        raise ValueError(f"the study has {th.shape[0]} starts, asked for {episodes}")
    return th[:episodes]


def available_methods() -> dict[str, str | None]:
    """Method → None if it can run here, else why not (a missing extra)."""
    out: dict[str, str | None] = dict.fromkeys(METHODS)
    try:
        import cernml.extremum_seeking  # noqa: F401
    except ImportError:
        out["cernml"] = "cernml-extremum-seeking not installed (extra [peers])"
    try:
        import xopt  # noqa: F401
    except ImportError:
        out["xopt-es"] = out["xopt-safe"] = "xopt not installed (extra [xopt])"
    return out


def _plant(noise: bool) -> Plant:
    sJ, sh = NOISE[noise]
    return make_plant("prad", noise_J=sJ, noise_h=sh, out_of_bounds="clip", seed=0)


@dataclass(frozen=True)
class MethodResult:
    """All episodes of one method at one noise setting (arrays of shape (B,) or (B, n))."""

    method: str
    noise: bool
    budget: int
    theta0: np.ndarray
    theta_end: np.ndarray
    n_evals: np.ndarray
    h_meas_min: np.ndarray
    J_end: np.ndarray
    h_end: np.ndarray
    h_start: np.ndarray
    t_total: np.ndarray
    t_plant: np.ndarray
    #: Evaluations per episode that measured h < −0.02 (−1: not recorded, an older journal).
    n_below: np.ndarray | None = None

    @property
    def label(self) -> str:
        return METHODS[self.method]

    @property
    def safe_start(self) -> np.ndarray:
        return self.h_start >= 0

    def row(self) -> dict[str, Any]:
        """The table's columns for this method."""
        safe = self.safe_start
        probes = self.h_meas_min[safe] < PRACTICAL_H
        own = (self.t_total - self.t_plant).sum() / max(int(self.n_evals.sum()), 1)
        nb = self.n_below
        share = None
        if nb is not None and (nb >= 0).all() and safe.any():
            share = float(nb[safe].sum() / max(int(self.n_evals[safe].sum()), 1))
        return {
            "method": self.label,
            "noise": self.noise,
            "episodes": int(self.theta0.shape[0]),
            "end_unsafe": float(np.mean(self.h_end < 0)),
            "safe_starts": int(safe.sum()),
            "safe_starts_below_margin": int(probes.sum()),
            "worst_h_safe_starts": float(self.h_meas_min[safe].min()) if safe.any() else None,
            "safe_start_points_below_margin": share,
            "median_J_end": float(np.median(self.J_end)),
            "median_evals": float(np.median(self.n_evals)),
            "us_per_eval": 1e6 * float(own),
            "us_plant_per_eval": 1e6 * float(self.t_plant.sum() / max(self.n_evals.sum(), 1)),
        }


def _episode_json(
    method: str, noise: bool, e: int, th0: np.ndarray, ep: Episode, *, budget: int, seed: int
) -> str:
    return json.dumps(
        {
            "method": method,
            "noise": noise,
            "episode": e,
            "budget": budget,
            "seed": seed,
            "theta0": th0.tolist(),
            "theta_end": ep.theta_end.tolist(),
            "n_evals": ep.n_evals,
            "h_meas_min": ep.h_meas_min,
            "t_total": ep.t_total,
            "t_plant": ep.t_plant,
            "n_below": ep.n_below,
        }
    )


def run_episodes(
    method: str,
    noise: bool,
    *,
    size: Size = FULL,
    seed: int = 0,
    journal: Path | None = None,
    gain_file: Path | None = None,
) -> MethodResult:
    """Every episode of one method at one noise setting (appended to ``journal`` if given;
    ``gain_file``: the designed gains of method ``"designed"``, :func:`design_gain_file`).

    Episode e measures with the plant's noise generator seeded by (seed, e), so each
    episode's noise does not depend on which methods ran before it.
    """
    plant = _plant(noise)
    params = default_params(plant)
    gains = match_gains(params, plant.n)
    th0 = prad_starts(size.episodes, seed=seed)
    eps: list[Episode] = []
    done: set[int] = set()
    if journal is not None and journal.exists():  # resume a split or interrupted run
        for rec in _read_journal(journal):
            if _same_run(rec, method, noise, size.steps, seed):
                done.add(rec["episode"])
    if len(done) < size.episodes:
        # Untimed warm-up (imports, compiled kernels, solver set-up) so that the first timed
        # episode does not carry one-off costs (COBYLA needs a budget of at least n + 2).
        run_episode(method, plant, th0[0], min(size.steps, plant.n + 4), params, gains,
                    gain_file=gain_file)  # fmt: skip
    for e in range(size.episodes):
        if e in done:
            continue
        plant.rng = np.random.default_rng([seed, e])
        ep = run_episode(method, plant, th0[e], size.steps, params, gains, gain_file=gain_file)
        eps.append(ep)
        if journal is not None:
            with open(journal, "a", encoding="utf-8") as f:
                f.write(
                    _episode_json(method, noise, e, th0[e], ep, budget=size.steps, seed=seed) + "\n"
                )
        log.info("%s noise=%s episode %d: %d evals, %.2f s", method, noise, e, ep.n_evals,
                 ep.t_total)  # fmt: skip
    if journal is not None:
        # the journal may hold more episodes (of a larger run): the first size.episodes
        return load_results(journal, budget=size.steps, seed=seed, episodes=size.episodes)[
            (method, noise)
        ]
    return _result(method, noise, size.steps, th0, eps)


def _result(
    method: str, noise: bool, budget: int, th0: np.ndarray, eps: list[Episode]
) -> MethodResult:
    plant = make_plant("prad")
    end = np.array([ep.theta_end for ep in eps])
    J1, h1, _ = plant.values(end)
    _, h0, _ = plant.values(th0)
    return MethodResult(
        method=method,
        noise=noise,
        budget=budget,
        theta0=np.asarray(th0, dtype=float),
        theta_end=end,
        n_evals=np.array([ep.n_evals for ep in eps]),
        h_meas_min=np.array([ep.h_meas_min for ep in eps]),
        J_end=np.asarray(J1, dtype=float),
        h_end=np.asarray(h1, dtype=float)[:, 0],
        h_start=np.asarray(h0, dtype=float)[:, 0],
        t_total=np.array([ep.t_total for ep in eps]),
        t_plant=np.array([ep.t_plant for ep in eps]),
        n_below=np.array([ep.n_below for ep in eps]),
    )


def _read_journal(path: Path) -> Iterable[dict[str, Any]]:
    with open(path, encoding="utf-8") as f:
        for line in f:
            if line.strip():
                yield json.loads(line)


def _same_run(rec: dict[str, Any], method: str, noise: bool, budget: int, seed: int) -> bool:
    """A journal line of this method, noise, budget and seed."""
    return (rec["method"], rec["noise"], rec["budget"], rec["seed"]) == (
        method,
        noise,
        budget,
        seed,
    )


def load_results(
    paths: Path | Iterable[Path],
    *,
    budget: int = FULL.steps,
    seed: int = 0,
    episodes: int | None = None,
) -> dict[tuple[str, bool], MethodResult]:
    """Assemble (method, noise) → :class:`MethodResult` from journals of :func:`run_episodes`:
    the episodes run with this ``budget`` and ``seed`` (the first ``episodes`` if given)."""
    paths = [paths] if isinstance(paths, str | Path) else list(paths)
    groups: dict[tuple[str, bool], dict[int, dict[str, Any]]] = {}
    for p in paths:
        for rec in _read_journal(Path(p)):
            if not _same_run(rec, rec["method"], rec["noise"], budget, seed):
                continue
            if episodes is None or rec["episode"] < episodes:
                groups.setdefault((rec["method"], rec["noise"]), {})[rec["episode"]] = rec
    out = {}
    for key, recs in groups.items():
        order = sorted(recs)
        eps = [
            Episode(
                theta_end=np.array(recs[e]["theta_end"]),
                n_evals=recs[e]["n_evals"],
                h_meas_min=recs[e]["h_meas_min"],
                t_total=recs[e]["t_total"],
                t_plant=recs[e]["t_plant"],
                n_below=recs[e].get("n_below", -1),
            )
            for e in order
        ]
        th0 = np.array([recs[e]["theta0"] for e in order])
        out[key] = _result(key[0], key[1], budget, th0, eps)
    return out


@dataclass
class PeerRun:
    """The results of :func:`run_peers`, with what could not run and the time it took."""

    size: Size
    results: dict[tuple[str, bool], MethodResult]
    gains: PeerGains
    skipped: dict[str, str] = field(default_factory=dict)
    wall_s: float = 0.0

    def rows(self) -> list[dict[str, Any]]:
        return [r.row() for r in self.results.values()]


def run_peers(
    *,
    reduced: bool = False,
    size: Size | None = None,
    methods: Iterable[str] | None = None,
    noise: Iterable[bool] = (False, True),
    seed: int = 0,
    journal: Path | None = None,
    gain_file: Path | None = None,
) -> PeerRun:
    """Run the comparison (every available method unless ``methods`` is given; the
    designed gains from ``gain_file``, or designed into a temporary file by the CLI)."""
    size = size or (REDUCED if reduced else FULL)
    avail = available_methods()
    wanted = list(methods) if methods is not None else list(METHODS)
    unknown = [m for m in wanted if m not in METHODS]
    if unknown:
        raise ValueError(f"unknown methods {unknown}; choose from {', '.join(METHODS)}")
    skipped = {m: why for m in wanted if (why := avail[m]) is not None}
    t0 = time.perf_counter()
    results = {}
    with tempfile.TemporaryDirectory() as tmp:
        if "designed" in wanted and gain_file is None:
            gain_file = Path(tmp) / "prad-gains.toml"
            design_gain_file(gain_file, seed=seed, validate=REDUCED_VALIDATION if reduced else None)
        for nz in noise:
            for m in wanted:
                if m not in skipped:
                    results[(m, nz)] = run_episodes(
                        m, nz, size=size, seed=seed, journal=journal, gain_file=gain_file
                    )
    plant = make_plant("prad")
    return PeerRun(
        size=size,
        results=results,
        gains=match_gains(default_params(plant), plant.n),
        skipped=skipped,
        wall_s=time.perf_counter() - t0,
    )


def markdown_table(rows: Iterable[dict[str, Any]]) -> str:
    """The comparison as a Markdown table."""
    head = (
        "| method | noise | end unsafe | safe starts measuring h < −0.02 | evaluated points "
        "with h < −0.02 (safe starts) | worst measured h (safe starts) | median final J [m²] "
        "| evaluations (median) | µs per evaluation |\n"
        "|---|---|---|---|---|---|---|---|---|\n"
    )
    lines = []
    for r in rows:
        worst = "–" if r["worst_h_safe_starts"] is None else f"{r['worst_h_safe_starts']:.3g}"
        pts = r.get("safe_start_points_below_margin")
        pts_s = "–" if pts is None else f"{100 * pts:.2f} %"
        lines.append(
            f"| {r['method']} | {'σ on' if r['noise'] else 'off'} | "
            f"{100 * r['end_unsafe']:.0f} % ({r['episodes']} ep.) | "
            f"{r['safe_starts_below_margin']} of {r['safe_starts']} | {pts_s} | {worst} | "
            f"{r['median_J_end']:.3g} | {r['median_evals']:.0f} | {r['us_per_eval']:.1f} |"
        )
    return head + "\n".join(lines) + "\n"


def figure(results: dict[tuple[str, bool], MethodResult], path: Path | None = None):
    """Final (J, h) of every episode per method, and the worst measured h of safe starts."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    noises = sorted({k[1] for k in results})
    methods = [m for m in METHODS if any(k[0] == m for k in results)]
    colors = dict(zip(METHODS, plt.get_cmap("tab10").colors))
    fig, axes = plt.subplots(len(noises), 2, figsize=(12, 4.2 * len(noises)), squeeze=False)
    for row, nz in enumerate(noises):
        ax, bx = axes[row]
        for m in methods:
            r = results.get((m, nz))
            if r is None:
                continue
            ax.scatter(r.J_end, r.h_end, s=12, alpha=0.7, color=colors[m], label=r.label)
        ax.axhline(0.0, color="k", lw=0.8)
        ax.set_xscale("log")
        ax.set_xlabel("final J (model) [m²]")
        ax.set_ylabel("final h (model)")
        ax.set_title(f"end of each episode, noise {'on' if nz else 'off'}")
        ax.legend(fontsize=7, loc="lower right")
        data = [results[(m, nz)] for m in methods if (m, nz) in results]
        vals = [r.h_meas_min[r.safe_start] for r in data]
        bx.boxplot(vals, orientation="horizontal", tick_labels=[r.label for r in data])
        bx.axvline(PRACTICAL_H, color="r", lw=0.8, ls="--", label="h = −0.02")
        bx.axvline(0.0, color="k", lw=0.8)
        bx.set_xscale("symlog", linthresh=0.05)
        bx.set_xlabel("lowest measured h over the episode (safe starts)")
        bx.tick_params(axis="y", labelsize=7)
        bx.legend(fontsize=7)
    fig.tight_layout()
    if path is not None:
        fig.savefig(path, dpi=120)
    return fig


def describe_settings() -> dict[str, Any]:
    """Every setting of the comparison (for a report)."""
    plant = make_plant("prad")
    p = default_params(plant)
    return {
        "paper_params": p.to_dict(),
        "gains": match_gains(p, plant.n).describe(),
        "scipy": SCIPY_OPTIONS,
        "noise": {"off": NOISE[False], "on": NOISE[True]},
    }
