"""The /api/v1 routers: thin, validating with pydantic and calling service.api.ops."""

from __future__ import annotations

import asyncio
from typing import Literal

from fastapi import APIRouter, Path, Query, Response
from fastapi.concurrency import run_in_threadpool

from service.api import ahu_ops, ops
from service.api.apply import apply_override_now
from service.api.deps import (ActuatorDep, Admin, ClockDep, DaemonDep, ModesDep, Operator, RegistryDep, SettingsDep,
                              SiteDep, SiteIdDep, StoreDep, Viewer)
from service.api.errors import AUTH, ERR_404, ERR_409, READ, WRITE, ApiError
from service.api.schemas import (
    AhuOut,
    AhuOverrideCreate,
    AhuOverrideCreated,
    AhuOverrideOut,
    AhuOverridePage,
    AhuOverrideStatus,
    AppliedOut,
    AuditPage,
    DecisionPage,
    HistoryPage,
    Me,
    ModelOut,
    ModelRegister,
    ModelsOut,
    ModeOut,
    ModeSet,
    ModesOut,
    Source,
    OverrideCreate,
    OverrideCreated,
    OverrideOut,
    OverridePage,
    PromoteIn,
    RollbackIn,
    RollbackOut,
    SiteOut,
    TimeIn,
    ZoneOut,
)

MAX_ID = 2**31 - 1
# Fresh parameter objects per use: FastAPI binds a FieldInfo to the first parameter it serves.
def ZonePath():
    return Path(min_length=1, max_length=64, pattern=r"^[A-Za-z0-9_.\-]+$", description="Zone id from the site file")


def AhuPath():
    return Path(min_length=1, max_length=64, pattern=r"^[A-Za-z0-9_.\-]+$", description="AHU id from the site file")


def IdPath():
    return Path(ge=1, le=MAX_ID)


def Limit():
    return Query(100, ge=1, le=ops.MAX_PAGE, description=f"Page size (at most {ops.MAX_PAGE})")


def Cursor():
    return Query(None, ge=1, le=MAX_ID, description="next_cursor of the previous page")
SourceQ = Source  # the decision sources (service.control.names.Source)

router = APIRouter(prefix="/api/v1")


# ------------------------------------------------------------------------------------ reads
@router.get("/me", tags=["auth"], summary="The caller's token name and role", response_model=Me, responses=AUTH)
def me(*, who: Viewer):
    return {"name": who.name, "role": who.role}


@router.get("/sites", tags=["read"], summary="The site this daemon controls", response_model=list[SiteOut],
            responses=AUTH)
def sites(*, _: Viewer, site: SiteDep, clk: ClockDep, modes: ModesDep):
    return [ops.site_summary(site, clk, modes)]


@router.get("/sites/{site_id}", tags=["read"], summary="One site", response_model=SiteOut,
            responses={**READ, **ERR_404})
def site(*, site_id: int = IdPath(), _: Viewer, site: SiteDep, clk: ClockDep, modes: ModesDep):
    if site_id != clk.site_id:
        raise ops.not_found(f"site {site_id}")
    return ops.site_summary(site, clk, modes)


@router.get("/zones", tags=["read"], response_model=list[ZoneOut], responses=AUTH,
            summary="Every zone: latest observation, comfort, power, last decision, active override")
async def zones(*, _: Viewer, store: StoreDep, site: SiteDep, clk: ClockDep, modes: ModesDep):
    # Served pre-serialized from a cache invalidated by ticks and mutations (see ops.zones_json).
    body = ops.zones_json_cached(clk)
    if body is None:
        body = await run_in_threadpool(ops.zones_json, store, site, clk, modes)
    return Response(body, media_type="application/json")


@router.get("/zones/{zone_id}", tags=["read"], summary="One zone", response_model=ZoneOut,
            responses={**READ, **ERR_404})
def zone(*, zone_id: str = ZonePath(), _: Viewer, store: StoreDep, site: SiteDep, clk: ClockDep, modes: ModesDep):
    return ops.zones_status(store, site, clk, modes, zone_id)[0]


