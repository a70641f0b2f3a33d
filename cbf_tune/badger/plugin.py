r"""Install the ``cbf_tune_steering`` environment plugin; launch Badger with Safe ES.

``python -m cbf_tune.badger install --root DIR`` writes
``DIR/environments/cbf_tune_steering/`` (``__init__.py``, ``configs.yaml``,
``README.md``); point Badger's ``BADGER_PLUGIN_ROOT`` at ``DIR`` (``badger config``).
``python -m cbf_tune.badger gui`` registers ``cbf_tune_safe_es`` and starts Badger's GUI
(any further arguments go to ``badger``).
"""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Sequence
from pathlib import Path

__all__ = ["ENV_NAME", "install_plugin", "main"]

log = logging.getLogger(__name__)

#: The environment's name in Badger.
ENV_NAME = "cbf_tune_steering"

_INIT = '''"""cbf_tune's steering soft IOC as a Badger environment (installed by cbf_tune.badger).

Importing it registers Safe ES (cbf_tune_safe_es) with Xopt's generators.
"""

from cbf_tune.badger.environment import SteeringEnvironment as Environment

__all__ = ["Environment"]
'''

_CONFIGS = f"""---
name: {ENV_NAME}
description: "cbf_tune: the LEBT steering soft IOC (cbf-tune ioc steering) through cbf_tune's
  machine safety layer (checked writes, put completion, readbacks, fresh readings, alarms)"
version: "1.0"
dependencies:
  - cbf-tune[badger]
"""

_README = f"""# {ENV_NAME}

The steering soft IOC of cbf_tune (`cbf-tune ioc steering`, over CA or `--protocol pva`)
as a Badger environment. Variables: TBSM402P01, TBSM502P01, TBSM602P01 (bounds from the
machine config, default cbf_tune/epics/examples/steering.toml); observables I_b, I_c [mA]
and h. Every setting is checked (bounds, max_step) before it is written, written with put
completion and read back; readings are fresh (IOC timestamps) and alarm-checked.

Parameters: `config` (machine TOML), `protocol` ("", "ca", "pva"), `machine` (overrides of
[machine] keys). Algorithm: `cbf_tune_safe_es` (start Badger with
`python -m cbf_tune.badger gui`, so that it is registered before the GUI lists them).
"""


def install_plugin(root: str | Path, *, overwrite: bool = True) -> Path:
    """Write the ``cbf_tune_steering`` environment plugin under ``root``; its folder.

    ``root`` is Badger's plugin root (``BADGER_PLUGIN_ROOT``): the plugin goes to
    ``root/environments/cbf_tune_steering/``. The files only import
    :mod:`cbf_tune.badger.environment`, so the installed cbf_tune is the one used.
    """
    root = Path(root)
    folder = root / "environments" / ENV_NAME
    if folder.exists() and not overwrite:
        return folder
    folder.mkdir(parents=True, exist_ok=True)
    for pkg in (root, root / "environments"):
        init = pkg / "__init__.py"
        if not init.exists():
            init.write_text("")
    (folder / "__init__.py").write_text(_INIT)
    (folder / "configs.yaml").write_text(_CONFIGS)
    (folder / "README.md").write_text(_README)
    log.info("installed the Badger environment %s in %s", ENV_NAME, folder)
    return folder


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m cbf_tune.badger {install,gui}`` (module docstring)."""
    args = list(sys.argv[1:] if argv is None else argv)
    p = argparse.ArgumentParser(
        prog="python -m cbf_tune.badger",
        description="Safe ES in Badger: install the steering environment plugin, or start "
        "Badger with cbf_tune_safe_es registered.",
    )
    sub = p.add_subparsers(dest="cmd", required=True)
    ins = sub.add_parser("install", help="write the cbf_tune_steering environment plugin")
    ins.add_argument("--root", required=True, help="Badger's plugin root (BADGER_PLUGIN_ROOT)")
    sub.add_parser(
        "gui", help="start Badger (badger -g) with Safe ES registered; more args go to badger"
    )
    ns, rest = p.parse_known_args(args)
    if ns.cmd == "install":
        if rest:
            p.error(f"unrecognized arguments: {' '.join(rest)}")
        print(install_plugin(ns.root))
        return 0
    from badger.__main__ import main as badger_main

    from .. import xopt  # noqa: F401 - registers cbf_tune_safe_es before Badger lists them

    sys.argv = ["badger", *(rest or ["-g"])]
    badger_main()
    return 0
