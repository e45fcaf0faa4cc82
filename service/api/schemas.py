"""Request and response models of /api/v1 (pydantic v2)."""

from __future__ import annotations

from datetime import datetime
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, PlainSerializer, TypeAdapter, WithJsonSchema, model_validator

from service.control import names

# Times out: ISO 8601 without an offset. Tick, override and history times are on the site clock
# (simulated time for the simulated building); created_at / at / updated_at are UTC wall time.
Time = Annotated[
    datetime,
    PlainSerializer(lambda t: t.isoformat(), return_type=str),
    WithJsonSchema({"type": "string", "pattern": r"^\d{4}-\d{2}-\d{2}T\d{2}:\d{2}:\d{2}(\.\d{1,6})?$",
                    "description": "ISO 8601 local date-time, no offset", "example": "2017-01-01T09:00:00"},
                   mode="serialization"),
]
Finite = Annotated[float, Field(allow_inf_nan=False)]
ZoneId = Annotated[str, Field(min_length=1, max_length=64, pattern=r"^[A-Za-z0-9_.\-]+$")]
Scope = Annotated[str, Field(min_length=1, max_length=64, pattern=r"^(site|floor--?[0-9]{1,3})$")]
Group = Annotated[str, Field(min_length=1, max_length=64, pattern=r"^(\*|floor--?[0-9]{1,3})$")]
# The names are defined once (service.control.names); as Literals the OpenAPI schema stays an enum of strings.
Mode = Literal[tuple(m.value for m in names.Mode)]  # type: ignore[valid-type]
Source = Literal[tuple(s.value for s in names.Source)]  # type: ignore[valid-type]


class _Out(BaseModel):
    model_config = ConfigDict(from_attributes=True)


class _In(BaseModel):
    model_config = ConfigDict(extra="forbid")


# ------------------------------------------------------------------------------------ reads
class Me(_Out):
    name: str
    role: Literal["viewer", "operator", "admin"]


class TickOut(_Out):
    tick_time: Time
    seq: int
    outcome: str
    duration_s: float
    zones_ok: int
    zones_degraded: int
    outdoor_air_temp_c: float | None = None
    hvac_electricity_kwh: float | None = None
    hvac_gas_kwh: float | None = None


class SiteOut(_Out):
    id: int
    name: str
    timezone: str
    tick_minutes: float
    clock: Time | None = Field(description="The site clock (simulated time for a simulated building); "
                                               "override expiries are on this clock")
    clock_kind: Literal["simulated", "wall"]
    zones: int
    groups: list[str]
    last_tick: TickOut | None
    ticks_done: int
    control_mode: Mode = Field(description="The site-wide mode")
    comfort_model: str


class ObservationOut(_Out):
    tick_time: Time
    zone_air_temp_c: float | None = None
    zone_rh_pct: float | None = None
    supply_airflow_cfm: float | None = None
    supply_air_temp_c: float | None = None
    occupancy_people: float | None = None
    heating_setpoint_c: float | None = None
    cooling_setpoint_c: float | None = None
    supply_airflow_setpoint_cfm: float | None = None
    outdoor_air_temp_c: float | None = None
    comfort_index: float | None = None
    iso_pmv: float | None = None
    power_estimate_w: float | None = None
    valid: bool
    degraded_reason: str | None = None


class DecisionOut(_Out):
    id: int
    zone_id: str
    tick_time: Time
    source: str = Field(description="policy / rbc / override / hold / native / relinquish")
    policy_version: str | None = None
    proposed_temp_setpoint_c: float | None = None
    proposed_deadband_c: float | None = None
    proposed_airflow_setpoint_cfm: float | None = None
    temp_setpoint_c: float | None = None
    deadband_c: float | None = None
    airflow_setpoint_cfm: float | None = None
    clamps: list[str] = Field(description="What the guard changed")
    fallback_reason: str | None = Field(default=None, description="Why the policy was not used (OOD, error...)")
    ood_score: float | None = None
    written: bool
    write_error: str | None = None


class OverrideOut(_Out):
    id: int
    zone_id: str
    zone_temp_setpoint_c: float | None = None
    deadband_c: float | None = None
    supply_airflow_setpoint_cfm: float | None = None
    reason: str
    created_by: str
    created_at: Time = Field(description="Wall-clock time (UTC) of the request")
    starts_at: Time = Field(description="Site clock")
    expires_at: Time = Field(description="Site clock")
    cancelled_at: Time | None = Field(default=None, description="Site clock")
    status: Literal["active", "scheduled", "expired", "cancelled"]


class Bounds(_Out):
    setpoint_min_c: float
    setpoint_max_c: float
    supply_airflow_max_cfm: float
    safe_airflow_floor_cfm: float
    min_deadband_c: float
    max_deadband_c: float
    default_deadband_c: float


class ZoneOut(_Out):
    zone_id: str
    floor: int
    group: str
    area_m2: float
    design_occupancy_people: float
    bounds: Bounds
    control_mode: Mode = Field(description="The mode in force for this zone (its group's, else the site's)")
    observation: ObservationOut | None
    decision: DecisionOut | None
    override: OverrideOut | None


