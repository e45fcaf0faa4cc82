"""Request and response models of /api/v1 (pydantic v2)."""

from __future__ import annotations

import re
import unicodedata
from datetime import datetime, timezone
from typing import Annotated, Any, Literal

from pydantic import (
    AfterValidator,
    BaseModel,
    BeforeValidator,
    ConfigDict,
    Field,
    PlainSerializer,
    TypeAdapter,
    WithJsonSchema,
    model_validator,
)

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

# Times in: an ISO 8601 string only (a bare number is not a date-time), with or without an offset;
# an offset is taken to UTC here, so an instant that has no UTC form (9999-12-31T23:59:59-14:00)
# is a validation error on its field instead of an overflow later.
TIME_IN_PATTERN = r"^\d{4}-\d{2}-\d{2}T\d{2}:\d{2}(:\d{2}(\.\d{1,6})?)?(Z|[+-]\d{2}:\d{2})?$"
_TIME_IN_RX = re.compile(TIME_IN_PATTERN, re.ASCII)


def _parse_time(v: Any) -> Any:
    if isinstance(v, datetime):  # Python callers
        return v
    if not isinstance(v, str) or not _TIME_IN_RX.fullmatch(v):
        raise ValueError("expected an ISO 8601 date-time string YYYY-MM-DDTHH:MM[:SS[.ffffff]][Z|+HH:MM|-HH:MM]")
    try:
        return datetime.fromisoformat(v)
    except ValueError as exc:
        raise ValueError(f"not a valid date-time: {exc}") from None


def _to_naive_utc(t: datetime) -> datetime:
    if t.tzinfo is None:
        return t
    try:
        return t.astimezone(timezone.utc).replace(tzinfo=None)
    except OverflowError:
        raise ValueError("outside 0001-01-01T00:00:00 .. 9999-12-31T23:59:59 once taken to UTC") from None


TimeIn = Annotated[
    datetime, BeforeValidator(_parse_time), AfterValidator(_to_naive_utc),
    WithJsonSchema({"type": "string", "format": "date-time", "pattern": TIME_IN_PATTERN,
                    "description": "ISO 8601; without an offset on the site clock, with one taken to UTC"},
                   mode="validation"),
]

# Free text in (the override reason): no control characters (NUL, newlines: the process log and the
# audit export are line based) and no bidirectional controls (they make a reason read differently
# from what is stored); at least one visible character.
_BIDI_CONTROLS = frozenset("\u061c\u200e\u200f\u202a\u202b\u202c\u202d\u202e\u2066\u2067\u2068\u2069")
TEXT_PATTERN = (r"^[^\x00-\x1f\x7f-\x9f\u061c\u200e\u200f\u202a-\u202e\u2066-\u2069]*"
                r"[^\s\x00-\x1f\x7f-\x9f\u061c\u200e\u200f\u202a-\u202e\u2066-\u2069]"
                r"[^\x00-\x1f\x7f-\x9f\u061c\u200e\u200f\u202a-\u202e\u2066-\u2069]*$")


def _check_text(v: str) -> str:
    for c in v:
        if unicodedata.category(c) == "Cc" or c in _BIDI_CONTROLS:
            raise ValueError(f"must not contain control or bidirectional control characters (U+{ord(c):04X})")
    if not any(not c.isspace() and unicodedata.category(c) not in ("Cf", "Zs", "Zl", "Zp") for c in v):
        raise ValueError("must contain a visible character, not only whitespace")
    return v


Text = Annotated[str, AfterValidator(_check_text)]
Finite = Annotated[float, Field(allow_inf_nan=False, strict=True)]
ZoneId = Annotated[str, Field(min_length=1, max_length=64, pattern=r"^[A-Za-z0-9_.\-]+$")]
Scope = Annotated[str, Field(min_length=1, max_length=64, pattern=r"^(site|floor--?[0-9]{1,3})$")]
Group = Annotated[str, Field(min_length=1, max_length=64, pattern=r"^(\*|floor--?[0-9]{1,3})$")]
# The names are defined once (service.control.names); as Literals the OpenAPI schema stays an enum of strings.
Mode = Literal[tuple(m.value for m in names.Mode)]  # type: ignore[valid-type]
Source = Literal[tuple(s.value for s in names.Source)]  # type: ignore[valid-type]


class _Out(BaseModel):
    model_config = ConfigDict(from_attributes=True)


class _In(BaseModel):
    # Strict: "22" is not a number and true is not 1.0 (JSON has types; a client that sends the
    # wrong one has a bug it should hear about).
    model_config = ConfigDict(extra="forbid", strict=True)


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
    source: str = Field(description="policy / rbc / override / hold / native / relinquish / explore")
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
MIN_OVERRIDE_MINUTES = 1.0  # shorter is not a hold anyone can act on (and 1e-300 min is zero)
_VALUES = ("zone_temp_setpoint_c", "deadband_c", "supply_airflow_setpoint_cfm")
# The body's cross-field rules, stated in its JSON schema so generated clients know them: exactly
# one of duration_minutes / expires_at (not null), at least one value.
_OVERRIDE_RULES = {"allOf": [
    {"oneOf": [
        {"required": ["duration_minutes"], "properties": {"duration_minutes": {"type": "number"},
                                                          "expires_at": {"type": "null"}}},
        {"required": ["expires_at"], "properties": {"expires_at": {"type": "string"},
                                                    "duration_minutes": {"type": "null"}}},
    ]},
    {"anyOf": [{"required": [f], "properties": {f: {"type": "number"}}} for f in _VALUES]},
]}


