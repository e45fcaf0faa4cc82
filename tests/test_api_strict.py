"""Regression tests of the API defects of issue #17 item 6, each against the real uvicorn server in
front of a real daemon (tests.test_api_server.harness): calendar-edge date-times, strict request
types, the Allow header, free-text and minimum-length rules, the malformed-Content-Length error
body, and the domain rules stated in the OpenAPI document."""

from __future__ import annotations

import socket
import time
from datetime import datetime, timedelta

import pytest

from tests.test_api_server import harness


@pytest.fixture(scope="module")
def api(tmp_path_factory):
    with harness(tmp_path_factory.mktemp("api-strict"), ticks=1) as h:
        yield h


def body(**kw):
    return {"zone_id": "core_bot", "zone_temp_setpoint_c": 22.0, "reason": "strict test", "duration_minutes": 30,
            **kw}


def fields(r) -> set[str]:
    assert r.status_code == 422, r.text
    err = r.json()["error"]
    assert err["code"] == "validation_error", err
    return {d["field"] for d in err["details"]}


def site_clock(c) -> datetime:
    return datetime.fromisoformat(c.get("/api/v1/sites").json()[0]["clock"])


def test_aware_times_at_the_calendar_edge_are_422_naming_the_field(api):
    with api.client("operator") as c:
        r = c.post("/api/v1/overrides", json=body(duration_minutes=None, expires_at="9999-12-31T23:59:59-14:00"))
        assert "body.expires_at" in fields(r)
        assert "UTC" in r.text
        assert "query.since" in fields(c.get("/api/v1/decisions", params={"since": "9999-12-31T23:59:59-14:00"}))
        assert "query.until" in fields(c.get("/api/v1/decisions", params={"until": "0001-01-01T00:00:00+14:00"}))
        r = c.get("/api/v1/zones/core_bot/history?until=0001-01-01T00:00:00%2B14:00")
        assert "query.until" in fields(r)
        assert "query.after" in fields(c.get("/api/v1/zones/core_bot/history",
                                             params={"after": "9999-12-31T23:59:59-14:00"}))
        # in range, an offset is taken to UTC and works
        assert c.get("/api/v1/decisions", params={"since": "2000-01-01T00:00:00+02:00"}).status_code == 200
        clock = site_clock(c)
        r = c.get("/api/v1/zones/core_bot/history", params={"until": (clock + timedelta(hours=2)).isoformat() + "+02:00"})
        assert r.status_code == 200, r.text
        assert datetime.fromisoformat(r.json()["until"]) == clock + timedelta(seconds=0)


def test_a_bare_number_is_not_a_date_time(api):
    with api.client("operator") as c:
        for q in ("0.5", "0", "1700000000", "true", "2017-01-01", "2017-01-01 09:00:00", "2017-01-01T25:00:00"):
            assert "query.until" in fields(c.get("/api/v1/zones/core_bot/history", params={"until": q})), q
            assert "query.since" in fields(c.get("/api/v1/decisions", params={"since": q})), q
        clock = site_clock(c)
        for v in (0.5, 1700000000, True):
            assert "body.expires_at" in fields(c.post("/api/v1/overrides", json=body(duration_minutes=None,
                                                                                     expires_at=v)))
        assert c.post("/api/v1/overrides", json=body(duration_minutes=None,
                                                     expires_at=(clock + timedelta(hours=1)).isoformat())
                      ).status_code == 201


def test_numeric_and_boolean_body_fields_are_strict(api):
    with api.client("operator") as c:
        for name, bad in (("zone_temp_setpoint_c", "22"), ("zone_temp_setpoint_c", True), ("deadband_c", "2"),
                          ("supply_airflow_setpoint_cfm", False), ("duration_minutes", "30"),
                          ("duration_minutes", True), ("apply_now", "true"), ("apply_now", 1), ("reason", 5),
                          ("zone_id", 7)):
            assert f"body.{name}" in fields(c.post("/api/v1/overrides", json=body(**{name: bad}))), (name, bad)
        r = c.post("/api/v1/overrides", json=body(zone_temp_setpoint_c=22))  # an integer is a number
        assert r.status_code == 201, r.text
        assert r.json()["zone_temp_setpoint_c"] == 22.0
    with api.client("admin") as c:
        assert "body.mode" in fields(c.put("/api/v1/modes/site", json={"mode": 1}))
        assert "body.zone_group" in fields(c.post("/api/v1/models/rollback", json={"zone_group": 3}))


