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

The checksum is CRC-32 (:func:`zlib.crc32`, the check of zip, PNG and Ethernet) over
that content: it detects every error confined to 4 consecutive bytes (so every
single-byte flip) and misses a random larger corruption with probability 2⁻³², at about
1 GB/s, the arrays hashed in place. It guards against damage, not against tampering
(anyone can recompute it).
"""

from __future__ import annotations

import json
import os
import zlib
from typing import Any

import numpy as np

from ..errors import RecordError
from .schema import READABLE_VERSIONS, SCHEMA, STEP_ARRAYS

__all__ = ["CHECKSUM_ATTR", "check_dataset", "content_digest"]

CHECKSUM_ATTR = "checksum"
_ALGO = "crc32"


class _CRC32:
    """zlib's CRC-32 with hashlib's ``update``/``hexdigest`` interface."""

    def __init__(self) -> None:
        self.value = 0

    def update(self, data: bytes | memoryview) -> None:
        self.value = zlib.crc32(data, self.value)

    def hexdigest(self) -> str:
        return f"{self.value:08x}"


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
        arr = np.asarray(value)
        return b"a" + json.dumps([arr.shape, arr.dtype.str, arr.tolist()], default=str).encode()
    return b"r" + repr(value).encode("utf-8")


def _put_array(h: Any, arr: np.ndarray) -> None:
    """Shape, kind and values of an array, independent of its byte order and string type;
    numeric arrays are hashed in place (no copy when already contiguous little-endian)."""
    h.update(json.dumps(list(arr.shape)).encode())
    if arr.dtype.kind in "OUS":  # names (coordinates): as text
        h.update(b"U" + json.dumps([str(x) for x in arr.ravel()]).encode("utf-8"))
        return
    if arr.dtype.kind == "b":
        arr = arr.view(np.uint8) if arr.flags.c_contiguous else arr.astype(np.uint8)
    dt = arr.dtype.newbyteorder("<")
    h.update(dt.str.encode())
    h.update(memoryview(np.ascontiguousarray(arr, dtype=dt)).cast("B"))


def content_digest(ds: Any) -> str:
    """The checksum of an ``xarray.Dataset``'s content (every attribute but the checksum)."""
    h = _CRC32()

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
        _put_array(h, np.asarray(var.values))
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
        # capped came later within version 2: a record without it has all False
        if spec.optional or (name == "nonfinite" and version < 2) or name == "capped":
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
