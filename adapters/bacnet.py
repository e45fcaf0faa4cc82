"""A BMS over BACnet/IP (bacpypes3), behind :class:`adapters.base.BMSAdapter`.

``BACnetAdapter(site)`` validates ``[adapter.options]`` (:class:`BACnetOptions`) and the point map
(each zone's ``points`` table and/or a CSV ``point_list``), then starts one bacpypes3 Application on
its own event loop in a daemon thread (:class:`adapters.bacnet_client.BACnetClient`).

Point map. Per zone, in the site file::

    [[zones]]
    id = "core_bot"
    ...
    [zones.points]
    device = "ahu1"                     # a name from [adapter.options.devices] ...
    # device_address = "10.0.0.5:47808" # ... or the device inline (instance optional)
    # device_instance = 1001
    zone_air_temp_c = "analog-input,101"
    zone_rh_pct = { object = "analog-input,102" }
    supply_airflow_cfm = { object = "analog-input,103", units = "L/s" }
    supply_air_temp_c = { object = "analog-input,104", units = "degF" }
    occupancy_people = "analog-input,105"
    reheat_power_w = { object = "analog-input,106", units = "kW" }
    heating_setpoint = "analog-value,101"         # writable (commandable) points
    cooling_setpoint = "analog-value,102"
    supply_airflow_setpoint = "analog-value,103"
    # Optional read-backs of what is in force (default: the writable point's present value):
    heating_setpoint_c = "analog-input,107"
    cooling_setpoint_c = "analog-input,108"
    supply_airflow_setpoint_cfm = "analog-input,109"

A point is ``"object-type,instance"`` or a table ``{object = ..., units = ..., scale = 1.0,
offset = 0.0, device = ...}`` (``object_type`` + ``object_instance`` also accepted). The value in
Regula's units is ``convert(raw * scale + offset, units)``; writes apply the inverse.
Units: temperatures degC | degF, airflow cfm | L/s | m3/s | m3/h, power W | kW, energy kWh | Wh |
MWh | J | MJ, humidity % | fraction, people.

Site points go in ``[adapter.options.site_points]``: ``outdoor_air_temp_c``, ``outdoor_rh_pct``,
``hvac_electricity_kwh``, ``hvac_gas_kwh`` (energy points are cumulative meters by default:
``cumulative = false`` for an interval value; the reading is the difference since the last read).

CSV point list (``point_list = "points.csv"``), one row per point, header
``zone_id,point,device_address,device_instance,object_type,object_instance,units,scale,offset``
(only the first five are required; ``zone_id = "site"`` for site points). CSV rows and TOML points
are merged; the same point defined twice is an error.

Reads: every present value of every device in ReadPropertyMultiple requests (at most
``rpm_max_objects`` objects each, concurrently); a device that rejects or aborts RPM is switched to
ReadProperty. A point that fails is ``None`` and the zone's ``zone_errors`` names it; a zone with
no point read at all is left out of ``zones`` (the loop marks it degraded, "missing:<why>").
A device that times out is skipped for the rest of that read and retried on the next one.

Writes: a zone with any point commanded above our priority (slot 1..priority-1 active) is
*outranked*: none of its points is written (the heating/cooling pair must stay consistent), our own
slots are left as they are, and the loop records it (decision ``write_error`` "outranked:...").
The check: each read also fetches the writable points' current-command-priority; a point held above
us is outranked at once, a point we hold within the deadband of the new value needs nothing, and
every other point has its priority array read just before the write (higher slots active ->
outranked; our slot within the deadband -> not rewritten). A point is written at ``priority`` only
when its value changes by more than ``write_deadband_c`` / ``write_deadband_cfm`` (controller
memory). Devices without current-command-priority get the priority array read every time.

Relinquish writes Null at ``priority`` where our slot is occupied (or cannot be read): zones on
``relinquish(ids)``, all zones on ``relinquish(None)``; ``close()`` stops the heartbeat and
relinquishes the heartbeat and any slot still held, then closes the socket.

BACnet errors, per class (the request helpers return them, nothing is raised to the loop):

* timeout (no answer within ``timeout_s``, after ``retries``; or abort "no-response"): reads - every
  point of that device is missing for this read (zones degraded "missing:..."; the device is not
  waited for again in the same read) and it is retried on the next read; writes - the zone fails
  (``WriteResult.failed``); the clock/site device timing out fails the whole read (AdapterError).
* reject (e.g. unrecognized-service) or abort (e.g. segmentation-not-supported) on
  ReadPropertyMultiple: the device is switched to ReadProperty for good (logged once), the same read
  is completed with ReadProperty. On a write: the zone fails.
* error unknown-object / unknown-property: that point is missing (``None`` + ``zone_errors``), never
  invented; on current-command-priority the point falls back to priority-array reads; on the
  priority array of a writable point the zone fails ("not commandable"), nothing is written.
* error write-access-denied (or any other Error PDU) on a write: the zone fails with the error
  class and code; the points of the zone that were written stay recorded as held, so they are
  relinquished later.
* relinquish: failures are collected and raised once as AdapterError after trying every point.

Lockstep with a simulator: ``tick_ack_point`` (``bms-sim --lockstep``) is written, a counter at our
priority, at each read after the first, meaning "the last reading is consumed and its writes are
done"; the simulator's next tick waits for it, so a slow tick never misses a simulated one.

SIGTERM: the daemon (service.daemon.serve) stops the loop and calls ``relinquish(None)`` then
``close()``; ``close()`` also relinquishes every slot still held.

Clock: with ``clock_point`` (a characterstring with an ISO date-time, e.g. the simulator's
"simulated-time") ``SiteReading.timestamp`` is the device's clock, and ``read_zones`` waits up to
``clock_wait_s`` for it to move past the previous reading (an accelerated simulator); a clock that
does not advance or cannot be read fails the whole read (``AdapterError``: a timestamp is never
invented). ``finished_point`` (a binary value) active -> ``SimulationFinished``. Without a clock the
timestamp is the site-local wall clock.
"""

