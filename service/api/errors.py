"""One error shape for every error the server returns::

    {"error": {"code": "override_rejected", "message": "...", "details": ...}}

* 400 ``malformed_json`` - the body is not JSON
* 401 ``unauthorized`` - no token, or not a valid one (with ``WWW-Authenticate: Bearer``)
* 403 ``forbidden`` - the token's role is too low
* 404 ``not_found`` - unknown path or id
* 405 ``method_not_allowed``
* 409 ``conflict`` - the request contradicts the current state (already cancelled, ...)
* 413 ``payload_too_large`` - body over ``REGULA_API_MAX_BODY_BYTES``
* 415 ``unsupported_media_type`` - a body that is not ``application/json``
* 422 ``validation_error`` (details: one entry per field) or a domain code such as
  ``override_rejected`` / ``verification_failed``
* 500 ``internal_error``
"""

from __future__ import annotations

import logging
from typing import Any

from fastapi import FastAPI, Request
from fastapi.encoders import jsonable_encoder
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from pydantic import BaseModel, Field
from starlette.exceptions import HTTPException as StarletteHTTPException

log = logging.getLogger(__name__)

CODES = {
    400: "bad_request", 401: "unauthorized", 403: "forbidden", 404: "not_found", 405: "method_not_allowed",
    406: "not_acceptable", 409: "conflict", 413: "payload_too_large", 415: "unsupported_media_type",
    422: "validation_error", 429: "too_many_requests", 500: "internal_error", 503: "unavailable",
}


class ErrorBody(BaseModel):
    code: str = Field(description="Stable machine-readable code")
    message: str = Field(description="Human-readable explanation")
    details: Any = Field(default=None, description="Per-field problems, reasons, or null")


class ErrorResponse(BaseModel):
    error: ErrorBody


class ApiError(Exception):
    def __init__(self, status: int, code: str, message: str, details: Any = None,
                 headers: dict[str, str] | None = None):
        super().__init__(message)
        self.status, self.code, self.message, self.details, self.headers = status, code, message, details, headers


def not_found(what: str) -> ApiError:
    return ApiError(404, "not_found", f"{what} not found")


def conflict(message: str, details: Any = None) -> ApiError:
    return ApiError(409, "conflict", message, details)


def error_json(status: int, code: str, message: str, details: Any = None,
               headers: dict[str, str] | None = None) -> JSONResponse:
    body = {"error": {"code": code, "message": message, "details": jsonable_encoder(details)}}
    return JSONResponse(body, status_code=status, headers=headers)


def _doc(description: str) -> dict:
    return {"model": ErrorResponse, "description": description}


ERR_400 = {400: _doc("Malformed JSON body")}
ERR_401 = {401: _doc("Missing or invalid bearer token")}
ERR_403 = {403: _doc("The token's role is too low")}
ERR_404 = {404: _doc("Unknown id")}
ERR_409 = {409: _doc("Conflicts with the current state")}
ERR_413 = {413: _doc("Request body too large")}
ERR_415 = {415: _doc("The body is not application/json")}
ERR_422 = {422: _doc("Validation failed (details name each field) or the request was refused (reason given)")}
ERR_500 = {500: _doc("Internal error (a bug; logged)")}
AUTH = {**ERR_401, **ERR_403, **ERR_500}
READ = {**AUTH, **ERR_422}
WRITE = {**ERR_400, **AUTH, **ERR_413, **ERR_415, **ERR_422}


def _allowed_methods(request: Request) -> list[str]:
    """The methods the router really serves at this path, asked of the router itself (so
    convertors count: ``/models/rollback`` is not ``/models/{model_id:int}``)."""
    from starlette.routing import Match

    allowed = []
    for method in ("GET", "HEAD", "POST", "PUT", "PATCH", "DELETE"):
        scope = {**request.scope, "method": method}
        if any(route.matches(scope)[0] == Match.FULL for route in request.app.router.routes):
            allowed.append(method)
    return allowed


def _field(loc: tuple | list) -> str:
    return ".".join(str(p) for p in loc)


def install(app: FastAPI) -> None:
    @app.exception_handler(ApiError)
    async def _api_error(request: Request, exc: ApiError) -> JSONResponse:
        return error_json(exc.status, exc.code, exc.message, exc.details, exc.headers)

    @app.exception_handler(StarletteHTTPException)
    async def _http_error(request: Request, exc: StarletteHTTPException) -> JSONResponse:
        code = CODES.get(exc.status_code, "error")
        message = exc.detail if isinstance(exc.detail, str) else code.replace("_", " ")
        headers = dict(getattr(exc, "headers", None) or {})
        if exc.status_code == 405:  # Starlette names only the first route's methods; name them all
            headers["Allow"] = ", ".join(_allowed_methods(request))
        return error_json(exc.status_code, code, message, None, headers or None)

    @app.exception_handler(RequestValidationError)
    async def _validation_error(request: Request, exc: RequestValidationError) -> JSONResponse:
        errors = exc.errors()
        if any(e.get("type") == "json_invalid" for e in errors):
            e = next(e for e in errors if e.get("type") == "json_invalid")
            ctx = e.get("ctx") or {}
            return error_json(400, "malformed_json", "the request body is not valid JSON",
                              {"position": e.get("loc", [None, None])[-1], "error": str(ctx.get("error", ""))})
        ctype = request.headers.get("content-type", "").split(";")[0].strip().lower()
        if request.method in ("POST", "PUT", "PATCH") and not (ctype == "application/json" or ctype.endswith("+json")) \
                and any(tuple(e.get("loc", ())) == ("body",) for e in errors):
            return error_json(415, "unsupported_media_type", "the request body must be application/json",
                              {"content_type": ctype or None})
        details = [{"field": _field(e.get("loc", ())), "message": e.get("msg", ""), "type": e.get("type", "")}
                   for e in errors]
        fields = ", ".join(d["field"] for d in details[:5])
        return error_json(422, "validation_error", f"invalid request: {fields}", details)

    @app.exception_handler(Exception)
    async def _unhandled(request: Request, exc: Exception) -> JSONResponse:  # pragma: no cover - a bug
        log.exception("unhandled error on %s %s", request.method, request.url.path)
        return error_json(500, "internal_error", "internal server error")
