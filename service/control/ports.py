"""The small protocols through which the world reaches the tick: the policy of a zone group, the
operator overrides in force, the state to resume from, and the wall clock. The store implements
the overrides and the resume state (``service.store.ports``); nothing here knows the ORM."""

from __future__ import annotations

from dataclasses import dataclass, field
from datetime import datetime
from typing import Protocol

import numpy as np


class Policy(Protocol):
    """What the loop needs of a loaded policy bundle (policies.rl.bundle.PolicyBundle)."""

    algorithm: str
    version: str
    ood_threshold: float

    def act(self, states_raw: np.ndarray) -> tuple[np.ndarray, np.ndarray]: ...


class OverrideLike(Protocol):
    zone_temp_setpoint_c: float | None
    deadband_c: float | None
    supply_airflow_setpoint_cfm: float | None


class OverrideSource(Protocol):
    def active(self, ts: datetime) -> dict[str, OverrideLike]:
        """The newest active override per zone at ``ts`` (site clock); {} when unknown."""
        ...


class NoOverrides:
    def active(self, ts: datetime) -> dict[str, OverrideLike]:
        return {}


class AhuOverrideLike(Protocol):
    id: int
    sat_setpoint_c: float


class AhuOverrideSource(Protocol):
    def active(self, ts: datetime) -> dict[str, AhuOverrideLike]:
        """The newest active AHU override per AHU id at ``ts`` (site clock); {} when unknown."""
        ...


@dataclass(frozen=True)
class StoredObservation:
    valid: bool
    zone_air_temp_c: float | None
    comfort_index: float | None
    outdoor_air_temp_c: float | None
    outdoor_rh_pct: float | None
    values: dict[str, float | None]  # the reading fields (policies.features.READING_FIELDS)


@dataclass(frozen=True)
class StoredDecision:
    source: str
    written: bool
    temp_setpoint_c: float | None
    deadband_c: float | None
    airflow_setpoint_cfm: float | None
    policy_version: str | None
    fallback_reason: str | None = None
    clamps: tuple[str, ...] = ()


@dataclass(frozen=True)
class StoredAhuDecision:
    """One AHU's stored decision of one tick (``ahu_decisions``): what a replay writes again."""

    source: str
    written: bool
    sat_setpoint_c: float | None
    proposed_sat_setpoint_c: float | None = None
    reason: str | None = None
    clamps: tuple[str, ...] = ()
    override_id: int | None = None


@dataclass(frozen=True)
class StoredTick:
    """The last stored tick of a site: what a restart resumes from."""

    tick_time: datetime
    seq: int
    observations: dict[str, StoredObservation] = field(default_factory=dict)
    decisions: dict[str, StoredDecision] = field(default_factory=dict)
    # Each AHU's (SAT setpoint, measured SAT) as stored (None where its reading was degraded): the
    # AHU context of the pending transitions.
    ahus: dict[str, tuple] = field(default_factory=dict)


class ResumeSource(Protocol):
    def last_tick(self) -> StoredTick | None: ...

    def observations_since(self, since: datetime, until: datetime) -> dict[datetime, dict[str, StoredObservation]]:
        """Stored observations with since <= tick time <= until, by tick in time order (the state
        builder's history: trends and occupied hours, policies.features.REBUILD_HOURS)."""
        ...

    def decisions_by_tick(self) -> dict[datetime, dict[str, StoredDecision]]:
        """Every stored decision of the run, by tick (the replay of a simulated run)."""
        ...

    def ahu_decisions_by_tick(self) -> dict[datetime, dict[str, StoredAhuDecision]]:
        """Every stored AHU decision of the run, by tick (the replay writes the SATs again)."""
        ...


class Clock(Protocol):
    def utcnow(self) -> datetime:
        """Wall-clock UTC (the tick's ``started_at``; the tick time itself is the reading's)."""
        ...


class SystemClock:
    def utcnow(self) -> datetime:
        return datetime.utcnow()
