"""The local spool: every tick's rows are appended here (fsync'd) before anything is written to
the BMS, then drained into the store in order. While the store is unreachable the spool grows;
when it returns, the entries are replayed in order, exactly once (every insert is idempotent on
its natural key, so a drain interrupted half-way and repeated inserts nothing twice).

File format: JSON lines. ``{"k": "batch", "t": tick, "b": TickBatch}`` (a table of the loop's as
``{"columns": {name: [values]}}``, service.store.columns; a list of row objects otherwise) then, once the BMS
write returned, ``{"k": "confirm", "t": tick, "written": [...], "failed": {...}}``. A batch
with no confirm (the process died between the two) is stored with its decisions marked
unconfirmed: nothing claims a write that may not have happened.
"""

from __future__ import annotations

import logging
import os
import threading
from datetime import datetime
from pathlib import Path
from typing import Callable

import orjson

from service.control.names import NOT_WRITTEN
from service.store.columns import ColumnRows
from service.store.db import TickBatch, mark_ahus_written, mark_decisions_written, mark_unconfirmed

log = logging.getLogger(__name__)

UNCONFIRMED = "unconfirmed: the process stopped before the BMS write returned"


class SpoolFull(RuntimeError):
    """The spool reached its size limit; new ticks cannot be kept until the store returns."""


DATETIME_KEYS = frozenset({"t", "tick_time", "next_tick_time", "started_at"})


def _revive_rows(rows: list[dict] | dict) -> list[dict] | ColumnRows:
    if isinstance(rows, dict):  # a table spooled as columns (service.store.columns)
        cols = rows["columns"]
        for k in DATETIME_KEYS.intersection(cols):
            cols[k] = [datetime.fromisoformat(v) if isinstance(v, str) else v for v in cols[k]]
        return ColumnRows(cols)
    for r in rows:
        for k in DATETIME_KEYS.intersection(r):
            if isinstance(r[k], str):
                r[k] = datetime.fromisoformat(r[k])
    return rows


def _spool_form(obj):
    if isinstance(obj, ColumnRows):
        return obj.spool_form()
    raise TypeError(f"the spool cannot encode {type(obj).__name__}")


def _encode(obj: dict) -> bytes:
    # orjson writes naive datetimes as ISO 8601; the known datetime keys are parsed back on read.
    return orjson.dumps(obj, default=_spool_form, option=orjson.OPT_SERIALIZE_NUMPY) + b"\n"


class Spool:
    def __init__(self, path: Path, *, max_bytes: int = 512 * 1024 * 1024, warn_fraction: float = 0.8):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.max_bytes = max_bytes
        self.warn_fraction = warn_fraction
        self._lock = threading.Lock()
        self._fh = open(self.path, "ab")

    # ---------------------------------------------------------------- append
    def size_bytes(self) -> int:
        return self.path.stat().st_size if self.path.exists() else 0

    @property
    def filling(self) -> bool:
        return self.size_bytes() >= self.warn_fraction * self.max_bytes

    def _append(self, record: dict) -> None:
        data = _encode(record)
        with self._lock:
            if self._fh.tell() + len(data) > self.max_bytes and record["k"] == "batch":
                raise SpoolFull(f"spool {self.path} is full ({self.max_bytes} bytes)")
            self._fh.write(data)
            self._fh.flush()
            os.fsync(self._fh.fileno())

    def append_batch(self, batch: TickBatch) -> None:
        self._append({"k": "batch", "t": batch.tick["tick_time"], "b": batch.__dict__})

    def confirm(self, tick_time: datetime, written: list[str], failed: dict[str, str], *,
                ahu_written: list[str] | None = None, ahu_failed: dict[str, str] | None = None) -> None:
        record = {"k": "confirm", "t": tick_time, "written": written, "failed": failed}
        if ahu_written is not None or ahu_failed is not None:  # a site with air handlers: their SAT writes
            record.update(ahu_written=list(ahu_written or ()), ahu_failed=dict(ahu_failed or {}))
        self._append(record)

    # ---------------------------------------------------------------- drain
    def entries(self) -> list[TickBatch]:
        """Batches in spool order with their confirmations merged in."""
        batches: list[TickBatch] = []
        by_tick: dict[datetime, TickBatch] = {}
        confirmed: set[datetime] = set()
        with self._lock, open(self.path, "rb") as fh:
            for line_no, line in enumerate(fh, 1):
                if not line.endswith(b"\n"):
                    log.warning("spool %s: ignoring a torn last line (%d bytes)", self.path, len(line))
                    break
                try:
                    rec = orjson.loads(line)
                except orjson.JSONDecodeError:
                    log.error("spool %s: line %d is corrupt; skipped", self.path, line_no)
                    continue
                t = datetime.fromisoformat(rec["t"])
                if rec["k"] == "batch":
                    raw = rec["b"]
                    b = TickBatch(tick=_revive_rows([raw["tick"]])[0], observations=_revive_rows(raw["observations"]),
                                  decisions=_revive_rows(raw["decisions"]), transitions=_revive_rows(raw["transitions"]),
                                  shadow_decisions=_revive_rows(raw.get("shadow_decisions", [])),
                                  ahu_observations=_revive_rows(raw.get("ahu_observations", [])),
                                  ahu_decisions=_revive_rows(raw.get("ahu_decisions", [])))
                    batches.append(b)
                    by_tick[t] = b
                elif rec["k"] == "confirm" and t in by_tick:
                    confirmed.add(t)
                    mark_decisions_written(by_tick[t].decisions, rec["written"], rec["failed"])
                    if "ahu_written" in rec:
                        mark_ahus_written(by_tick[t].ahu_decisions, rec["ahu_written"], rec["ahu_failed"])
        for b in batches:
            if b.tick["tick_time"] not in confirmed:
                mark_unconfirmed(b.decisions, NOT_WRITTEN, UNCONFIRMED)
                mark_unconfirmed(b.ahu_decisions, NOT_WRITTEN, UNCONFIRMED)
        return batches

    def pending_ticks(self) -> int:
        if self.size_bytes() == 0:
            return 0
        return len(self.entries())

    def drain(self, write: Callable[[TickBatch], None]) -> int:
        """Write every spooled batch through ``write`` in order; truncate once all are stored.

        Raises whatever ``write`` raises (the store is still down): the spool stays as it is."""
        if self.size_bytes() == 0:
            return 0
        batches = self.entries()
        for b in batches:
            write(b)
        self.truncate()
        return len(batches)

    def truncate(self) -> None:
        """Everything spooled is in the store now."""
        with self._lock:
            self._fh.truncate(0)
            self._fh.seek(0)
            os.fsync(self._fh.fileno())

    def close(self) -> None:
        with self._lock:
            self._fh.close()
