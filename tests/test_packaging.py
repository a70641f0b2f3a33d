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


def test_start_up_imports_only_what_it_uses():
    """``import cbf_tune`` loads none of the numerical modules (not even numpy), and the
    CLI's parser (``cbf-tune --help``) neither the controllers, records, studies nor any of
    xarray, matplotlib, CasADi, cvxpy, pandas, qpsolvers, scipy: they load when a name or a
    command uses them. In a fresh interpreter (this process has them all loaded)."""
    import subprocess
    import sys

    code = (
        "import sys\n"
        "import cbf_tune\n"
        "print('after import:', 'numpy' in sys.modules)\n"
        "from cbf_tune.cli.main import build_parser\n"
        "build_parser()\n"
        "heavy = ('xarray', 'matplotlib', 'casadi', 'cvxpy', 'pandas', 'qpsolvers', 'scipy',\n"
        "         'cbf_tune.core.es', 'cbf_tune.runs.records', 'cbf_tune.comparisons.study')\n"
        "print('after the parser:', *[m for m in heavy if m in sys.modules])\n"
        "from cbf_tune import SafeES, RunConfig, make_plant\n"
        "assert set(cbf_tune.__all__) <= set(dir(cbf_tune))\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True
    )
    assert out.stdout.split("\n")[:2] == ["after import: False", "after the parser:"], out.stdout


def test_lazy_packages_resolve_every_public_name():
    """Each lazily loaded package gives every name of its ``__all__`` (the TYPE_CHECKING
    imports and the lazy table list the same names)."""
    import importlib

    for pkg in ("cbf_tune", "cbf_tune.core", "cbf_tune.epics", "cbf_tune.sweep", "cbf_tune.design"):
        mod = importlib.import_module(pkg)
        for name in mod.__all__:
            assert getattr(mod, name) is not None, (pkg, name)