def test_allow_names_the_methods_that_exist(api):
    with api.client("admin") as c:
        for path, methods in (("/api/v1/models/rollback", {"POST"}), ("/api/v1/models/1", {"GET"}),
                              ("/api/v1/models/1/promote", {"POST"}), ("/api/v1/overrides", {"GET", "POST"}),
                              ("/api/v1/modes/site", {"PUT"})):
            r = c.options(path)
            assert r.status_code == 405 and r.json()["error"]["code"] == "method_not_allowed", (path, r.text)
            assert set(r.headers["allow"].split(", ")) == methods, (path, r.headers["allow"])
            for m in methods:  # each one named is routed (not 405)
                assert c.request(m, path, json={} if m != "GET" else None).status_code != 405, (path, m)
        r = c.get("/api/v1/models/rollback")
        assert r.status_code == 405 and r.headers["allow"] == "POST"
        assert c.get("/api/v1/models/999999").status_code == 404


def test_reason_must_be_visible_text(api):
    with api.client("operator") as c:
        for bad in (" ", "   \t ", "\u3000", "\u200b", "a\x00b", "line\nbreak", "esc\x1b[31m", "abc\u202eevil",
                    "\u2066isolate\u2069", "mark\u200f"):
            assert "body.reason" in fields(c.post("/api/v1/overrides", json=body(reason=bad))), repr(bad)
        r = c.post("/api/v1/overrides", json=body(reason="  Réunion du comité 会议 🙂 "))
        assert r.status_code == 201, r.text
        assert r.json()["reason"] == "  Réunion du comité 会议 🙂 "


def test_an_override_lasts_at_least_the_documented_minimum(api):
    with api.client("operator") as c:
        for d in (1e-300, 1e-9, 0.5):
            assert "body.duration_minutes" in fields(c.post("/api/v1/overrides", json=body(duration_minutes=d))), d
        clock = site_clock(c)
        r = c.post("/api/v1/overrides", json=body(duration_minutes=None,
                                                  expires_at=(clock + timedelta(seconds=30)).isoformat()))
        assert "body.expires_at" in fields(r)
        assert r.json()["error"]["details"][0]["type"] == "too_short"
        r = c.post("/api/v1/overrides", json=body(duration_minutes=1))
        assert r.status_code == 201, r.text
        o = r.json()
        assert datetime.fromisoformat(o["expires_at"]) - datetime.fromisoformat(o["starts_at"]) == timedelta(minutes=1)
        doc = c.get("/openapi.json").json()
        props = doc["components"]["schemas"]["OverrideCreate"]["properties"]
        assert props["duration_minutes"]["anyOf"][0]["minimum"] == 1.0
        assert "at least 1 min" in props["expires_at"]["description"]


def raw(api, request: bytes) -> tuple[int, dict[str, str], bytes]:
    with socket.create_connection(("127.0.0.1", api.port), timeout=10) as s:
        s.sendall(request)
        data = b""
        while True:
            chunk = s.recv(65536)
            if not chunk:
                break
            data += chunk
    head, _, rest = data.partition(b"\r\n\r\n")
    lines = head.decode("latin-1").split("\r\n")
    headers = {k.strip().lower(): v.strip() for k, _, v in (line.partition(":") for line in lines[1:])}
    return int(lines[0].split(" ")[1]), headers, rest


