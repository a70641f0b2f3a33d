"""The study contract and its one driver, :func:`run_study`.

A study reproduces a result (a figure or claim of the paper, an accuracy measurement, a
cross-check) and writes figures and ``report.md`` into a folder. It is a module of
:mod:`cbf_tune.comparisons.studies` (or a package whose ``__init__`` holds these names),
registered in :data:`STUDIES`, that provides four parts::

    NAME = "my-study"                      # the name on the command line
    TITLE = "What it shows (paper, Fig. x)"  # the report's title
    FULL, REDUCED = Size(...), Size(...)   # optional: ctx.size is one of them
    FULL, REDUCED = sizes(Size, {"steps": (2500, 400), ...})   # the same, side by side

    def compute(ctx: StudyContext) -> dict[str, Any]:
        '''Run and measure. Returns the study's data by name: numbers, arrays, records.'''
    def checks(data: dict, ctx: StudyContext) -> list[Check]:
        '''The claims: what was expected, whether it held, the measured numbers.'''
    def sections(data: dict, ctx: StudyContext) -> list[tuple[str, str]]:
        '''The report's sections, (heading, Markdown); a figure is ``![..](STEM.png)``.'''
    def figures(data: dict, ctx: StudyContext) -> Iterable[tuple[str, Figure]]:
        '''(STEM, matplotlib figure) pairs, best yielded one at a time.'''

    TIME_BUDGET_S = 60.0                   # optional: checked at full size
    IN_ALL = False                         # optional: reproduce all leaves it out
    REUSES = ("other-study",)              # optional: studies whose records it reads

:func:`run_study` does everything else, the same way for every study: it makes the folder,
calls the parts in the order compute, figures (saved as ``STEM.png`` and ``STEM.pdf``, then
closed), checks, sections (so the checks see the run time with the figures in it), adds the
check of ``TIME_BUDGET_S`` at full size, and writes the report: title, the command line that
reproduces the study and its size, the sections, a "Run time" section (total, the parts timed
with ``ctx.timed``, and where each record came from) and the table of claims. The data of
``compute`` is returned as :attr:`StudyResult.data`.

What the parts may rely on
--------------------------
* ``ctx.reduced`` selects a smaller size with the same code path (for CI); ``ctx.seed`` seeds
  every random thing; ``ctx.size`` is ``REDUCED`` or ``FULL`` when the study defines them.
* ``compute`` may write data files (records, CSV) into ``ctx.out``. Records another study
  made are reused through ``ctx.load_or_run(cfg, filename, search=[ctx.sibling("other")])``,
  which runs the config when no folder holds a record of the same config and plant version.
  ``ctx.sibling("other")`` needs ``"other"`` in the study's ``REUSES``: ``cbf-tune
  reproduce`` runs a study after those it reuses and the rest side by side
  (:func:`cbf_tune.comparisons.cli.chains`).
* ``checks`` and ``sections`` read ``ctx.elapsed_s``, the time of compute and figures.
* The parts are plain functions of (data, ctx): a later tool (a sweep over a study's grid,
  a comparison with other methods) can call ``compute`` alone and read its data.

Adding a study
--------------
Write ``comparisons/studies/my_study.py`` with the parts above, add ``"my-study":
"cbf_tune.comparisons.studies.my_study"`` to :data:`STUDIES`, and a reduced-size test in
``tests/test_studies_*.py`` that calls ``run_study("my-study", tmp_path, reduced=True)`` and
:func:`study_checks.assert_study_outputs` on the result. Pieces that several studies use go
into :mod:`cbf_tune.comparisons.studies.common` under public names; a study does not import
another study's module.
"""

from __future__ import annotations

import importlib
import json
import logging
import math
import time
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from types import ModuleType
from typing import Any, TypeVar

from cbf_tune import RunConfig, RunResult, run
from cbf_tune.errors import ConfigError, RecordError, UnknownNameError
from cbf_tune.sweep import plant_version as sweep_plant_version

from .registry import STUDIES  # re-exported (cbf_tune.comparisons.study.STUDIES)

log = logging.getLogger(__name__)

__all__ = [
    "PARTS",
    "STUDIES",
    "Check",
    "StudyContext",
    "StudyResult",
    "find_record",
    "load_or_run",
    "load_study",
    "markdown_table",
    "plant_version",
    "pyplot",
    "reproduce_command",
    "run_study",
    "sizes",
]

S = TypeVar("S")

#: What a study module must define (see the module docstring).
PARTS = ("NAME", "TITLE", "compute", "checks", "sections", "figures")


@dataclass(frozen=True)
class Check:
    """One claim checked by a study: what was expected, whether it held, the numbers."""

    claim: str
    ok: bool
    detail: str = ""


