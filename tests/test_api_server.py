"""Shared harness of the API tests (a real daemon on the simulated office, stepped tick by tick,
served by a real uvicorn server on a free loopback port), plus the transport-level tests: body
limit, malformed JSON, CORS closed by default, the error shape, no default credentials."""

from __future__ import annotations

import socket
import threading
import time
from contextlib import contextmanager
from pathlib import Path

import httpx
import pytest

from service.settings import Settings
from tests.conftest import EXAMPLE_SITE, short_site


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def iso_site(days: int = 2):
    from service.site import load_site

    site = load_site(EXAMPLE_SITE)
    site = short_site(site, days=days)
    return site.model_copy(update={"site": site.site.model_copy(update={"comfort_model": "iso"})})


class Harness:
    """A stepped daemon (no scheduler job: tests call ``tick()``), an HTTP server and tokens."""

    def __init__(self, tmp: Path, *, ticks: int = 2, settings: dict | None = None, days: int = 2, site=None):
        from service.api.auth import create_token
        from service.daemon import Daemon

        self.tmp = tmp
        self.settings = Settings(data_dir=tmp, accelerated=False, **(settings or {}))
        self.daemon = Daemon(self.settings, site=site or iso_site(days))
        self.daemon.start()
        try:  # stepped: the tests drive the ticks
            self.daemon.scheduler.remove_job("tick")
        except Exception:  # noqa: BLE001 - the first tick may have run already; fine
            pass
        while self.daemon.ticks_done < ticks:
            assert self.tick(), self.daemon.last_error
        self.tokens = {role: create_token(self.daemon.store, f"test-{role}", role)[0]
                       for role in ("viewer", "operator", "admin")}
        self.port = free_port()
        self.base = f"http://127.0.0.1:{self.port}"
        self._serve()

    def _serve(self) -> None:
        import uvicorn

        from service.api.app import create_app

        self.app = create_app(self.daemon)
        from service.api.http import http_protocol

        config = uvicorn.Config(self.app, host="127.0.0.1", port=self.port, log_level="warning", access_log=False,
                                http=http_protocol())
        self.server = uvicorn.Server(config)
        self.thread = threading.Thread(target=self.server.run, daemon=True)
        self.thread.start()
        deadline = time.time() + 30
        while time.time() < deadline:
            try:
                if httpx.get(f"{self.base}/healthz", timeout=1).status_code == 200:
                    return
            except httpx.HTTPError:
                time.sleep(0.05)
        raise RuntimeError("the API server did not start")

    def tick(self) -> bool:
        return self.daemon.tick_once()

    def client(self, role: str | None = None, token: str | None = None) -> httpx.Client:
        headers = {}
        tok = token if token is not None else (self.tokens[role] if role else None)
        if tok:
            headers["Authorization"] = f"Bearer {tok}"
        return httpx.Client(base_url=self.base, headers=headers, timeout=30)

    def close(self) -> None:
        self.server.should_exit = True
        self.thread.join(timeout=10)
        self.daemon.stop()


@contextmanager
def harness(tmp: Path, **kw):
    h = Harness(tmp, **kw)
    try:
        yield h
    finally:
        h.close()


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    with harness(tmp_path_factory.mktemp("api-server"), ticks=1) as h:
        yield h


# ------------------------------------------------------------------------------------ tests
def test_no_default_credentials_and_error_shape(server):
    with server.client() as c:
        r = c.get("/api/v1/zones")
        assert r.status_code == 401
        assert r.headers["www-authenticate"].startswith("Bearer")
        body = r.json()
        assert set(body) == {"error"} and body["error"]["code"] == "unauthorized"
        assert set(body["error"]) == {"code", "message", "details"}
        for bad in ("nope", "rgl_x_y", "Basic abc", server.tokens["admin"] + "x"):
            r = c.get("/api/v1/me", headers={"Authorization": f"Bearer {bad}"})
            assert r.status_code == 401, bad
        assert c.get("/api/v1/nothing-here").json()["error"]["code"] == "not_found"


