"""The wheel holds every package of the tree, and only cbf_tune at its top level.

pyproject.toml lists the packages explicitly (plants/ and comparisons/ install as
cbf_tune.plants and cbf_tune.comparisons through ``package-dir``), so a new subpackage that
is not listed would work in an editable install and be missing from ``pip install .``.
"""

from __future__ import annotations

import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _tree_packages() -> set[str]:
    config = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    found = set()
    for name, folder in config["package-dir"].items():
        base = ROOT / folder
        for init in base.rglob("__init__.py"):
            rel = init.parent.relative_to(base)
            if any(part.startswith(".") or part == "__pycache__" for part in rel.parts):
                continue
            found.add(".".join((name, *rel.parts)))
    return found


def test_every_package_of_the_tree_is_in_the_wheel():
    config = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    listed = set(config["packages"])
    assert _tree_packages() - listed == set(), "add these to [tool.setuptools] packages"
    assert listed - _tree_packages() == set(), "these listed packages have no folder"
    assert {p.split(".")[0] for p in listed} == {"cbf_tune"}
