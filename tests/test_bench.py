"""The benchmark command's plumbing (no timing is asserted): figures against their targets,
and the README table it writes."""

from __future__ import annotations

import pytest
from cbf_tune.comparisons.bench import BEGIN, END, write_readme
from cbf_tune.comparisons.timing import Figure, ratio


def test_a_figure_is_met_at_or_below_its_target():
    assert Figure("a", 12.0, "µs", 12.0, "cmd").met is True
    assert Figure("a", 12.1, "µs", 12.0, "cmd").verdict == "NOT met"
    assert Figure("a", 1.0, "s", None, "cmd").met is None
    assert ratio([2.0, 6.0, 3.0], [1.0, 2.0, 3.0]) == 2.0  # the median of per-round ratios


def test_readme_table_is_replaced_between_the_markers(tmp_path):
    readme = tmp_path / "README.md"
    readme.write_text(f"# x\n\n{BEGIN}\nold table\n{END}\n\nafter\n", encoding="utf-8")
    figs = [Figure("in-loop QP", 10.5, "µs", 12.0, "python -m x"),
            Figure("ratio", 12.3, "×", 10.0, "python -m y", "note")]  # fmt: skip
    write_readme(readme, figs, ("load 1", "load 2"))
    text = readme.read_text(encoding="utf-8")
    assert "old table" not in text and text.endswith(f"{END}\n\nafter\n")
    assert "| in-loop QP | 10.5 µs | ≤ 12 µs met | `python -m x` |" in text
    assert "| ratio | 12.30× (note) | ≤ 10.00× NOT met | `python -m y` |" in text
    assert "load 1 at the start, load 2 at the end" in text


def test_readme_without_markers_is_refused(tmp_path):
    readme = tmp_path / "README.md"
    readme.write_text("# no table\n", encoding="utf-8")
    with pytest.raises(SystemExit, match="bench:begin"):
        write_readme(readme, [], ("", ""))
