"""Engine, Alembic upgrade, and the batched, idempotent writes of one tick.

Every row a tick writes has a natural key (site, zone, tick time), and every insert is
``ON CONFLICT DO NOTHING`` on it: a retried or replayed tick never duplicates anything.
One transaction per tick: on PostgreSQL one binary COPY per table, on SQLite one ``executemany`` per table.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from datetime import datetime
import heapq
import io
import json
import os
import socket
import threading
import time
from contextlib import contextmanager
from importlib import resources
from operator import itemgetter
from pathlib import Path
from typing import Any, Callable, Iterable, Sequence

from alembic import command
from alembic.config import Config
from sqlalchemy import (JSON, Boolean, DateTime, Engine, Float, Integer, String, Text, bindparam, create_engine, event, func,
                        literal, select, text)
from sqlalchemy.dialects import postgresql, sqlite
from sqlalchemy.orm import Session, sessionmaker

from service.site import SiteConfig
from service.store import partitions
from service.store.columns import ColumnRows, assign, column
from service.store import vectors
from service.store.models import (
    AhuDecision,
    AhuObservation,
    Base,
    Decision,
    FloatVectorType,
    Observation,
    Override,
    ShadowDecision,
    Site,
    Tick,
    Transition,
    Zone,
)


class StoreError(RuntimeError):
    """The store is unusable for this request (schema missing, conflicting run, ...)."""


STATEMENT_DEADLINE_S = 30.0  # a PostgreSQL call that takes longer is cut off client-side
UNAVAILABLE_BACKOFF_S = 5.0  # after a connection failure, calls fail at once for this long


def _shutdown_socket(dbapi_conn) -> None:
    """Cut a hung PostgreSQL connection from another thread: the blocked call then fails fast
    (a peer that accepts TCP but never answers would otherwise block a tick forever)."""
    try:
        fd = dbapi_conn.pgconn.socket
        sock = socket.socket(fileno=os.dup(fd))
        try:
            sock.shutdown(socket.SHUT_RDWR)
        finally:
            sock.close()
    except Exception:  # noqa: BLE001 - already closed
        pass


class _Watchdog:
    """One thread for every deadline of the process: arming a deadline is a heap push, not a
    thread start (a Timer thread per statement cost a large tick's write milliseconds)."""

    def __init__(self):
        self._cv = threading.Condition()
        self._heap: list[list] = []  # [due, seq, conn, live]
        self._seq = 0
        self._thread: threading.Thread | None = None

    def arm(self, seconds: float, dbapi_conn) -> list:
        with self._cv:
            self._seq += 1
            entry = [time.monotonic() + seconds, self._seq, dbapi_conn, True]
            heapq.heappush(self._heap, entry)
            if self._thread is None or not self._thread.is_alive():
                self._thread = threading.Thread(target=self._run, name="regula-store-deadlines", daemon=True)
                self._thread.start()
            elif self._heap[0] is entry:
                self._cv.notify()
        return entry

    @staticmethod
    def cancel(entry: list) -> None:
        entry[3] = False  # dropped lazily by the thread
        entry[2] = None

    def _run(self) -> None:
        with self._cv:
            while True:
                while self._heap and not self._heap[0][3]:
                    heapq.heappop(self._heap)
                if not self._heap:
                    self._cv.wait(timeout=60)
                    if not self._heap:
                        self._thread = None
                        return
                    continue
                due = self._heap[0][0] - time.monotonic()
                if due > 0:
                    self._cv.wait(timeout=due)
                    continue
                entry = heapq.heappop(self._heap)
                if entry[3]:
                    conn = entry[2]
                    entry[3] = False
                    _shutdown_socket(conn)


_WATCHDOG = _Watchdog()
# A forked child (a bench's writer, a worker) starts with a fresh watchdog: the parent's lock
# may be held at the fork and its thread does not exist there.
os.register_at_fork(after_in_child=lambda: _WATCHDOG.__init__())


@contextmanager
def statement_deadline(dbapi_conn, seconds: float = STATEMENT_DEADLINE_S):
    entry = _WATCHDOG.arm(seconds, dbapi_conn)
    try:
        yield
    finally:
        _WATCHDOG.cancel(entry)


def _guard_postgres(engine: Engine) -> None:
    """Bound every PostgreSQL call: a statement (and the pool's pre-ping) is cut off after
    STATEMENT_DEADLINE_S, and after a connection failure new connections fail at once for
    UNAVAILABLE_BACKOFF_S, so a silent server costs a tick seconds, not minutes."""
    import psycopg

    state = {"down_until": 0.0}

    def _arm(conn) -> list:
        return _WATCHDOG.arm(STATEMENT_DEADLINE_S, conn)

    @event.listens_for(engine, "do_connect")
    def _connect(dialect, conn_rec, cargs, cparams):  # pragma: no cover - trivial
        if time.monotonic() < state["down_until"]:
            raise psycopg.OperationalError("store unavailable (backing off after a failed connection)")
        try:
            return dialect.dbapi.connect(*cargs, **cparams)
        except psycopg.OperationalError:
            state["down_until"] = time.monotonic() + UNAVAILABLE_BACKOFF_S
            raise

    @event.listens_for(engine, "before_cursor_execute")
    def _before(conn, cursor, statement, parameters, context, executemany):  # pragma: no cover - trivial
        conn.info.setdefault("regula_deadlines", []).append(_arm(conn.connection.driver_connection))

    def _disarm(conn) -> None:
        for entry in conn.info.pop("regula_deadlines", []):
            _WATCHDOG.cancel(entry)

    @event.listens_for(engine, "after_cursor_execute")
    def _after(conn, cursor, statement, parameters, context, executemany):  # pragma: no cover - trivial
        _disarm(conn)

    @event.listens_for(engine, "handle_error")
    def _error(ctx):  # pragma: no cover - trivial
        if ctx.connection is not None:
            _disarm(ctx.connection)
        if ctx.is_disconnect:
            state["down_until"] = time.monotonic() + UNAVAILABLE_BACKOFF_S

    original_ping = engine.dialect.do_ping

    def _ping(dbapi_connection):  # the pool's pre-ping bypasses the cursor events
        entry = _arm(dbapi_connection)
        try:
            return original_ping(dbapi_connection)
        finally:
            _WATCHDOG.cancel(entry)

    engine.dialect.do_ping = _ping  # type: ignore[method-assign]


def make_engine(url: str, *, sync_commits: bool = True) -> Engine:
    """``sync_commits=False`` (SQLite only): ``synchronous=NORMAL``, no fsync per commit. In WAL
    mode that stays consistent through a crash of the process or the machine; only the last
    commits before a power loss or OS crash can be lost (see Store)."""
    kwargs: dict[str, Any] = {"future": True}
    if url.startswith("sqlite"):
        path = url.split("///", 1)[-1]
        if path and path != ":memory:":
            Path(path).parent.mkdir(parents=True, exist_ok=True)
        kwargs["connect_args"] = {"timeout": 30}
    else:
        kwargs["pool_pre_ping"] = True
        # Fail fast on a dead or silent server instead of hanging a tick.
        # Server-side limits too: a backend whose client vanished mid-transaction (killed, or cut
        # off by the client-side deadline) must not keep its locks and block the next writer.
        kwargs["connect_args"] = {"connect_timeout": 5, "keepalives": 1, "keepalives_idle": 10,
                                  "keepalives_interval": 5, "keepalives_count": 3,
                                  "options": "-c lock_timeout=20000 -c statement_timeout=60000 "
                                             "-c idle_in_transaction_session_timeout=60000"}
    engine = create_engine(url, **kwargs)
    if engine.dialect.name == "postgresql":
        _guard_postgres(engine)
    if engine.dialect.name == "sqlite":

        @event.listens_for(engine, "connect")
        def _sqlite_pragmas(dbapi_conn, _record):  # pragma: no cover - trivial
            cur = dbapi_conn.cursor()
            cur.execute("PRAGMA journal_mode=WAL")
            cur.execute("PRAGMA synchronous=FULL" if sync_commits else "PRAGMA synchronous=NORMAL")
            cur.execute("PRAGMA foreign_keys=ON")
            cur.close()

    return engine


def alembic_config(url: str) -> Config:
    script_location = str(resources.files("migrations"))
    cfg = Config()
    cfg.set_main_option("script_location", script_location)
    cfg.set_main_option("sqlalchemy.url", url.replace("%", "%%"))
    return cfg


def upgrade(url: str) -> None:
    """Bring the schema to head (the only way the schema ever changes)."""
    store = Store(url)
    try:
        store.upgrade()
    finally:
        store.close()


def _insert_ignore(session: Session, model: type[Base], rows: Sequence[dict], keys: Sequence[str]) -> None:
    if not rows:
        return
    dialect = session.get_bind().dialect.name
    if dialect == "postgresql":
        stmt = postgresql.insert(model).on_conflict_do_nothing(index_elements=list(keys))
    elif dialect == "sqlite":
        stmt = sqlite.insert(model).on_conflict_do_nothing(index_elements=list(keys))
    else:  # pragma: no cover - only the two supported backends
        raise StoreError(f"unsupported database dialect {dialect!r}")
    session.execute(stmt, list(rows))


_SQLITE_PLANS: dict[tuple, tuple[str, list, list]] = {}


def _sqlite_plan(model: type[Base], names: tuple[str, ...], keys: Sequence[str], dialect) -> tuple[str, list, list]:
    """(INSERT ... ON CONFLICT DO NOTHING with ``?`` parameters, each column's SQLAlchemy bind
    processor or None, whether each is a ``float_vector`` column stored as json.dumps' text) for
    the columns ``names`` of ``model``."""
    plan = _SQLITE_PLANS.get((model, names))
    if plan is None:
        table = model.__table__
        cols = [table.c[n] for n in names]
        quoted = ", ".join(f'"{n}"' for n in names)
        sql = (f'INSERT INTO "{table.name}" ({quoted}) VALUES ({", ".join("?" for _ in names)}) '
               f'ON CONFLICT ({", ".join(keys)}) DO NOTHING')
        # FloatVectorType on SQLite: JSON's processor, json.dumps unless the engine was given a serializer
        stdlib_json = getattr(dialect, "_json_serializer", None) in (None, json.dumps)
        vectors_ = [stdlib_json and bool(c.info.get("float_vector")) and isinstance(c.type, FloatVectorType)
                    for c in cols]
        plan = _SQLITE_PLANS[(model, names)] = (sql, [c.type._cached_bind_processor(dialect) for c in cols],
                                                vectors_)
    return plan


def _json_vector_texts(values: list) -> list[str] | None:
    """json.dumps of each value, for a column of flat lists of numbers (a ``float_vector`` column:
    the transitions' states and actions), from one json.dumps of the whole column cut at the row
    boundaries (the list separator is ``", "`` at every depth, and a number's text holds no
    bracket): 4 calls a tick instead of 60, json.dumps' fixed cost per call being most of a
    15-zone tick's (bench/sim_speed.py). None where the text is not n flat lists (a NULL, a
    nested value): the caller encodes value by value then. :func:`_vector_texts` for orjson."""
    n = len(values)
    text = json.dumps(values)
    if n == 0 or not (text.startswith("[[") and text.endswith("]]")) or text.count("[") != n + 1 \
            or '"' in text or "{" in text:
        return None
    parts = text[2:-2].split("], [")
    if len(parts) != n:
        return None
    return [f"[{p}]" for p in parts]


def _sqlite_insert(dialect, model: type[Base], rows: Sequence[dict], keys: Sequence[str]) -> tuple[str, list[tuple]]:
    """:func:`_insert_ignore` on SQLite without the ORM, as (statement, parameter tuples) for one
    DB-API ``executemany``: the rows' values through the same bind processors SQLAlchemy applies
    (so the same stored text: datetimes, JSON, booleans). For a 15-zone tick this is about a
    quarter of the ORM bulk insert's Python (4-5 ms at load 3; bench/sim_speed.py)."""
    kept = rows.columns if isinstance(rows, ColumnRows) else None
    first = kept if kept is not None else rows[0]
    names = tuple(c.name for c in model.__table__.columns if c.name != "id" and c.name in first)
    sql, processors, vector_cols = _sqlite_plan(model, names, keys, dialect)
    if kept is not None:
        columns = [kept[n] for n in names]
    else:
        columns = [[r.get(n) for r in rows] for n in names]  # a row that leaves a column out: NULL, as Core binds it
    out = []
    for proc, vector, values in zip(processors, vector_cols, columns):
        texts = _json_vector_texts(values) if vector else None
        out.append(values if proc is None else texts if texts is not None else list(map(proc, values)))
    return sql, list(zip(*out))


COPY_THRESHOLD_ROWS = 200  # the bulk path's size in the SQLite-era design; PostgreSQL now COPYs every tick


def _pg_type(col) -> str:
    """The PostgreSQL type name binary COPY needs for a column."""
    t = col.type
    if isinstance(t, JSON):
        return "json"
    if isinstance(t, Boolean):
        return "bool"
    if isinstance(t, DateTime):
        return "timestamp"
    if isinstance(t, Float):
        return "float8"
    if isinstance(t, Integer):
        return "int8" if col.name == "id" else "int4"
    if isinstance(t, (String, Text)):
        return "text"
    raise StoreError(f"no COPY type for column {col.name} ({t})")  # pragma: no cover - a new column type


def _copy_plan(model: type[Base], only: tuple[str, ...] | None = None, packed: bool = False) -> tuple[
        str, str, list[str], Any, list[int], frozenset[int], bool]:
    """``packed``: the ``float_vector`` columns are bytea in this store (migration 0006), not json."""
    table = model.__table__
    cols = [c for c in table.columns if c.name != "id" and (only is None or c.name in only)]
    names = ", ".join(f'"{c.name}"' for c in cols)
    get = itemgetter(*(c.name for c in cols))
    json_idx = [k for k, c in enumerate(cols) if isinstance(c.type, (JSON, FloatVectorType))]
    vector_idx = frozenset(k for k in json_idx if cols[k].info.get("float_vector"))
    # A JSON column's values arrive as the text orjson made, and json's binary wire format is that
    # text; a packed vector's are its bytea (service.store.vectors): either way they go as bytea
    # (psycopg's bytes dumper, _encoder), the bytes as they are.
    types = ["bytea" if k in json_idx else _pg_type(c) for k, c in enumerate(cols)]
    return table.name, names, types, (get, [c.name for c in cols]), json_idx, vector_idx, packed


_COPY_PLANS: dict[Any, tuple] = {}


class _Records(list):
    """COPY row tuples with the plan (columns, types) they were built for."""

    plan: tuple


def _plan_for(model: type[Base], first, packed: bool = False) -> tuple:
    """Every column of the model (the loop's rows carry them all); rows that leave columns out
    entirely (written by a caller that predates them) COPY only theirs, the rest left to NULL.
    ``first``: the first row, or the columns of :class:`ColumnRows` (what it has: its keys)."""
    full = _COPY_PLANS.get((model, packed)) or _COPY_PLANS.setdefault((model, packed), _copy_plan(model, None, packed))
    names = full[3][1]
    if all(c in first for c in names):
        return full
    only = tuple(c for c in names if c in first)
    return _COPY_PLANS.get((model, only, packed)) or _COPY_PLANS.setdefault((model, only, packed),
                                                                            _copy_plan(model, only, packed))


def _vector_texts(values: list) -> list[bytes] | None:
    """Each value's JSON text, for a column of flat lists of numbers (a ``float_vector`` column:
    the transitions' states and actions), from one orjson call for the whole column cut at the
    row boundaries: orjson's cost per call (~2 us: an output buffer each) made most of a
    10,000-zone tick's COPY formatting, value by value. None where the column's text is not n
    flat lists (a shape this cut cannot split): the caller encodes value by value then."""
    import orjson

    n = len(values)
    text = orjson.dumps(values)
    if n == 0 or not (text.startswith(b"[[") and text.endswith(b"]]")) or text.count(b"[") != n + 1 \
            or b'"' in text or b"{" in text:
        return None
    parts = text[2:-2].split(b"],[")
    if len(parts) != n:
        return None
    return [b"[" + p + b"]" for p in parts]


def _records(model: type[Base], rows: Sequence[dict], packed: bool = False) -> list[tuple]:
    """Row tuples in column order, JSON columns already encoded (orjson), for binary COPY; with
    ``packed`` (the store at 0006) the ``float_vector`` columns as their bytea (service.store.vectors).
    Built column by column with map/zip: C-level loops, no Python code per row."""
    import orjson

    kept = rows.columns if isinstance(rows, ColumnRows) else None
    plan = _plan_for(model, kept if kept is not None else rows[0], packed)
    col_names, json_idx = plan[3][1], set(plan[4])
    if kept is not None:  # the loop's rows: their columns as they are
        columns = [kept[c] for c in col_names]
    else:
        try:
            columns = [list(map(itemgetter(c), rows)) for c in col_names]
        except KeyError:  # rows that leave nullable columns out
            columns = [[r.get(c) for r in rows] for c in col_names]
    vector_idx = plan[5]
    for j in json_idx:
        name = col_names[j]
        if packed and j in vector_idx:
            arr = rows.array(name) if kept is not None else None  # the loop's own array of these lists
            columns[j] = vectors.pack_array(arr) if arr is not None else vectors.pack_column(columns[j])
            continue
        texts = rows.json_texts(name) if kept is not None else None
        if texts is None:
            texts = _vector_texts(columns[j]) if j in vector_idx else None
            texts = texts if texts is not None else list(map(orjson.dumps, columns[j]))
            if kept is not None:
                rows.keep_json_texts(name, texts)  # the spool writes these bytes too
        columns[j] = texts
    out = _Records(zip(*columns))
    out.plan = plan
    return out


def _raw_bytes_dumper():
    """psycopg's own dumper of bytes in binary (C where psycopg has its C module): the one for
    bytea by oid, instead of the DB-API ``Binary`` wrapper's (Python, one call per value)."""
    from psycopg import adapters
    from psycopg.adapt import PyFormat

    return adapters.get_dumper(bytes, PyFormat.BINARY)


def _encoder(dbapi_conn):
    """A cursor that never runs a statement: the adapters COPY data is formatted with (bytea by oid)."""
    cur = dbapi_conn.cursor()
    cur.adapters.register_dumper(None, _raw_bytes_dumper())
    return cur


def _copy_payload(encoder, records: "_Records") -> bytes:
    """The binary COPY data of these row tuples (signature, rows, trailer), formatted here by
    psycopg (a Copy on a file, no server involved) and sent later by :func:`_send_copy`."""
    from psycopg.copy import Copy, FileWriter

    buf = io.BytesIO()
    with Copy(encoder, binary=True, writer=FileWriter(buf)) as copy:
        copy.set_types(records.plan[2])
        write = copy.write_row
        for rec in records:
            write(rec)
    return buf.getvalue()


def _send_copy(cur, target: str, names: str, payload: bytes) -> None:
    with cur.copy(f'COPY "{target}" ({names}) FROM STDIN (FORMAT BINARY)') as copy:
        copy.write(payload)


def _copy_rows(cur, model: type[Base], target: str, records: "_Records") -> None:
    names = (getattr(records, "plan", None) or _COPY_PLANS[model])[1]
    _send_copy(cur, target, names, _copy_payload(_encoder(cur.connection), records))


class _LayoutChanged(Exception):
    """The vector columns became bytea (``db upgrade`` to 0006) since the COPY data was formatted as JSON."""


_PACKED_QUERY = ("SELECT atttypid = CAST('bytea' AS regtype) FROM pg_attribute "
                 "WHERE attrelid = CAST('transitions' AS regclass) AND attname = 'state'")


def _packed_now(cur) -> bool:
    """Whether the vector columns are bytea, asked in the writing transaction under a lock that
    0006's ALTER TABLE waits for: a writer that formatted JSON for a store before 0006 (a running
    daemon while `regula db upgrade` runs elsewhere) must not COPY it into the bytea columns,
    which would take any bytes. The other way round (packed bytes into json) PostgreSQL refuses.
    Only asked of a store not at 0006 (one round trip a tick, until it is upgraded)."""
    cur.execute("LOCK TABLE ONLY transitions IN ACCESS SHARE MODE")
    return bool(cur.execute(_PACKED_QUERY).fetchone()[0])


def _copy_tick(session: Session, parts: Sequence[tuple[type[Base], Sequence[dict], Sequence[str]]],
               packed: bool = False) -> bool:
    """Every table of one tick by binary COPY, idempotently, in the session's transaction
    (``packed``: the store's vector columns are bytea, see :func:`_records`; returned: whether
    they were, as found in the transaction where the caller thought not).

    First COPY straight into the tables inside one savepoint (the usual case: nothing is there
    yet); if any row exists already (a retried or replayed tick), roll that back and COPY each
    table into a staging table, then INSERT ... SELECT ... ON CONFLICT DO NOTHING on its natural key."""
    from psycopg.errors import UniqueViolation

    dbapi = session.connection().connection.driver_connection  # psycopg.Connection, same transaction
    with dbapi.cursor() as cur, statement_deadline(dbapi):
        packed = packed or _packed_now(cur)
        prepared = [(model, _records(model, rows, packed), keys) for model, rows, keys in parts if rows]
        try:
            with dbapi.transaction():  # a savepoint inside the tick's transaction
                for model, records, _ in prepared:
                    _copy_rows(cur, model, model.__table__.name, records)
            return packed
        except UniqueViolation:
            pass
        for model, records, keys in prepared:
            table, names = model.__table__.name, records.plan[1]
            # (a session's temp table keeps the layout it was made with)
            stage = f"_stage_{table}" + ("_packed" if packed else "")
            cur.execute(f'CREATE TEMP TABLE IF NOT EXISTS "{stage}" ON COMMIT DELETE ROWS AS '
                        f'SELECT {names} FROM "{table}" WITH NO DATA')
            _copy_rows(cur, model, stage, records)
            conflict = ", ".join(f'"{k}"' for k in keys)
            cur.execute(f'INSERT INTO "{table}" ({names}) SELECT {names} FROM "{stage}" '
                        f"ON CONFLICT ({conflict}) DO NOTHING")
            cur.execute(f'TRUNCATE "{stage}"')  # a second replay in the same transaction starts empty
    return packed


class TickWrite:
    """A tick's PostgreSQL write begun before the BMS write it waits for (:meth:`Store.begin_tick`).

    The zone observations and the transitions do not change once the tick is spooled; the
    decisions do (the write's outcome). A worker thread COPYs the first two at once in a
    transaction of its own connection, while the tick goes on (the spool's fsync, the BMS write):
    the server's work on them - most of a large tick's persist time - overlaps the tick's instead
    of following it. :meth:`finish` COPYs the rest into the same transaction and commits: nothing
    is visible before the commit, which comes where it always came. A tick that is stored already
    (all or part: a replay) or meets a missing partition is written again by :meth:`Store.write_tick`
    (its staging and partition paths); any other failure is the caller's, as from ``write_tick``.
    """

    def __init__(self, store: "Store", batch: "TickBatch", kept=None):
        self.store = store
        self.site_id, self.tick_time = batch.tick["site_id"], batch.tick["tick_time"]
        self._early = [(Observation, batch.observations), (Transition, batch.transitions)]
        self._error: BaseException | None = None
        self._conn, self._kept, self._payloads = kept, kept is not None, None
        self._packed = store.packed_vectors()
        if kept is not None:
            # A connection kept from the last tick: the COPY data is formatted here (no I/O: the
            # encoder only lends its adapters) and the worker just sends it - its waits on the
            # socket release the GIL the tick's own Python needs meanwhile.
            try:
                kept.begin()
                enc = _encoder(kept.connection.driver_connection)
                self._payloads = [(m.__table__.name, *self._payload(enc, m, rows, self._packed))
                                  for m, rows in self._early if rows]
            except BaseException:
                self._close_quietly()
                raise
        # Otherwise everything in the worker, the connection too: a silent store never delays the tick.
        self._thread = threading.Thread(target=self._run, name="regula-tick-copy", daemon=True)
        self._thread.start()

    @staticmethod
    def _payload(enc, model, rows, packed: bool) -> tuple[str, bytes]:
        records = _records(model, rows, packed)
        return records.plan[1], _copy_payload(enc, records)

    def _run(self) -> None:
        try:
            if self._conn is None:
                self._conn = self.store.engine.connect()
                self._conn.begin()  # the transaction SQLAlchemy commits in finish() (without it: a no-op)
            dbapi = self._conn.connection.driver_connection
            if self._payloads is None:
                enc = _encoder(dbapi)
                self._payloads = [(m.__table__.name, *self._payload(enc, m, rows, self._packed))
                                  for m, rows in self._early if rows]
            with dbapi.cursor() as cur, statement_deadline(dbapi):
                if not self._packed and _packed_now(cur):
                    raise _LayoutChanged("the store's vector columns are bytea now (migration 0006)")
                for table, names, payload in self._payloads:
                    _send_copy(cur, table, names, payload)
        except BaseException as exc:  # noqa: BLE001 - handed to finish()
            self._error = exc
        finally:
            self._payloads = None

    def _close(self, commit: bool) -> None:
        conn, self._conn = self._conn, None
        if conn is None:
            return
        if not commit:
            try:
                if self._broke(conn):
                    conn.invalidate()  # gone already: no rollback to send (nor a failure to count)
                else:
                    conn.rollback()
            finally:
                conn.close()
            return
        try:
            conn.commit()
        except BaseException:
            conn.close()
            raise
        self.store._keep_writer(conn)  # the next tick formats its COPY data with it

    @staticmethod
    def _broke(conn) -> bool:
        """Whether the connection itself is gone, not a statement refused."""
        dbapi = getattr(getattr(conn, "connection", None), "driver_connection", None)
        return dbapi is None or bool(getattr(dbapi, "broken", False) or dbapi.closed)

    def covers(self, batch: "TickBatch") -> bool:
        """Whether this write began on this tick's very rows (the same objects, site and time)."""
        return (batch.tick["site_id"] == self.site_id and batch.tick["tick_time"] == self.tick_time
                and batch.observations is self._early[0][1] and batch.transitions is self._early[1][1])

    def finish(self, batch: "TickBatch") -> None:
        """COPY the rest of the tick into the same transaction and commit (see the class)."""
        from psycopg.errors import UniqueViolation

        self._thread.join()
        try:
            if self._error is not None:
                raise self._error
            rest = [(model, rows) for model, rows, _ in _tick_parts(batch)
                    if rows and model is not Observation and model is not Transition]
            dbapi = self._conn.connection.driver_connection
            with dbapi.cursor() as cur, statement_deadline(dbapi):
                for model, rows in rest:
                    _copy_rows(cur, model, model.__table__.name, _records(model, rows, self._packed))
            self._close(commit=True)
        except BaseException as exc:
            self.store._packed_vectors = None  # the schema may have moved on (`db upgrade`): asked again
            stale = self._kept and self._broke(self._conn)  # e.g. the server restarted since the last tick
            self._close_quietly()
            if isinstance(exc, (UniqueViolation, _LayoutChanged)) or (isinstance(exc, Exception) and (
                    stale or "no partition of relation" in str(exc))):
                # The idempotent path (staging), a fresh connection (the pool pings it), or the
                # partitions created: write_tick's, from the start.
                self.store.write_tick(batch)
                return
            raise

    def _close_quietly(self) -> None:
        try:
            self._close(commit=False)
        except Exception:  # noqa: BLE001 - a broken connection: the server rolls it back
            pass

    def cancel(self) -> None:
        """Roll back what was sent (the tick is written another way, or not at all)."""
        self._thread.join()
        self._close_quietly()


def _tick_parts(batch: "TickBatch") -> tuple:
    """(model, rows, natural key) of every table of a tick, in the order they are written."""
    return ((Tick, [batch.tick], ("site_id", "tick_time")),
            (Observation, batch.observations, ("site_id", "zone_id", "tick_time")),
            (Decision, batch.decisions, ("site_id", "zone_id", "tick_time")),
            (Transition, batch.transitions, ("site_id", "zone_id", "tick_time")),
            (ShadowDecision, batch.shadow_decisions, ("site_id", "zone_id", "tick_time", "model_id")),
            (AhuObservation, batch.ahu_observations, ("site_id", "ahu_id", "tick_time")),
            (AhuDecision, batch.ahu_decisions, ("site_id", "ahu_id", "tick_time")))


@dataclass
class TickBatch:
    """Everything one tick persists, written in one transaction."""

    tick: dict[str, Any]
    # The zone tables: lists of row dicts, or the loop's ColumnRows (service.store.columns).
    observations: Sequence[dict[str, Any]] = field(default_factory=list)
    decisions: Sequence[dict[str, Any]] = field(default_factory=list)
    transitions: Sequence[dict[str, Any]] = field(default_factory=list)
    shadow_decisions: list[dict[str, Any]] = field(default_factory=list)
    # The site's air handlers ([[ahus]]), one row each per tick (none for a site without AHUs).
    ahu_observations: list[dict[str, Any]] = field(default_factory=list)
    ahu_decisions: list[dict[str, Any]] = field(default_factory=list)

    def rows(self) -> tuple[list[dict[str, Any]], ...]:
        """Every row list but the tick's, the site id of each to be set alike."""
        return (self.observations, self.decisions, self.transitions, self.shadow_decisions, self.ahu_observations,
                self.ahu_decisions)


def mark_decisions_written(decisions: Sequence[dict], written: Iterable[str], failed: dict[str, str]) -> None:
    """The BMS write's outcome on a tick's zone decision rows (the loop's, or a spooled confirm's)."""
    written = set(written)
    zone_ids = column(decisions, "zone_id")
    assign(decisions, "written", [z in written for z in zone_ids])
    if failed:
        errors = column(decisions, "write_error")
        assign(decisions, "write_error", [failed[z][:300] if z in failed else e for z, e in zip(zone_ids, errors)])


def mark_unconfirmed(decisions: Sequence[dict], not_written: frozenset, reason: str) -> None:
    """Decision rows whose BMS write was never confirmed: nothing claims a write that may not have
    happened (the rows of a source that writes nothing, or with an error already, stay as they are)."""
    errors = column(decisions, "write_error", None)
    claims = [e is None and s not in not_written for e, s in zip(errors, column(decisions, "source"))]
    if any(claims):
        assign(decisions, "written", [False if c else w for c, w in zip(claims, column(decisions, "written"))])
        assign(decisions, "write_error", [reason if c else e for c, e in zip(claims, errors)])


def mark_ahus_written(ahu_decisions: list[dict[str, Any]], written: Iterable[str], failed: dict[str, str]) -> None:
    """The SAT write's outcome on a tick's AHU decision rows (the loop's, or a spooled confirm's)."""
    written = set(written)
    for d in ahu_decisions:
        d["written"] = d["ahu_id"] in written
        reason = failed.get(d["ahu_id"])
        if reason is not None:
            d["write_error"] = reason[:300]
            d["outranked"] = reason.startswith("outranked:")


# Asked every tick: built once (building the statement and its cache key was half of the query's
# 0.5 ms on SQLite, bench/sim_speed.py).
_ACTIVE_OVERRIDE = (Override.site_id == bindparam("p_site"), Override.cancelled_at.is_(None),
                    Override.starts_at <= bindparam("p_now"), Override.expires_at > bindparam("p_now"))
_ACTIVE_OVERRIDES = select(Override).where(*_ACTIVE_OVERRIDE).order_by(Override.created_at, Override.id)
_ANY_ACTIVE_OVERRIDE = select(literal(1)).where(*_ACTIVE_OVERRIDE).limit(1)


def any_row(engine: Engine, probe, params: dict) -> bool:
    """Whether ``probe`` (a ``SELECT 1 ... LIMIT 1``) finds a row: through Core, no ORM session.

    The loop asks for the overrides in force every tick, and nearly every tick there are none: an
    ORM session and query was ~0.25 ms (idle) to 0.8 ms (beside the tick writes) of a simulated
    tick's main thread, this check about a third of that (bench/sim_speed.py). Where it finds a
    row, the ORM query runs as before (both read one committed snapshot each: as if the query had
    run at the check)."""
    with engine.connect() as conn:
        return conn.execute(probe, params).first() is not None


class Store:
    """``sync_commits=False``: on SQLite, commits are not fsync'd (make_engine) - for ``regula
    simulate``, whose interrupted run resumes by replay from its last stored tick anyway; the fsync
    of every tick was 2-3 ms of a 15-zone simulated tick (bench/sim_speed.py). PostgreSQL ignores it."""

    def __init__(self, url: str, *, sync_commits: bool = True):
        self.url = url
        self.engine = make_engine(url, sync_commits=sync_commits)
        self.sessions = sessionmaker(self.engine, expire_on_commit=False)
        self._partitioned: bool | None = None  # PostgreSQL at revision >= 0004 (asked once)
        self._packed_vectors: bool | None = None  # PostgreSQL at revision >= 0006 (asked once)
        self._partitions_ready: set[tuple[int, Any]] = set()  # (site id, month) known to exist
        self._writer = None  # the connection the last write-ahead committed on (TickWrite), kept

    def close(self) -> None:
        writer, self._writer = self._writer, None
        if writer is not None:
            try:
                writer.close()
            except Exception:  # noqa: BLE001 - closing a broken connection
                pass
        self.engine.dispose()

    # -- schema -----------------------------------------------------------------------------
    def upgrade(self, revision: str = "head") -> None:
        """The schema to ``revision`` (head: this build's; an earlier one for tests and tools)."""
        with self.engine.begin() as conn:
            cfg = alembic_config(self.url)
            cfg.attributes["connection"] = conn
            command.upgrade(cfg, revision)
        self._partitioned = None
        self._packed_vectors = None
        self._partitions_ready.clear()

    def check_schema(self) -> None:
        with self.engine.connect() as conn:
            try:
                rev = conn.execute(text("SELECT version_num FROM alembic_version")).scalar()
            except Exception as exc:  # noqa: BLE001 - missing table, wrong db, ...
                raise StoreError("the store has no schema: run `regula db upgrade`") from exc
        if rev is None:
            raise StoreError("the store has no schema: run `regula db upgrade`")

    def ping(self) -> bool:
        try:
            with self.engine.connect() as conn:
                conn.execute(text("SELECT 1"))
            return True
        except Exception:  # noqa: BLE001 - readiness only reports
            return False

    # -- site and zones ---------------------------------------------------------------------
    def ensure_site(self, site: SiteConfig, controller: str, name: str | None = None, now: datetime | None = None) -> int:
        """The site's row (created on first use). A different controller under the same name
        is refused: resuming one run's history with another controller would mix them."""
        name = name or site.site.name
        now = now or datetime.utcnow()
        with self.sessions.begin() as s:
            row = s.scalar(select(Site).where(Site.name == name))
            if row is None:
                row = Site(name=name, timezone=site.site.timezone, tick_minutes=site.site.tick_minutes,
                           controller=controller, created_at=now)
                s.add(row)
                s.flush()
            elif row.controller != controller:
                raise StoreError(
                    f"run {name!r} in the store was made with controller {row.controller!r}, not "
                    f"{controller!r}: choose another run name or database"
                )
            site_id = row.id
            _insert_ignore(s, Zone, [
                dict(site_id=site_id, zone_id=z.id, floor=z.floor, area_m2=z.area_m2, height_m=z.height_m,
                     design_occupancy_people=z.design_occupancy_people,
                     safe_airflow_floor_cfm=z.safe_airflow_floor_cfm, supply_airflow_max_cfm=z.supply_airflow_max_cfm)
                for z in site.zones
            ], ("site_id", "zone_id"))
        if self.partitioned():  # this month and the next, ahead of the first tick
            this_month = partitions.month_start(now)
            self.ensure_partitions(site_id, [this_month, partitions.add_months(this_month, 1)])
        return site_id

    # -- partitions (PostgreSQL) ------------------------------------------------------------
    def partitioned(self) -> bool:
        if self._partitioned is None:
            with self.engine.connect() as conn:
                self._partitioned = partitions.is_partitioned(conn)
        return self._partitioned

    def packed_vectors(self) -> bool:
        """Whether the transitions' vector columns are bytea (PostgreSQL at revision >= 0006), as the
        COPY path then sends them (service.store.vectors); json before it (SQLite's is not COPYed)."""
        if self._packed_vectors is None:
            if self.engine.dialect.name != "postgresql":
                self._packed_vectors = False
            else:
                with self.engine.connect() as conn:
                    self._packed_vectors = bool(conn.execute(text(_PACKED_QUERY)).scalar())
        return self._packed_vectors

    def ensure_partitions(self, site_id: int, months: Iterable[Any]) -> list[str]:
        """Create the site's missing month partitions (own transaction); remembered per process."""
        months = {partitions.month_start(m) for m in months}
        missing = {m for m in months if (site_id, m) not in self._partitions_ready}
        if not missing:
            return []
        with self.engine.begin() as conn:
            created = partitions.ensure_partitions(conn, site_id, missing)
        self._partitions_ready.update((site_id, m) for m in missing)
        return created

    def maintain(self, now: datetime, ahead_months: int, retention_months: int) -> dict:
        """Partitions ahead for every site, and retention (see service.store.partitions.maintain)."""
        if not self.partitioned():
            raise StoreError("the store is not partitioned (SQLite, or PostgreSQL before `regula db upgrade`): "
                             "nothing to maintain")
        with self.engine.begin() as conn:
            report = partitions.maintain(conn, now, ahead_months, retention_months)
        self._partitions_ready.clear()  # some may have been dropped
        return report

    def _tick_partitions(self, batch: TickBatch) -> None:
        months: dict[int, set] = {}
        for rows in ([batch.tick], batch.observations, batch.decisions, batch.transitions, batch.ahu_observations,
                     batch.ahu_decisions):
            if rows:
                site_ids = set(column(rows, "site_id"))
                times = set(column(rows, "tick_time"))
                for sid in site_ids:
                    months.setdefault(sid, set()).update(partitions.month_start(t) for t in times)
        for sid, ms in months.items():
            self.ensure_partitions(sid, ms)

    # -- the tick ---------------------------------------------------------------------------
    def write_tick(self, batch: TickBatch) -> None:
        for attempt in (0, 1):
            if self.partitioned():
                self._tick_partitions(batch)
            try:
                return self._write_tick(batch)
            except Exception as exc:  # noqa: BLE001 - only a missing partition is retried
                self._packed_vectors = None  # the schema may have moved on (`db upgrade`): asked again
                if attempt or "no partition of relation" not in str(exc):
                    raise
            # A partition this process thought it had was dropped (retention), or the store was
            # partitioned (`db upgrade`) while this process ran: look again, create, once more.
            self._partitioned = None
            self._partitions_ready.clear()

    def begin_tick(self, batch: TickBatch, *, formatted_here: bool = False) -> TickWrite | None:
        """Start writing a tick whose decisions are not final yet (PostgreSQL; None on SQLite):
        :meth:`TickWrite.finish` with the final batch commits it, as :meth:`write_tick` would.
        ``formatted_here``: only if the COPY data can be formatted in this thread now, on the
        connection the last tick's write kept (None when there is none)."""
        if self.engine.dialect.name != "postgresql":
            return None
        kept, self._writer = self._writer, None
        if kept is None and formatted_here:
            return None
        try:
            if self.partitioned():
                self._tick_partitions(batch)
        except BaseException:
            if kept is not None:
                kept.close()
            raise
        return TickWrite(self, batch, kept)

    def _keep_writer(self, conn) -> None:
        old, self._writer = self._writer, conn
        if old is not None:
            old.close()

    def stage_tick(self, batch: TickBatch) -> Callable[[], None]:
        """:meth:`write_tick` in two steps. On SQLite the rows are inserted now, in a transaction
        left open, and the returned call commits it (the fsync; any thread may call it, once, and
        must: until then the database's write lock is held). A worker thread committing spends its
        time in SQLite, which releases the GIL: no Python of its own beside the loop and the
        simulation's callbacks, which would wait for it (service.store.persist.BackgroundPersister).
        On PostgreSQL the returned call does the whole write."""
        if self.engine.dialect.name == "postgresql":
            return lambda: self.write_tick(batch)
        conn = self.engine.connect()
        try:
            trans = conn.begin()
            for model, rows, keys in _tick_parts(batch):
                if rows:
                    conn.exec_driver_sql(*_sqlite_insert(conn.dialect, model, rows, keys))
        except BaseException:
            conn.close()  # rolls back
            raise

        def commit() -> None:
            try:
                trans.commit()
            finally:
                conn.close()

        return commit

    def _write_tick(self, batch: TickBatch) -> None:
        if self.engine.dialect.name != "postgresql":
            self.stage_tick(batch)()  # SQLite: one executemany per table, committed
            return
        with self.sessions.begin() as s:
            # one savepoint, one binary COPY per table
            packed = _copy_tick(s, _tick_parts(batch), self.packed_vectors())
        self._packed_vectors = packed

    def last_tick(self, site_id: int) -> Tick | None:
        with self.sessions() as s:
            return s.scalar(select(Tick).where(Tick.site_id == site_id).order_by(Tick.tick_time.desc()).limit(1))

    def stored_tick_times(self, site_id: int) -> list[datetime]:
        with self.sessions() as s:
            return list(s.scalars(select(Tick.tick_time).where(Tick.site_id == site_id).order_by(Tick.tick_time)))

    def decisions_at(self, site_id: int, tick_time: datetime) -> list[Decision]:
        with self.sessions() as s:
            return list(s.scalars(select(Decision).where(Decision.site_id == site_id, Decision.tick_time == tick_time)))

    def observations_at(self, site_id: int, tick_time: datetime) -> list[Observation]:
        with self.sessions() as s:
            return list(s.scalars(select(Observation).where(Observation.site_id == site_id,
                                                            Observation.tick_time == tick_time)))

    def observations_between(self, site_id: int, since: datetime, until: datetime) -> list[Observation]:
        """Observations with since <= tick_time <= until, in time order (the state builder's history)."""
        with self.sessions() as s:
            return list(s.scalars(select(Observation).where(
                Observation.site_id == site_id, Observation.tick_time >= since, Observation.tick_time <= until)
                .order_by(Observation.tick_time, Observation.zone_id)))

    def active_overrides(self, site_id: int, now: datetime) -> dict[str, Override]:
        """The newest active override per zone (a later one supersedes an earlier one)."""
        params = {"p_site": site_id, "p_now": now}
        if not any_row(self.engine, _ANY_ACTIVE_OVERRIDE, params):
            return {}
        with self.sessions() as s:
            return {o.zone_id: o for o in s.scalars(_ACTIVE_OVERRIDES, params)}

    def count(self, model: type[Base], site_id: int) -> int:
        with self.sessions() as s:
            return int(s.scalar(select(func.count()).select_from(model).where(model.site_id == site_id)) or 0)

    def transitions(self, site_id: int | None = None, since: datetime | None = None,
                    until: datetime | None = None) -> Iterable[Transition]:
        with self.sessions() as s:
            q = select(Transition).order_by(Transition.site_id, Transition.zone_id, Transition.tick_time)
            if site_id is not None:
                q = q.where(Transition.site_id == site_id)
            if since is not None:
                q = q.where(Transition.tick_time >= since)
            if until is not None:
                q = q.where(Transition.tick_time < until)
            yield from s.scalars(q.execution_options(yield_per=5000))

    def site_id(self, name: str) -> int | None:
        with self.sessions() as s:
            return s.scalar(select(Site.id).where(Site.name == name))
