"""The store's query functions for the operator API and the audit trail: every SELECT / INSERT /
UPDATE the API needs, by name (the API shapes the rows; it writes no SQL)."""

from __future__ import annotations

from datetime import datetime
from types import SimpleNamespace
from typing import Callable

from sqlalchemy import bindparam, func, insert, literal, select, update

from service.store.auth_models import ApiToken
from service.store.db import Store, any_row, statement_deadline
from service.store.models import (AhuDecision, AhuObservation, AhuOverride, AuditRecord, ControlMode, Decision,
                                  ModelRecord, Observation, Override, Site, Tick)


def audit(session, actor: str, action: str, target: str, before: dict | None, after: dict | None,
          now: datetime | None = None) -> None:
    """One audit record, in the caller's transaction."""
    session.add(AuditRecord(at=now or datetime.utcnow(), actor=actor, action=action, target=target,
                            before=before, after=after))


def record_audit(store: Store, actor: str, action: str, target: str, before: dict | None, after: dict | None,
                 now: datetime | None = None) -> None:
    """One audit record, in its own transaction."""
    with store.sessions.begin() as s:
        audit(s, actor, action, target, before, after, now)


def rows_at_tick(store: Store, site_id: int, tick_time: datetime,
                 zone_id: str | None = None) -> tuple[dict[str, Observation], dict[str, Decision]]:
    """The observations and decisions of one tick, by zone (one zone when ``zone_id``)."""
    q = select(Observation).where(Observation.site_id == site_id, Observation.tick_time == tick_time)
    qd = select(Decision).where(Decision.site_id == site_id, Decision.tick_time == tick_time)
    if zone_id is not None:
        q = q.where(Observation.zone_id == zone_id)
        qd = qd.where(Decision.zone_id == zone_id)
    with store.sessions() as s:
        return {o.zone_id: o for o in s.scalars(q)}, {d.zone_id: d for d in s.scalars(qd)}


def zone_history(store: Store, site_id: int, zone_id: str, lo: datetime, until: datetime, *, after: bool,
                 limit: int) -> list[tuple[Observation, Decision | None]]:
    """A zone's observations with their decisions in [lo, until) (``after``: (lo, until)), oldest first."""
    q = (select(Observation, Decision)
         .outerjoin(Decision, (Decision.site_id == Observation.site_id) & (Decision.zone_id == Observation.zone_id)
                    & (Decision.tick_time == Observation.tick_time))
         .where(Observation.site_id == site_id, Observation.zone_id == zone_id, Observation.tick_time < until,
                (Observation.tick_time > lo) if after else (Observation.tick_time >= lo))
         .order_by(Observation.tick_time).limit(limit))
    with store.sessions() as s:
        return [tuple(r) for r in s.execute(q).all()]


def decision_page(store: Store, site_id: int, *, zone_id: str | None, source: str | None, since: datetime | None,
                  until: datetime | None, cursor: int | None, limit: int) -> list[Decision]:
    """Decisions, newest first, below the id ``cursor``."""
    q = select(Decision).where(Decision.site_id == site_id)
    if zone_id is not None:
        q = q.where(Decision.zone_id == zone_id)
    if source is not None:
        q = q.where(Decision.source == source)
    if since is not None:
        q = q.where(Decision.tick_time >= since)
    if until is not None:
        q = q.where(Decision.tick_time < until)
    if cursor is not None:
        q = q.where(Decision.id < cursor)
    with store.sessions() as s:
        return list(s.scalars(q.order_by(Decision.id.desc()).limit(limit)))


def override_page(store: Store, site_id: int, *, zone_id: str | None, status: str | None, now: datetime | None,
                  cursor: int | None, limit: int) -> list[Override]:
    """Overrides, newest first, by status at ``now`` (active / scheduled / expired / cancelled)."""
    q = select(Override).where(Override.site_id == site_id)
    if zone_id is not None:
        q = q.where(Override.zone_id == zone_id)
    if status == "cancelled":
        q = q.where(Override.cancelled_at.is_not(None))
    elif status in ("active", "expired", "scheduled"):
        q = q.where(Override.cancelled_at.is_(None))
        if now is not None:
            if status == "active":
                q = q.where(Override.starts_at <= now, Override.expires_at > now)
            elif status == "expired":
                q = q.where(Override.expires_at <= now)
            else:
                q = q.where(Override.starts_at > now, Override.expires_at > now)
        elif status != "active":
            q = q.where(False)
    if cursor is not None:
        q = q.where(Override.id < cursor)
    with store.sessions() as s:
        return list(s.scalars(q.order_by(Override.id.desc()).limit(limit)))


