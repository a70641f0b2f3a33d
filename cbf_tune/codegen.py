"""Compile CasADi functions to C once, and reuse the shared library from a disk cache.

CasADi evaluates SX graphs in a virtual machine; generated C is 2–6 times
faster on the graphs here (the ES step, the beamline models). This module
generates C with ``Function.generate``, compiles it with the system C compiler
into a content-addressed cache (the key hashes the serialized function, the
CasADi version and the flags), and loads it with ``casadi.external``. A second
process finds the library in the cache and pays no compile time.

Settings (environment):

``CBF_TUNE_JIT=0``
    never compile (everything runs in CasADi's virtual machine: identical
    formulas, results equal up to rounding).
``CBF_TUNE_CACHE=DIR``
    cache directory (default ``$XDG_CACHE_HOME/cbf_tune`` or ``~/.cache/cbf_tune``;
    a temporary directory if that is not writable).
``CC``
    the C compiler (default ``cc``, then ``gcc``).

Any failure (no compiler, a read-only disk, a compiler error) is logged and the
caller falls back to the virtual machine.
"""

from __future__ import annotations

import hashlib
import logging
import os
import shutil
import subprocess
import tempfile
from pathlib import Path
from typing import Any

log = logging.getLogger(__name__)

__all__ = ["cache_dir", "compile_function", "jit_enabled"]

#: Above this many SX instructions, -O1 compile time grows past several seconds: use -O0.
O1_LIMIT = 10_000


def jit_enabled() -> bool:
    """Compilation is on unless ``CBF_TUNE_JIT`` is 0/false/no."""
    return os.environ.get("CBF_TUNE_JIT", "1").lower() not in ("0", "false", "no")


def cache_dir() -> Path | None:
    """The cache directory (created), or None if no writable place exists."""
    env = os.environ.get("CBF_TUNE_CACHE")
    candidates = [Path(env)] if env else []
    xdg = os.environ.get("XDG_CACHE_HOME")
    candidates.append(Path(xdg) / "cbf_tune" if xdg else Path.home() / ".cache" / "cbf_tune")
    candidates.append(Path(tempfile.gettempdir()) / f"cbf_tune_cache_{os.getuid()}")
    for d in candidates:
        try:
            d.mkdir(parents=True, exist_ok=True)
            probe = d / f".probe{os.getpid()}"
            probe.write_text("")
            probe.unlink()
            return d
        except OSError:
            continue
    return None


def _compiler() -> str | None:
    for cand in (os.environ.get("CC"), "cc", "gcc"):
        if cand and shutil.which(cand):
            return cand
    return None


_LOADED: dict[str, Any] = {}


def compile_function(f: Any, *, flags: tuple[str, ...] | None = None) -> Any | None:
    """A compiled copy of CasADi Function ``f`` (same inputs/outputs), or None.

    Parameters
    ----------
    f : casadi.Function
    flags : tuple of str, optional
        Compiler optimization flags (default ``-O1``, or ``-O0`` for graphs above
        :data:`O1_LIMIT` instructions).
    """
    if not jit_enabled():
        return None
    import casadi as ca

    try:
        n_instr = f.n_instructions()
    except Exception:  # MX functions: count is not defined the same way
        n_instr = 0
    if flags is None:
        flags = ("-O1",) if n_instr <= O1_LIMIT else ("-O0",)
    try:
        blob = f.serialize()
    except Exception as exc:  # a function CasADi cannot serialize: compile every time
        log.debug("cannot serialize %s (%s)", f.name(), exc)
        blob = repr(f) + str(id(f))
    key = hashlib.sha256(
        (blob + "|" + ca.__version__ + "|" + " ".join(flags)).encode()
    ).hexdigest()[:20]
    name = f.name()
    hit = _LOADED.get(key)
    if hit is not None:
        return hit
    cdir = cache_dir()
    cc = _compiler()
    if cdir is None or cc is None:
        what = "C compiler" if cc is None else "writable cache directory"
        log.info("no %s: CasADi functions run in the virtual machine", what)
        return None
    so = cdir / f"{name}_{key}.so"
    try:
        if not so.exists():
            with tempfile.TemporaryDirectory(dir=cdir, prefix=".build_") as tmp:
                cg = ca.CodeGenerator(f"{name}.c", {"with_header": False})
                cg.add(f)
                c_file = cg.generate(tmp + os.sep)
                tmp_so = Path(tmp) / f"{name}.so"
                cmd = [cc, "-shared", "-fPIC", *flags, "-o", str(tmp_so), c_file, "-lm"]
                proc = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
                if proc.returncode != 0:
                    log.info("compiling %s failed: %s", name, proc.stderr[-500:])
                    return None
                os.replace(tmp_so, so)  # atomic: a concurrent process sees all or nothing
            log.debug("compiled %s (%d instructions, %s) into %s", name, n_instr, flags, so)
        fc = ca.external(name, str(so))
    except (OSError, RuntimeError, subprocess.SubprocessError) as exc:
        log.info("compiling %s failed (%s): it runs in the virtual machine", name, exc)
        return None
    _LOADED[key] = fc
    return fc
