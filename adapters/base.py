"""The one interface the control loop depends on, and what an adapter is built from.

An adapter reads every configured zone, writes guarded setpoints and can hand
control back to the BMS's own logic. The loop never imports a protocol library
(bacpypes3, pyenergyplus): it only sees these dataclasses.

An adapter is built from an :class:`AdapterSite`: the site file's ``[adapter]`` table
(:class:`AdapterConfig`, owned here and composed into the site file by ``service.site``), the tick,
the timezone and each zone's :class:`AdapterZone` (its id and its ``points`` table). Anything that
can produce one (:class:`SupportsAdapterSite`, e.g. the service's ``SiteConfig``) may be passed to
an adapter's constructor instead.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from datetime import datetime
from typing import Any, Literal, Mapping, Protocol, Sequence, TypeVar, runtime_checkable

from pydantic import BaseModel, ConfigDict, Field, ValidationError

OptionsT = TypeVar("OptionsT", bound=BaseModel)


def parse_options(model: type[OptionsT], kind: str, options: dict[str, Any] | None) -> OptionsT:
    """Validate an adapter's ``adapter.options``; errors become one ValueError naming each field."""
    try:
        return model.model_validate(options or {})
    except ValidationError as err:
        lines = [f"adapter.options ({kind}): {err.error_count()} error(s)"]
        for e in err.errors():
            loc = ".".join(str(p) for p in e["loc"]) or "(options)"
            got = e.get("input")
            got_s = "" if isinstance(got, dict) else f" (got {got!r})"
            lines.append(f"  adapter.options.{loc}: {e['msg']}{got_s}")
        raise ValueError("\n".join(lines)) from None


