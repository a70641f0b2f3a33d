"""Shared checks of a study's written outputs (used by the tests of every study)."""


def assert_study_outputs(res) -> str:
    """A reduced-size study wrote a report that checks claims and shows every figure.

    Returns the report's text for further, study-specific assertions.
    """
    assert res.reduced and res.report.name == "report.md"
    text = res.report.read_text(encoding="utf-8")
    assert "reduced (CI) size" in text and "## What matched" in text
    assert res.checks, "a study must check its claims"
    pngs = [p for p in res.figures if p.suffix == ".png"]
    assert pngs
    for p in res.figures:
        assert p.stat().st_size > 0, p
        assert p.name in text or p.suffix == ".pdf", f"{p.name} not shown in the report"
    for p in pngs:
        assert p.with_suffix(".pdf").exists()
    # every row of every Markdown table has as many cells as its header (no stray '|')
    for block in text.split("\n\n"):
        lines = [ln for ln in block.splitlines() if ln.startswith("|")]
        if lines:
            assert len({ln.count("|") for ln in lines}) == 1, lines[0]
    return text