def test_malformed_json_is_400_and_validation_names_the_field(server):
    with server.client("operator") as c:
        r = c.post("/api/v1/overrides", content=b'{"zone_id": "core_bot", ', headers={"Content-Type": "application/json"})
        assert r.status_code == 400 and r.json()["error"]["code"] == "malformed_json"
        r = c.post("/api/v1/overrides", json={"zone_id": "core_bot", "reason": "x", "duration_minutes": 10,
                                              "zone_temp_setpoint_c": "warm"})
        assert r.status_code == 422
        err = r.json()["error"]
        assert err["code"] == "validation_error"
        assert any(d["field"] == "body.zone_temp_setpoint_c" for d in err["details"])
        r = c.post("/api/v1/overrides", json={"zone_id": "core_bot", "reason": "x", "duration_minutes": 10,
                                              "zone_temp_setpoint_c": 22, "colour": "red"})
        assert r.status_code == 422 and any(d["field"] == "body.colour" for d in r.json()["error"]["details"])


def test_wrong_content_type_is_415_and_405_names_the_methods(server):
    with server.client("operator") as c:
        r = c.post("/api/v1/overrides", content=b'{"zone_id": "core_bot"}', headers={"Content-Type": "text/plain"})
        assert r.status_code == 415 and r.json()["error"]["code"] == "unsupported_media_type"
        r = c.patch("/api/v1/overrides")
        assert r.status_code == 405 and r.json()["error"]["code"] == "method_not_allowed"
        assert set(r.headers["allow"].split(", ")) == {"GET", "POST"}  # HEAD is not routed (FastAPI)


def test_body_size_limit_is_413(server):
    limit = server.settings.api_max_body_bytes
    with server.client("admin") as c:
        big = b'{"zone_id": "core_bot", "reason": "' + b"x" * (limit + 10) + b'"}'
        r = c.post("/api/v1/overrides", content=big, headers={"Content-Type": "application/json"})
        assert r.status_code == 413 and r.json()["error"]["code"] == "payload_too_large"

        def chunks():  # no Content-Length: streamed, counted as it arrives
            for _ in range(limit // 1000 + 2):
                yield b" " * 1000

        r = c.post("/api/v1/overrides", content=chunks(), headers={"Content-Type": "application/json"})
        assert r.status_code == 413


def test_cors_closed_by_default(server):
    with server.client("viewer") as c:
        r = c.get("/api/v1/zones", headers={"Origin": "http://evil.example"})
        assert r.status_code == 200 and "access-control-allow-origin" not in r.headers
        r = c.options("/api/v1/zones", headers={"Origin": "http://evil.example", "Access-Control-Request-Method": "GET"})
        assert "access-control-allow-origin" not in r.headers


@contextmanager
def serve_app(app):
    import uvicorn

    port = free_port()
    server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=port, log_level="warning"))
    t = threading.Thread(target=server.run, daemon=True)
    t.start()
    base = f"http://127.0.0.1:{port}"
    deadline = time.time() + 20
    while time.time() < deadline:
        try:
            httpx.get(f"{base}/healthz", timeout=1)
            break
        except httpx.HTTPError:
            time.sleep(0.05)
    try:
        with httpx.Client(base_url=base, timeout=10) as c:
            yield c
    finally:
        server.should_exit = True
        t.join(timeout=10)


def test_cors_open_only_for_configured_origins(tmp_path):
    from service.api.app import create_app

    class D:  # create_app needs only these attributes to mount
        settings = Settings(data_dir=tmp_path, api_cors_origins=["http://console.example"])
        store = None

    app = create_app(D())
    with serve_app(app) as c:
        r = c.options("/api/v1/zones", headers={"Origin": "http://console.example", "Access-Control-Request-Method": "GET"})
        assert r.headers.get("access-control-allow-origin") == "http://console.example"
        r = c.options("/api/v1/zones", headers={"Origin": "http://evil.example", "Access-Control-Request-Method": "GET"})
        assert r.headers.get("access-control-allow-origin") is None


def test_tokens_are_stored_as_salted_hashes_only(server):
    from sqlalchemy import select

    from service.store.auth_models import ApiToken

    with server.daemon.store.sessions() as s:
        rows = list(s.scalars(select(ApiToken)))
    assert {r.role for r in rows} >= {"viewer", "operator", "admin"}
    for r in rows:
        tok = server.tokens.get(r.role)
        secret = tok.split("_", 2)[2]
        for v in (r.hash_hex, r.salt_hex, r.key_id, r.name):
            assert secret not in v and tok not in v
        assert len(r.salt_hex) == 32 and r.hash_scheme.startswith("scrypt$")
    assert len({r.salt_hex for r in rows}) == len(rows)


