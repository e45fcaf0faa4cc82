"""The HTTP side of the daemon: health, readiness, metrics, the operator API and the console."""

from __future__ import annotations

import time
from typing import Any, Protocol

from fastapi import FastAPI, Response
from fastapi.responses import JSONResponse
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest

from service import __version__

class ServedDaemon(Protocol):
    """What the HTTP side needs of the daemon (service.daemon.Daemon): typed here so that the
    API does not import the daemon that mounts it."""

    metrics: Any
    settings: Any
    store: Any

    def readiness(self) -> dict[str, dict]: ...


def create_app(daemon: ServedDaemon) -> FastAPI:
    app = FastAPI(title="Regula", version=__version__, docs_url="/docs", redoc_url=None)
    app.state.daemon = daemon

    @app.get("/healthz", tags=["health"], summary="The process is alive")
    def healthz() -> dict:
        return {"status": "ok", "version": __version__}

    @app.get("/readyz", tags=["health"], summary="The store answers and ticks are running",
             responses={503: {"description": "Not ready"}})
    def readyz() -> JSONResponse:
        checks = daemon.readiness()
        ok = all(c["ok"] for c in checks.values())
        return JSONResponse({"ready": ok, "checks": checks, "time": time.time()}, status_code=200 if ok else 503)

    @app.get("/metrics", tags=["health"], summary="Prometheus metrics", response_class=Response)
    def metrics() -> Response:
        return Response(generate_latest(daemon.metrics.registry), media_type=CONTENT_TYPE_LATEST)

    # The operator API (/api/v1: bearer tokens with roles, one error shape, body size limit, CORS
    # closed unless REGULA_API_CORS_ORIGINS) and the console (/console).
    from service.api import mount

    mount(app, daemon)
    return app
