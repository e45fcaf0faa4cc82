"""One table's rows of a tick, kept column by column (:class:`ColumnRows`).

The loop has its zones' values as columns already (numpy arrays, one value per zone); a list of
one dict per zone and column costs a 10,000-zone tick more than it takes to store it (the dicts
are built, JSON-encoded for the spool, taken apart again for COPY, then freed). A
:class:`ColumnRows` keeps the columns - Python lists, holding the very values the dicts would
hold - and the store, the spool and the loop read and set whole columns (:func:`column`,
:func:`assign`). Anything else that iterates or indexes the rows gets the dicts, made once, and
from then on the object holds those dicts (so a row changed in place stays changed).

Every function here takes a plain list of row dicts as well (tests and tools build those).
"""

from __future__ import annotations

from itertools import repeat
from collections.abc import Iterator, Sequence
from typing import Any

_MISSING = object()


class ColumnRows(Sequence):
    """Rows as columns of equal length (name -> list of values, in the table's key order)."""

    __slots__ = ("_cols", "_rows", "_n", "_json", "_arrays")

    def __init__(self, columns: dict[str, list]):
        lengths = {len(v) for v in columns.values()}
        if len(lengths) > 1:
            raise ValueError(f"ColumnRows: columns of different lengths {sorted(lengths)}")
        self._cols: dict[str, list] | None = {k: list(v) for k, v in columns.items()}
        self._rows: list[dict] | None = None
        self._n = lengths.pop() if lengths else 0
        # JSON columns' texts, one per row, as the store's COPY formatting made them: the spool
        # writes those same bytes (orjson.Fragment) instead of encoding the values again.
        self._json: dict[str, list[bytes]] = {}
        # Columns of equal-length number lists that the loop made from a 2-D array (``tolist``):
        # that array, for the store to pack at once (service.store.vectors) instead of reading the lists.
        self._arrays: dict[str, Any] = {}

    @property
    def columns(self) -> dict[str, list] | None:
        """The columns while the rows are still kept as columns (None once they are dicts)."""
        return self._cols

    def rows(self) -> list[dict]:
        """The rows as dicts, made once; from then on this object holds them."""
        if self._rows is None:
            keys = tuple(self._cols)
            self._rows = list(map(dict, map(zip, repeat(keys), zip(*self._cols.values())))) if keys else [
                {} for _ in range(self._n)]
            self._cols = None
            self._json = {}
            self._arrays = {}
        return self._rows

    def __len__(self) -> int:
        return self._n if self._rows is None else len(self._rows)

    def __iter__(self) -> Iterator[dict]:
        return iter(self.rows())

    def __getitem__(self, k):
        if isinstance(k, slice) and self._cols is not None:
            return ColumnRows({c: v[k] for c, v in self._cols.items()})
        return self.rows()[k]

    def __repr__(self) -> str:
        kept = "columns" if self._cols is not None else "dicts"
        return f"ColumnRows({len(self)} rows as {kept})"

    def json_texts(self, name: str) -> list[bytes] | None:
        """The JSON texts of a column kept by :meth:`keep_json_texts` (None if none are)."""
        return self._json.get(name) if self._cols is not None else None

    def keep_json_texts(self, name: str, texts: list[bytes]) -> None:
        """Keep each row's JSON text of column ``name`` (until the column is assigned)."""
        if self._cols is not None:
            self._json[name] = texts

    def array(self, name: str):
        """The 2-D array a column's lists were made from, kept by :meth:`keep_array` (else None)."""
        return self._arrays.get(name) if self._cols is not None else None

    def keep_array(self, name: str, array) -> None:
        """Keep the array (one row per row) whose ``tolist()`` column ``name`` is (until it is assigned)."""
        if self._cols is not None:
            if len(array) != self._n:
                raise ValueError(f"ColumnRows: an array of {len(array)} rows for a column of {self._n}")
            self._arrays[name] = array

    def spool_form(self) -> dict | list:
        """What the spool writes: ``{"columns": ...}`` (a column whose JSON texts are kept, as those
        bytes: the same document), or the dicts once there are dicts."""
        if self._cols is None:
            return self._rows
        if not self._json:
            return {"columns": self._cols}
        import orjson

        return {"columns": {k: list(map(orjson.Fragment, self._json[k])) if k in self._json else v
                            for k, v in self._cols.items()}}


def column(rows: Sequence[dict], name: str, default: Any = _MISSING) -> list:
    """One column's values, in row order (``default`` where a row lacks it; KeyError without one)."""
    cols = rows.columns if isinstance(rows, ColumnRows) else None
    if cols is not None:
        if name in cols:
            return cols[name]
        if default is _MISSING:
            raise KeyError(name)
        return [default] * len(rows)
    if default is _MISSING:
        return [r[name] for r in rows]
    return [r.get(name, default) for r in rows]


def assign(rows: Sequence[dict], name: str, values: Any, *, each: bool = True) -> None:
    """Set one column: ``values`` a sequence (one per row), or with ``each=False`` one value for all."""
    cols = rows.columns if isinstance(rows, ColumnRows) else None
    if cols is not None:
        cols[name] = list(values) if each else [values] * len(rows)
        rows._json.pop(name, None)  # the kept texts were of the old values
        rows._arrays.pop(name, None)  # and so was the kept array
        return
    if each:
        for r, v in zip(rows, values, strict=True):
            r[name] = v
    else:
        for r in rows:
            r[name] = values
