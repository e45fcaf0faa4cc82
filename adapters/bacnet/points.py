"""The point map: every zone's and air handler's ``points`` table plus the CSV point list, validated
into a :class:`PointMap` (devices, zone points, AHU points, site points, heartbeat / clock /
finished / tick-ack)."""

from __future__ import annotations

import csv
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

from pydantic import ValidationError

from adapters.bacnet.options import (
    _DEVICE_KEYS,
    _QUANTITY,
    AHU_READ_POINTS,
    AHU_REQUIRED_POINTS,
    AHU_WRITE_POINTS,
    READ_POINTS,
    SITE_POINTS,
    UNITS,
    WRITE_POINTS,
    BACnetOptions,
    DeviceOptions,
    PointSpec,
    _check_address,
)
from adapters.base import AdapterAhu, AdapterSite, AdapterZone, SupportsAdapterSite, as_adapter_site

# The repository's sites/ folder (a relative point_list is also looked up there).
_SITES_DIR = Path(__file__).resolve().parents[2] / "sites"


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
    # AHU id -> point name -> (device key, PointSpec)
    ahus: dict[str, dict[str, tuple[str, PointSpec]]] = field(default_factory=dict)


def _resolve_csv(path: str) -> Path:
    p = Path(path).expanduser()
    if p.is_file():
        return p
    q = _SITES_DIR / path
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


def load_point_map(site: AdapterSite | SupportsAdapterSite, opts: BACnetOptions) -> PointMap:
    """Validate every zone's points (+ the CSV point list) into a :class:`PointMap` (ValueError).

    ``site``: an :class:`adapters.base.AdapterSite` (or a site that provides one)."""
    zones_in: Sequence[AdapterZone] = as_adapter_site(site).zones
    ahus_in: Sequence[AdapterAhu] = as_adapter_site(site).ahus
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

    zone_ids = [z.zone_id for z in zones_in]
    zones: dict[str, dict[str, tuple[str, PointSpec]]] = {z: {} for z in zone_ids}
    site_pts: dict[str, tuple[str, PointSpec]] = {}
    allowed = set(READ_POINTS) | set(WRITE_POINTS)
    ahus: dict[str, dict[str, tuple[str, PointSpec]]] = {a.ahu_id: {} for a in ahus_in}
    ahu_allowed = set(AHU_READ_POINTS) | set(AHU_WRITE_POINTS)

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

    for z in zones_in:
        pts = dict(z.points)
        where = f"zones.{z.zone_id}.points"
        zdev = device_key(pts.get("device") or pts.get("device_address"), pts.get("device_instance"), where)
        for name, raw in pts.items():
            if name in _DEVICE_KEYS:
                continue
            if name not in allowed:
                errors.append(f"{where}: unknown point {name!r}; allowed: {', '.join(sorted(allowed))}")
                continue
            add(zones[z.zone_id], z.zone_id, name, zdev, raw, where)

    for a in ahus_in:
        pts = dict(a.points)
        where = f"ahus.{a.ahu_id}.points"
        adev = device_key(pts.get("device") or pts.get("device_address"), pts.get("device_instance"), where)
        for name, raw in pts.items():
            if name in _DEVICE_KEYS:
                continue
            if name not in ahu_allowed:
                errors.append(f"{where}: unknown AHU point {name!r}; allowed: {', '.join(sorted(ahu_allowed))}")
                continue
            add(ahus[a.ahu_id], a.ahu_id, name, adev, raw, where)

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
            elif zid in ahus and zid in zones:
                errors.append(f"{where}: {zid!r} is both a zone and an AHU id (ambiguous in a point list)")
            elif zid in ahus:
                if name not in ahu_allowed:
                    errors.append(f"{where}: unknown AHU point {name!r}; allowed: {', '.join(sorted(ahu_allowed))}")
                else:
                    add(ahus[zid], zid, name, dkey, raw, where)
            elif zid not in zones:
                errors.append(f"{where}: zone {zid!r} is not in the site file (nor an AHU)")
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
    for aid, pts in ahus.items():
        for need in AHU_REQUIRED_POINTS:
            if not any(n in pts for n in need):
                errors.append(f"ahus.{aid}.points: no {' or '.join(need)} point (every AHU needs its measured "
                              "supply-air temperature and the SAT setpoint in force)")
    if errors:
        head = f"BACnet point map: {len(errors)} error(s)"
        raise ValueError("\n".join([head, *("  " + e for e in errors[:50])]))
    return PointMap(devices, zones, site_pts, hb, clock, fin, ack, ahus)
