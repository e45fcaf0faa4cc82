"""FastAPI dependencies: the daemon and the caller's role."""

from __future__ import annotations

from typing import Callable

from fastapi import Depends, Request
from fastapi.concurrency import run_in_threadpool
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

from service.api.errors import ApiError
from service.auth import ROLE_RANK, Principal

bearer = HTTPBearer(auto_error=False, description="`regula token create --role viewer|operator|admin --name NAME`")

_CHALLENGE = {"WWW-Authenticate": "Bearer"}


# The dependencies are async on purpose: a sync one costs a thread-pool hop on every request.
async def get_daemon(request: Request):
    return request.app.state.daemon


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