from __future__ import annotations

import asyncio
import csv
import logging
import math
import threading
import time
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path
from typing import Any, Sequence
from zoneinfo import ZoneInfo

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from adapters.base import (AdapterError, SimulationFinished, SiteReading, WriteResult, ZoneCommand, ZoneReading,
                           parse_options)
from adapters.bacnet_client import BACnetClient, ObjRef, Result, parse_object_id, priority_slots

log = logging.getLogger(__name__)

__all__ = ["BACnetAdapter", "BACnetOptions", "PointSpec", "DeviceOptions", "load_point_map", "PointMap",
           "READ_POINTS", "WRITE_POINTS", "SITE_POINTS", "UNITS"]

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
}


# --------------------------------------------------------------------------------------------
# Options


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


# --------------------------------------------------------------------------------------------
# The point map


@dataclass(frozen=True)
class Device:
    key: str  # name or address
    address: str
    instance: int | None
    timeout_s: float
    retries: int
    use_rpm: bool


@dataclass
class PointMap:
    devices: dict[str, Device]
    # zone id -> point name -> (device key, PointSpec)
    zones: dict[str, dict[str, tuple[str, PointSpec]]]
    site: dict[str, tuple[str, PointSpec]]
    heartbeat: tuple[str, PointSpec] | None = None
    clock: tuple[str, PointSpec] | None = None
    finished: tuple[str, PointSpec] | None = None
    tick_ack: tuple[str, PointSpec] | None = None


def _resolve_csv(path: str) -> Path:
    p = Path(path).expanduser()
    if p.is_file():
        return p
    q = Path(__file__).resolve().parent.parent / "sites" / path
    if q.is_file():
        return q
    raise ValueError(f"adapter.options.point_list: {path!r} is not a file (looked in the working directory and sites/)")


def read_point_csv(path: str | Path) -> list[dict[str, str]]:
    p = _resolve_csv(str(path))
    required = {"zone_id", "point", "device_address", "object_type", "object_instance"}
    with p.open(newline="", encoding="utf-8-sig") as fh:
        rows = list(csv.DictReader(fh))
        header = set(rows[0].keys()) if rows else set()
    if not rows:
        raise ValueError(f"{p}: the point list is empty")
    missing = required - header
    if missing:
        raise ValueError(f"{p}: missing column(s) {sorted(missing)}; header is {sorted(header)}")
    return [{k.strip(): (v or "").strip() for k, v in r.items() if k} for r in rows]


