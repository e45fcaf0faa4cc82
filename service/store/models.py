"""SQLAlchemy 2.0 typed models. The schema changes only through an Alembic migration."""

from __future__ import annotations

from datetime import datetime
from typing import Any

from sqlalchemy import JSON, Boolean, DateTime, Float, ForeignKey, Integer, String, Text, UniqueConstraint
from sqlalchemy.dialects import postgresql
from sqlalchemy.types import TypeDecorator
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column

from service.store import vectors


# Column.info of a column that always holds a flat list of numbers (service.store.db's COPY
# formatting encodes such a column in one call). Not part of the schema: no migration.
FLOAT_VECTOR = {"float_vector": True}


class FloatVectorType(TypeDecorator):
    """Such a column's type: JSON on SQLite; on PostgreSQL from migration 0006 bytea, the numbers
    packed as float64 (service.store.vectors). Read back as the list of floats either way (a
    PostgreSQL store before 0006 has json there: its lists as they come)."""

    impl = JSON
    cache_ok = True

    def load_dialect_impl(self, dialect):
        if dialect.name == "postgresql":
            return dialect.type_descriptor(postgresql.BYTEA())
        return dialect.type_descriptor(JSON())

    def process_bind_param(self, value, dialect):
        return vectors.pack(value) if dialect.name == "postgresql" else value

    def process_result_value(self, value, dialect):
        return vectors.unpack(value) if dialect.name == "postgresql" else value


# The unique natural key of a zone's row at a tick. Observations and decisions: zone first (the
# API reads them by zone). Transitions on PostgreSQL from migration 0007: time before zone, so that
# a tick's rows append at the end of the index instead of going to one place per zone, its
# (site_id, tick_time) prefix serving what ix_tr_site_time did. SQLite keeps 0001's zone-first keys
# and ix_tr_site_time (0007 leaves it alone). ON CONFLICT names the columns in any order.
ZONE_ROW_KEY = ("site_id", "zone_id", "tick_time")
TRANSITION_KEY = ("site_id", "tick_time", "zone_id")


class Base(DeclarativeBase):
    type_annotation_map = {dict[str, Any]: JSON, list[Any]: JSON}


class Site(Base):
    __tablename__ = "sites"
    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    name: Mapped[str] = mapped_column(String(200), unique=True)
    timezone: Mapped[str] = mapped_column(String(64))
    tick_minutes: Mapped[float] = mapped_column(Float)
    # What decides here: "auto" for a live daemon, or the simulate controller ("native", "rbc", ...).
    controller: Mapped[str] = mapped_column(String(300))
    created_at: Mapped[datetime] = mapped_column(DateTime)


class Zone(Base):
    __tablename__ = "zones"
    __table_args__ = (UniqueConstraint("site_id", "zone_id", name="uq_zones_site_zone"),)
    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    site_id: Mapped[int] = mapped_column(ForeignKey("sites.id", ondelete="CASCADE"))
    zone_id: Mapped[str] = mapped_column(String(64))
    floor: Mapped[int] = mapped_column(Integer)
    area_m2: Mapped[float] = mapped_column(Float)
    height_m: Mapped[float] = mapped_column(Float)
    design_occupancy_people: Mapped[float] = mapped_column(Float)
    safe_airflow_floor_cfm: Mapped[float] = mapped_column(Float)
    supply_airflow_max_cfm: Mapped[float] = mapped_column(Float)


class Tick(Base):
    __tablename__ = "ticks"
    __table_args__ = (UniqueConstraint("site_id", "tick_time", name="uq_ticks_site_time"),)
    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    site_id: Mapped[int] = mapped_column(ForeignKey("sites.id", ondelete="CASCADE"))
    tick_time: Mapped[datetime] = mapped_column(DateTime)
    seq: Mapped[int] = mapped_column(Integer)
    started_at: Mapped[datetime] = mapped_column(DateTime)
    duration_s: Mapped[float] = mapped_column(Float)
    outcome: Mapped[str] = mapped_column(String(32))
    zones_ok: Mapped[int] = mapped_column(Integer)
    zones_degraded: Mapped[int] = mapped_column(Integer)
    outdoor_air_temp_c: Mapped[float | None] = mapped_column(Float, nullable=True)
    hvac_electricity_kwh: Mapped[float | None] = mapped_column(Float, nullable=True)
    hvac_gas_kwh: Mapped[float | None] = mapped_column(Float, nullable=True)