def get_override(store: Store, override_id: int) -> Override | None:
    with store.sessions() as s:
        return s.get(Override, override_id)


def get_model(store: Store, model_id: int) -> ModelRecord | None:
    with store.sessions() as s:
        return s.get(ModelRecord, model_id)


def audit_page(store: Store, *, action: str | None, actor: str | None, target: str | None, cursor: int | None,
               limit: int) -> list[AuditRecord]:
    q = select(AuditRecord)
    if action is not None:
        q = q.where(AuditRecord.action == action)
    if actor is not None:
        q = q.where(AuditRecord.actor == actor)
    if target is not None:
        q = q.where(AuditRecord.target == target)
    if cursor is not None:
        q = q.where(AuditRecord.id < cursor)
    with store.sessions() as s:
        return list(s.scalars(q.order_by(AuditRecord.id.desc()).limit(limit)))


def control_modes(store: Store, site_id: int) -> dict[str, ControlMode]:
    with store.sessions() as s:
        return {r.scope: r for r in s.scalars(select(ControlMode).where(ControlMode.site_id == site_id))}


_T = Override.__table__
# Built once: a statement object memoizes its cache key, so the hot path skips SQL compilation.
_SEL_OLDER = (select(_T).where(_T.c.site_id == bindparam("p_site"), _T.c.zone_id.in_(bindparam("p_zones", expanding=True)),
                               _T.c.cancelled_at.is_(None), _T.c.expires_at > bindparam("p_now"))
              .order_by(_T.c.id))
_INSERT = insert(_T).returning(_T.c.id, sort_by_parameter_order=True)
_SUPERSEDE = update(_T).where(_T.c.id == bindparam("p_id")).values(cancelled_at=bindparam("p_cancelled"))
_AUDIT = insert(AuditRecord.__table__)

# The same statements for PostgreSQL's multi-statement strings (psycopg's placeholders), from the tables' columns.
_OVR_COLS = [c.name for c in _T.columns]
_OVR_INSERT_COLS = [c for c in _OVR_COLS if c != "id"]
_AUDIT_COLS = [c.name for c in AuditRecord.__table__.columns if c.name != "id"]
_PG_SEL_OLDER = (f"SELECT {', '.join(_OVR_COLS)} FROM {_T.name} WHERE site_id = %s AND zone_id = ANY(%s) "
                 "AND cancelled_at IS NULL AND expires_at > %s ORDER BY id")
_PG_INSERT = (f"INSERT INTO {_T.name} ({', '.join(_OVR_INSERT_COLS)}) "
              f"VALUES ({', '.join(['%s'] * len(_OVR_INSERT_COLS))}) RETURNING id")
_PG_SUPERSEDE = f"UPDATE {_T.name} SET cancelled_at = %s WHERE id = %s"
_PG_AUDIT_HEAD = f"INSERT INTO {AuditRecord.__table__.name} ({', '.join(_AUDIT_COLS)}) VALUES "
_PG_AUDIT_ROW = f"({', '.join(['%s'] * len(_AUDIT_COLS))})"


def _older_rows(items: list[dict]) -> tuple[int, list[str], datetime]:
    """The read of the zones' active overrides a batch may supersede: site, zones, earliest start."""
    return items[0]["site_id"], sorted({v["zone_id"] for v in items}), min(v["starts_at"] for v in items)


def _supersede(ids: list[int], items: list[dict], older_rows, view: Callable) -> tuple[list, list[dict], list[dict]]:
    """Each new row (its id, its values) in batch order against the zone's rows not cancelled so
    far (``older_rows``: the store's, by id): the results, the supersedes, the audit records."""
    active: dict[str, list] = {}  # zone -> its rows not cancelled so far, by id
    for o in older_rows:
        active.setdefault(o.zone_id, []).append(o)
    out, audits, cancels = [], [], []
    for i, values in zip(ids, items):
        row = SimpleNamespace(id=i, **values)
        now, actor, wall = row.starts_at, row.created_by, row.created_at
        zone = active.setdefault(row.zone_id, [])
        older = [o for o in zone if o.expires_at > now]
        if older:
            zone[:] = [o for o in zone if o.expires_at <= now]
            cancels.extend({"p_id": o.id, "p_cancelled": now} for o in older)
            for o in older:
                before = view(o, now)
                after = {**before, "cancelled_at": now.isoformat(), "status": "cancelled", "superseded_by": row.id}
                audits.append(dict(at=wall, actor=actor, action="override.supersede", target=f"override:{o.id}",
                                   before=before, after=after))
        audits.append(dict(at=wall, actor=actor, action="override.create", target=f"override:{row.id}",
                           before=None, after=view(row, now)))
        zone.append(row)
        out.append((row, older))
    return out, cancels, audits