_RANGE = (f"until - since is at most {ops.MAX_RANGE.days} days and since < until "
          "(else 422 validation_error naming query.since)")


@router.get("/zones/{zone_id}/history", tags=["read"], response_model=HistoryPage, responses={**READ, **ERR_404},
            summary="A zone's observations and decisions over a time range (site clock), oldest first, paged",
            description=f"The range: {_RANGE}.",
            openapi_extra={"x-regula-max-range-days": ops.MAX_RANGE.days})
def zone_history(*,
    zone_id: str = ZonePath(),
    since: TimeIn | None = Query(None, description=f"Start (inclusive); default until - 24 h; {_RANGE}"),
    until: TimeIn | None = Query(None, description=f"End (exclusive); default just after the last tick; {_RANGE}"),
    after: TimeIn | None = Query(None, description="next_cursor of the previous page"),
    limit: int = Query(500, ge=1, le=ops.MAX_PAGE),
    _: Viewer, store: StoreDep, site: SiteDep, clk: ClockDep,
):
    return ops.history(store, site, clk, zone_id, since, until, after, limit)


@router.get("/decisions", tags=["read"], response_model=DecisionPage, responses={**READ, **ERR_404},
            summary="The decision log, newest first")
def decision_log(*,
    zone_id: str | None = Query(None, min_length=1, max_length=64, pattern=r"^[A-Za-z0-9_.\-]+$"),
    source: SourceQ | None = Query(None),
    since: TimeIn | None = Query(None, description="Tick time from (inclusive)"),
    until: TimeIn | None = Query(None, description="Tick time to (exclusive)"),
    cursor: int | None = Cursor(), limit: int = Limit(),
    _: Viewer, store: StoreDep, site: SiteDep, site_id: SiteIdDep,
):
    return ops.decisions(store, site, site_id, zone_id, source, since, until, cursor, limit)


# ------------------------------------------------------------------------------------ overrides
@router.get("/overrides", tags=["overrides"], response_model=OverridePage, responses={**READ, **ERR_404},
            summary="Overrides, newest first")
def overrides(*,
    zone_id: str | None = Query(None, min_length=1, max_length=64, pattern=r"^[A-Za-z0-9_.\-]+$"),
    status: Literal["active", "scheduled", "expired", "cancelled"] | None = Query(None),
    cursor: int | None = Cursor(), limit: int = Limit(),
    _: Viewer, store: StoreDep, site: SiteDep, clk: ClockDep,
):
    return ops.list_overrides(store, site, clk, zone_id, status, cursor, limit)


@router.get("/overrides/{override_id}", tags=["overrides"], response_model=OverrideOut,
            responses={**READ, **ERR_404}, summary="One override")
def override(*, override_id: int = IdPath(), _: Viewer, store: StoreDep, clk: ClockDep):
    return ops.get_override(store, clk, override_id)


@router.post(
    "/overrides", tags=["overrides"], status_code=201, response_model=OverrideCreated,
    responses={**WRITE, **ERR_404, **ERR_409},
    summary="Hold setpoints on a zone for a while",
    description=(
        "Values are checked against the zone's bounds, the guard's deadband limits, the safe airflow floor "
        "and the airflow maximum before acceptance: a request the guard would change is refused with 422 "
        "`override_rejected` (details: one entry per reason), never clamped. A newer override on the same zone "
        "supersedes the older one, which is marked cancelled (audit `override.supersede`). The tick applies it "
        "(decision source `override`) until it expires on the site clock; `apply_now` also writes it at once "
        "through the guard (its per-tick rate limit may pace the first step; refused with 409 in hold/relinquish)."),
)
async def create_override(*, body: OverrideCreate, who: Operator, site: SiteDep, clk: ClockDep, modes: ModesDep,
                          actuator: ActuatorDep, settings: SettingsDep, daemon: DaemonDep):
    max_hours = settings.api_max_override_hours
    if body.apply_now:  # reads the modes from the store
        values = await run_in_threadpool(ops.prepare_override, site, clk, modes, actuator, body, who.actor, max_hours)
    else:  # cheap: bounds, guard, cached clock
        values = ops.prepare_override(site, clk, modes, actuator, body, who.actor, max_hours)
    row, older = await asyncio.wrap_future(ops.override_writer(clk).submit(values))
    ops.announce_override(row, older, who.actor)
    # apply_now takes the daemon: it re-checks under the tick lock that the daemon still runs.
    applied = await run_in_threadpool(apply_override_now, daemon, row, who.actor) if body.apply_now else None
    return {**ops.override_dict(row, row.starts_at), "superseded": [o.id for o in older],
            "applied": AppliedOut(**applied) if applied else None}