class Observation(Base):
    __tablename__ = "observations"
    __table_args__ = (UniqueConstraint(*ZONE_ROW_KEY, name="uq_obs_site_zone_time"),)
    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    site_id: Mapped[int] = mapped_column(ForeignKey("sites.id", ondelete="CASCADE"))
    zone_id: Mapped[str] = mapped_column(String(64))
    tick_time: Mapped[datetime] = mapped_column(DateTime)
    zone_air_temp_c: Mapped[float | None] = mapped_column(Float, nullable=True)
    zone_rh_pct: Mapped[float | None] = mapped_column(Float, nullable=True)
    supply_airflow_cfm: Mapped[float | None] = mapped_column(Float, nullable=True)
    supply_air_temp_c: Mapped[float | None] = mapped_column(Float, nullable=True)
    occupancy_people: Mapped[float | None] = mapped_column(Float, nullable=True)
    heating_setpoint_c: Mapped[float | None] = mapped_column(Float, nullable=True)
    cooling_setpoint_c: Mapped[float | None] = mapped_column(Float, nullable=True)
    supply_airflow_setpoint_cfm: Mapped[float | None] = mapped_column(Float, nullable=True)
    outdoor_air_temp_c: Mapped[float | None] = mapped_column(Float, nullable=True)
    outdoor_rh_pct: Mapped[float | None] = mapped_column(Float, nullable=True)
    comfort_index: Mapped[float | None] = mapped_column(Float, nullable=True)
    iso_pmv: Mapped[float | None] = mapped_column(Float, nullable=True)
    power_estimate_w: Mapped[float | None] = mapped_column(Float, nullable=True)
    valid: Mapped[bool] = mapped_column(Boolean)
    degraded_reason: Mapped[str | None] = mapped_column(String(200), nullable=True)


class Decision(Base):
    __tablename__ = "decisions"
    __table_args__ = (UniqueConstraint(*ZONE_ROW_KEY, name="uq_dec_site_zone_time"),)
    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    site_id: Mapped[int] = mapped_column(ForeignKey("sites.id", ondelete="CASCADE"))
    zone_id: Mapped[str] = mapped_column(String(64))
    tick_time: Mapped[datetime] = mapped_column(DateTime)
    # policy / rbc / override / hold / native
    source: Mapped[str] = mapped_column(String(16))
    policy_version: Mapped[str | None] = mapped_column(String(200), nullable=True)
    proposed_temp_setpoint_c: Mapped[float | None] = mapped_column(Float, nullable=True)
    proposed_deadband_c: Mapped[float | None] = mapped_column(Float, nullable=True)
    proposed_airflow_setpoint_cfm: Mapped[float | None] = mapped_column(Float, nullable=True)
    temp_setpoint_c: Mapped[float | None] = mapped_column(Float, nullable=True)
    deadband_c: Mapped[float | None] = mapped_column(Float, nullable=True)
    airflow_setpoint_cfm: Mapped[float | None] = mapped_column(Float, nullable=True)
    clamps: Mapped[list[Any]] = mapped_column(JSON)
    fallback_reason: Mapped[str | None] = mapped_column(String(200), nullable=True)
    ood_score: Mapped[float | None] = mapped_column(Float, nullable=True)
    written: Mapped[bool] = mapped_column(Boolean)
    write_error: Mapped[str | None] = mapped_column(String(300), nullable=True)


class Transition(Base):
    __tablename__ = "transitions"
    __table_args__ = (
        UniqueConstraint(*TRANSITION_KEY, name="uq_tr_site_zone_time"),
    )
    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    site_id: Mapped[int] = mapped_column(ForeignKey("sites.id", ondelete="CASCADE"))
    zone_id: Mapped[str] = mapped_column(String(64))
    tick_time: Mapped[datetime] = mapped_column(DateTime)  # time of s_t
    next_tick_time: Mapped[datetime] = mapped_column(DateTime)
    # float_vector: a flat list of numbers, the COPY path encodes the column at once (store.db);
    # PostgreSQL keeps them as packed float64 bytes (0006, service.store.vectors), SQLite as JSON
    state: Mapped[list[Any]] = mapped_column(FloatVectorType(), info=FLOAT_VECTOR)
    action: Mapped[list[Any]] = mapped_column(FloatVectorType(), info=FLOAT_VECTOR)  # in [-1, 1] (policies.features)
    action_raw: Mapped[list[Any]] = mapped_column(FloatVectorType(), info=FLOAT_VECTOR)  # physical units
    reward: Mapped[float] = mapped_column(Float)
    next_state: Mapped[list[Any]] = mapped_column(FloatVectorType(), info=FLOAT_VECTOR)
    done: Mapped[bool] = mapped_column(Boolean)
    source: Mapped[str] = mapped_column(String(16))
    policy_version: Mapped[str | None] = mapped_column(String(200), nullable=True)
    # The air handler serving the zone as the policy saw it at tick_time (migration 0005); None
    # for a zone no [[ahus]] entry serves, or an AHU that was not read.
    ahu_id: Mapped[str | None] = mapped_column(String(64), nullable=True)
    ahu_sat_setpoint_c: Mapped[float | None] = mapped_column(Float, nullable=True)
    ahu_supply_air_temp_c: Mapped[float | None] = mapped_column(Float, nullable=True)