ZONES_ADAPTER = TypeAdapter(list[ZoneOut])


class HistoryPoint(_Out):
    tick_time: Time
    zone_air_temp_c: float | None = None
    heating_setpoint_c: float | None = None
    cooling_setpoint_c: float | None = None
    setpoint_c: float | None = Field(default=None, description="Mid-point of the heating/cooling pair in force")
    supply_airflow_cfm: float | None = None
    supply_airflow_setpoint_cfm: float | None = None
    occupancy_people: float | None = None
    comfort_index: float | None = None
    power_estimate_w: float | None = None
    valid: bool
    source: str | None = None
    clamps: list[str] | None = None


class HistoryPage(_Out):
    zone_id: str
    since: Time
    until: Time
    items: list[HistoryPoint]
    next_cursor: Time | None = Field(description="Pass as `after` for the next page; null at the end")


class DecisionPage(_Out):
    items: list[DecisionOut]
    next_cursor: int | None = Field(description="Pass as `cursor` for the next (older) page; null at the end")


class OverridePage(_Out):
    items: list[OverrideOut]
    next_cursor: int | None


# ------------------------------------------------------------------------------------ overrides
class OverrideCreate(_In):
    zone_id: ZoneId
    zone_temp_setpoint_c: Finite | None = Field(default=None, ge=-50, le=100,
                                                description="Zone temperature setpoint (mid-band), degC")
    deadband_c: Finite | None = Field(default=None, gt=0, le=50, description="Heating/cooling split, degC")
    supply_airflow_setpoint_cfm: Finite | None = Field(default=None, ge=0, le=10_000_000)
    reason: str = Field(min_length=1, max_length=500)
    duration_minutes: Finite | None = Field(default=None, gt=0, le=1_000_000,
                                            description="How long to hold (or give expires_at)")
    expires_at: datetime | None = Field(default=None, description="End time on the site clock (or give duration_minutes)")
    apply_now: bool = Field(default=False, description="Write it to the zone now instead of at the next tick")

    @model_validator(mode="after")
    def _one_of(self) -> "OverrideCreate":
        if self.zone_temp_setpoint_c is None and self.deadband_c is None and self.supply_airflow_setpoint_cfm is None:
            raise ValueError("give at least one of zone_temp_setpoint_c, deadband_c, supply_airflow_setpoint_cfm")
        if (self.duration_minutes is None) == (self.expires_at is None):
            raise ValueError("give exactly one of duration_minutes or expires_at")
        return self


class CommandOut(_Out):
    zone_temp_setpoint_c: float
    deadband_c: float
    supply_airflow_setpoint_cfm: float
    heating_setpoint_c: float
    cooling_setpoint_c: float


class AppliedOut(_Out):
    written: bool
    command: CommandOut | None = None
    clamps: list[str] = Field(default_factory=list,
                              description="Per-tick rate limits the guard applied to the immediate write")
    error: str | None = None


class OverrideCreated(OverrideOut):
    superseded: list[int] = Field(description="Older overrides of the zone this one cancelled")
    applied: AppliedOut | None = Field(description="The immediate write (apply_now), else null")


# ------------------------------------------------------------------------------------ modes
class ModeSet(_In):
    mode: Mode


class ModeOut(_Out):
    scope: str
    mode: Mode | None = Field(description="Set explicitly for this scope, else null (inherits the site's)")
    in_force: Mode
    updated_at: Time | None = None
    updated_by: str | None = None


class ModesOut(_Out):
    site: Mode
    scopes: list[ModeOut]


# ------------------------------------------------------------------------------------ registry
class ModelOut(_Out):
    id: int
    kind: str
    algorithm: str
    version: str
    path: str
    sha256: str
    zone_group: str | None
    status: str = Field(description="registered / promoted / retired")
    metrics: dict[str, Any]
    created_at: Time
    promoted_at: Time | None


class ModelsOut(_Out):
    items: list[ModelOut]
    promoted: dict[str, int] = Field(description="zone group ('*' = all without their own) -> model id")


class ModelRegister(_In):
    path: str = Field(min_length=1, max_length=1000, description="Bundle directory, under REGULA_MODEL_DIR")
    zone_group: Group | None = None


class PromoteIn(_In):
    zone_group: Group | None = Field(default=None, description="Default: the model's group, else '*'")


class RollbackIn(_In):
    zone_group: Group | None = Field(default=None, description="Default '*'")


class RollbackOut(_Out):
    zone_group: str
    rolled_back: int = Field(description="The model taken out of service")
    now_promoted: ModelOut | None = Field(description="The previous model back in service; null = the RBC")


# ------------------------------------------------------------------------------------ audit
class AuditOut(_Out):
    id: int
    at: Time
    actor: str
    action: str
    target: str
    before: dict[str, Any] | None
    after: dict[str, Any] | None


class AuditPage(_Out):
    items: list[AuditOut]
    next_cursor: int | None
