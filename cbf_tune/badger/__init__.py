r"""Safe ES inside Badger (1.6): the generator, an environment plugin, a launcher.

Needs the ``[badger]`` extra (Badger pulls in Xopt and torch: install a CPU torch first)::

    pip install torch==2.13.0 && pip install "cbf-tune[badger]"

How Badger 1.6 finds its pieces, and what this package does for each:

* **Generators** are Xopt's: Badger lists the keys of ``xopt.generators.generators``
  (``badger.factory.list_generators``) and builds a routine's generator with
  ``xopt.generators.get_generator(name)``; it loads no generator plugins
  (``LOAD_LOCAL_ALGO = False``). Importing :mod:`cbf_tune.xopt` registers
  ``cbf_tune_safe_es`` there; this package imports it, so any process that imports
  ``cbf_tune.badger`` (the environment plugin does) offers Safe ES.
* **Environments** are plugins: a folder ``$BADGER_PLUGIN_ROOT/environments/NAME/`` with a
  ``configs.yaml`` and an ``__init__.py`` defining ``Environment``.
  :func:`install_plugin` writes ``cbf_tune_steering`` there
  (:class:`~cbf_tune.badger.environment.SteeringEnvironment`, the steering soft IOC
  through cbf_tune's machine safety layer).
* **The GUI** builds its list of algorithms when it starts, before any environment is
  loaded, so Safe ES must be registered first: ``python -m cbf_tune.badger gui`` (the
  documented patch point) imports :mod:`cbf_tune.xopt` and then runs Badger's own
  ``main`` (``badger -g``). ``python -m cbf_tune.badger install --root DIR`` installs the
  plugin.

A routine runs headless through ``badger.core.run_routine`` (no GUI, no Qt event loop):
``tests/test_badger.py`` builds one through Badger's own ``Routine`` with
``cbf_tune_safe_es``, the VOCS constraint and this environment, and runs it.
"""

from __future__ import annotations

try:
    import badger as _badger  # noqa: F401
except ImportError as exc:  # pragma: no cover - exercised only without the extra
    from ..errors import SolverNotFoundError

    raise SolverNotFoundError(
        "cbf_tune.badger needs Badger: pip install torch==2.13.0 && pip install "
        "'cbf-tune[badger]' (the CPU torch first, else pip takes a CUDA build of several GB)"
    ) from exc

from .. import xopt as _xopt  # noqa: F401 - registers cbf_tune_safe_es with Xopt
from .environment import SteeringEnvironment
from .plugin import ENV_NAME, install_plugin, main

__all__ = ["ENV_NAME", "SteeringEnvironment", "install_plugin", "main"]
