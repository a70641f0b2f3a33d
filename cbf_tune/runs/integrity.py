"""Integrity of a NetCDF run record: its format version, its variables, and a checksum.

:func:`content_digest` hashes what a record *means* — every variable's name, dimensions,
attributes and values, and every global attribute (config, meta, units, version) — not
the bytes of the HDF5 file, so the same digest is computed from the dataset before it is
written and from the dataset read back. :meth:`~cbf_tune.runs.records.RunResult.save`
stores it as the global attribute ``checksum``; :func:`check_dataset` (called by
``load``) refuses a record whose digest differs, whose ``format_version`` it cannot read,
or that lacks a variable of :data:`~cbf_tune.runs.schema.SCHEMA`. So a corrupted record
either fails to load with a :class:`~cbf_tune.errors.RecordError`, or loads with exactly
the content that was saved (a flipped byte in unused file space changes nothing).

The hash is BLAKE2b (160 bits, :mod:`hashlib`): a check against corruption, not a
signature against tampering (anyone can recompute it).
"""

from __future__ import annotations

import hashlib
import json
import os
from typing import Any

import numpy as np

from ..errors import RecordError
from .schema import READABLE_VERSIONS, SCHEMA, STEP_ARRAYS

__all__ = ["CHECKSUM_ATTR", "check_dataset", "content_digest"]

CHECKSUM_ATTR = "checksum"
_ALGO = "blake2b-160"


def _attr_bytes(value: Any) -> bytes:
    """A canonical encoding of an attribute value (the same before writing and after reading)."""
    if isinstance(value, str):
        return b"s" + value.encode("utf-8")
    if isinstance(value, bool | np.bool_):
        return b"b" + str(bool(value)).encode()
    if isinstance(value, int | np.integer):
        return b"i" + str(int(value)).encode()
    if isinstance(value, float | np.floating):
        return b"f" + repr(float(value)).encode()
    if isinstance(value, np.ndarray | list | tuple):
        return b"a" + _array_bytes(np.asarray(value))
    return b"r" + repr(value).encode("utf-8")


def _array_bytes(arr: np.ndarray) -> bytes:
    """Shape, kind and values of an array, independent of its byte order and string type."""
    head = json.dumps(list(arr.shape)).encode()
    if arr.dtype.kind in "OUS":  # names (coordinates): as text
        return head + b"U" + json.dumps([str(x) for x in arr.ravel()]).encode("utf-8")
    if arr.dtype.kind == "b":
        return head + b"b" + np.ascontiguousarray(arr, dtype=np.uint8).tobytes()
    dt = arr.dtype.newbyteorder("<")
    return head + dt.str.encode() + np.ascontiguousarray(arr, dtype=dt).tobytes()


def content_digest(ds: Any) -> str:
    """The checksum of an ``xarray.Dataset``'s content (every attribute but the checksum)."""
    h = hashlib.blake2b(digest_size=20)

    def put(b: bytes) -> None:
        h.update(len(b).to_bytes(8, "little"))
        h.update(b)

    for key in sorted(ds.attrs):
        if key != CHECKSUM_ATTR:
            put(key.encode("utf-8"))
            put(_attr_bytes(ds.attrs[key]))
    for name in sorted(str(v) for v in ds.variables):
        var = ds.variables[name]
        put(name.encode("utf-8"))
        put(json.dumps([str(d) for d in var.dims]).encode("utf-8"))
        for key in sorted(var.attrs):
            put(key.encode("utf-8"))
            put(_attr_bytes(var.attrs[key]))
        put(_array_bytes(np.asarray(var.values)))
    return f"{_ALGO}:{h.hexdigest()}"


def _version(ds: Any, path: str | os.PathLike) -> int:
    raw = ds.attrs.get("format_version")
    if raw is None:
        raise RecordError(
            f"{path} has no format_version attribute: it is not a complete cbf_tune record"
        )
    ok = isinstance(raw, int | np.integer) and not isinstance(raw, bool | np.bool_)
    if not ok or int(raw) not in READABLE_VERSIONS:
        newer = ok and int(raw) > max(READABLE_VERSIONS)
        raise RecordError(
            f"{path} has format_version {raw!r}; this cbf_tune reads versions "
            f"{', '.join(map(str, READABLE_VERSIONS))}"
            + ("; upgrade cbf_tune to read it" if newer else "; the record is damaged")
        )
    return int(raw)


def check_dataset(ds: Any, path: str | os.PathLike) -> int:
    """Check a record read back: format, version, variables and their dimensions, checksum.

    Returns the format version. Raises :class:`~cbf_tune.errors.RecordError` naming
    ``path`` and what is wrong.
    """
    if ds.attrs.get("format") != "cbf_tune run record":
        raise RecordError(f"{path} is not a cbf_tune run record (no 'format' attribute)")
    version = _version(ds, path)
    missing = []
    for name, spec in SCHEMA.items():
        if spec.optional or (name == "nonfinite" and version < 2):
            if name not in ds.variables:
                continue
        elif name not in ds.variables:
            missing.append(name)
            continue
        dims = ("step", *spec.dims) if spec.per_step else spec.dims
        if tuple(ds[name].dims) != dims:
            raise RecordError(
                f"{path}: variable {name!r} has dimensions {tuple(ds[name].dims)}, the schema "
                f"says {dims}: the record is damaged"
            )
    for coord in ("knob", "constraint"):
        if coord not in ds.variables:
            missing.append(coord)
    if missing:
        raise RecordError(
            f"{path} lacks the variable(s) {', '.join(missing)} of a run record "
            f"(variables: {', '.join(('t', *STEP_ARRAYS, 'theta_hat_final'))}): it is damaged "
            f"or incomplete"
        )
    if version >= 2:
        stored = ds.attrs.get(CHECKSUM_ATTR)
        if not isinstance(stored, str):
            raise RecordError(f"{path} has no checksum attribute: the record is damaged")
        if stored != content_digest(ds):
            raise RecordError(
                f"{path} fails its checksum: its content changed after it was written (a "
                f"damaged file or an edit); re-create it (cbf_tune.replay, or the run)"
            )
    return version