class AdapterConfig(BaseModel):
    """The site file's ``[adapter]`` table: which adapter, and its options (validated by the adapter)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    kind: Literal["energyplus", "bacnet"] = "energyplus"
    options: dict[str, Any] = Field(default_factory=dict)


@dataclass(frozen=True, slots=True)
class AdapterZone:
    """One zone as an adapter sees it: its id and its point table (the keys depend on the adapter)."""

    zone_id: str
    points: Mapping[str, Any]


@dataclass(frozen=True, slots=True)
class AdapterAhu:
    """One air handler as an adapter sees it: its id, the zone ids it serves, its point table."""

    ahu_id: str
    zones: tuple[str, ...]
    points: Mapping[str, Any]


@dataclass(frozen=True, slots=True)
class AdapterSite:
    """Everything an adapter is built from (the adapter parts of a site file)."""

    adapter: AdapterConfig
    zones: tuple[AdapterZone, ...]
    tick_minutes: float
    timezone: str = "UTC"
    ahus: tuple[AdapterAhu, ...] = ()

    @property
    def zone_ids(self) -> tuple[str, ...]:
        return tuple(z.zone_id for z in self.zones)

    def with_options(self, options: Mapping[str, Any]) -> "AdapterSite":
        """The same site with ``adapter.options`` replaced."""
        return dataclasses.replace(self, adapter=AdapterConfig(kind=self.adapter.kind, options=dict(options)))


@runtime_checkable
class SupportsAdapterSite(Protocol):
    """A site description that knows its adapter parts (the service's ``SiteConfig``)."""

    def adapter_site(self) -> AdapterSite: ...


def as_adapter_site(site: AdapterSite | SupportsAdapterSite) -> AdapterSite:
    """``site`` itself, or the adapter parts of a richer site description."""
    if isinstance(site, AdapterSite):
        return site
    if isinstance(site, SupportsAdapterSite):
        return site.adapter_site()
    raise TypeError(f"an adapter is built from an AdapterSite (or a site with adapter_site()), not {type(site).__name__}")


class AdapterError(RuntimeError):
    """The BMS could not be read or written as a whole (not one zone)."""


class SimulationFinished(AdapterError):
    """A simulated building reached the end of its run period."""


# Physically possible ranges of a zone reading's points; outside them a sensor is broken, not the
# room. Defined with the reading type so that adapters (the fault drill's report of the building's
# own unusable readings, adapters.faults) and the tick's validator (service.control.readings) judge
# by the same published numbers.
ZONE_READING_PLAUSIBLE: dict[str, tuple[float, float]] = {
    "zone_air_temp_c": (-20.0, 60.0),
    "zone_rh_pct": (0.0, 100.0),
    # The reference model's reheat coils have no discharge-temperature cap: EnergyPlus reports up to
    # ~80 degC at morning warm-up and 100-130 degC at a low VAV minimum. Above 150 the sensor is broken.
    "supply_air_temp_c": (-10.0, 150.0),
    "heating_setpoint_c": (0.0, 45.0),
    "cooling_setpoint_c": (0.0, 50.0),
    "occupancy_people": (0.0, 1e5),
}
# The points every tick needs of a zone (policies.features.READING_FIELDS, the same names: a test
# holds them equal; adapters may not import policies).
ZONE_READING_REQUIRED: tuple[str, ...] = (
    "zone_air_temp_c", "zone_rh_pct", "supply_airflow_cfm", "supply_air_temp_c", "occupancy_people",
    "heating_setpoint_c", "cooling_setpoint_c", "supply_airflow_setpoint_cfm",
)


@dataclass(frozen=True, slots=True)
class ZoneReading:
    """One zone's points at one instant. Missing points are ``None``, never invented."""

    zone_id: str
    zone_air_temp_c: float | None
    zone_rh_pct: float | None
    supply_airflow_cfm: float | None
    supply_air_temp_c: float | None
    occupancy_people: float | None
    heating_setpoint_c: float | None
    cooling_setpoint_c: float | None
    # The VAV box minimum airflow currently in force (the writable airflow point).
    supply_airflow_setpoint_cfm: float | None
    # Electric reheat of the terminal, when the BMS exposes it.
    reheat_power_w: float | None = None
    # When the value was sampled (site-local, naive); ``None`` means "with the site reading".
    sampled_at: datetime | None = None


@dataclass(frozen=True, slots=True)
class AhuReading:
    """One air handler's points at one instant. Missing points are ``None``, never invented."""

    ahu_id: str
    # The supply-air temperature setpoint in force (written or the AHU's own schedule).
    sat_setpoint_c: float | None
    # Measured supply air at the supply fan / coil outlet.
    supply_air_temp_c: float | None
    mixed_air_temp_c: float | None
    outdoor_air_temp_c: float | None
    fan_power_w: float | None = None
    supply_airflow_cfm: float | None = None
    sampled_at: datetime | None = None


@dataclass(frozen=True, slots=True)
class AhuCommand:
    """A guarded supply-air temperature setpoint for one air handler."""

    ahu_id: str
    sat_setpoint_c: float


@dataclass(frozen=True, slots=True)
class SiteReading:
    """Everything one read returns: site weather, each zone, metered energy since the last read."""

    timestamp: datetime  # site-local time the reading represents (naive)
    outdoor_air_temp_c: float | None
    outdoor_rh_pct: float | None
    zones: dict[str, ZoneReading]
    # Metered HVAC energy over the interval that ended at ``timestamp``: the KPIs, and the reward's
    # energy charge where the site asks for it (RewardConfig.energy_charge); never a policy input.
    # ``None`` where the BMS has no meter.
    hvac_electricity_kwh: float | None = None
    hvac_gas_kwh: float | None = None
    # zone id -> why it could not be read (timeouts, unknown object, ...).
    zone_errors: dict[str, str] = field(default_factory=dict)
    # Air handlers the site declares (``[[ahus]]``), where the adapter reads them.
    ahus: dict[str, AhuReading] = field(default_factory=dict)
    ahu_errors: dict[str, str] = field(default_factory=dict)


@dataclass(frozen=True, slots=True)
class ZoneCommand:
    """A guarded setpoint for one zone.

    The thermostat pair written is ``zone_temp_setpoint_c ∓ deadband_c / 2``.
    """

    zone_id: str
    zone_temp_setpoint_c: float
    deadband_c: float
    supply_airflow_setpoint_cfm: float

    @property
    def heating_setpoint_c(self) -> float:
        return self.zone_temp_setpoint_c - self.deadband_c / 2.0

    @property
    def cooling_setpoint_c(self) -> float:
        return self.zone_temp_setpoint_c + self.deadband_c / 2.0


@dataclass(frozen=True, slots=True)
class WriteResult:
    """Per-zone outcome of a write: zones written, zones refused and why."""

    written: tuple[str, ...] = ()
    failed: dict[str, str] = field(default_factory=dict)
    # Zones where a higher-priority command is active (BACnet): not written, not fought.
    outranked: dict[str, str] = field(default_factory=dict)


@runtime_checkable
class BMSAdapter(Protocol):
    """Read zones, write setpoints, relinquish. That is all the loop needs."""

    def read_zones(self) -> SiteReading:
        """Read every zone. A simulated building advances one tick here."""
        ...

    def write_setpoints(self, commands: Sequence[ZoneCommand]) -> WriteResult:
        """Write guarded commands; only the zones named are touched."""
        ...

    def relinquish(self, zone_ids: Sequence[str] | None = None) -> None:
        """Hand the zones (all when ``None``) back to the BMS's own control."""
        ...

    def close(self) -> None:
        """Release connections, threads and temporary files."""
        ...


@runtime_checkable
class AhuAdapter(Protocol):
    """What an adapter with air-handler points adds to :class:`BMSAdapter`: AHU readings come
    in ``SiteReading.ahus``; the supply-air temperature setpoint is written and relinquished
    here. Relinquish returns the AHU to its own logic (in the reference model its schedule,
    12.8 degC)."""

    def write_ahus(self, commands: Sequence[AhuCommand]) -> WriteResult:
        """Write guarded SAT setpoints; only the AHUs named are touched."""
        ...

    def relinquish_ahus(self, ahu_ids: Sequence[str] | None = None) -> None:
        """Hand the AHUs (all when ``None``) back to their own control."""
        ...