class AhuObservation(Base):
    """One air handler's points at one tick (migration 0005); a degraded AHU says why."""

    __tablename__ = "ahu_observations"
    __table_args__ = (UniqueConstraint("site_id", "ahu_id", "tick_time", name="uq_ahu_obs_site_ahu_time"),)
    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    site_id: Mapped[int] = mapped_column(ForeignKey("sites.id", ondelete="CASCADE"))
    ahu_id: Mapped[str] = mapped_column(String(64))
    tick_time: Mapped[datetime] = mapped_column(DateTime)
    sat_setpoint_c: Mapped[float | None] = mapped_column(Float, nullable=True)
    supply_air_temp_c: Mapped[float | None] = mapped_column(Float, nullable=True)
    mixed_air_temp_c: Mapped[float | None] = mapped_column(Float, nullable=True)
    outdoor_air_temp_c: Mapped[float | None] = mapped_column(Float, nullable=True)
    fan_power_w: Mapped[float | None] = mapped_column(Float, nullable=True)
    supply_airflow_cfm: Mapped[float | None] = mapped_column(Float, nullable=True)
    valid: Mapped[bool] = mapped_column(Boolean)
    degraded_reason: Mapped[str | None] = mapped_column(String(200), nullable=True)


class AhuDecision(Base):
    """What decided one AHU's SAT setpoint at one tick, before and after the SAT guard (0005)."""

    __tablename__ = "ahu_decisions"
    __table_args__ = (UniqueConstraint("site_id", "ahu_id", "tick_time", name="uq_ahu_dec_site_ahu_time"),)
    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    site_id: Mapped[int] = mapped_column(ForeignKey("sites.id", ondelete="CASCADE"))
    ahu_id: Mapped[str] = mapped_column(String(64))
    tick_time: Mapped[datetime] = mapped_column(DateTime)
    controller: Mapped[str] = mapped_column(String(32))  # the loop's rule: g36 / rbc / ... (service.control.names)
    # rbc (the rule, g36) / override / hold (degraded: nothing written) / native (the AHU's own logic)
    source: Mapped[str] = mapped_column(String(16))
    proposed_sat_setpoint_c: Mapped[float | None] = mapped_column(Float, nullable=True)
    sat_setpoint_c: Mapped[float | None] = mapped_column(Float, nullable=True)  # what the guard let through
    clamps: Mapped[list[Any]] = mapped_column(JSON)
    reason: Mapped[str | None] = mapped_column(String(200), nullable=True)  # degraded / why not written
    override_id: Mapped[int | None] = mapped_column(Integer, nullable=True)
    written: Mapped[bool] = mapped_column(Boolean)
    write_error: Mapped[str | None] = mapped_column(String(300), nullable=True)
    outranked: Mapped[bool] = mapped_column(Boolean)


class AhuOverride(Base):
    """An operator's SAT setpoint for one AHU until it expires (0005); audited like zone overrides."""

    __tablename__ = "ahu_overrides"
    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    site_id: Mapped[int] = mapped_column(ForeignKey("sites.id", ondelete="CASCADE"))
    ahu_id: Mapped[str] = mapped_column(String(64))
    sat_setpoint_c: Mapped[float] = mapped_column(Float)
    reason: Mapped[str] = mapped_column(Text)
    created_by: Mapped[str] = mapped_column(String(200))
    created_at: Mapped[datetime] = mapped_column(DateTime)
    starts_at: Mapped[datetime] = mapped_column(DateTime)
    expires_at: Mapped[datetime] = mapped_column(DateTime)
    cancelled_at: Mapped[datetime | None] = mapped_column(DateTime, nullable=True)


class Override(Base):
    __tablename__ = "overrides"
    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    site_id: Mapped[int] = mapped_column(ForeignKey("sites.id", ondelete="CASCADE"))
    zone_id: Mapped[str] = mapped_column(String(64))
    zone_temp_setpoint_c: Mapped[float | None] = mapped_column(Float, nullable=True)
    deadband_c: Mapped[float | None] = mapped_column(Float, nullable=True)
    supply_airflow_setpoint_cfm: Mapped[float | None] = mapped_column(Float, nullable=True)
    reason: Mapped[str] = mapped_column(Text)
    created_by: Mapped[str] = mapped_column(String(200))
    created_at: Mapped[datetime] = mapped_column(DateTime)
    starts_at: Mapped[datetime] = mapped_column(DateTime)
    expires_at: Mapped[datetime] = mapped_column(DateTime)
    cancelled_at: Mapped[datetime | None] = mapped_column(DateTime, nullable=True)