def test_a_malformed_content_length_gets_the_json_error_body(api):
    import json

    tok = api.tokens["operator"]
    for cl in (b"abc", b"-1", b"1e3", b"12 34", b"99999999999999999999999", b"5, 6"):
        req = (b"POST /api/v1/overrides HTTP/1.1\r\nHost: x\r\nAuthorization: Bearer " + tok.encode()
               + b"\r\nContent-Type: application/json\r\nContent-Length: " + cl + b"\r\n\r\n{}")
        status, headers, payload = raw(api, req)
        assert status == 400, (cl, status, payload)
        assert headers["content-type"] == "application/json", (cl, headers)
        err = json.loads(payload)["error"]
        assert err["code"] == "bad_request" and set(err) == {"code", "message", "details"}, (cl, err)
    status, headers, payload = raw(api, b"GET /api/v1/zones HTTP/1.1\r\nHost: x\r\nBad Header\r\n\r\n")
    assert status == 400 and json.loads(payload)["error"]["code"] == "bad_request"


def test_openapi_states_the_domain_rules(api):
    import httpx
    import jsonschema

    doc = httpx.get(f"{api.base}/openapi.json").json()
    schema = doc["components"]["schemas"]["OverrideCreate"]
    v = jsonschema.Draft202012Validator(schema)
    base = {"zone_id": "core_bot", "reason": "r", "zone_temp_setpoint_c": 22.0}
    assert v.is_valid({**base, "duration_minutes": 30})
    assert v.is_valid({**base, "expires_at": "2017-01-01T10:00:00"})
    assert v.is_valid({**base, "expires_at": "2017-01-01T10:00:00", "duration_minutes": None})
    assert not v.is_valid({**base, "duration_minutes": 30, "expires_at": "2017-01-01T10:00:00"})
    assert not v.is_valid(base)
    assert not v.is_valid({"zone_id": "core_bot", "reason": "r", "duration_minutes": 30})
    assert not v.is_valid({**base, "duration_minutes": 30, "reason": "   "})
    assert not v.is_valid({**base, "duration_minutes": 30, "reason": "a\u202eb"})
    assert not v.is_valid({**base, "expires_at": "0.5"})
    hist = doc["paths"]["/api/v1/zones/{zone_id}/history"]["get"]
    assert hist["x-regula-max-range-days"] == 366 and "366 days" in hist["description"]
    params = {p["name"]: p for p in hist["parameters"]}
    assert "366 days" in params["since"]["description"] and "366 days" in params["until"]["description"]
    assert params["until"]["schema"]["anyOf"][0]["pattern"].startswith("^\\d{4}")
    # and the server enforces what the document says
    with api.client("viewer") as c:
        r = c.get("/api/v1/zones/core_bot/history", params={"since": "2016-01-01T00:00:00",
                                                           "until": "2017-01-02T00:00:01"})
        assert "query.since" in fields(r)
        r = c.get("/api/v1/zones/core_bot/history", params={"since": "2016-01-01T00:00:00",
                                                           "until": "2017-01-01T00:00:00"})
        assert r.status_code == 200, r.text
    with api.client("operator") as c:
        r = c.post("/api/v1/overrides", json=body(expires_at="2030-01-01T00:00:00"))
        assert r.status_code == 422 and "exactly one" in r.text