def insert_overrides(store: Store, items: list[dict], view: Callable, conn=None) -> list[tuple[SimpleNamespace, list]]:
    """Insert a batch of overrides as if one after the other, each superseding its zone's older
    active ones, audited (``view(row, now)``: the audit record's picture of an override); a later
    one in the batch supersedes an earlier one of the same zone. One transaction, committed (and
    so durable: synchronous commit) before this returns. A constant number of statements whatever
    the batch size (one read of the zones' active overrides, the inserts, the supersedes, the
    audit records): a burst costs the single writer less per request, not more. On PostgreSQL
    they go in two round trips (BEGIN, read and inserts; then supersedes, audit and COMMIT).
    ``conn``: a connection the caller holds, not in a transaction (else one from the pool)."""
    if conn is None:
        with store.engine.connect() as conn:
            return insert_overrides(store, items, view, conn)
    if conn.dialect.name == "postgresql":
        return _insert_overrides_pg(conn, items, view)
    with conn.begin():
        return insert_overrides_in(conn, items, view)


def insert_overrides_in(conn, items: list[dict], view: Callable) -> list[tuple[SimpleNamespace, list]]:
    """:func:`insert_overrides` in the caller's transaction (SQLAlchemy Core; any backend), one
    statement after the other."""
    site_id, zones, earliest = _older_rows(items)
    older_rows = conn.execute(_SEL_OLDER, {"p_site": site_id, "p_zones": zones, "p_now": earliest}).all()
    ids = [r.id for r in conn.execute(_INSERT, items)] if len(items) > 1 else \
        [conn.execute(_INSERT, items[0]).scalar_one()]
    out, cancels, audits = _supersede(ids, items, older_rows, view)
    if cancels:
        conn.execute(_SUPERSEDE, cancels)
    conn.execute(_AUDIT, audits)
    return out


def _insert_overrides_pg(sa_conn, items: list[dict], view: Callable) -> list[tuple[SimpleNamespace, list]]:
    """:func:`insert_overrides` on PostgreSQL in two round trips, each one query string of several
    statements: BEGIN, the read and the inserts; then the supersedes, the audit records and
    COMMIT. Each statement waited for on its own (seven round trips a batch, with the pool's
    pre-ping), or even queued in psycopg's pipeline (a poll per statement, ~30 a batch), gave the
    GIL away at every wait, and each wait is a wakeup of the server and of this thread: on two
    busy cores, with the event loop holding the GIL on the other thread, each costs milliseconds.
    Several statements in one query string take the simple query protocol, so the parameters are
    bound client-side (psycopg's ClientCursor: its dumpers quote them, as literals of their
    types; the JSON is the text ``json.dumps`` makes, as SQLAlchemy's JSON type writes it). The
    connection is in autocommit so that BEGIN and COMMIT are statements of these strings, not
    round trips of their own; COMMIT is the usual synchronous one: the batch is durable when this
    returns. A failed statement ends its string; the transaction is rolled back."""
    from psycopg import ClientCursor, pq
    from psycopg.rows import namedtuple_row
    from psycopg.types.json import Json

    sa_conn.execution_options(isolation_level="AUTOCOMMIT")  # reset when the pool takes it back
    dbapi = sa_conn.connection.driver_connection  # psycopg.Connection
    try:
        with statement_deadline(dbapi), ClientCursor(dbapi, row_factory=namedtuple_row) as cur:
            cur.execute(";\n".join(["BEGIN", _PG_SEL_OLDER] + [_PG_INSERT] * len(items)),  # round trip 1
                        [*_older_rows(items), *(v[c] for v in items for c in _OVR_INSERT_COLS)])
            cur.nextset()  # BEGIN's
            older_rows = cur.fetchall()
            ids = []
            while cur.nextset():
                ids.append(cur.fetchone().id)
            out, cancels, audits = _supersede(ids, items, older_rows, view)
            rows = [tuple(Json(a[c]) if c in ("before", "after") else a[c] for c in _AUDIT_COLS) for a in audits]
            audit_sql = _PG_AUDIT_HEAD + ", ".join([_PG_AUDIT_ROW] * len(rows))
            cur.execute(";\n".join([_PG_SUPERSEDE] * len(cancels) + [audit_sql, "COMMIT"]),  # round trip 2
                        [x for c in cancels for x in (c["p_cancelled"], c["p_id"])] + [x for r in rows for x in r])
    except BaseException:
        if not dbapi.closed and dbapi.pgconn.transaction_status != pq.TransactionStatus.IDLE:
            dbapi.rollback()  # the pool resets autocommit only on an idle connection
        raise
    return out