def load_point_map(site: Any, opts: BACnetOptions) -> PointMap:
    """Validate every zone's points (+ the CSV point list) into a :class:`PointMap` (ValueError)."""
    errors: list[str] = []
    devices: dict[str, Device] = {}

    def dev_from_opts(name: str, d: DeviceOptions) -> Device:
        return Device(name, d.address, d.instance, d.timeout_s or opts.timeout_s,
                      opts.retries if d.retries is None else d.retries, d.use_rpm)

    for name, d in opts.devices.items():
        devices[name] = dev_from_opts(name, d)
    by_addr = {d.address: k for k, d in devices.items()}

    def device_key(ref: str | None, instance: Any = None, where: str = "") -> str | None:
        if ref is None:
            return None
        if ref in devices:
            return ref
        if ref in by_addr:
            return by_addr[ref]
        try:
            _check_address(ref)
        except ValueError as exc:
            errors.append(f"{where}: {exc} (nor a device name in adapter.options.devices: {sorted(opts.devices)})")
            return None
        inst = None
        if instance not in (None, ""):
            try:
                inst = int(instance)
            except (TypeError, ValueError):
                errors.append(f"{where}: device_instance {instance!r} is not an integer")
        devices[ref] = Device(ref, ref, inst, opts.timeout_s, opts.retries, True)
        by_addr[ref] = ref
        return ref

    zone_ids = [z.id for z in site.zones]
    zones: dict[str, dict[str, tuple[str, PointSpec]]] = {z: {} for z in zone_ids}
    site_pts: dict[str, tuple[str, PointSpec]] = {}
    allowed = set(READ_POINTS) | set(WRITE_POINTS)

    def add(target: dict, zid: str, name: str, dkey: str | None, raw: Any, where: str) -> None:
        if name in target:
            errors.append(f"{where}: point {name!r} of {zid!r} is defined twice")
            return
        try:
            spec = PointSpec.model_validate(raw)
        except ValidationError as err:
            errors.extend(f"{where}.{name}: {e['msg']}" for e in err.errors())
            return
        if spec.device is not None:
            dkey = device_key(spec.device, None, f"{where}.{name}.device")
        if dkey is None:
            errors.append(f"{where}.{name}: no device (set device / device_address for the zone or the point)")
            return
        if spec.units and UNITS[spec.units][0] != _QUANTITY.get(name, UNITS[spec.units][0]):
            errors.append(f"{where}.{name}: units {spec.units!r} are not a {_QUANTITY[name]}")
            return
        target[name] = (dkey, spec)

    for z in site.zones:
        pts = dict(z.points)
        where = f"zones.{z.id}.points"
        zdev = device_key(pts.get("device") or pts.get("device_address"), pts.get("device_instance"), where)
        for name, raw in pts.items():
            if name in _DEVICE_KEYS:
                continue
            if name not in allowed:
                errors.append(f"{where}: unknown point {name!r}; allowed: {', '.join(sorted(allowed))}")
                continue
            add(zones[z.id], z.id, name, zdev, raw, where)

    if opts.point_list:
        try:
            rows = read_point_csv(opts.point_list)
        except ValueError as exc:
            errors.append(str(exc))
            rows = []
        for i, r in enumerate(rows, start=2):
            where = f"{opts.point_list}:{i}"
            zid, name = r["zone_id"], r["point"]
            dkey = device_key(r["device_address"], r.get("device_instance"), where)
            raw: dict[str, Any] = {"object": f"{r['object_type']},{r['object_instance']}"}
            for k in ("units",):
                if r.get(k):
                    raw[k] = r[k]
            for k in ("scale", "offset"):
                if r.get(k):
                    try:
                        raw[k] = float(r[k])
                    except ValueError:
                        errors.append(f"{where}: {k} {r[k]!r} is not a number")
            if zid.lower() in ("site", "_site", ""):
                if name not in SITE_POINTS:
                    errors.append(f"{where}: unknown site point {name!r}; allowed: {', '.join(SITE_POINTS)}")
                    continue
                add(site_pts, "site", name, dkey, raw, where)
            elif zid not in zones:
                errors.append(f"{where}: zone {zid!r} is not in the site file")
            elif name not in allowed:
                errors.append(f"{where}: unknown point {name!r}; allowed: {', '.join(sorted(allowed))}")
            else:
                add(zones[zid], zid, name, dkey, raw, where)

    if opts.site_device is not None:
        default_dev = device_key(opts.site_device, None, "adapter.options.site_device")
    elif len(devices) == 1:
        default_dev = next(iter(devices))
    else:
        default_dev = None
    for name, spec in opts.site_points.items():
        add(site_pts, "site", name, default_dev, spec.model_dump(), "adapter.options.site_points")

    def single(spec: PointSpec | None, what: str) -> tuple[str, PointSpec] | None:
        if spec is None:
            return None
        dkey = device_key(spec.device, None, f"adapter.options.{what}.device") if spec.device else default_dev
        if dkey is None:
            errors.append(f"adapter.options.{what}: no device (set its device, or adapter.options.site_device)")
            return None
        return dkey, spec

    hb = single(opts.heartbeat_point, "heartbeat_point")
    clock = single(opts.clock_point, "clock_point")
    fin = single(opts.finished_point, "finished_point")
    ack = single(opts.tick_ack_point, "tick_ack_point")

    for zid, pts in zones.items():
        if "zone_air_temp_c" not in pts:
            errors.append(f"zones.{zid}.points: no zone_air_temp_c point (every zone needs at least its temperature)")
    if errors:
        head = f"BACnet point map: {len(errors)} error(s)"
        raise ValueError("\n".join([head, *("  " + e for e in errors[:50])]))
    return PointMap(devices, zones, site_pts, hb, clock, fin, ack)