def test_token_cli_prints_once_and_stores_only_a_hash(tmp_path, monkeypatch):
    import typer
    from typer.testing import CliRunner

    from service.api.auth import TokenVerifier
    from service.cli.token import register
    from service.store.db import Store

    monkeypatch.setenv("REGULA_DATA_DIR", str(tmp_path))
    monkeypatch.delenv("REGULA_DATABASE_URL", raising=False)
    app = typer.Typer()

    @app.callback()
    def _main() -> None:
        pass

    register(app)
    runner = CliRunner()
    r = runner.invoke(app, ["token", "create", "--role", "operator", "--name", "night-shift"])
    assert r.exit_code == 0, r.output
    token = r.stdout.strip().splitlines()[0]
    assert token.startswith("rgl_")
    assert runner.invoke(app, ["token", "create", "--role", "operator", "--name", "night-shift"]).exit_code == 2
    assert runner.invoke(app, ["token", "create", "--role", "root", "--name", "x"]).exit_code == 2
    listed = runner.invoke(app, ["token", "list"])
    assert "night-shift" in listed.stdout and token.split("_", 2)[2] not in listed.stdout
    store = Store(Settings(data_dir=tmp_path).database_url)
    try:
        who = TokenVerifier(store).verify(token)
        assert who is not None and who.role == "operator" and who.actor == "token:night-shift"
        assert runner.invoke(app, ["token", "revoke", "--name", "night-shift"]).exit_code == 0
        assert TokenVerifier(store).verify(token) is None
        raw = (tmp_path / "regula.db").read_bytes()
        assert token.split("_", 2)[2].encode() not in raw
    finally:
        store.close()


@pytest.mark.postgres
def test_overrides_and_audit_on_postgresql(tmp_path, pg_url):
    with harness(tmp_path, ticks=1, settings={"database_url": pg_url}) as h:
        with h.client("operator") as c:
            body = {"zone_id": "core_bot", "zone_temp_setpoint_c": 22.0, "reason": "pg", "duration_minutes": 30}
            a = c.post("/api/v1/overrides", json=body)
            assert a.status_code == 201, a.text
            b = c.post("/api/v1/overrides", json={**body, "zone_temp_setpoint_c": 22.5}).json()
            assert b["superseded"] == [a.json()["id"]]
            assert c.post(f"/api/v1/overrides/{b['id']}/cancel").json()["status"] == "cancelled"
            assert c.get("/api/v1/zones").status_code == 200
        with h.client("admin") as c:
            actions = [i["action"] for i in c.get("/api/v1/audit").json()["items"]]
            assert {"override.create", "override.supersede", "override.cancel"} <= set(actions)
            assert c.put("/api/v1/modes/floor-1", json={"mode": "rbc"}).status_code == 200


def test_token_kdf_runs_once_per_token_and_an_expiry_revalidates_by_the_row(tmp_path, monkeypatch):
    """A cache expiry costs a row read, not a KDF run per request in flight (the API's once-a-minute
    tail); concurrent first requests share one KDF run; a revocation or a wrong secret still fails."""
    from concurrent.futures import ThreadPoolExecutor

    from service.api import auth
    from service.store.db import Store

    store = Store(f"sqlite:///{tmp_path / 'r.db'}")
    store.upgrade()
    try:
        token, _ = auth.create_token(store, "herd", "operator")
        runs = []
        real = auth._kdf
        monkeypatch.setattr(auth, "_kdf", lambda *a: (runs.append(1), time.sleep(0.05), real(*a))[2])
        v = auth.TokenVerifier(store, ttl_s=0.2)
        with ThreadPoolExecutor(16) as pool:
            who = list(pool.map(lambda _: v.verify(token), range(32)))
        assert all(w is not None and w.role == "operator" for w in who) and len(runs) == 1
        time.sleep(0.25)  # expired: revalidated by its row, no KDF
        with ThreadPoolExecutor(16) as pool:
            assert all(pool.map(lambda _: v.verify(token), range(32)))
        assert len(runs) == 1
        wrong = token[:-4] + ("aaaa" if not token.endswith("aaaa") else "bbbb")
        assert v.verify(wrong) is None and len(runs) == 2  # another secret: the KDF, and refused
        auth.revoke_token(store, "herd")
        time.sleep(0.25)
        assert v.verify(token) is None  # revoked elsewhere: refused at the next revalidation
    finally:
        store.close()