@router.post("/overrides/{override_id}/cancel", tags=["overrides"], response_model=OverrideOut,
             responses={**READ, **ERR_404, **ERR_409},
             summary="Cancel an override early (the next tick goes back to the policy / RBC)")
def cancel_override(*, override_id: int = IdPath(), who: Operator, store: StoreDep, clk: ClockDep):
    return ops.cancel_override(store, clk, override_id, who.actor)


# ------------------------------------------------------------------------------------ air handlers
@router.get("/ahus", tags=["ahus"], response_model=list[AhuOut], responses=AUTH,
            summary="Every air handler: SAT bounds, latest points, last SAT decision, active override")
def ahus(*, _: Viewer, store: StoreDep, site: SiteDep, clk: ClockDep):
    return ahu_ops.ahus_status(store, site, clk)


@router.get("/ahus/{ahu_id}", tags=["ahus"], response_model=AhuOut, responses={**READ, **ERR_404},
            summary="One air handler")
def ahu(*, ahu_id: str = AhuPath(), _: Viewer, store: StoreDep, site: SiteDep, clk: ClockDep):
    return ahu_ops.ahus_status(store, site, clk, ahu_id)[0]


@router.get("/ahus/{ahu_id}/overrides", tags=["ahus"], response_model=AhuOverridePage,
            responses={**READ, **ERR_404}, summary="An air handler's SAT overrides, newest first")
def ahu_overrides(*,
    ahu_id: str = AhuPath(), status: AhuOverrideStatus | None = Query(None),
    cursor: int | None = Cursor(), limit: int = Limit(),
    _: Viewer, store: StoreDep, site: SiteDep, clk: ClockDep,
):
    return ahu_ops.list_overrides(store, site, clk, ahu_id, status, cursor, limit)


@router.post(
    "/ahus/{ahu_id}/overrides", tags=["ahus"], status_code=201, response_model=AhuOverrideCreated,
    responses={**WRITE, **ERR_404, **ERR_409},
    summary="Hold an air handler's supply-air temperature setpoint for a while",
    description=(
        "The SAT setpoint is checked against the AHU's bounds (GET /ahus: the site file's sat_min_c / sat_max_c, "
        "never below the dew-point-safe minimum) before acceptance: a value the SAT guard would change is refused "
        "with 422 `override_rejected` naming `sat_setpoint_c`, never clamped, and nothing is stored. A newer "
        "override of the same AHU supersedes the older one (audit `ahu_override.supersede`). The tick applies it "
        "(AHU decision source `override`, outranking the rule) through the SAT guard, whose per-tick rate limit "
        "paces the approach, until it expires on the site clock; then the rule (g36) or the AHU's own logic "
        "takes the SAT back."),
)
def create_ahu_override(*, body: AhuOverrideCreate, ahu_id: str = AhuPath(), who: Operator, store: StoreDep,
                        site: SiteDep, clk: ClockDep, settings: SettingsDep):
    return ahu_ops.create_override(store, site, clk, ahu_id, body, who.actor, settings.api_max_override_hours)


@router.post("/ahus/{ahu_id}/overrides/{override_id}/cancel", tags=["ahus"], response_model=AhuOverrideOut,
             responses={**READ, **ERR_404, **ERR_409},
             summary="Cancel an AHU override early (the next tick gives the SAT back)")
def cancel_ahu_override(*, ahu_id: str = AhuPath(), override_id: int = IdPath(), who: Operator, store: StoreDep,
                        site: SiteDep, clk: ClockDep):
    return ahu_ops.cancel_override(store, site, clk, ahu_id, override_id, who.actor)


