"""The console's "is it paying?" panels: per-day site aggregates, the learning timeline and the
shadow comparisons (aggregated in the database: service.store.aggregates; shaped by
service.api.insights_ops). Viewer role; bounded and paged."""

from __future__ import annotations

import re
from datetime import date, datetime
from typing import Annotated, Any

from fastapi import APIRouter, Query
from pydantic import BaseModel, BeforeValidator, ConfigDict, Field, WithJsonSchema

from service.api import insights_ops as ops
from service.api.deps import SiteDep, SiteIdDep, StoreDep, Viewer
from service.api.errors import READ
from service.api.schemas import Time

DAY_PATTERN = r"^\d{4}-\d{2}-\d{2}$"
_DAY_RX = re.compile(DAY_PATTERN, re.ASCII)


def _parse_day(v: Any) -> Any:
    if isinstance(v, date) and not isinstance(v, datetime):
        return v
    if not isinstance(v, str) or not _DAY_RX.fullmatch(v):
        raise ValueError("expected a date YYYY-MM-DD")
    try:
        return date.fromisoformat(v)
    except ValueError as exc:
        raise ValueError(f"not a valid date: {exc}") from None


DayIn = Annotated[date, BeforeValidator(_parse_day),
                  WithJsonSchema({"type": "string", "format": "date", "pattern": DAY_PATTERN}, mode="validation")]

_RANGE = (f"since..until (both inclusive) spans at most {ops.MAX_RANGE_DAYS} days and since <= until, "
          "else 422 validation_error naming query.since")


class _Out(BaseModel):
    model_config = ConfigDict(from_attributes=True)


class DayOut(_Out):
    day: str = Field(description="Calendar day on the site clock, YYYY-MM-DD")
    ticks: int
    electricity_kwh: float | None = Field(description="Metered HVAC electricity that day")
    gas_kwh: float | None = Field(description="Metered HVAC natural gas that day")
    degraded_zone_ticks: int
    occupied_zone_ticks: int
    comfort_violation_share: float | None = Field(description="Share of occupied zone-ticks with |comfort| > 0.5")
    tdis_kh: float | None = Field(description="Thermal discomfort, K.h outside the seasonal band, summed over zones")
    tdis_kh_per_zone: float | None
    decisions_by_source: dict[str, int]


class TotalOut(_Out):
    electricity_kwh: float
    gas_kwh: float
    tdis_kh: float
    comfort_violation_share: float | None
    decisions_by_source: dict[str, int]


class SiteDailyOut(_Out):
    since: str
    until: str
    max_range_days: int
    data_from: str | None = Field(description="The first stored tick time")
    data_to: str | None = Field(description="The last stored tick time")
    zones: int
    days: list[DayOut]
    total: TotalOut


class CheckOut(_Out):
    passed: bool
    numbers: dict[str, float] = Field(description="The check's figures, dotted keys (fqe: candidate.mean, ...)")
    reason: str | None


class GateOut(_Out):
    passed: bool
    failed_checks: list[str]
    checks: dict[str, CheckOut]


class EventOut(_Out):
    at: Time
    action: str = Field(description="promoted / replaced / rejected / rolled_back / restored")
    actor: str
    group: str | None


class TimelineItem(_Out):
    id: int
    created_at: Time
    kind: str = Field(description="retrain / finetune / manual")
    actor: str | None
    algorithm: str
    version: str
    zone_group: str
    status: str = Field(description="registered / promoted / retired / rejected")
    promoted_at: Time | None
    gate: GateOut | None
    rolled_back_at: Time | None
    events: list[EventOut]


class TimelinePage(_Out):
    items: list[TimelineItem]
    next_cursor: int | None


class DiffOut(_Out):
    zone_temp_setpoint_c: float | None
    deadband_c: float | None
    supply_airflow_setpoint_cfm: float | None


class ShadowRunOut(_Out):
    id: int
    model_id: int
    version: str
    algorithm: str
    zone_group: str | None
    started_at: Time
    ends_at: Time
    stopped_at: Time | None
    created_by: str
    decisions: int
    compared_with_live: int
    mean_abs_difference: DiffOut
    would_fall_back_share: float | None
    first_tick: Time | None
    last_tick: Time | None
    live_sources: dict[str, int]


class ShadowRunsOut(_Out):
    items: list[ShadowRunOut]


router = APIRouter(prefix="/api/v1")


@router.get("/site/daily", tags=["insights"], response_model=SiteDailyOut, responses=READ,
            summary="Per day: metered energy (electricity, gas), comfort violation share, tdis, decisions by source",
            description=f"Aggregated in the database, one row per day with data. The range: {_RANGE}. "
                        f"Default: the last {ops.DEFAULT_DAYS} days up to the last tick.",
            openapi_extra={"x-regula-max-range-days": ops.MAX_RANGE_DAYS})
def site_daily(*, since: DayIn | None = Query(None, description=f"First day (inclusive); {_RANGE}"),
               until: DayIn | None = Query(None, description="Last day (inclusive); default the last tick's day"),
               _: Viewer, store: StoreDep, site: SiteDep, site_id: SiteIdDep):
    return ops.site_daily(store, site, site_id, since, until)


@router.get("/learning/timeline", tags=["insights"], response_model=TimelinePage, responses=READ,
            summary="Each retrain / fine-tune candidate, newest first: gate checks with their numbers, outcome, "
                    "promotions and rollbacks")
def learning_timeline(*, cursor: int | None = Query(None, ge=1, le=2**31 - 1, description="next_cursor of the previous page"),
                      limit: int = Query(50, ge=1, le=ops.MAX_TIMELINE_PAGE,
                                         description=f"Page size (at most {ops.MAX_TIMELINE_PAGE})"),
                      _: Viewer, store: StoreDep, site_id: SiteIdDep):
    return ops.learning_timeline(store, site_id, cursor, limit)


@router.get("/shadow-runs", tags=["insights"], response_model=ShadowRunsOut, responses=READ,
            summary="Shadow runs, newest first, each compared with what ran (aggregated in the database)")
def shadow_runs(*, limit: int = Query(10, ge=1, le=ops.MAX_SHADOW_RUNS,
                                      description=f"At most {ops.MAX_SHADOW_RUNS}"),
                _: Viewer, store: StoreDep, site_id: SiteIdDep):
    return ops.shadow_comparison(store, site_id, limit)