def test_a_batch_of_overrides_is_stored_exactly_as_one_by_one(db_url, example_site, tmp_path):
    """The override writer's group commit (one read, the inserts, the supersedes, the audit insert
    per batch; on PostgreSQL pipelined in two round trips) leaves the same rows and audit trail, to
    the stored JSON text, as the requests committed one at a time by the portable statements
    (SQLAlchemy Core, one after the other), on both backends: supersedes within the batch, across
    batches, expired ones left alone."""
    from sqlalchemy import create_engine, select, text

    from service.api.ops import _audit_view
    from service.store.queries import insert_overrides, insert_overrides_in
    from service.store.db import Store
    from service.store.models import AuditRecord, Override

    t0 = datetime(2017, 1, 1, 9, 0)
    ACTOR = "token:it's; -- 100% \\ \"q\" \u00fc"  # bound client-side on PostgreSQL: stored as given

    def item(zone, k, minutes, starts=0.0):
        return dict(site_id=None, zone_id=zone, zone_temp_setpoint_c=20.0 + k, deadband_c=None,
                    supply_airflow_setpoint_cfm=None, reason=f"r{k}", created_by=ACTOR,
                    created_at=datetime(2026, 1, 1, 0, 0, k), starts_at=t0 + timedelta(seconds=starts),
                    expires_at=t0 + timedelta(seconds=starts, minutes=minutes), cancelled_at=None)

    first = [item("a", 0, 30), item("b", 1, 0.01)]  # b's expires 0.6 s later: not superseded below
    batch = [item("a", 2, 30, 1), item("b", 3, 30, 2), item("a", 4, 30, 3), item("c", 5, 30, 3),
             item("a", 6, 30, 4)]

    def run(url, grouped: bool):
        store = Store(url)
        store.upgrade()
        sid = store.ensure_site(example_site, controller="rbc", name="batch")
        results = []
        for chunk in ([first, batch] if grouped else [[x] for x in first + batch]):
            chunk = [{**x, "site_id": sid} for x in chunk]
            if grouped:
                results += insert_overrides(store, chunk, _audit_view)
            else:
                with store.engine.begin() as conn:
                    results += insert_overrides_in(conn, chunk, _audit_view)
        with store.sessions() as s:
            rows = [tuple(o) for o in s.execute(select(Override.__table__).order_by(Override.id))]
            audit = [(a.action, a.target, a.before, a.after) for a in s.scalars(select(AuditRecord).order_by(AuditRecord.id))]
            as_text = "::text" if not url.startswith("sqlite") else ""  # the JSON as stored ('null', not NULL)
            audit_text = s.execute(text(f"SELECT before{as_text}, after{as_text} FROM audit ORDER BY id")).all()
        store.close()
        return [(r.id, [o.id for o in older]) for r, older in results], rows, audit, [tuple(a) for a in audit_text]

    if db_url.startswith("sqlite"):
        other = f"sqlite:///{tmp_path / 'one-by-one.db'}"
    else:  # a second clean schema in the same database would share the sequences: a fresh database
        import uuid

        name = f"regula_batch_{uuid.uuid4().hex[:8]}"
        admin = create_engine(db_url.rsplit("/", 1)[0] + "/postgres", isolation_level="AUTOCOMMIT")
        with admin.connect() as c:
            c.execute(text(f'CREATE DATABASE "{name}"'))
        other = db_url.rsplit("/", 1)[0] + f"/{name}"
    try:
        grouped = run(db_url, True)
        single = run(other, False)
    finally:
        if not db_url.startswith("sqlite"):
            with admin.connect() as c:
                c.execute(text(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)'))
            admin.dispose()
    assert grouped == single
    results, rows, _audit, audit_text = grouped
    cols = [c.name for c in Override.__table__.columns]
    assert audit_text[0][0] == "null" and len(audit_text) == 7 + 3  # 7 created, 3 superseded
    assert {r[cols.index("created_by")] for r in rows} == {ACTOR}
    by_reason = {d["reason"]: (d["id"], d["cancelled_at"]) for d in (dict(zip(cols, v)) for v in rows)}
    assert [older for _id, older in results] == [[], [], [by_reason["r0"][0]], [], [by_reason["r2"][0]], [],
                                                 [by_reason["r4"][0]]]
    assert by_reason["r1"][1] is None  # expired before r3 arrived: left alone
    assert by_reason["r6"][1] is None and by_reason["r4"][1] == t0 + timedelta(seconds=4)


@pytest.mark.postgres
def test_the_override_writer_outlives_a_dead_held_connection(pg_url, example_site, monkeypatch):
    """The writer keeps its connection between batches (no pre-ping round trip each): when the
    server cut it meanwhile, the next request is still committed, once, on a fresh connection;
    idle, the writer gives its connection back."""
    from sqlalchemy import func, select

    from service.api import ops
    from service.store.db import Store
    from service.store.models import AuditRecord, Override
    from tests.test_fault_tolerance import proxied

    monkeypatch.setattr(ops.OverrideWriter, "IDLE_RELEASE_S", 2.0)  # far longer than the cut below takes
    proxy, url = proxied(pg_url)
    proxy.start()
    store = Store(url)
    store.upgrade()

    class Daemon:  # what the writer uses of one
        pass

    daemon = Daemon()
    daemon.store = store
    sid = store.ensure_site(example_site, controller="rbc", name="held")
    t0 = datetime(2017, 1, 1, 9, 0)
    item = dict(site_id=sid, zone_id="core_bot", zone_temp_setpoint_c=21.0, deadband_c=None,
                supply_airflow_setpoint_cfm=None, reason="held", created_by="token:t", created_at=datetime(2026, 1, 1),
                starts_at=t0, expires_at=t0 + timedelta(minutes=30), cancelled_at=None)
    try:
        writer = ops.OverrideWriter(daemon)
        first, _ = writer.submit(item).result(timeout=30)
        held = writer._conn[1]  # held for the next batch
        proxy.cut()  # the held connection is reset under the writer
        proxy.restore()
        second, older = writer.submit({**item, "starts_at": t0 + timedelta(minutes=1),
                                       "zone_temp_setpoint_c": 22.0}).result(timeout=30)
        assert [o.id for o in older] == [first.id] and writer._conn[1] is not held  # the dead one discarded
        with store.sessions() as s:
            assert s.scalar(select(func.count()).select_from(Override)) == 2
            assert s.scalar(select(func.count()).select_from(AuditRecord)) == 3  # 2 created, 1 superseded
        deadline = time.monotonic() + 10
        while writer._conn is not None and time.monotonic() < deadline:
            time.sleep(0.05)
        assert writer._conn is None  # idle: given back
    finally:
        store.close()
        proxy.close()


def test_the_site_clock_is_revalidated_off_the_caller(api, monkeypatch):
    """The override path reads the site clock on the event loop: after a tick the last tick is read
    at once, otherwise an expired cache is served and re-read on another thread."""
    import threading
    import time

    from service.api import ops

    reads: list[str] = []
    real = api.daemon.store.last_tick

    def recording(site_id):
        reads.append(threading.current_thread().name)
        return real(site_id)

    monkeypatch.setattr(api.daemon.store, "last_tick", recording)
    monkeypatch.setattr(ops, "CACHE_TTL_S", 0.05)
    ops._tick_cache.pop(api.daemon, None)
    first = ops.last_tick(api.daemon)
    assert reads == [threading.current_thread().name] and first is not None
    deadline = time.time() + 10
    while time.time() < deadline and not any(r == "regula-api-clock" for r in reads):
        time.sleep(0.06)
        assert ops.last_tick(api.daemon).tick_time == first.tick_time  # served from the cache
    assert "regula-api-clock" in reads
    assert reads.count(threading.current_thread().name) == 1  # the caller read the store once only
    assert api.tick()  # a tick: the next call reads the new last tick at once
    assert ops.last_tick(api.daemon).tick_time > first.tick_time
    assert reads.count(threading.current_thread().name) == 2


def test_a_zones_cache_miss_is_recomputed_once_for_every_request_waiting(api, monkeypatch):
    """GET /zones after its cache expired: the requests that miss together share one recompute
    (each ran its own: on PostgreSQL under load, GET's tail)."""
    import threading
    from concurrent.futures import ThreadPoolExecutor

    from service.api import ops

    d = api.daemon
    runs = []
    real = ops.zones_status

    def slow(*a, **k):
        runs.append(threading.current_thread().name)
        time.sleep(0.2)  # every other request arrives while this one runs
        return real(*a, **k)

    monkeypatch.setattr(ops, "zones_status", slow)
    ops._zones_cache.pop(d, None)
    clk = ops.SiteClock(d)
    with ThreadPoolExecutor(16) as pool:
        bodies = list(pool.map(lambda _: ops.zones_json(d.store, d.site, clk, d.modes), range(16)))
    assert len(runs) == 1 and len(set(bodies)) == 1 and bodies[0].startswith(b"[")
    ops.bump(d)  # a mutation: the next request recomputes
    ops.zones_json(d.store, d.site, clk, d.modes)
    assert len(runs) == 2
