"""The study interface: each study writes figures and a Markdown report into a folder.

A study module in :mod:`cbf_tune.comparisons.studies` defines ``NAME``, ``TITLE`` and::

    def run(out: Path, *, reduced: bool = False, seed: int = 0) -> StudyResult

``reduced`` runs a smaller size (fewer episodes/steps/grid points) with the same
code path, for CI; the report states which size was run. A study states what
matched the paper and what did not, with the measured numbers, in
``StudyResult.checks`` and in its report.
"""

from __future__ import annotations

import importlib
import json
import logging
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from cbf_tune import RunConfig, RunResult, run
from cbf_tune.errors import RecordError

log = logging.getLogger(__name__)

__all__ = [
    "STUDIES",
    "Check",
    "StudyResult",
    "load_or_run",
    "load_study",
    "markdown_table",
    "reproduce_command",
    "write_report",
]

#: Study name → module (imported on demand).
STUDIES: dict[str, str] = {
    "prad-episodes": "cbf_tune.comparisons.studies.prad_episodes",
    "prad-trajectory": "cbf_tune.comparisons.studies.prad_trajectory",
    "lebt-c": "cbf_tune.comparisons.studies.lebt_c",
    "lebt-w": "cbf_tune.comparisons.studies.lebt_w",
    "lebt-envelope": "cbf_tune.comparisons.studies.lebt_envelope",
    "steering": "cbf_tune.comparisons.studies.steering",
    "gradients": "cbf_tune.comparisons.studies.gradients",
    "filters": "cbf_tune.comparisons.studies.filters",
}


@dataclass(frozen=True)
class Check:
    """One claim checked by a study: what was expected, whether it held, the numbers."""

    claim: str
    ok: bool
    detail: str = ""


@dataclass
class StudyResult:
    name: str
    out: Path
    report: Path
    figures: list[Path] = field(default_factory=list)
    metrics: dict[str, Any] = field(default_factory=dict)
    checks: list[Check] = field(default_factory=list)
    elapsed_s: float = 0.0
    reduced: bool = False

    @property
    def ok(self) -> bool:
        return all(c.ok for c in self.checks)


def load_study(name: str):
    """The study module ``name`` (raises UnknownNameError listing the studies)."""
    from cbf_tune.errors import UnknownNameError

    mod = STUDIES.get(name)
    if mod is None:
        raise UnknownNameError(f"unknown study {name!r}; studies are: {', '.join(STUDIES)}, all")
    return importlib.import_module(mod)


def markdown_table(header: Sequence[str], rows: Iterable[Sequence[Any]]) -> str:
    """A Markdown table; floats formatted with 4 significant digits."""

    def fmt(x: Any) -> str:
        text = f"{x:.4g}" if isinstance(x, float) else str(x)
        return text.replace("|", "\\|")  # a literal pipe would split the cell

    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(fmt(x) for x in row) + " |" for row in rows]
    return "\n".join(lines) + "\n"


def write_report(
    path: Path,
    title: str,
    *,
    reduced: bool,
    command: str,
    sections: Sequence[tuple[str, str]],
    checks: Sequence[Check],
    elapsed_s: float,
) -> Path:
    """Write a study's Markdown report: size, command, sections, and the checked claims."""
    size = "reduced (CI) size" if reduced else "full size"
    parts = [
        f"# {title}\n",
        f"Run: `{command}` ({size}), {time.strftime('%Y-%m-%d %H:%M')}, {elapsed_s:.1f} s.\n",
    ]
    for head, body in sections:
        parts.append(f"## {head}\n\n{body.strip()}\n")
    if checks:
        rows = [("yes" if c.ok else "**no**", c.claim, c.detail) for c in checks]
        parts.append("## What matched\n\n" + markdown_table(["holds", "claim", "measured"], rows))
    path.write_text("\n".join(parts), encoding="utf-8")
    return path


def _same_config(a: dict[str, Any], b: dict[str, Any]) -> bool:
    """Whether two run configs describe the same run (every RunConfig field agrees)."""

    def norm(d: dict[str, Any]) -> str:
        return json.dumps(
            {k: d.get(k) for k in RunConfig.field_names()}, sort_keys=True, default=str
        )

    return norm(a) == norm(b)


def load_or_run(
    cfg: RunConfig, filename: str, search: Sequence[Path] = (), *, save_to: Path | None = None
) -> tuple[RunResult, str]:
    """A run's record: loaded from the first folder of ``search`` that holds it with the same
    config (and no error), else run here (and saved into ``save_to``, if given).

    Studies share runs this way (``filters`` reuses ``prad-episodes``' records, ``lebt-w``
    and ``lebt-envelope`` reuse ``lebt-c``'s) while each still works on its own.

    Returns
    -------
    record : RunResult
    source : str
        ``"loaded <path>"`` or ``"run here (<s> s)"``, for the report.
    """
    for folder in search:
        path = Path(folder) / filename
        if not path.exists():
            continue
        try:
            rec = RunResult.load(path)
        except RecordError as exc:
            log.warning("cannot reuse %s (%s)", path, exc)
            continue
        if _same_config(rec.config, cfg.to_dict()) and not rec.error:
            log.info("reusing %s", path)
            return rec, f"loaded {path}"
        log.info("%s has another config (size, seed or start); not reused", path)
    t0 = time.perf_counter()
    rec = run(cfg, progress=False)
    if rec.error:
        log.warning("%s stopped: %s", filename, rec.error)
    source = f"run here ({time.perf_counter() - t0:.1f} s)"
    if save_to is not None:
        Path(save_to).mkdir(parents=True, exist_ok=True)
        rec.save(Path(save_to) / filename)
    return rec, source


def reproduce_command(name: str, *, reduced: bool, seed: int) -> str:
    """The command line that reproduces a study (for its report)."""
    return (
        f"cbf-tune reproduce {name}"
        + (" --reduced" if reduced else "")
        + (f" --seed {seed}" if seed else "")
    )
