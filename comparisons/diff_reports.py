"""Compare the numbers of two ``cbf-tune reproduce`` output folders, ignoring timings.

For a change that must not change behaviour (a refactoring, a speed-up)::

    cbf-tune reproduce all --out /tmp/before      # on the old code
    cbf-tune reproduce all --out /tmp/after       # on the new code
    python -m cbf_tune.comparisons.diff_reports /tmp/before /tmp/after

For every study folder in both, it compares

* the numbers of ``report.md``, section by section: every number in the text and tables, after
  dropping what measures time (the report's date and run time line, the "Run time" section,
  numbers with a unit of seconds, table columns and rows about time, the claim of a time
  budget) and replacing file paths (they name the output folder);
* every CSV file, byte for byte;
* every NetCDF record, array by array (bit for bit; the wall-clock entries of ``meta`` are
  left out).

It prints what differs and exits with status 1 if anything does.
"""

from __future__ import annotations

import argparse
import re
import sys
from pathlib import Path

__all__ = ["compare_folders", "compare_records", "report_numbers"]

_NUMBER = re.compile(r"[-+−]?\d+(?:\.\d+)?(?:e[-+]?\d+)?", re.IGNORECASE)
#: A number with a unit of time: "12.3 s", "0.25 s)", "53 µs".
_TIMED = re.compile(r"[-+]?\d+(?:\.\d+)?(?:e[-+]?\d+)?\s*(?:µs|ms|s)\b")
_PATH = re.compile(r"/[\w.\-+/]+")
#: Table headers and row labels whose numbers are timings.
_TIME_WORDS = re.compile(r"µs|\[s\]|\btime\b|wall", re.IGNORECASE)
_DROPPED_SECTIONS = ("Run time",)


def _mask_table(lines: list[str]) -> list[str]:
    """A Markdown table with the cells of timing columns and rows blanked."""
    cells = [ln.strip().strip("|").split("|") for ln in lines]
    header = cells[0]
    timed_cols = {i for i, h in enumerate(header) if _TIME_WORDS.search(h)}
    out = []
    for row in cells:
        if _TIME_WORDS.search(row[0]) and row is not header:
            continue
        if any(re.search(r"run time|runs in under", c, re.IGNORECASE) for c in row):
            continue
        out.append("|".join("<t>" if i in timed_cols else c for i, c in enumerate(row)))
    return out


def report_numbers(text: str) -> dict[str, list[str]]:
    """Section heading → the numbers of a report's section, in order, timings removed."""
    sections: dict[str, list[str]] = {}
    head = ""
    block: list[str] = []
    body: dict[str, list[str]] = {}
    for line in text.splitlines():
        if line.startswith("## "):
            head = line[3:].strip()
            body.setdefault(head, [])
            continue
        if line.startswith(("# ", "Run: `")):
            continue
        body.setdefault(head, []).append(line)
    for head, lines in body.items():
        if head in _DROPPED_SECTIONS:
            continue
        kept: list[str] = []
        block = []
        for line in [*lines, ""]:
            if line.startswith("|"):
                block.append(line)
                continue
            if block:
                kept += _mask_table([b for b in block if not set(b) <= set("|-: ")])
                block = []
            kept.append(line)
        joined = _TIMED.sub("<t>", _PATH.sub("<path>", "\n".join(kept)))
        sections[head] = _NUMBER.findall(joined)
    return sections


def compare_records(a: Path, b: Path) -> list[str]:
    """Differences between two NetCDF records (arrays bit for bit, config and meta)."""
    import numpy as np

    from cbf_tune import RunResult

    ra, rb = RunResult.load(a), RunResult.load(b)
    out = []
    names = [n for n in vars(ra) if isinstance(getattr(ra, n), np.ndarray)]
    for n in names:
        x, y = getattr(ra, n), getattr(rb, n, None)
        if y is None or x.shape != y.shape or not np.array_equal(x, y, equal_nan=True):
            out.append(f"{b.name}: array {n} differs")
    for n in sorted(set(ra.signals) | set(rb.signals)):
        x, y = ra.signals.get(n), rb.signals.get(n)
        if x is None or y is None or not np.array_equal(x, y, equal_nan=True):
            out.append(f"{b.name}: signal {n} differs")
    if ra.config != rb.config:
        out.append(f"{b.name}: config differs")
    skip = {"wall_time_s", "started", "finished", "created", "host"}
    ma = {k: v for k, v in ra.meta.items() if k not in skip and "time" not in k}
    mb = {k: v for k, v in rb.meta.items() if k not in skip and "time" not in k}
    if ma != mb:
        keys = sorted(k for k in set(ma) | set(mb) if ma.get(k) != mb.get(k))
        out.append(f"{b.name}: meta differs in {', '.join(keys)}")
    return out


def compare_folders(before: Path, after: Path) -> list[str]:
    """Every difference between two ``reproduce`` output folders (empty: the same numbers)."""
    diffs: list[str] = []
    studies = sorted(p.name for p in before.iterdir() if (p / "report.md").exists())
    for name in studies:
        a, b = before / name, after / name
        if not (b / "report.md").exists():
            diffs.append(f"{name}: no report in {after}")
            continue
        na = report_numbers((a / "report.md").read_text(encoding="utf-8"))
        nb = report_numbers((b / "report.md").read_text(encoding="utf-8"))
        for head in sorted(set(na) | set(nb)):
            if na.get(head) != nb.get(head):
                x, y = na.get(head, []), nb.get(head, [])
                i = next((k for k, (u, v) in enumerate(zip(x, y)) if u != v), min(len(x), len(y)))
                diffs.append(
                    f"{name}/report.md, section {head!r}: {len(x)} vs {len(y)} numbers, first "
                    f"difference at #{i}: {x[i : i + 4]} vs {y[i : i + 4]}"
                )
        for f in sorted(a.glob("*.csv")):
            if not (b / f.name).exists() or f.read_bytes() != (b / f.name).read_bytes():
                diffs.append(f"{name}/{f.name} differs")
        for f in sorted(a.glob("*.nc")):
            if not (b / f.name).exists():
                diffs.append(f"{name}/{f.name} missing in {after}")
            else:
                diffs += [f"{name}/{d}" for d in compare_records(f, b / f.name)]
    return diffs


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m cbf_tune.comparisons.diff_reports",
        description=__doc__.split("\n\n")[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="example:\n  python -m cbf_tune.comparisons.diff_reports /tmp/before /tmp/after",
    )
    p.add_argument("before", type=Path, help="output folder of the reference run")
    p.add_argument("after", type=Path, help="output folder of the run to check")
    args = p.parse_args(argv)
    diffs = compare_folders(args.before, args.after)
    for d in diffs:
        print(d)
    n = sum(1 for x in args.before.iterdir() if (x / "report.md").exists())
    print(f"{len(diffs)} difference(s) over {n} studies" if diffs else f"same numbers, {n} studies")
    return 1 if diffs else 0


if __name__ == "__main__":
    sys.exit(main())
