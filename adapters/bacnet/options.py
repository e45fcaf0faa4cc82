"""``[adapter.options]`` of a ``bacnet`` site and the point spec: :class:`BACnetOptions`,
:class:`DeviceOptions`, :class:`PointSpec`, the point names and the unit conversions."""

from __future__ import annotations

import math
from typing import Any

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from adapters.bacnet.client import ObjRef, parse_object_id
from adapters.base import parse_options

# Reading point name -> ZoneReading field (same names).
READ_POINTS = (
    "zone_air_temp_c", "zone_rh_pct", "supply_airflow_cfm", "supply_air_temp_c", "occupancy_people",
    "heating_setpoint_c", "cooling_setpoint_c", "supply_airflow_setpoint_cfm", "reheat_power_w",
)
# Writable point -> (ZoneCommand attribute, read-back field).
WRITE_POINTS = {
    "heating_setpoint": ("heating_setpoint_c", "heating_setpoint_c"),
    "cooling_setpoint": ("cooling_setpoint_c", "cooling_setpoint_c"),
    "supply_airflow_setpoint": ("supply_airflow_setpoint_cfm", "supply_airflow_setpoint_cfm"),
}
# Air handlers ([[ahus]] points): reading point name -> AhuReading field (same names), and the
# writable supply-air temperature setpoint -> (AhuCommand attribute, read-back field).
AHU_READ_POINTS = (
    "sat_setpoint_c", "supply_air_temp_c", "mixed_air_temp_c", "outdoor_air_temp_c", "fan_power_w",
    "supply_airflow_cfm",
)
AHU_WRITE_POINTS = {"sat_setpoint": ("sat_setpoint_c", "sat_setpoint_c")}
# Every AHU needs its measured supply air and the SAT setpoint in force (read-back or the writable point).
AHU_REQUIRED_POINTS = (("supply_air_temp_c",), ("sat_setpoint_c", "sat_setpoint"))
SITE_POINTS = ("outdoor_air_temp_c", "outdoor_rh_pct", "hvac_electricity_kwh", "hvac_gas_kwh")
_DEVICE_KEYS = ("device", "device_address", "device_instance")

# units -> (quantity, to_regula(x), from_regula(y))
UNITS: dict[str, tuple[str, Any, Any]] = {
    "degC": ("temperature", lambda x: x, lambda y: y),
    "degF": ("temperature", lambda x: (x - 32.0) * 5.0 / 9.0, lambda y: y * 9.0 / 5.0 + 32.0),
    "cfm": ("airflow", lambda x: x, lambda y: y),
    "L/s": ("airflow", lambda x: x * 2.118880003, lambda y: y / 2.118880003),
    "m3/s": ("airflow", lambda x: x * 2118.880003, lambda y: y / 2118.880003),
    "m3/h": ("airflow", lambda x: x * 2118.880003 / 3600.0, lambda y: y * 3600.0 / 2118.880003),
    "W": ("power", lambda x: x, lambda y: y),
    "kW": ("power", lambda x: x * 1000.0, lambda y: y / 1000.0),
    "kWh": ("energy", lambda x: x, lambda y: y),
    "Wh": ("energy", lambda x: x / 1000.0, lambda y: y * 1000.0),
    "MWh": ("energy", lambda x: x * 1000.0, lambda y: y / 1000.0),
    "J": ("energy", lambda x: x / 3.6e6, lambda y: y * 3.6e6),
    "MJ": ("energy", lambda x: x / 3.6, lambda y: y * 3.6),
    "%": ("humidity", lambda x: x, lambda y: y),
    "fraction": ("humidity", lambda x: x * 100.0, lambda y: y / 100.0),
    "people": ("count", lambda x: x, lambda y: y),
}
_QUANTITY = {
    "zone_air_temp_c": "temperature", "supply_air_temp_c": "temperature", "heating_setpoint_c": "temperature",
    "cooling_setpoint_c": "temperature", "heating_setpoint": "temperature", "cooling_setpoint": "temperature",
    "outdoor_air_temp_c": "temperature", "zone_rh_pct": "humidity", "outdoor_rh_pct": "humidity",
    "supply_airflow_cfm": "airflow", "supply_airflow_setpoint_cfm": "airflow", "supply_airflow_setpoint": "airflow",
    "occupancy_people": "count", "reheat_power_w": "power", "hvac_electricity_kwh": "energy",
    "hvac_gas_kwh": "energy",
    "sat_setpoint_c": "temperature", "sat_setpoint": "temperature", "mixed_air_temp_c": "temperature",
    "fan_power_w": "power",
}


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