def cancel_override(store: Store, site_id: int, override_id: int, now: datetime, actor: str, wall: datetime,
                    check: Callable[[Override | None], None], view: Callable) -> Override:
    """Cancel one override of the site at ``now``, audited; ``check(row or None)`` raises to refuse
    (inside the transaction: nothing changes then)."""
    with store.sessions.begin() as s:
        o = s.get(Override, override_id)
        o = o if o is not None and o.site_id == site_id else None
        check(o)
        before = view(o, now)
        o.cancelled_at = now
        audit(s, actor, "override.cancel", f"override:{o.id}", before, view(o, now), wall)
    return o


# ------------------------------------------------------------------------------------ air handlers
# Asked every tick (as Store.active_overrides): built once, and checked for a row first (db.any_row).
_ACTIVE_AHU_OVERRIDE = (AhuOverride.site_id == bindparam("p_site"), AhuOverride.cancelled_at.is_(None),
                        AhuOverride.starts_at <= bindparam("p_now"), AhuOverride.expires_at > bindparam("p_now"))
_ACTIVE_AHU_OVERRIDES = (select(AhuOverride).where(*_ACTIVE_AHU_OVERRIDE)
                         .order_by(AhuOverride.created_at, AhuOverride.id))
_ANY_ACTIVE_AHU_OVERRIDE = select(literal(1)).where(*_ACTIVE_AHU_OVERRIDE).limit(1)


def active_ahu_overrides(store: Store, site_id: int, now: datetime) -> dict[str, AhuOverride]:
    """The newest active AHU override per AHU at ``now`` (a later one supersedes an earlier one)."""
    params = {"p_site": site_id, "p_now": now}
    if not any_row(store.engine, _ANY_ACTIVE_AHU_OVERRIDE, params):
        return {}
    with store.sessions() as s:
        return {o.ahu_id: o for o in s.scalars(_ACTIVE_AHU_OVERRIDES, params)}


def ahu_rows_at(store: Store, site_id: int, tick_time: datetime) -> tuple[dict[str, AhuObservation],
                                                                          dict[str, AhuDecision]]:
    """Each AHU's observation and decision of one tick, by AHU id."""
    with store.sessions() as s:
        obs = {o.ahu_id: o for o in s.scalars(select(AhuObservation).where(
            AhuObservation.site_id == site_id, AhuObservation.tick_time == tick_time))}
        dec = {d.ahu_id: d for d in s.scalars(select(AhuDecision).where(
            AhuDecision.site_id == site_id, AhuDecision.tick_time == tick_time))}
    return obs, dec


def ahu_override_page(store: Store, site_id: int, *, ahu_id: str | None, status: str | None, now: datetime | None,
                      cursor: int | None, limit: int) -> list[AhuOverride]:
    """AHU overrides, newest first, by status at ``now`` (active / scheduled / expired / cancelled)."""
    q = select(AhuOverride).where(AhuOverride.site_id == site_id)
    if ahu_id is not None:
        q = q.where(AhuOverride.ahu_id == ahu_id)
    if status == "cancelled":
        q = q.where(AhuOverride.cancelled_at.is_not(None))
    elif status in ("active", "expired", "scheduled"):
        q = q.where(AhuOverride.cancelled_at.is_(None))
        if now is None:  # no site clock yet: nothing has expired or is waiting
            q = q.where(status == "active")
        elif status == "active":
            q = q.where(AhuOverride.starts_at <= now, AhuOverride.expires_at > now)
        elif status == "expired":
            q = q.where(AhuOverride.expires_at <= now)
        else:
            q = q.where(AhuOverride.starts_at > now, AhuOverride.expires_at > now)
    if cursor is not None:
        q = q.where(AhuOverride.id < cursor)
    with store.sessions() as s:
        return list(s.scalars(q.order_by(AhuOverride.id.desc()).limit(limit)))


