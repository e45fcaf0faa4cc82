"""The transitions' vector columns (``FLOAT_VECTOR``: flat lists of numbers) as PostgreSQL stores
them from migration 0006: ``bytea``, the numbers' IEEE 754 float64 one after another, big-endian
(each element exactly what ``float8send`` writes; 8 bytes a number, no header).

Why not ``json`` or ``float8[]``: the server's CPU for one transition row of the loop (23-number
states, binary COPY, 0006's indexes; ``bench/vector_layouts.py``, min (median) of 7 rounds,
``docs/bench/ingest-s8/vector_layouts.json``) is 8.8 (10.5) us as json (the text is lexed and
validated), 8.5 (10.3) us as float8[] (array_recv calls float8recv per element, and the binary
array is 12 bytes a number: larger than these numbers' JSON text), 8.5 (9.0) us as real[] (which
rounds every value to float32), 6.5 (8.3) us as packed float64 (a copy). The values read back bit
for bit.

A vector with None elements (the loop writes none: its states and actions are finite) stores NaN
there and reads back NaN (the export, the only numeric reader, made NaN of a JSON null anyway).
SQLite keeps JSON (service.store.models.FloatVectorType).
"""

from __future__ import annotations

import math
import struct
from functools import lru_cache


class VectorError(ValueError):
    """A value that is not a flat list of numbers (nothing else goes into a vector column)."""


@lru_cache(maxsize=64)
def _layout(n: int) -> struct.Struct:
    return struct.Struct(f">{n}d")


def pack(value) -> bytes | None:
    """One flat list of numbers as the column's bytes (None stays NULL; None elements: NaN)."""
    if value is None:
        return None
    items = [math.nan if x is None else x for x in value]
    for x in items:
        if not isinstance(x, (int, float)):
            raise VectorError(f"a float vector holds {x!r}: only numbers (or None) are stored")
    return _layout(len(items)).pack(*items)


def pack_column(values: list) -> list[bytes | None]:
    """:func:`pack` of every value of a column: vectors of one length (the loop's) by numpy for the
    whole column at once, cut per row; anything else (ragged, None, not numbers) value by value."""
    import numpy as np

    n = len(values)
    if n:
        try:
            arr = np.asarray(values)
        except (TypeError, ValueError):  # ragged
            arr = None
        # Only plain numbers take this path: with a None element numpy makes an object array,
        # with a string a str one (as a float array it would turn them into NaN and numbers).
        if arr is not None and arr.ndim == 2 and arr.dtype.kind in "fiu":
            return pack_array(arr)
    return list(map(pack, values))


def pack_array(arr) -> list[bytes]:
    """:func:`pack` of each row of a 2-D numeric array (what the loop's number lists were made from)."""
    import numpy as np

    arr = np.asarray(arr)
    if arr.ndim != 2 or arr.dtype.kind not in "fiu":
        raise VectorError(f"a vector column's array must be 2-D numbers, not {arr.dtype} of shape {arr.shape}")
    buf, w = arr.astype(">f8").tobytes(), arr.shape[1] * 8
    return [buf[i:i + w] for i in range(0, len(buf), w)] if w else [b""] * len(arr)


def unpack(data) -> list[float] | None:
    """The column's bytes as the list of floats (a json value from a store before 0006: as it is)."""
    if data is None or isinstance(data, list):
        return data
    data = bytes(data)
    if len(data) % 8:
        raise VectorError(f"a float vector of {len(data)} bytes (not a multiple of 8)")
    return list(_layout(len(data) // 8).unpack(data))