@dataclass
class StudyContext:
    """What the parts of a study know about the run (see the module docstring).

    Attributes
    ----------
    name : str
        The study's NAME.
    out : Path
        The study's folder (made by the driver).
    reduced : bool
        Reduced size (CI).
    seed : int
        Seed of every random thing.
    size : object
        The study's ``REDUCED`` or ``FULL`` (None if it defines neither).
    timings : dict
        Label → seconds of the parts timed with :meth:`timed` (and ``"figures"``).
    sources : dict
        Record file → where it came from (``"loaded <path>"`` or ``"run here (<s> s)"``).
    elapsed_s : float
        Seconds of compute and figures; set by the driver before checks and sections.
    reuses : tuple of str
        The study's ``REUSES``: the studies :meth:`sibling` may name.
    """

    name: str
    out: Path
    reduced: bool = False
    seed: int = 0
    size: Any = None
    timings: dict[str, float] = field(default_factory=dict)
    sources: dict[str, str] = field(default_factory=dict)
    elapsed_s: float = math.nan
    reuses: tuple[str, ...] = ()

    @property
    def command(self) -> str:
        """The command line that reproduces this study."""
        return reproduce_command(self.name, reduced=self.reduced, seed=self.seed)

    def sibling(self, name: str) -> Path:
        """The folder of study ``name`` next to this one (as ``reproduce all`` lays them out).

        Raises ConfigError unless ``name`` is in the study's ``REUSES`` (else ``reproduce``
        could run the two side by side, and this one would not find the other's records)."""
        if name not in self.reuses:
            raise ConfigError(
                f"study {self.name!r} reads the records of {name!r}: add {name!r} to its "
                f"REUSES (now {self.reuses}) so that reproduce runs it after {name!r}"
            )
        return self.out.parent / name

    @contextmanager
    def timed(self, label: str) -> Iterator[None]:
        """Time the block; the Run time section lists it as ``label``."""
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.timings[label] = self.timings.get(label, 0.0) + time.perf_counter() - t0

    def load_or_run(
        self,
        cfg: RunConfig,
        filename: str,
        search: Sequence[Path] = (),
        *,
        save_to: Path | None = None,
    ) -> RunResult:
        """:func:`load_or_run`, noting where the record came from in :attr:`sources`."""
        rec, self.sources[filename] = load_or_run(cfg, filename, search, save_to=save_to)
        return rec


@dataclass
class StudyResult:
    """What :func:`run_study` returns: the files written, the data and the claims."""

    name: str
    out: Path
    report: Path
    figures: list[Path] = field(default_factory=list)
    data: dict[str, Any] = field(default_factory=dict)
    checks: list[Check] = field(default_factory=list)
    elapsed_s: float = 0.0
    reduced: bool = False
    timings: dict[str, float] = field(default_factory=dict)
    sources: dict[str, str] = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        """Whether every claim held."""
        return all(c.ok for c in self.checks)


def load_study(name: str) -> ModuleType:
    """The study module ``name`` (raises UnknownNameError listing the studies)."""
    mod = STUDIES.get(name)
    if mod is None:
        raise UnknownNameError(f"unknown study {name!r}; studies are: {', '.join(STUDIES)}, all")
    return importlib.import_module(mod)


def _as_study(study: str | ModuleType) -> ModuleType:
    mod = load_study(study) if isinstance(study, str) else study
    missing = [p for p in PARTS if not hasattr(mod, p)]
    if missing:
        raise TypeError(
            f"study module {getattr(mod, '__name__', mod)!r} lacks {', '.join(missing)}; a study "
            f"defines {', '.join(PARTS)} (see cbf_tune.comparisons.study)"
        )
    return mod


def sizes(cls: Callable[..., S], table: Mapping[str, tuple[Any, Any]]) -> tuple[S, S]:
    """A study's ``(FULL, REDUCED)`` from one table, field → (full size, reduced size)."""
    return (
        cls(**{k: full for k, (full, _) in table.items()}),
        cls(**{k: red for k, (_, red) in table.items()}),
    )