# --------------------------------------------------------------------------------------------
# The adapter


@dataclass
class _Stats:
    reads: int = 0
    writes: int = 0
    skipped_deadband: int = 0
    outranked: int = 0
    relinquished: int = 0
    errors: dict[str, int] = field(default_factory=dict)

    def error(self, kind: str) -> None:
        self.errors[kind] = self.errors.get(kind, 0) + 1


class BACnetAdapter:
    """A BMS over BACnet/IP. See the module docstring for the point map and the discipline."""

    def __init__(self, site: Any, *, client: BACnetClient | None = None) -> None:
        if site.adapter.kind != "bacnet":
            raise ValueError(f"site adapter kind is {site.adapter.kind!r}, not 'bacnet'")
        self.site = site
        self.options = opts = BACnetOptions.parse(site.adapter.options)
        self.points = load_point_map(site, opts)
        self.zone_ids = tuple(z.id for z in site.zones)
        self._tz = ZoneInfo(site.site.timezone)
        self.priority = opts.priority
        self.stats = _Stats()
        self._lock = threading.RLock()
        self._closed = False
        self._no_rpm: set[str] = {k for k, d in self.points.devices.items() if not d.use_rpm}
        self._held: set[tuple[str, ObjRef]] = set()  # slots we wrote and have not relinquished
        # Our last value written per point (raw units), and each writable point's
        # current-command-priority from the last read (the cheap pre-check before the priority array).
        self._last_written: dict[tuple[str, ObjRef], float] = {}
        self._ccp: dict[tuple[str, ObjRef], Any] = {}
        self._no_ccp: set[tuple[str, ObjRef]] = set()
        self._last_ts: datetime | None = None
        self._meter_last: dict[str, float] = {}
        self._hb_value = 0
        self._hb_stop = threading.Event()
        self._hb_thread: threading.Thread | None = None
        self.heartbeat_failures = 0
        max_timeout = max([d.timeout_s for d in self.points.devices.values()] + [opts.timeout_s])
        try:
            self.client = client or BACnetClient(opts.local_address, opts.local_port, opts.device_instance,
                                                 opts.device_name, max_timeout_s=max_timeout)
        except RuntimeError as exc:
            raise AdapterError(str(exc)) from exc
        if self.points.heartbeat is not None:
            self._hb_thread = threading.Thread(target=self._heartbeat_loop, name="bacnet-heartbeat", daemon=True)
            self._hb_thread.start()

    # ------------------------------------------------------------------ helpers
    def _dev(self, key: str):
        return self.points.devices[key]

    def _budget(self, keys: Sequence[str], n_requests: int = 1) -> float:
        """Wall-clock bound of a batch: the slowest device's timeout x attempts, a few rounds."""
        worst = max((self._dev(k).timeout_s * (self._dev(k).retries + 1) for k in keys), default=self.options.timeout_s)
        return worst * (2 + n_requests) + 5.0

    async def _read_device(self, dkey: str, specs: list[tuple[ObjRef, str]]) -> dict[tuple[ObjRef, str], Result]:
        """All specs of one device: RPM in chunks (concurrently), ReadProperty when RPM is refused."""
        dev = self._dev(dkey)
        out: dict[tuple[ObjRef, str], Result] = {}
        uniq = list(dict.fromkeys(specs))
        if dkey not in self._no_rpm:
            n = self.options.rpm_max_objects
            chunks = [uniq[i:i + n] for i in range(0, len(uniq), n)]
            results = await asyncio.gather(*(self.client.read_multiple(dev.address, c, timeout_s=dev.timeout_s,
                                                                       retries=dev.retries) for c in chunks))
            fallback: list[tuple[ObjRef, str]] = []
            for chunk, r in zip(chunks, results):
                if r.ok:
                    out.update(r.value)
                elif r.kind in ("reject", "abort") or (r.kind == "error" and "service" in r.detail):
                    log.warning("device %s refused ReadPropertyMultiple (%s): using ReadProperty", dkey, r.describe())
                    self._no_rpm.add(dkey)
                    self.stats.error(r.kind)
                    fallback += chunk
                else:
                    self.stats.error(r.kind)
                    for s in chunk:
                        out[s] = r
            if not fallback:
                return out
            uniq = fallback
        # ReadProperty, one by one but concurrently; the first timeout stops the rest of this device.
        first = await self.client.read(dev.address, uniq[0][0], uniq[0][1], timeout_s=dev.timeout_s, retries=dev.retries)
        out[uniq[0]] = first
        if first.kind == "timeout":
            self.stats.error("timeout")
            for s in uniq[1:]:
                out[s] = first
            return out
        rest = await asyncio.gather(*(self.client.read(dev.address, o, p, timeout_s=dev.timeout_s, retries=dev.retries)
                                      for o, p in uniq[1:]))
        for s, r in zip(uniq[1:], rest):
            out[s] = r
            if not r.ok:
                self.stats.error(r.kind)
        return out

    async def _read_all(self, wanted: dict[str, list[tuple[ObjRef, str]]]) -> dict[str, dict[tuple[ObjRef, str], Result]]:
        keys = list(wanted)
        res = await asyncio.gather(*(self._read_device(k, wanted[k]) for k in keys))
        return dict(zip(keys, res))

    def _run(self, coro_fn, keys: Sequence[str], n: int = 1):
        try:
            return self.client.call(coro_fn, self._budget(keys, n))
        except TimeoutError as exc:
            raise AdapterError(f"BACnet: {exc}") from None
        except RuntimeError as exc:
            raise AdapterError(f"BACnet: {exc}") from None

    def _check_open(self) -> None:
        if self._closed:
            raise AdapterError("the BACnet adapter is closed")

    # ------------------------------------------------------------------ clock
    def _read_clock(self) -> tuple[datetime, bool]:
        assert self.points.clock is not None
        dkey, spec = self.points.clock
        specs = {dkey: [(spec.ref, "present-value")]}
        fin = self.points.finished
        if fin is not None:
            specs.setdefault(fin[0], []).append((fin[1].ref, "present-value"))
        res = self._run(lambda: self._read_all(specs), list(specs))
        r = res[dkey][(spec.ref, "present-value")]
        if not r.ok:
            raise AdapterError(f"BACnet clock point {spec.object} on {dkey}: {r.describe()}")
        try:
            ts = datetime.fromisoformat(str(r.value).strip())
        except ValueError:
            raise AdapterError(f"BACnet clock point {spec.object} on {dkey}: not an ISO date-time: {r.value!r}") from None
        if ts.tzinfo is not None:
            ts = ts.astimezone(self._tz).replace(tzinfo=None)
        finished = False
        if fin is not None:
            rf = res[fin[0]][(fin[1].ref, "present-value")]
            finished = rf.ok and str(rf.value) in ("active", "1", "1.0", "True")
        return ts, finished

    def _ack(self) -> None:
        assert self.points.tick_ack is not None
        dkey, spec = self.points.tick_ack
        dev = self._dev(dkey)
        self._ack_value = (getattr(self, "_ack_value", 0) + 1) % 65536
        val = float(self._ack_value)
        r = self._run(lambda: self.client.write(dev.address, spec.ref, val, priority=self.priority,
                                                timeout_s=dev.timeout_s, retries=dev.retries), [dkey])
        if r.ok:
            self._held.add((dkey, spec.ref))
        else:
            log.warning("tick_ack write failed: %s", r.describe())

    def _timestamp(self) -> datetime:
        if self.points.tick_ack is not None and self._last_ts is not None:
            self._ack()
        if self.points.clock is None:
            return datetime.now(self._tz).replace(tzinfo=None)
        deadline = time.monotonic() + self.options.clock_wait_s
        while True:
            ts, finished = self._read_clock()
            if self._last_ts is None or ts > self._last_ts:
                return ts
            if finished:
                raise SimulationFinished(f"the simulated BMS finished its run at {ts.isoformat()}")
            if time.monotonic() >= deadline:
                raise AdapterError(
                    f"the BMS clock has not advanced past {self._last_ts.isoformat()} (read {ts.isoformat()})")
            time.sleep(min(0.02, max(0.0, deadline - time.monotonic())))

    # ------------------------------------------------------------------ read
    def _read_specs(self) -> dict[str, list[tuple[ObjRef, str]]]:
        wanted: dict[str, list[tuple[ObjRef, str]]] = {}
        for pts in self.points.zones.values():
            for name, (dkey, spec) in pts.items():
                wanted.setdefault(dkey, []).append((spec.ref, "present-value"))
                if name in WRITE_POINTS and (dkey, spec.ref) not in self._no_ccp:
                    wanted[dkey].append((spec.ref, "current-command-priority"))
        for dkey, spec in self.points.site.values():
            wanted.setdefault(dkey, []).append((spec.ref, "present-value"))
        return wanted

    def read_zones(self) -> SiteReading:
        with self._lock:
            self._check_open()
            ts = self._timestamp()
            wanted = self._read_specs()
            res = self._run(lambda: self._read_all(wanted), list(wanted))
            self.stats.reads += 1
            self._ccp = {}
            for dkey, got in res.items():
                for (ref, prop), r in got.items():
                    if prop != "current-command-priority":
                        continue
                    if r.ok:
                        self._ccp[(dkey, ref)] = r.value  # int priority, or None (nothing commanded)
                    elif r.kind == "error" and "unknown-property" in r.detail:
                        self._no_ccp.add((dkey, ref))  # an older device: full priority arrays only

            def value(dkey: str, spec: PointSpec) -> tuple[float | None, str | None]:
                r = res[dkey][(spec.ref, "present-value")]
                if not r.ok:
                    return None, f"{spec.object}@{self._dev(dkey).address}: {r.describe()}"
                try:
                    v = float(r.value)
                except (TypeError, ValueError):
                    return None, f"{spec.object}@{self._dev(dkey).address}: not a number ({r.value!r})"
                if not math.isfinite(v):
                    return None, f"{spec.object}@{self._dev(dkey).address}: non-finite value"
                return spec.to_regula(v), None

            zones: dict[str, ZoneReading] = {}
            zone_errors: dict[str, str] = {}
            for zid in self.zone_ids:
                pts = self.points.zones[zid]
                vals: dict[str, float | None] = {}
                errs: list[str] = []
                for name in READ_POINTS:
                    src = pts.get(name)
                    if src is None:
                        # read-backs default to the writable point's present value
                        for wname, (_cmd, back) in WRITE_POINTS.items():
                            if back == name and wname in pts:
                                src = pts[wname]
                    if src is None:
                        vals[name] = None
                        continue
                    v, err = value(*src)
                    vals[name] = v
                    if err:
                        errs.append(f"{name}: {err}")
                mapped = [n for n in READ_POINTS if vals.get(n) is not None]
                if errs:
                    zone_errors[zid] = "; ".join(errs)
                if not mapped:
                    continue  # nothing could be read: the loop marks the zone missing
                zones[zid] = ZoneReading(zone_id=zid, **vals)  # type: ignore[arg-type]

            site_vals: dict[str, float | None] = {}
            for name in SITE_POINTS:
                src = self.points.site.get(name)
                if src is None:
                    site_vals[name] = None
                    continue
                v, err = value(*src)
                if err:
                    log.warning("site point %s: %s", name, err)
                if name in ("hvac_electricity_kwh", "hvac_gas_kwh") and src[1].cumulative:
                    prev = self._meter_last.get(name)
                    if v is not None:
                        self._meter_last[name] = v
                    v = None if (v is None or prev is None or v < prev) else v - prev
                site_vals[name] = v
            self._last_ts = ts
            return SiteReading(timestamp=ts, zones=zones, zone_errors=zone_errors, **site_vals)  # type: ignore[arg-type]

    # ------------------------------------------------------------------ write
    def _priority_arrays(self, points: list[tuple[str, ObjRef]]) -> dict[tuple[str, ObjRef], Result]:
        wanted: dict[str, list[tuple[ObjRef, str]]] = {}
        for dkey, ref in points:
            wanted.setdefault(dkey, []).append((ref, "priority-array"))
        res = self._run(lambda: self._read_all(wanted), list(wanted), 2)
        return {(d, ref): res[d][(ref, "priority-array")] for d, ref in points}

    def write_setpoints(self, commands: Sequence[ZoneCommand]) -> WriteResult:
        with self._lock:
            self._check_open()
            failed: dict[str, str] = {}
            outranked: dict[str, str] = {}
            plan: dict[str, list[tuple[str, str, PointSpec, float]]] = {}
            for cmd in commands:
                zid = cmd.zone_id
                pts = self.points.zones.get(zid)
                if pts is None:
                    failed[zid] = "unknown zone id"
                    continue
                missing = [w for w in WRITE_POINTS if w not in pts]
                if missing:
                    failed[zid] = f"no writable point(s) {missing} in the point map"
                    continue
                htg, clg = cmd.heating_setpoint_c, cmd.cooling_setpoint_c
                vals = [getattr(cmd, WRITE_POINTS[w][0]) for w in WRITE_POINTS]
                if not all(math.isfinite(v) for v in vals):
                    failed[zid] = f"non-finite command {vals}"
                    continue
                if htg > clg:
                    failed[zid] = f"heating setpoint {htg} above cooling setpoint {clg}"
                    continue
                plan[zid] = [(w, pts[w][0], pts[w][1], getattr(cmd, WRITE_POINTS[w][0])) for w in WRITE_POINTS]
            if not plan:
                return WriteResult((), failed, outranked)

            # Pre-check with the current-command-priority read with the zones a moment ago: a point
            # commanded above us is outranked; a point we hold within the deadband of its new value
            # needs nothing. Every other point gets its priority array read now, just before the write.
            db_of = {w: (self.options.write_deadband_cfm if w == "supply_airflow_setpoint" else self.options.write_deadband_c)
                     for w in WRITE_POINTS}
            need_pa: list[tuple[str, ObjRef]] = []
            pre: dict[tuple[str, ObjRef], str] = {}
            for zid, items in plan.items():
                for w, dkey, spec, value in items:
                    key = (dkey, spec.ref)
                    ccp = self._ccp.get(key, "unknown")
                    raw = spec.from_regula(value)
                    db_raw = abs(spec.from_regula(value + db_of[w]) - raw)
                    last = self._last_written.get(key)
                    if isinstance(ccp, int) and ccp < self.priority:
                        pre[key] = f"{w} held at priority {ccp}"
                    elif ccp == self.priority and last is not None and abs(last - raw) <= db_raw + 1e-6:
                        pre[key] = "deadband"
                    else:
                        need_pa.append(key)
            arrays = self._priority_arrays(need_pa) if need_pa else {}
            to_write: list[tuple[str, str, str, PointSpec, float]] = []
            for zid, items in plan.items():
                above: list[str] = []
                errs: list[str] = []
                zone_writes = []
                for w, dkey, spec, value in items:
                    key = (dkey, spec.ref)
                    if key in pre:
                        if pre[key] == "deadband":
                            self.stats.skipped_deadband += 1
                        else:
                            above.append(pre[key])
                        continue
                    r = arrays[key]
                    if not r.ok:
                        errs.append(f"{w} ({spec.object}) priority-array: {r.describe()}")
                        continue
                    try:
                        slots = priority_slots(r.value)
                    except TypeError:
                        errs.append(f"{w} ({spec.object}): no priority array (not commandable)")
                        continue
                    higher = [(i + 1, v) for i, v in enumerate(slots[: self.priority - 1]) if v is not None]
                    if higher:
                        p, v = higher[0]
                        above.append(f"{w} held at priority {p} ({v:g})" if isinstance(v, float) else
                                     f"{w} held at priority {p}")
                        continue
                    raw = spec.from_regula(value)
                    mine = slots[self.priority - 1]
                    db_raw = abs(spec.from_regula(value + db_of[w]) - raw)
                    if isinstance(mine, float) and abs(mine - raw) <= db_raw + 1e-6:
                        self._last_written[key] = mine
                        self.stats.skipped_deadband += 1
                        continue
                    zone_writes.append((zid, w, dkey, spec, raw))
                if above:
                    outranked[zid] = "; ".join(above)
                    self.stats.outranked += 1
                    continue
                if errs:
                    failed[zid] = "; ".join(errs)
                    continue
                to_write += zone_writes

            async def _write_all():
                return await asyncio.gather(*(
                    self.client.write(self._dev(d).address, s.ref, raw, priority=self.priority,
                                      timeout_s=self._dev(d).timeout_s, retries=self._dev(d).retries)
                    for _z, _w, d, s, raw in to_write))

            results = self._run(_write_all, list({d for _z, _w, d, _s, _r in to_write}) or list(self.points.devices),
                                2) if to_write else []
            for (zid, w, dkey, spec, _raw), r in zip(to_write, results):  # noqa: B007
                if r.ok:
                    self._held.add((dkey, spec.ref))
                    self._last_written[(dkey, spec.ref)] = _raw
                    self.stats.writes += 1
                else:
                    self.stats.error(r.kind)
                    prev = failed.get(zid)
                    msg = f"{w} ({spec.object}): {r.describe()}"
                    failed[zid] = f"{prev}; {msg}" if prev else msg
            written = tuple(z for z in plan if z not in failed and z not in outranked)
            return WriteResult(written, failed, outranked)

    # ------------------------------------------------------------------ relinquish
    def _relinquish_points(self, points: list[tuple[str, ObjRef]]) -> list[str]:
        """Write Null at our priority where our slot is held (or unknown). Returns the failures."""
        if not points:
            return []
        arrays = self._priority_arrays(points)
        targets = []
        for key in points:
            r = arrays[key]
            if not r.ok and r.kind == "error" and "unknown-property" in r.detail and key not in self._held:
                continue  # not commandable, never written by us: nothing to relinquish
            if r.ok:
                try:
                    if priority_slots(r.value)[self.priority - 1] is None:
                        self._held.discard(key)
                        self._last_written.pop(key, None)
                        continue
                except TypeError:
                    pass
            targets.append(key)

        async def _all():
            return await asyncio.gather(*(
                self.client.write(self._dev(d).address, ref, None, priority=self.priority,
                                  timeout_s=self._dev(d).timeout_s, retries=self._dev(d).retries)
                for d, ref in targets))

        results = self._run(_all, list({d for d, _ in targets}) or list(self.points.devices), 2) if targets else []
        failures = []
        for (d, ref), r in zip(targets, results):
            if r.ok:
                self._held.discard((d, ref))
                self._last_written.pop((d, ref), None)
                self.stats.relinquished += 1
            else:
                self.stats.error(r.kind)
                failures.append(f"{ref}@{self._dev(d).address}: {r.describe()}")
        return failures

    def relinquish(self, zone_ids: Sequence[str] | None = None) -> None:
        with self._lock:
            self._check_open()
            ids = self.zone_ids if zone_ids is None else tuple(zone_ids)
            unknown = [z for z in ids if z not in self.points.zones]
            if unknown:
                raise AdapterError(f"relinquish: unknown zone id(s) {unknown}")
            points = [(self.points.zones[z][w][0], self.points.zones[z][w][1].ref)
                      for z in ids for w in WRITE_POINTS if w in self.points.zones[z]]
            if zone_ids is None:  # everything we ever wrote, too (a point map edited since)
                points += [p for p in self._held if p not in points]
            failures = self._relinquish_points(points)
            if failures:
                raise AdapterError(f"relinquish failed for {len(failures)} point(s): {'; '.join(failures[:5])}")

    # ------------------------------------------------------------------ heartbeat
    def heartbeat_once(self) -> Result:
        assert self.points.heartbeat is not None
        dkey, spec = self.points.heartbeat
        dev = self._dev(dkey)
        self._hb_value = (self._hb_value + 1) % 65536
        val = float(self._hb_value)
        r = self.client.call(lambda: self.client.write(dev.address, spec.ref, val, priority=self.priority,
                                                       timeout_s=dev.timeout_s, retries=0), dev.timeout_s + 2)
        if r.ok:
            self._held.add((dkey, spec.ref))
        return r

    def _heartbeat_loop(self) -> None:
        interval = self.options.heartbeat_interval_s
        while not self._hb_stop.is_set():
            try:
                r = self.heartbeat_once()
                if not r.ok:
                    self.heartbeat_failures += 1
                    if self.heartbeat_failures in (1, 10) or self.heartbeat_failures % 100 == 0:
                        log.warning("heartbeat write failed (%d so far): %s", self.heartbeat_failures, r.describe())
            except Exception as exc:  # noqa: BLE001 - the heartbeat never kills the process
                self.heartbeat_failures += 1
                log.debug("heartbeat: %s", exc)
            self._hb_stop.wait(interval)

    # ------------------------------------------------------------------ close
    def close(self) -> None:
        if self._closed:
            return
        self._hb_stop.set()
        if self._hb_thread is not None:
            self._hb_thread.join(timeout=10)
        with self._lock:
            held = list(self._held)
            if self.points.heartbeat is not None:
                hb = (self.points.heartbeat[0], self.points.heartbeat[1].ref)
                if hb not in held:
                    held.append(hb)
            try:
                failures = self._relinquish_points(held)
                if failures:
                    log.error("relinquish on close failed for %d point(s): %s", len(failures), "; ".join(failures[:5]))
            except AdapterError as exc:
                log.error("relinquish on close failed: %s", exc)
            self._closed = True
            self.client.close()

    def __enter__(self) -> "BACnetAdapter":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()
