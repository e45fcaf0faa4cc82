"""The operator API (/api/v1) and the console (/console): mounted by service.app.create_app."""

from __future__ import annotations

from pathlib import Path

from fastapi import FastAPI
from fastapi.responses import RedirectResponse
from fastapi.staticfiles import StaticFiles

from service.api import errors
from service.api.middleware import BodyLimit, SecurityHeaders
from service.auth import TokenVerifier

STATIC_DIR = Path(__file__).resolve().parent.parent / "static"


def mount(app: FastAPI, daemon) -> None:
    from fastapi.middleware.cors import CORSMiddleware

    from service.api.routes import router

    settings = daemon.settings
    app.state.tokens = TokenVerifier(daemon.store)
    errors.install(app)
    app.include_router(router)
    if STATIC_DIR.is_dir():
        app.mount("/console", StaticFiles(directory=STATIC_DIR, html=True), name="console")

        @app.get("/", include_in_schema=False)
        def root() -> RedirectResponse:
            return RedirectResponse("/console/", status_code=307)

    # Outermost last: the body limit runs before anything reads a body.
    app.add_middleware(SecurityHeaders)
    origins = list(getattr(settings, "api_cors_origins", []) or [])
    if origins:  # closed unless configured: no CORS headers at all by default
        app.add_middleware(CORSMiddleware, allow_origins=origins, allow_methods=["GET", "POST", "PUT"],
                           allow_headers=["Authorization", "Content-Type"], allow_credentials=False, max_age=600)
    app.add_middleware(BodyLimit, max_bytes=int(getattr(settings, "api_max_body_bytes", 64 * 1024)))