class ControlMode(Base):
    __tablename__ = "control_modes"
    __table_args__ = (UniqueConstraint("site_id", "scope", name="uq_modes_site_scope"),)
    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    site_id: Mapped[int] = mapped_column(ForeignKey("sites.id", ondelete="CASCADE"))
    scope: Mapped[str] = mapped_column(String(64))  # "site" or "floor-<n>"
    mode: Mapped[str] = mapped_column(String(16))  # auto / rbc / hold / relinquish
    updated_at: Mapped[datetime] = mapped_column(DateTime)
    updated_by: Mapped[str] = mapped_column(String(200))


class ModelRecord(Base):
    __tablename__ = "models"
    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    site_id: Mapped[int | None] = mapped_column(ForeignKey("sites.id", ondelete="CASCADE"), nullable=True)
    kind: Mapped[str] = mapped_column(String(16))  # policy / comfort
    algorithm: Mapped[str] = mapped_column(String(32))
    version: Mapped[str] = mapped_column(String(200))
    path: Mapped[str] = mapped_column(Text)
    sha256: Mapped[str] = mapped_column(String(64))
    zone_group: Mapped[str | None] = mapped_column(String(64), nullable=True)
    status: Mapped[str] = mapped_column(String(16))  # registered / promoted / retired
    metrics: Mapped[dict[str, Any]] = mapped_column(JSON)
    created_at: Mapped[datetime] = mapped_column(DateTime)
    promoted_at: Mapped[datetime | None] = mapped_column(DateTime, nullable=True)


class AuditRecord(Base):
    __tablename__ = "audit"
    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    at: Mapped[datetime] = mapped_column(DateTime)
    actor: Mapped[str] = mapped_column(String(200))
    action: Mapped[str] = mapped_column(String(64))
    target: Mapped[str] = mapped_column(String(200))
    before: Mapped[dict[str, Any] | None] = mapped_column(JSON, nullable=True)
    after: Mapped[dict[str, Any] | None] = mapped_column(JSON, nullable=True)


class ShadowRun(Base):
    """A candidate deciding beside the live policy for a while; nothing it decides is written."""

    __tablename__ = "shadow_runs"
    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    site_id: Mapped[int] = mapped_column(ForeignKey("sites.id", ondelete="CASCADE"))
    model_id: Mapped[int] = mapped_column(ForeignKey("models.id", ondelete="CASCADE"))
    zone_group: Mapped[str | None] = mapped_column(String(64), nullable=True)  # None: every group
    started_at: Mapped[datetime] = mapped_column(DateTime)
    ends_at: Mapped[datetime] = mapped_column(DateTime)
    stopped_at: Mapped[datetime | None] = mapped_column(DateTime, nullable=True)
    created_by: Mapped[str] = mapped_column(String(200))


class ShadowDecision(Base):
    __tablename__ = "shadow_decisions"
    __table_args__ = (UniqueConstraint("site_id", "zone_id", "tick_time", "model_id", name="uq_shadow_site_zone_time_model"),)
    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    site_id: Mapped[int] = mapped_column(ForeignKey("sites.id", ondelete="CASCADE"))
    zone_id: Mapped[str] = mapped_column(String(64))
    tick_time: Mapped[datetime] = mapped_column(DateTime)
    model_id: Mapped[int] = mapped_column(ForeignKey("models.id", ondelete="CASCADE"))
    temp_setpoint_c: Mapped[float] = mapped_column(Float)
    deadband_c: Mapped[float] = mapped_column(Float)
    airflow_setpoint_cfm: Mapped[float] = mapped_column(Float)
    ood_score: Mapped[float | None] = mapped_column(Float, nullable=True)
    would_fall_back: Mapped[bool] = mapped_column(Boolean)
    clamps: Mapped[list[Any]] = mapped_column(JSON)
    live_source: Mapped[str] = mapped_column(String(16))
    live_temp_setpoint_c: Mapped[float | None] = mapped_column(Float, nullable=True)
    live_deadband_c: Mapped[float | None] = mapped_column(Float, nullable=True)
    live_airflow_setpoint_cfm: Mapped[float | None] = mapped_column(Float, nullable=True)
