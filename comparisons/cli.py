"""``cbf-tune reproduce``: run the studies of :mod:`cbf_tune.comparisons.studies` through
:func:`cbf_tune.comparisons.study.run_study`."""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from .study import STUDIES, load_study, run_study

EXAMPLES = (
    """examples:
  cbf-tune reproduce prad-episodes --out studies/
  cbf-tune reproduce all --out studies/
  cbf-tune reproduce lebt-c --reduced          (small size, as in CI)
  cbf-tune reproduce all --reduced --strict    (exit status 1 if a claim does not hold)

studies: """
    + ", ".join(STUDIES)
    + """
each writes figures (PNG and PDF) and report.md into OUT/NAME/; a study that reuses another's
records (prad-trajectory and filters: prad-episodes'; lebt-w and lebt-envelope: lebt-c's)
looks for them in OUT/OTHER/ and runs them itself when they are not there.
all runs every study but the two long ones, which run by name: peers (needs the extras
[xopt,peers]; about 40 min) and tuning (about 17 min):
  cbf-tune reproduce peers --out studies/
  cbf-tune reproduce tuning --out studies/
to check that a change keeps every number of the reports:
  python -m cbf_tune.comparisons.diff_reports OLD_OUT NEW_OUT"""
)


def study_names(name: str) -> list[str]:
    """The studies ``cbf-tune reproduce NAME`` runs: ``all`` is every study of
    :data:`STUDIES` but those that set ``IN_ALL = False`` (they run only by name)."""
    if name != "all":
        return [name]
    return [n for n in STUDIES if getattr(load_study(n), "IN_ALL", True)]


def cmd_reproduce(args: argparse.Namespace) -> int:
    names = study_names(args.name)
    mods = [load_study(n) for n in names]  # unknown names fail before any work
    out = Path(args.out)
    total = time.perf_counter()
    failed = []
    for name, mod in zip(names, mods):
        res = run_study(mod, out / name, reduced=args.reduced, seed=args.seed)
        flag = (
            "all claims hold"
            if res.ok
            else f"{sum(not c.ok for c in res.checks)} claim(s) do not hold"
        )
        print(f"{name:16s} {res.elapsed_s:7.1f} s  {flag:28s} {res.report}")
        for c in res.checks:
            if not c.ok:
                print(f"{'':16s}   not reproduced: {c.claim} ({c.detail})")
        if not res.ok:
            failed.append(name)
    print(f"{'total':16s} {time.perf_counter() - total:7.1f} s")
    if failed and args.strict:
        print(f"--strict: claims not reproduced in {', '.join(failed)}")
        return 1
    return 0


def add_reproduce_command(sub, formatter_class) -> None:
    sp = sub.add_parser(
        "reproduce",
        help="reproduce the paper's studies, gradient accuracy and filter cross-checks",
        formatter_class=formatter_class,
        epilog=EXAMPLES,
    )
    sp.add_argument("name", choices=[*STUDIES, "all"], help="study to run")
    sp.add_argument("--out", default="studies", help="output folder (one subfolder per study)")
    sp.add_argument("--reduced", action="store_true", help="reduced size (fast; what CI runs)")
    sp.add_argument("--seed", type=int, default=0, help="seed of random starts and noise")
    sp.add_argument(
        "--strict", action="store_true", help="exit with status 1 if any claim is not reproduced"
    )
    sp.set_defaults(func=cmd_reproduce)
