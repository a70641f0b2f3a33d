"""Sphinx configuration of the cbf_tune API reference (``docs/README.md`` says how to build).

The module list is not kept by hand: every public module of the installed packages (a module
whose name has no leading underscore) gets a page, generated at build time into
``_generated/`` (not tracked). A new module therefore appears in the reference without an
edit here, and its docstrings are built with warnings as errors like the rest.
"""

from __future__ import annotations

import importlib
import pkgutil
import re
import sys
import tomllib
from pathlib import Path

import cbf_tune

project = "cbf_tune"
author = "cbf_tune developers"
copyright = "cbf_tune developers"
release = cbf_tune.__version__
version = release

extensions = [
    "sphinx.ext.autodoc",
    "sphinx.ext.napoleon",
    "sphinx.ext.mathjax",
    "sphinx.ext.viewcode",
    "myst_nb",
]

exclude_patterns = ["_build", "README.md", "**.ipynb_checkpoints"]

# The tutorials (tutorials/*.ipynb, committed without outputs) are executed while the docs
# build, so the rendered pages show their figures and checked numbers; a notebook that fails
# fails the build (tests/test_tutorials.py runs the same notebooks in the test suite).
nb_execution_mode = "auto"
nb_execution_timeout = 600
nb_execution_raise_on_error = True
nb_execution_show_tb = True
root_doc = "index"
html_theme = "alabaster"
html_static_path: list[str] = []

# numpy-style docstrings (napoleon ships with Sphinx: no extra dependency)
napoleon_google_docstring = False
napoleon_numpy_docstring = True
napoleon_use_ivar = True  # "Attributes" sections as fields, not as duplicate attribute entries
# types as plain text: "ndarray, shape (B, n)" is not a list of names to cross-reference
napoleon_use_param = False
napoleon_use_rtype = False

# Each member is documented once, in the module that defines it: re-exports (``cbf_tune``,
# ``cbf_tune.plant_api``, ...) are not repeated, so ``__all__`` is not used to pick members.
autodoc_default_options = {
    "members": True,
    "show-inheritance": True,
    "ignore-module-all": True,
}
autodoc_member_order = "bysource"
autodoc_typehints = "description"
autodoc_class_signature = "separated"
# Type fields such as "ndarray, shape (B, n)" are cross-referenced word by word, and "n" then
# matches several attributes (Plant.n, MachineConfig.n): an ambiguity warning, not an error
# in a docstring. Only that warning type is silenced; every other warning fails the build.
suppress_warnings = ["ref.python"]


_PROTECTED = re.compile(r"``.*?``|`[^`]*`")  # inline literals and roles (:math:`...`)
_BAR = re.compile(r"(?<!\\)\|")  # a | not already escaped


def _escape_bars(text: str) -> str:
    out, pos = [], 0
    for m in _PROTECTED.finditer(text):
        out += [_BAR.sub(r"\\|", text[pos : m.start()]), m.group()]
        pos = m.end()
    return "".join([*out, _BAR.sub(r"\\|", text[pos:])])


def literal_bars(app, what, name, obj, options, lines: list[str]) -> None:
    """Docstrings write |x| for absolute values and norms; keep ``|`` literal.

    reStructuredText would read ``|x|`` as a substitution reference (an error: none are
    defined). No docstring here uses substitutions, line blocks or grid tables, so every
    ``|`` of running text is escaped before docutils parses the docstring. Not touched:
    inline literals and roles (``:math:`\\|v\\|```), directives with their content
    (``.. math::``) and literal blocks (after ``::``), where LaTeX's ``\\|`` or a literal
    ``|`` must stay as written.
    """
    protected_indent = None  # indent of the line that opened a directive or literal block
    for i, line in enumerate(lines):
        stripped = line.lstrip()
        indent = len(line) - len(stripped)
        if protected_indent is not None and stripped and indent <= protected_indent:
            protected_indent = None
        if protected_indent is None:
            if stripped.startswith(".. "):
                protected_indent = indent
                continue
            lines[i] = _escape_bars(line)
            if stripped.endswith("::"):
                protected_indent = indent


def setup(app):
    app.connect("autodoc-process-docstring", literal_bars)


def public_modules() -> list[str]:
    """Every public module of the installed packages, sorted.

    The packages are the ones ``pyproject.toml`` installs (``[tool.setuptools] packages``:
    ``cbf_tune.plants`` and ``cbf_tune.comparisons`` live outside ``cbf_tune/`` in the
    repository); the modules are each package's own, without ``__main__`` and ``_private``.
    A package that needs an extra not installed here (``cbf_tune.xopt`` without ``[xopt]``)
    gets no pages, and the build says so; CI builds with every extra installed.
    """
    with open(Path(__file__).parents[1] / "pyproject.toml", "rb") as f:
        packages = tomllib.load(f)["tool"]["setuptools"]["packages"]
    names = set()
    for package in packages:
        try:
            path = importlib.import_module(package).__path__
        except ImportError as exc:  # a package of an extra not installed (cbf_tune.xopt)
            print(f"docs: no pages for {package}: {exc}", file=sys.stderr)
            continue
        names.add(package)
        for info in pkgutil.iter_modules(path):
            if not info.ispkg and not info.name.startswith("_"):
                names.add(f"{package}.{info.name}")
    return sorted(names)


def module_page(name: str) -> str:
    """The reST page of module ``name``: its docstring and members, and for a module whose
    ``__all__`` re-exports names defined elsewhere, a list of links to their definitions."""
    module = importlib.import_module(name)
    text = f"{name}\n{'=' * len(name)}\n\n.. automodule:: {name}\n"
    links = []
    for attr in getattr(module, "__all__", ()):
        obj = getattr(module, attr, None)
        home = getattr(obj, "__module__", None)
        if home and home != name and hasattr(obj, "__qualname__") and home.startswith(project):
            links.append(f"* :py:obj:`{attr} <{home}.{obj.__qualname__}>` (:mod:`{home}`)\n")
    if links:
        text += "\n.. rubric:: Also importable from here\n\n" + "".join(links)
    return text


def _write(path: Path, text: str) -> None:
    """Write ``text`` unless the file already holds it (keeps incremental builds incremental)."""
    if not path.exists() or path.read_text(encoding="utf-8") != text:
        path.write_text(text, encoding="utf-8")


_generated = Path(__file__).parent / "_generated"
(_generated / "api").mkdir(parents=True, exist_ok=True)
_modules = public_modules()
for _stale in (_generated / "api").glob("*.rst"):  # a module that was removed or renamed
    if _stale.stem not in _modules:
        _stale.unlink()
for _name in _modules:
    _write(_generated / "api" / f"{_name}.rst", module_page(_name))

# the tutorials, copied in so that Sphinx (whose sources live under docs/) renders them
_tutorials = sorted((Path(__file__).parents[1] / "tutorials").glob("[0-9]*.ipynb"))
(_generated / "tutorials").mkdir(parents=True, exist_ok=True)
for _nb in _tutorials:
    _write(_generated / "tutorials" / _nb.name, _nb.read_text(encoding="utf-8"))
_write(
    _generated / "tutorials.rst",
    "Tutorials\n=========\n\nExecuted when the docs are built; the notebooks live in "
    "``tutorials/``.\n\n.. toctree::\n   :maxdepth: 1\n\n"
    + "".join(f"   tutorials/{nb.stem}\n" for nb in _tutorials),
)
_write(
    _generated / "modules.rst",
    "Modules\n=======\n\n.. toctree::\n   :maxdepth: 1\n\n"
    + "".join(f"   api/{name}\n" for name in _modules),
)
