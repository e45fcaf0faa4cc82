"""The HTTP side of the daemon: health, readiness and metrics (``app``), the operator API (/api/v1:
thin routers in ``routes``, typed dependencies in ``deps``, shapes in ``schemas``, the logic in
``ops`` on store query functions, immediate override apply through the loop's actuator in
``apply``, tokens in ``auth``) and the console (/console). May import ``service.store``,
``service.control``, ``service.learning`` (registry), ``service.site`` and ``policies``; it does not
import the daemon that mounts it (the daemon is typed by a protocol).

The operator API (/api/v1) and the console (/console): mounted by service.api.app.create_app.

Bearer tokens (``regula token create --role viewer|operator|admin --name NAME``), roles
viewer < operator < admin; 401 without/invalid token, 403 below the role. Every error is
``{"error": {"code", "message", "details"}}`` (service.api.errors). Times are ISO 8601 without an
offset: tick / override / history times on the site clock (simulated time for the simulated
building), created_at / at / updated_at in UTC.

=======  ==========================================  =========  =====================================
method   path                                        role       what
=======  ==========================================  =========  =====================================
GET      /api/v1/me                                  viewer     the token's name and role
GET      /api/v1/sites, /sites/{id}                  viewer     site, clock, last tick, site mode
GET      /api/v1/zones, /zones/{zone_id}             viewer     latest observation, comfort, power,
                                                                last decision (source, clamps,
                                                                fallback), active override, bounds
GET      /api/v1/zones/{zone_id}/history             viewer     since/until/after/limit (<= 2000)
GET      /api/v1/decisions                           viewer     zone_id/source/since/until, cursor
GET      /api/v1/overrides, /overrides/{id}          viewer     status=active|scheduled|expired|cancelled
POST     /api/v1/overrides                           operator   201; 422 override_rejected (reasons)
POST     /api/v1/overrides/{id}/cancel               operator   409 if already cancelled / expired
GET      /api/v1/modes                               viewer     site + every zone group
PUT      /api/v1/modes/{site|floor-N}                admin      auto / rbc / hold / relinquish
GET      /api/v1/models, /models/{id}                viewer     bundles, metrics, promoted per group
POST     /api/v1/models                              admin      register (path under REGULA_MODEL_DIR)
POST     /api/v1/models/{id}/promote                 admin      422 verification_failed; next tick
POST     /api/v1/models/rollback                     admin      409 if nothing promoted
GET      /api/v1/audit                               admin      action/actor/target filters, cursor
GET      /api/v1/status                              viewer     start-up facts, ticks, degraded zones,
                                                                decisions by source, energy, learning
GET      /api/v1/site/daily                          viewer     per day: energy, comfort, tdis,
                                                                sources; since/until <= 366 days
GET      /api/v1/learning/timeline                   viewer     candidates, gate checks, promotions,
                                                                rollbacks; cursor
GET      /api/v1/shadow-runs                         viewer     shadow vs live, per run
=======  ==========================================  =========  =====================================
"""

from __future__ import annotations

from pathlib import Path

from fastapi import FastAPI
from fastapi.responses import RedirectResponse
from fastapi.staticfiles import StaticFiles

from service.api import errors
from service.api.middleware import BodyLimit, SecurityHeaders
from service.api.auth import TokenVerifier

STATIC_DIR = Path(__file__).resolve().parent.parent / "static"


def mount(app: FastAPI, daemon) -> None:
    from fastapi.middleware.cors import CORSMiddleware

    from service.api.routes import router
    from service.api.insights import router as insights_router
    from service.api.status import router as status_router

    settings = daemon.settings
    app.state.tokens = TokenVerifier(daemon.store)
    errors.install(app)
    app.include_router(router)
    app.include_router(status_router)
    app.include_router(insights_router)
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
