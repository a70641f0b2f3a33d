"""The package's layers: every import runs down (docs/architecture.md), and the library
imports without the studies."""

import ast
import pathlib
import subprocess
import sys

import pytest

import cbf_tune

#: Bottom to top; a module may import its own layer and those below it (lazily too).
LAYERS = (
    {"errors", "_version", "_lazy", "validation", "signals", "files", "codegen"},
    {"filters"},
    {"core"},
    {"plant_api"},
    {"lattice"},  # beamline plants built from element lists (on the plant contract)
    {"runs"},
    {"design"},
    {"epics"},
    {"sweep", "teach", "xopt", "badger"},
    {"cli", "__init__"},
)
ROOT = pathlib.Path(cbf_tune.__file__).parent
#: Upward imports known and not yet removed: (module, layer it imports). The epics
#: commands call the CLI's validation pass (cli/checks.py) inside their functions; moving
#: epics/cli.py's commands into cli/ (as cbf-tune design's were) removes them.
KNOWN_UPWARD = {("epics/cli.py", "cli"), ("epics/ioc.py", "cli")}


def _layer(part: str) -> int:
    for i, names in enumerate(LAYERS):
        if part in names:
            return i
    raise AssertionError(f"cbf_tune.{part} is in no layer of LAYERS: add it")


def _imports(path: pathlib.Path):
    """(line, top-level part of cbf_tune imported) of every import in ``path``."""
    rel = path.relative_to(ROOT).with_suffix("").parts
    pkg = list(rel[:-1])  # the package the module is in (an __init__: the package itself)
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.ImportFrom) and node.level:
            base = pkg[: len(pkg) - node.level + 1]
            parts = base + (node.module.split(".") if node.module else [])
            if not parts:  # "from . import x" at the top: x names the part
                parts = [node.names[0].name]
        elif isinstance(node, ast.ImportFrom) and (node.module or "").startswith("cbf_tune."):
            parts = node.module.split(".")[1:]
        elif isinstance(node, ast.Import):
            names = [a.name for a in node.names if a.name.startswith("cbf_tune.")]
            if not names:
                continue
            parts = names[0].split(".")[1:]
        else:
            continue
        yield node.lineno, parts[0]


def test_no_import_runs_up_a_layer():
    upward = []
    for path in sorted(ROOT.rglob("*.py")):
        rel = path.relative_to(ROOT).parts
        me = rel[0].removesuffix(".py")
        for line, part in _imports(path):
            if part in ("plants", "comparisons"):  # installed beside the library, not in it
                upward.append(f"{path.relative_to(ROOT)}:{line} imports cbf_tune.{part}")
            elif (
                _layer(part) > _layer(me)
                and (str(path.relative_to(ROOT)), part) not in KNOWN_UPWARD
            ):
                upward.append(f"{path.relative_to(ROOT)}:{line} ({me}) imports cbf_tune.{part}")
    assert not upward, "imports that run up a layer:\n" + "\n".join(upward)


@pytest.mark.integration  # a fresh interpreter (about a second of imports)
def test_the_library_and_its_cli_import_without_the_studies():
    code = (
        "import importlib, sys\n"
        "for name in ('cbf_tune', 'cbf_tune.cli.main', 'cbf_tune.runs.loop',\n"
        "             'cbf_tune.epics.tuner', 'cbf_tune.sweep.engine', 'cbf_tune.design'):\n"
        "    importlib.import_module(name)\n"
        "print(sorted(k for k in sys.modules if k.startswith('cbf_tune.comparisons')))\n"
        "cli = importlib.import_module('cbf_tune.cli.main')\n"
        "sub = next(a for a in cli.build_parser()._actions if a.dest == 'command')\n"
        "print('reproduce' in sub.choices)\n"  # the studies' command, through the registry
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["[]", "True"], out.stdout


def test_every_relative_import_names_a_module_that_exists():
    """Also the imports inside functions (which run only when a command does): a module
    moved to another package keeps no import of its old neighbours."""
    import importlib.util

    missing = []
    for path in sorted(ROOT.rglob("*.py")):
        rel = path.relative_to(ROOT).with_suffix("").parts
        package = ".".join(("cbf_tune", *rel[:-1]))
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, ast.ImportFrom) and node.level and node.module:
                name = "." * node.level + node.module
                if not _module_exists(importlib.util.resolve_name(name, package)):
                    missing.append(f"{path.relative_to(ROOT)}:{node.lineno} from {name}")
    assert not missing, "relative imports of modules that do not exist:\n" + "\n".join(missing)


def _module_exists(name: str) -> bool:
    """Whether module ``name`` exists, found without importing it or its packages (a
    package such as ``cbf_tune.badger`` refuses to import without its optional extra)."""
    import importlib.util

    parts = name.split(".")
    if parts[0] != "cbf_tune":
        return importlib.util.find_spec(name) is not None
    import cbf_tune.comparisons
    import cbf_tune.plants

    mapped = {  # installed as cbf_tune.plants / .comparisons from top-level folders
        "cbf_tune.plants": pathlib.Path(cbf_tune.plants.__file__).parent,
        "cbf_tune.comparisons": pathlib.Path(cbf_tune.comparisons.__file__).parent,
    }
    dirs = [str(ROOT)]
    for i, part in enumerate(parts[1:], start=1):
        sub = ".".join(parts[: i + 1])
        if sub in mapped:
            dirs = [str(mapped[sub])]
            continue
        found = [pathlib.Path(d) / part for d in dirs if (pathlib.Path(d) / part).is_dir()]
        if i == len(parts) - 1:
            return bool(found) or any((pathlib.Path(d) / f"{part}.py").is_file() for d in dirs)
        if not found:
            return False
        dirs = [str(f) for f in found]
    return True
