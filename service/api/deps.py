"""FastAPI dependencies, typed (``Annotated[T, Depends(...)]``, the full-stack FastAPI template's
style): the daemon's parts a route needs (store, site, site id, settings, control modes, model
registry, actuator, and the site clock with the read caches) and the caller's role. Routers
declare what they use (``store: StoreDep``, ``_: Viewer``) and stay thin; ``DaemonDep`` only where
nothing smaller serves. None of them adds a parameter to the OpenAPI document."""

from __future__ import annotations

from typing import Annotated, Any, Callable

from fastapi import Depends, Request
from fastapi.concurrency import run_in_threadpool
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

from service.api.auth import ROLE_RANK, Principal
from service.api.errors import ApiError
from service.api.ops import SiteClock
from service.control.actuator import Actuator
from service.control.modes import ModeStore
from service.learning.registry import PolicyRegistry
from service.settings import Settings
from service.site import SiteConfig
from service.store.db import Store

bearer = HTTPBearer(auto_error=False, description="`regula token create --role viewer|operator|admin --name NAME`")

_CHALLENGE = {"WWW-Authenticate": "Bearer"}


# The dependencies are async on purpose: a sync one costs a thread-pool hop on every request.
async def get_daemon(request: Request):
    return request.app.state.daemon


DaemonDep = Annotated[Any, Depends(get_daemon)]  # service.daemon.Daemon (not imported: it mounts the API)


async def get_store(daemon: DaemonDep) -> Store:
    return daemon.store


async def get_site(daemon: DaemonDep) -> SiteConfig:
    return daemon.site


async def get_registry(daemon: DaemonDep) -> PolicyRegistry | None:
    return daemon.registry


async def get_actuator(daemon: DaemonDep) -> Actuator | None:
    """The loop's one path to the BMS (None while the daemon is not running)."""
    return daemon.loop.actuator if daemon.loop is not None else None


async def get_site_id(daemon: DaemonDep) -> int:
    """The site's row id in the store."""
    return daemon.site_id


async def get_settings(daemon: DaemonDep) -> Settings:
    return daemon.settings


async def get_modes(daemon: DaemonDep) -> ModeStore | None:
    """The persisted control modes (None before the daemon has its site row)."""
    return daemon.modes


async def get_clock(daemon: DaemonDep) -> SiteClock:
    """The site clock and the read caches, keyed by the daemon (its ticks, the API's mutations)."""
    return SiteClock(daemon)


StoreDep = Annotated[Store, Depends(get_store)]
SiteDep = Annotated[SiteConfig, Depends(get_site)]
SiteIdDep = Annotated[int, Depends(get_site_id)]
SettingsDep = Annotated[Settings, Depends(get_settings)]
ModesDep = Annotated[ModeStore | None, Depends(get_modes)]
ClockDep = Annotated[SiteClock, Depends(get_clock)]
RegistryDep = Annotated[PolicyRegistry | None, Depends(get_registry)]
ActuatorDep = Annotated[Actuator | None, Depends(get_actuator)]


async def principal(request: Request, creds: HTTPAuthorizationCredentials | None = Depends(bearer)) -> Principal:
    if creds is None or creds.scheme.lower() != "bearer" or not creds.credentials:
        raise ApiError(401, "unauthorized", "a bearer token is required", headers=_CHALLENGE)
    tokens = request.app.state.tokens
    who = tokens.cached(creds.credentials)
    if who is None:  # the KDF (tens of ms) runs off the event loop
        who = await run_in_threadpool(tokens.verify, creds.credentials)
    if who is None:
        raise ApiError(401, "unauthorized", "the token is not valid (unknown, revoked or malformed)",
                       headers={"WWW-Authenticate": 'Bearer error="invalid_token"'})
    return who


def require(role: str) -> Callable[..., Principal]:
    assert role in ROLE_RANK

    async def dep(who: Principal = Depends(principal)) -> Principal:
        if not who.has(role):
            raise ApiError(403, "forbidden", f"this needs the {role} role; the token has {who.role}",
                           {"required": role, "role": who.role})
        return who

    dep.__name__ = f"require_{role}"
    return dep


viewer = require("viewer")
operator = require("operator")
admin = require("admin")

Viewer = Annotated[Principal, Depends(viewer)]
Operator = Annotated[Principal, Depends(operator)]
Admin = Annotated[Principal, Depends(admin)]