# ------------------------------------------------------------------------------------ modes
@router.get("/modes", tags=["modes"], response_model=ModesOut, responses=AUTH,
            summary="Control modes: the site's and each zone group's")
def modes(*, _: Viewer, store: StoreDep, site: SiteDep, site_id: SiteIdDep):
    return ops.modes_view(store, site, site_id)


@router.put("/modes/{scope}", tags=["modes"], response_model=ModeOut, responses={**WRITE, **ERR_404},
            summary="Set the control mode of the site or a zone group (persists across restarts)",
            description="auto (policy, RBC fallback) / rbc (rules only) / hold (keep the last safe setpoints) / "
                        "relinquish (hand control back to the BMS). Takes effect at the next tick.")
def set_mode(*, body: ModeSet, scope: str = Path(min_length=1, max_length=64, pattern=r"^(site|floor--?[0-9]{1,3})$"),
             who: Admin, store: StoreDep, site: SiteDep, clk: ClockDep, modes: ModesDep):
    return ops.set_mode(store, site, clk, modes, scope, body.mode, who.actor)


# ------------------------------------------------------------------------------------ registry
@router.get("/models", tags=["registry"], response_model=ModelsOut, responses=AUTH,
            summary="Policy bundles with their metrics, and which is promoted per zone group")
def models(*, _: Viewer, registry: RegistryDep):
    return ops.models_view(registry)


@router.post("/models", tags=["registry"], status_code=201, response_model=ModelOut, responses={**WRITE, **ERR_404},
             summary="Register a bundle (verified: checksums, feature spec)")
async def register_model(*, body: ModelRegister, who: Admin, site: SiteDep, settings: SettingsDep,
                         registry: RegistryDep, clk: ClockDep):
    return await run_in_threadpool(ops.register_model, site, settings, registry, clk, body.path, body.zone_group,
                                   who.actor)


@router.post("/models/rollback", tags=["registry"], response_model=RollbackOut, responses={**WRITE, **ERR_404, **ERR_409},
             summary="Back to the group's previously promoted bundle (or the RBC), at the next tick")
def rollback(*, body: RollbackIn | None = None, who: Admin, site: SiteDep, registry: RegistryDep, clk: ClockDep):
    return ops.rollback_model(site, registry, clk, (body or RollbackIn()).zone_group, who.actor)


# {model_id:int}: /models/rollback is not a model id, so the router (and the Allow header) knows
# that only POST exists there.
@router.get("/models/{model_id:int}", tags=["registry"], response_model=ModelOut, responses={**READ, **ERR_404},
            summary="One registered bundle")
def model(*, model_id: int = IdPath(), _: Viewer, store: StoreDep, site_id: SiteIdDep):
    return ops.get_model(store, site_id, model_id)


@router.post("/models/{model_id:int}/promote", tags=["registry"], response_model=ModelOut,
             responses={**WRITE, **ERR_404},
             summary="Promote a bundle for a zone group; takes effect at the next tick boundary",
             description="Re-verified first: a bundle that fails verification is refused with 422 "
                         "`verification_failed`.")
async def promote(*, body: PromoteIn | None = None, model_id: int = IdPath(), who: Admin,
                  store: StoreDep, site: SiteDep, registry: RegistryDep, clk: ClockDep):
    group = (body or PromoteIn()).zone_group
    return await run_in_threadpool(ops.promote_model, store, site, registry, clk, model_id, group, who.actor)


# ------------------------------------------------------------------------------------ audit
@router.get("/audit", tags=["audit"], response_model=AuditPage, responses=READ,
            summary="Every mutation: who, when, what, before and after; newest first")
def audit_log(*,
    action: str | None = Query(None, max_length=64), actor: str | None = Query(None, max_length=200),
    target: str | None = Query(None, max_length=200), cursor: int | None = Cursor(), limit: int = Limit(),
    _: Admin, store: StoreDep,
):
    return ops.audit_log(store, action, actor, target, cursor, limit)


__all__ = ["router", "ApiError"]