def pyplot() -> Any:
    """matplotlib.pyplot on the non-interactive Agg backend (for a study's figures)."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    return plt


def run_study(
    study: str | ModuleType, out: str | Path, *, reduced: bool = False, seed: int = 0
) -> StudyResult:
    """Run a study's parts and write its figures and ``report.md`` into ``out``.

    Parameters
    ----------
    study : str or module
        A name of :data:`STUDIES` or a module with the parts of the module docstring.
    out : path
        The study's folder (created). Studies that reuse records look for them in the
        sibling folders named after the other studies.
    reduced : bool
        Run the reduced size (same code path, smaller; what CI runs).
    seed : int
        Seed of the study's random starts, noise and subsamples.
    """
    from cbf_tune.runs import figures as figure_files

    mod = _as_study(study)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    size = getattr(mod, "REDUCED" if reduced else "FULL", None)
    ctx = StudyContext(
        name=mod.NAME, out=out, reduced=reduced, seed=seed, size=size,
        reuses=tuple(getattr(mod, "REUSES", ())),
    )  # fmt: skip
    t0 = time.perf_counter()
    data = mod.compute(ctx)
    paths: list[Path] = []
    with ctx.timed("figures"):
        plt = pyplot()
        for stem, fig in mod.figures(data, ctx):
            paths += figure_files.save(fig, out / stem)
            plt.close(fig)
    ctx.elapsed_s = time.perf_counter() - t0
    checks = list(mod.checks(data, ctx))
    budget = getattr(mod, "TIME_BUDGET_S", None)
    if budget is not None and not reduced:
        checks.append(
            Check(
                f"The full study runs in under {budget:.0f} s",
                ctx.elapsed_s < budget,
                f"{ctx.elapsed_s:.1f} s",
            )
        )
    report = write_report(
        out / "report.md",
        mod.TITLE,
        reduced=reduced,
        command=ctx.command,
        sections=[*mod.sections(data, ctx), ("Run time", _run_time(ctx))],
        checks=checks,
        elapsed_s=ctx.elapsed_s,
    )
    return StudyResult(
        name=mod.NAME,
        out=out,
        report=report,
        figures=paths,
        data=data,
        checks=checks,
        elapsed_s=ctx.elapsed_s,
        reduced=reduced,
        timings=dict(ctx.timings),
        sources=dict(ctx.sources),
    )


def _run_time(ctx: StudyContext) -> str:
    """The Run time section: total, the timed parts, and where each record came from."""
    text = (
        f"{ctx.elapsed_s:.1f} s in all (wall clock, one run, on a machine shared with other "
        "jobs: timings are noisy single measurements).\n\n"
        + markdown_table(["part", "s"], [[k, f"{v:.1f}"] for k, v in ctx.timings.items()])
    )
    if ctx.sources:
        text += "\nRecords: " + "; ".join(f"`{k}` {v}" for k, v in ctx.sources.items()) + "."
    return text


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


def plant_version(cfg: RunConfig) -> Any:
    """The ``version`` of the plant class a config runs (None if the class has none)."""
    return sweep_plant_version(cfg.plant, cfg.plant_options)


def find_record(
    cfg: RunConfig, filename: str, search: Sequence[Path] = ()
) -> tuple[RunResult, str] | None:
    """The record of ``cfg`` from the first folder of ``search`` that holds ``filename`` with
    the same config, the same plant version and no error, with ``"loaded <path>"``; else None.

    A record is reused only if its ``meta["plant_version"]`` equals the ``version`` of the
    plant class it names: a model that changed since the record was made is run again (a
    record without the key, from before plants had versions, counts as unknown and is reused
    only by a plant class without a version).
    """
    version: Any = ...  # looked up once, at the first record found
    for folder in search:
        path = Path(folder) / filename
        if not path.exists():
            continue
        try:
            rec = RunResult.load(path)
        except RecordError as exc:
            log.warning("cannot reuse %s (%s)", path, exc)
            continue
        if not _same_config(rec.config, cfg.to_dict()) or rec.error:
            log.info("%s has another config (size, seed or start); not reused", path)
            continue
        if version is ...:
            version = plant_version(cfg)
        if rec.meta.get("plant_version") != version:
            log.info(
                "%s was made with plant version %r, the plant %r is now %r; not reused",
                path,
                rec.meta.get("plant_version"),
                cfg.plant,
                version,
            )
            continue
        log.info("reusing %s", path)
        return rec, f"loaded {path}"
    return None


def load_or_run(
    cfg: RunConfig, filename: str, search: Sequence[Path] = (), *, save_to: Path | None = None
) -> tuple[RunResult, str]:
    """A run's record: loaded from the first folder of ``search`` that holds it with the same
    config, the same plant version and no error (:func:`find_record`), else run here (and
    saved into ``save_to``).

    Studies share runs this way (``filters`` reuses ``prad-episodes``' records, ``lebt-w``
    and ``lebt-envelope`` reuse ``lebt-c``'s) while each still works on its own.

    Returns
    -------
    record : RunResult
    source : str
        ``"loaded <path>"`` or ``"run here (<s> s)"``, for the report.
    """
    found = find_record(cfg, filename, search)
    if found is not None:
        return found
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