class OverrideCreate(_In):
    model_config = ConfigDict(json_schema_extra=_OVERRIDE_RULES)

    zone_id: ZoneId
    zone_temp_setpoint_c: Finite | None = Field(default=None, ge=-50, le=100,
                                                description="Zone temperature setpoint (mid-band), degC")
    deadband_c: Finite | None = Field(default=None, gt=0, le=50, description="Heating/cooling split, degC")
    supply_airflow_setpoint_cfm: Finite | None = Field(default=None, ge=0, le=10_000_000)
    reason: Text = Field(min_length=1, max_length=500, json_schema_extra={"pattern": TEXT_PATTERN},
                         description="Why (audited): visible text, no control or bidirectional control characters")
    duration_minutes: Finite | None = Field(default=None, ge=MIN_OVERRIDE_MINUTES, le=1_000_000,
                                            description=f"How long to hold, at least {MIN_OVERRIDE_MINUTES:g} min "
                                                        "(exactly one of duration_minutes / expires_at)")
    expires_at: TimeIn | None = Field(default=None, description=(
        f"End time on the site clock, at least {MIN_OVERRIDE_MINUTES:g} min after it "
        "(exactly one of duration_minutes / expires_at)"))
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


# ------------------------------------------------------------------------------------ air handlers
class AhuBounds(_Out):
    sat_min_c: float = Field(description="The lowest SAT setpoint written: the site's sat_min_c, never below "
                                         "the dew-point-safe minimum")
    sat_max_c: float
    dew_point_safe_min_c: float
    max_sat_step_c_per_tick: float = Field(description="The SAT guard's rate limit per tick")


class AhuObservationOut(_Out):
    tick_time: Time
    sat_setpoint_c: float | None = Field(default=None, description="SAT setpoint in force, as read")
    supply_air_temp_c: float | None = Field(default=None, description="Measured supply-air temperature")
    mixed_air_temp_c: float | None = None
    outdoor_air_temp_c: float | None = None
    fan_power_w: float | None = None
    supply_airflow_cfm: float | None = None
    valid: bool
    degraded_reason: str | None = Field(default=None, description="Why the reading was unusable (SAT not written)")


class AhuDecisionOut(_Out):
    tick_time: Time
    controller: str = Field(description="The loop's rule (g36 drives the SAT; others leave it to the AHU)")
    source: str = Field(description="rbc (the rule) / override / hold (degraded) / native (the AHU's own logic)")
    proposed_sat_setpoint_c: float | None = None
    sat_setpoint_c: float | None = Field(default=None, description="What the SAT guard let through")
    clamps: list[str] = Field(description="What the SAT guard changed")
    reason: str | None = None
    override_id: int | None = None
    written: bool
    write_error: str | None = None
    outranked: bool


AhuOverrideStatus = Literal["active", "scheduled", "expired", "cancelled"]


class AhuOverrideOut(_Out):
    id: int
    ahu_id: str
    sat_setpoint_c: float
    reason: str
    created_by: str
    created_at: Time = Field(description="Wall-clock time (UTC) of the request")
    starts_at: Time = Field(description="Site clock")
    expires_at: Time = Field(description="Site clock")
    cancelled_at: Time | None = Field(default=None, description="Site clock")
    status: AhuOverrideStatus


class AhuOut(_Out):
    ahu_id: str
    zones: list[str]
    bounds: AhuBounds
    observation: AhuObservationOut | None = Field(description="The last tick's reading")
    decision: AhuDecisionOut | None = Field(description="The last tick's SAT decision")
    override: AhuOverrideOut | None = Field(description="The override in force, if any")


class AhuOverridePage(_Out):
    items: list[AhuOverrideOut]
    next_cursor: int | None


_AHU_OVERRIDE_RULES = {"oneOf": _OVERRIDE_RULES["allOf"][0]["oneOf"]}


class AhuOverrideCreate(_In):
    model_config = ConfigDict(json_schema_extra=_AHU_OVERRIDE_RULES)

    sat_setpoint_c: Finite = Field(ge=-50, le=100, description=(
        "Supply-air temperature setpoint, degC; within the AHU's bounds (GET /ahus), else 422 "
        "override_rejected naming sat_setpoint_c"))
    reason: Text = Field(min_length=1, max_length=500, json_schema_extra={"pattern": TEXT_PATTERN},
                         description="Why (audited): visible text, no control or bidirectional control characters")
    duration_minutes: Finite | None = Field(default=None, ge=MIN_OVERRIDE_MINUTES, le=1_000_000,
                                            description=f"How long to hold, at least {MIN_OVERRIDE_MINUTES:g} min "
                                                        "(exactly one of duration_minutes / expires_at)")
    expires_at: TimeIn | None = Field(default=None, description=(
        f"End time on the site clock, at least {MIN_OVERRIDE_MINUTES:g} min after it "
        "(exactly one of duration_minutes / expires_at)"))

    @model_validator(mode="after")
    def _one_of(self) -> "AhuOverrideCreate":
        if (self.duration_minutes is None) == (self.expires_at is None):
            raise ValueError("give exactly one of duration_minutes or expires_at")
        return self


class AhuOverrideCreated(AhuOverrideOut):
    superseded: list[int] = Field(description="Older overrides of the AHU this one cancelled")