def insert_ahu_override(store: Store, values: dict, view: Callable) -> tuple[AhuOverride, list[AhuOverride]]:
    """Insert an AHU override, superseding the AHU's older ones still in force at its start; all
    audited (``ahu_override.create`` / ``ahu_override.supersede``) in one transaction."""
    with store.sessions.begin() as s:
        now, actor, wall = values["starts_at"], values["created_by"], values["created_at"]
        older = list(s.scalars(select(AhuOverride).where(
            AhuOverride.site_id == values["site_id"], AhuOverride.ahu_id == values["ahu_id"],
            AhuOverride.cancelled_at.is_(None), AhuOverride.expires_at > now).order_by(AhuOverride.id)))
        row = AhuOverride(**values)
        s.add(row)
        s.flush()
        for o in older:
            before = view(o, now)
            o.cancelled_at = now
            audit(s, actor, "ahu_override.supersede", f"ahu_override:{o.id}", before,
                  {**view(o, now), "superseded_by": row.id}, wall)
        audit(s, actor, "ahu_override.create", f"ahu_override:{row.id}", None, view(row, now), wall)
    return row, older


def get_ahu_override(store: Store, override_id: int) -> AhuOverride | None:
    with store.sessions() as s:
        return s.get(AhuOverride, override_id)


def cancel_ahu_override(store: Store, site_id: int, ahu_id: str, override_id: int, now: datetime, actor: str,
                        wall: datetime, check: Callable[[AhuOverride | None], None], view: Callable) -> AhuOverride:
    """Cancel one override of the AHU at ``now``, audited; ``check(row or None)`` raises to refuse
    (inside the transaction: nothing changes then)."""
    with store.sessions.begin() as s:
        o = s.get(AhuOverride, override_id)
        o = o if o is not None and o.site_id == site_id and o.ahu_id == ahu_id else None
        check(o)
        before = view(o, now)
        o.cancelled_at = now
        audit(s, actor, "ahu_override.cancel", f"ahu_override:{o.id}", before, view(o, now), wall)
    return o


# ------------------------------------------------------------------------------------ API tokens
def insert_token(store: Store, row: ApiToken, actor: str, now: datetime) -> ApiToken | None:
    """Add a token row, audited (``token.create``); None, and nothing written, when a token of
    that name exists already."""
    with store.sessions.begin() as s:
        if s.scalar(select(ApiToken.id).where(ApiToken.name == row.name)) is not None:
            return None
        s.add(row)
        s.flush()
        audit(s, actor, "token.create", f"token:{row.name}", None,
              {"name": row.name, "role": row.role, "key_id": row.key_id}, now)
    return row


def revoke_token(store: Store, name: str, actor: str, now: datetime) -> ApiToken | None:
    """Mark the named token revoked, audited (``token.revoke``; a revoked one stays as it is);
    None when there is no token of that name."""
    with store.sessions.begin() as s:
        row = s.scalar(select(ApiToken).where(ApiToken.name == name))
        if row is None:
            return None
        if row.revoked_at is None:
            row.revoked_at = now
            audit(s, actor, "token.revoke", f"token:{name}", {"revoked": False}, {"revoked": True}, now)
    return row


def list_tokens(store: Store) -> list[ApiToken]:
    with store.sessions() as s:
        return list(s.scalars(select(ApiToken).order_by(ApiToken.id)))


def token_by_key_id(store: Store, key_id: str) -> ApiToken | None:
    with store.sessions() as s:
        return s.scalar(select(ApiToken).where(ApiToken.key_id == key_id))


def touch_token(store: Store, token_id: int, now: datetime) -> None:
    """When the token was last verified."""
    with store.sessions.begin() as s:
        r = s.get(ApiToken, token_id)
        if r is not None:
            r.last_used_at = now


def first_tick_time(store: Store, site_id: int) -> datetime | None:
    """The site time of the site's first stored tick (None: the site has not ticked yet)."""
    with store.sessions() as s:
        return s.scalar(select(func.min(Tick.tick_time)).where(Tick.site_id == site_id))


def list_sites(store: Store, *, names: list[str] | None = None, controller: str | None = None) -> list[Site]:
    """The store's sites by id (those named, or those run by ``controller``: "auto" = live daemons)."""
    q = select(Site).order_by(Site.id)
    if names is not None:
        q = q.where(Site.name.in_(names))
    if controller is not None:
        q = q.where(Site.controller == controller)
    with store.sessions() as s:
        return list(s.scalars(q))