def _check_address(v: str) -> str:
    host, sep, port = v.rpartition(":")
    if not sep or not host:
        raise ValueError(f"device address {v!r}: expected HOST:PORT such as '10.0.0.5:47808'")
    try:
        p = int(port)
    except ValueError:
        raise ValueError(f"device address {v!r}: port {port!r} is not an integer") from None
    if not 1 <= p <= 65535:
        raise ValueError(f"device address {v!r}: port {p} outside 1..65535")
    return v


class DeviceOptions(_Strict):
    """One BACnet device: where it is and how patiently to talk to it."""

    address: str
    instance: int | None = Field(default=None, ge=0, le=4194302)
    timeout_s: float | None = Field(default=None, gt=0, le=30)
    retries: int | None = Field(default=None, ge=0, le=5)
    # False: never try ReadPropertyMultiple on this device (it is also learnt from a reject).
    use_rpm: bool = True

    @field_validator("address")
    @classmethod
    def _addr(cls, v: str) -> str:
        return _check_address(v)


class PointSpec(_Strict):
    object: str
    units: str | None = None
    scale: float = 1.0
    offset: float = 0.0
    # Device name (options.devices) or address; default: the zone's device.
    device: str | None = None
    # Energy meters only: a cumulative total (the reading is the difference since the last read).
    cumulative: bool = True

    @model_validator(mode="before")
    @classmethod
    def _coerce(cls, v: Any) -> Any:
        if isinstance(v, str):
            return {"object": v}
        if isinstance(v, dict) and "object" not in v and "object_type" in v:
            v = dict(v)
            v["object"] = f"{v.pop('object_type')},{v.pop('object_instance', '')}"
        return v

    @field_validator("object")
    @classmethod
    def _obj(cls, v: str) -> str:
        return str(parse_object_id(v))

    @field_validator("units")
    @classmethod
    def _units(cls, v: str | None) -> str | None:
        if v is not None and v not in UNITS:
            raise ValueError(f"unknown units {v!r}; one of {', '.join(UNITS)}")
        return v

    @field_validator("scale")
    @classmethod
    def _scale(cls, v: float) -> float:
        if v == 0 or not math.isfinite(v):
            raise ValueError("scale must be finite and non-zero")
        return v

    @property
    def ref(self) -> ObjRef:
        return parse_object_id(self.object)

    def to_regula(self, raw: float) -> float:
        x = raw * self.scale + self.offset
        return UNITS[self.units][1](x) if self.units else x

    def from_regula(self, value: float) -> float:
        y = UNITS[self.units][2](value) if self.units else value
        return (y - self.offset) / self.scale


class BACnetOptions(_Strict):
    """``[adapter.options]`` of a site whose adapter kind is ``bacnet``."""

    # Our own BACnet/IP endpoint (one port per process) and device object.
    local_address: str = "0.0.0.0"
    local_port: int = Field(default=47808, ge=1, le=65535)
    device_instance: int = Field(default=599, ge=0, le=4194302)
    device_name: str = Field(default="regula", min_length=1, max_length=64)
    # Our command priority: 9..16 (1-8 belong to life safety, equipment and operators).
    priority: int = Field(default=13, ge=9, le=16)
    write_deadband_c: float = Field(default=0.05, ge=0, le=2)
    write_deadband_cfm: float = Field(default=5.0, ge=0, le=10_000)
    # Defaults for every device (per device in [adapter.options.devices.NAME]).
    timeout_s: float = Field(default=2.0, gt=0, le=30)
    retries: int = Field(default=1, ge=0, le=5)
    rpm_max_objects: int = Field(default=40, ge=1, le=500)
    devices: dict[str, DeviceOptions] = Field(default_factory=dict)
    site_points: dict[str, PointSpec] = Field(default_factory=dict)
    # Default device for site / heartbeat / clock points (name or address); default: the only device.
    site_device: str | None = None
    point_list: str | None = None
    heartbeat_point: PointSpec | None = None
    heartbeat_interval_s: float = Field(default=15.0, ge=0.5, le=600)
    clock_point: PointSpec | None = None
    clock_wait_s: float = Field(default=0.0, ge=0, le=3600)
    finished_point: PointSpec | None = None
    # A simulator in lockstep: written (a counter, at our priority) when a reading has been consumed.
    tick_ack_point: PointSpec | None = None

    @field_validator("site_points")
    @classmethod
    def _site_points(cls, v: dict[str, PointSpec]) -> dict[str, PointSpec]:
        unknown = sorted(set(v) - set(SITE_POINTS))
        if unknown:
            raise ValueError(f"unknown site point(s) {unknown}; allowed: {', '.join(SITE_POINTS)}")
        return v

    @classmethod
    def parse(cls, options: dict[str, Any] | None) -> "BACnetOptions":
        return parse_options(cls, "bacnet", options)
