"""msgpack with numpy arrays, byte-for-byte the format of openpi-client 0.1.2's ``msgpack_numpy``.

An array travels as the map ``{b"__ndarray__": True, b"data": raw bytes, b"dtype": dtype.str, b"shape":
shape}`` and a numpy scalar as ``{b"__npgeneric__": True, b"data": value, b"dtype": dtype.str}``. Object,
void and complex dtypes are refused (openpi falls back to nothing that could run code, and neither do we).
This is *not* the format of the ``msgpack-numpy`` PyPI package, so it is re-implemented here rather than
imported; ``tests/serving/test_msgpack_numpy.py`` checks it against openpi-client's own packer.

Arrays come back read-only views of the received bytes (no copy); copy before writing into one.
"""

from __future__ import annotations

import functools
from typing import Any

import msgpack
import numpy as np

_REFUSED_KINDS = ("V", "O", "c")


def pack_array(obj: Any) -> Any:
    """msgpack ``default`` hook: numpy arrays and scalars to openpi's maps; anything else unchanged."""
    if isinstance(obj, (np.ndarray, np.generic)) and obj.dtype.kind in _REFUSED_KINDS:
        raise ValueError(f"Unsupported dtype: {obj.dtype}")
    if isinstance(obj, np.ndarray):
        return {
            b"__ndarray__": True,
            b"data": obj.tobytes(),
            b"dtype": obj.dtype.str,
            b"shape": obj.shape,
        }
    if isinstance(obj, np.generic):
        return {b"__npgeneric__": True, b"data": obj.item(), b"dtype": obj.dtype.str}
    return obj


def unpack_array(obj: dict) -> Any:
    """msgpack ``object_hook``: openpi's array and scalar maps back to numpy; other maps unchanged.

    A map whose data does not fit its dtype and shape raises ``ValueError`` or ``TypeError`` (from numpy);
    the server turns either into a ``malformed_message`` error reply.
    """
    if b"__ndarray__" in obj:
        dtype = np.dtype(obj[b"dtype"])
        if dtype.kind in _REFUSED_KINDS:
            raise ValueError(f"Unsupported dtype: {dtype}")
        return np.ndarray(buffer=obj[b"data"], dtype=dtype, shape=obj[b"shape"])
    if b"__npgeneric__" in obj:
        return np.dtype(obj[b"dtype"]).type(obj[b"data"])
    return obj


Packer = functools.partial(msgpack.Packer, default=pack_array)
packb = functools.partial(msgpack.packb, default=pack_array)
Unpacker = functools.partial(msgpack.Unpacker, object_hook=unpack_array)
unpackb = functools.partial(msgpack.unpackb, object_hook=unpack_array)
