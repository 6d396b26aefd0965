"""Canonical JSON and content hashes shared by every store.

A record's identity is the sha256 of its canonical JSON text, so the text must
not depend on how a caller happened to build the object:

- mappings: string keys only, emitted in sorted (code point) order;
- no insignificant whitespace (``separators=(",", ":")``), ASCII only;
- floats: finite only, written by Python's shortest round-trip ``repr`` (so
  ``json.loads`` gives back the identical double; ``-0.0`` stays ``-0.0``);
  NaN and infinities are rejected - an absent value is ``null``, and an
  unknown numerical claim says so explicitly (paper, "Stores and Lifetimes");
- tuples become lists; sets are rejected (they have no order);
- ``enum.Enum`` members become their value; numpy scalars become Python
  scalars; numpy (or jax) arrays become ``{"__ndarray__": {dtype, shape,
  data}}`` (see ``encode_array``), which round-trips exactly for bool, int and
  float dtypes (a float32 value is exactly representable as a double).

This module has no I/O and no jax dependency.
"""

from __future__ import annotations

import enum
import hashlib
import json
import math
from collections.abc import Mapping
from typing import Any

import numpy as np

__all__ = [
    "CanonicalJSONError",
    "normalize",
    "canonical_json",
    "sha256_hex",
    "content_hash",
    "encode_array",
    "decode_array",
    "is_encoded_array",
]

ARRAY_TAG = "__ndarray__"
_ARRAY_KINDS = "biuf"  # bool, signed int, unsigned int, float


class CanonicalJSONError(ValueError):
    """The object cannot be written as canonical JSON (the path says where)."""


def encode_array(a: Any) -> dict:
    """``{"__ndarray__": {"dtype", "shape", "data"}}`` for a bool/int/float array.

    ``data`` is the row-major nested list; the dtype name is numpy's
    (``"float32"``, ``"int64"``, ...). Non-finite floats are rejected.
    """
    arr = np.asarray(a)
    if arr.dtype.kind not in _ARRAY_KINDS:
        raise CanonicalJSONError(
            f"array dtype {arr.dtype} is not bool/int/float; store it as a blob"
        )
    if arr.dtype.kind == "f" and not np.all(np.isfinite(arr)):
        raise CanonicalJSONError("array contains NaN or inf; canonical JSON needs finite values")
    return {
        ARRAY_TAG: {
            "dtype": arr.dtype.name,
            "shape": list(arr.shape),
            "data": arr.tolist(),
        }
    }


def is_encoded_array(obj: Any) -> bool:
    return isinstance(obj, Mapping) and set(obj.keys()) == {ARRAY_TAG}


def decode_array(obj: Mapping) -> np.ndarray:
    """Inverse of ``encode_array`` (dtype and shape restored exactly)."""
    if not is_encoded_array(obj):
        raise CanonicalJSONError(f"not an encoded array: keys {sorted(obj)}")
    spec = obj[ARRAY_TAG]
    dtype = np.dtype(spec["dtype"])
    shape = tuple(int(s) for s in spec["shape"])
    arr = np.asarray(spec["data"], dtype=dtype)
    if arr.shape != shape:
        arr = arr.reshape(shape)
    return arr


def normalize(obj: Any, _path: str = "$") -> Any:
    """The plain JSON tree (dict/list/str/int/float/bool/None) for ``obj``."""
    if obj is None or isinstance(obj, bool | str):
        return obj
    if isinstance(obj, enum.Enum):
        return normalize(obj.value, _path)
    if isinstance(obj, int):
        return int(obj)
    if isinstance(obj, float):
        if not math.isfinite(obj):
            raise CanonicalJSONError(f"{_path}: non-finite float {obj!r}; use null or an explicit unknown")
        return float(obj)
    if isinstance(obj, np.generic):
        if obj.dtype.kind == "b":
            return bool(obj)
        if obj.dtype.kind in "iu":
            return int(obj)
        if obj.dtype.kind == "f":
            return normalize(float(obj), _path)
        if obj.dtype.kind in "US":
            return str(obj)
        raise CanonicalJSONError(f"{_path}: numpy scalar of dtype {obj.dtype} is not JSON")
    if isinstance(obj, Mapping):
        out = {}
        for k, v in obj.items():
            if not isinstance(k, str):
                raise CanonicalJSONError(f"{_path}: mapping key {k!r} is not a string")
            t = type(v)  # plain scalars inline (what the recursion returns for them), the rest recursively
            if v is None or t is str or t is bool or t is int or (t is float and math.isfinite(v)):
                out[k] = v
            else:
                out[k] = normalize(v, f"{_path}.{k}")
        return out
    if isinstance(obj, list | tuple):
        out_l = []
        for i, v in enumerate(obj):
            t = type(v)
            if v is None or t is str or t is bool or t is int or (t is float and math.isfinite(v)):
                out_l.append(v)
            else:
                out_l.append(normalize(v, f"{_path}[{i}]"))
        return out_l
    if isinstance(obj, set | frozenset):
        raise CanonicalJSONError(f"{_path}: sets have no canonical order; pass a sorted list")
    if isinstance(obj, np.ndarray) or hasattr(obj, "__array__"):
        try:
            return encode_array(obj)
        except CanonicalJSONError as e:
            raise CanonicalJSONError(f"{_path}: {e}") from None
    raise CanonicalJSONError(f"{_path}: {type(obj).__name__} is not JSON-serialisable")


def canonical_json(obj: Any) -> str:
    """Canonical JSON text of ``obj`` (see the module docstring)."""
    return json.dumps(
        normalize(obj),
        sort_keys=True,
        separators=(",", ":"),
        ensure_ascii=True,
        allow_nan=False,
    )


def sha256_hex(data: bytes | str) -> str:
    if isinstance(data, str):
        data = data.encode("utf-8")
    return hashlib.sha256(data).hexdigest()


def content_hash(obj: Any) -> str:
    """sha256 (hex) of the canonical JSON of ``obj``."""
    return sha256_hex(canonical_json(obj))
