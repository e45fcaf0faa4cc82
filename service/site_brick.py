"""A draft site file from a Brick model (``regula site from-brick MODEL.ttl [--bacnet] --out site.toml``).

What is read (Brick 1.4 with brickschema; subclasses and the Brick inverse relationships count):

* HVAC zones (``brick:HVAC_Zone``) -> ``[[zones]]``; the zone id is the URI's local name.
* The VAV box feeding each zone (``brick:feeds`` / ``brick:isFedBy``) and the AHU feeding the box: listed in the
  file's header and the report (the site file has no field for them).
* Geometry: ``brick:area`` (or ``netArea`` / ``grossArea``) and ``brick:volume`` with ``brick:value`` and a QUDT
  ``brick:hasUnit`` (height = volume / area); the floor: the ``brick:Floor`` the zone is part of, numbered by
  RealEstateCore's ``rec:levelNumber``; design occupancy: ``rec:personCapacity``; the maximum supply airflow:
  the box's ``brick:Max_Air_Flow_Setpoint_Limit`` with its value (``brick:lastKnownValue`` or ``brick:value``).
* Points of the zone, its box and the box's parts (``brick:hasPoint`` / ``brick:isPointOf``), by Brick class
  (table :data:`ZONE_POINTS`); with ``--bacnet`` their external BACnet references (``ref:hasExternalReference``
  -> ``ref:BACnetReference`` with ``bacnet:object-identifier`` and ``bacnet:objectOf`` a ``bacnet:BACnetDevice``
  with ``bacnet:device-instance`` and ``bacnet:hasAddress``, or a ``ref:BACnetURI``). A temperature or airflow
  setpoint served by an input object is the setpoint in force (read); one served by a value or output object
  is the commandable one (written) - BACnet input objects cannot be commanded.
* Air handlers (``brick:AHU`` feeding the zones' boxes) -> ``[[ahus]]``: the id is the URI's local name, the
  zones its boxes feed, the SAT bounds from its ``brick:Min_/Max_Supply_Air_Temperature_Setpoint_Limit`` values
  and, with ``--bacnet``, the points of the AHU and its parts (table :data:`AHU_POINTS`: the SAT setpoint
  commanded (value object) and in force (input object), supply / mixed / outdoor air temperature sensors,
  supply fan power, supply airflow). An AHU without a usable measured SAT and SAT setpoint is left out (listed).
* Site points: the outdoor air temperature and humidity sensors (not an AHU's own), the energy sensors of the
  electricity and gas meters.

Nothing is guessed: a zone without a zone air temperature sensor, a value without a unit Regula knows, or an
ambiguous match is not mapped, and is listed with its URI. A zone that lacks what the site file requires
(geometry, floor, occupancy, maximum airflow, a temperature point) is an error naming the zone URIs, and then
nothing is written. The draft is validated by :func:`service.site.parse_site` (and the BACnet point map) before
it is written.
"""

from __future__ import annotations

import functools
import hashlib
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable

BRICK = "https://brickschema.org/schema/Brick#"
REF = "https://brickschema.org/schema/Brick/ref#"
BACNET = "http://data.ashrae.org/bacnet/2020#"
UNIT = "http://qudt.org/vocab/unit/"
REC = "https://w3id.org/rec#"
BRICK_VERSION = "1.4"

# Regula zone point -> Brick classes (with their subclasses); "read"/"write": BACnet object kind required.
ZONE_POINTS: dict[str, tuple[tuple[str, ...], str | None]] = {
    "zone_air_temp_c": (("Zone_Air_Temperature_Sensor",), None),
    "zone_rh_pct": (("Zone_Air_Humidity_Sensor",), None),
    "supply_airflow_cfm": (("Supply_Air_Flow_Sensor", "Discharge_Air_Flow_Sensor"), None),
    "supply_air_temp_c": (("Supply_Air_Temperature_Sensor", "Discharge_Air_Temperature_Sensor"), None),
    "occupancy_people": (("Occupancy_Count_Sensor",), None),
    "reheat_power_w": (("Electric_Power_Sensor",), None),
    "heating_setpoint_c": (("Zone_Air_Heating_Temperature_Setpoint",), "read"),
    "cooling_setpoint_c": (("Zone_Air_Cooling_Temperature_Setpoint",), "read"),
    "supply_airflow_setpoint_cfm": (("Supply_Air_Flow_Setpoint", "Discharge_Air_Flow_Setpoint"), "read"),
    "heating_setpoint": (("Zone_Air_Heating_Temperature_Setpoint",), "write"),
    "cooling_setpoint": (("Zone_Air_Cooling_Temperature_Setpoint",), "write"),
    "supply_airflow_setpoint": (("Supply_Air_Flow_Setpoint", "Discharge_Air_Flow_Setpoint"), "write"),
}
REQUIRED_ZONE_POINTS = ("zone_air_temp_c",)
# Regula AHU point -> Brick classes, BACnet object kind ("read"/"write"), as for the zones.
AHU_POINTS: dict[str, tuple[tuple[str, ...], str | None]] = {
    "sat_setpoint_c": (("Supply_Air_Temperature_Setpoint",), "read"),
    "supply_air_temp_c": (("Supply_Air_Temperature_Sensor",), None),
    "mixed_air_temp_c": (("Mixed_Air_Temperature_Sensor",), None),
    "outdoor_air_temp_c": (("Outside_Air_Temperature_Sensor",), None),
    "fan_power_w": (("Electric_Power_Sensor",), None),
    "supply_airflow_cfm": (("Supply_Air_Flow_Sensor",), None),
    "sat_setpoint": (("Supply_Air_Temperature_Setpoint",), "write"),
}
# Limit class -> the [[ahus]] field it sets.
AHU_LIMITS = {"Min_Supply_Air_Temperature_Setpoint_Limit": "sat_min_c",
              "Max_Supply_Air_Temperature_Setpoint_Limit": "sat_max_c"}
TEMPERATURE_C = {"DEG_C": (1.0, 0.0), "DEG_F": (5.0 / 9.0, -32.0 * 5.0 / 9.0)}
SITE_POINTS: dict[str, tuple[tuple[str, ...], tuple[str, ...] | None]] = {
    # Regula site point -> (point classes, classes of the meter that must own it, or None: anywhere)
    "outdoor_air_temp_c": (("Outside_Air_Temperature_Sensor",), None),
    "outdoor_rh_pct": (("Outside_Air_Humidity_Sensor",), None),
    "hvac_electricity_kwh": (("Energy_Sensor",), ("Electrical_Meter",)),
    "hvac_gas_kwh": (("Energy_Sensor",), ("Gas_Meter",)),
}
# QUDT unit -> (quantity, the BACnet adapter's units name); Regula's own unit first per quantity.
QUDT_UNITS: dict[str, tuple[str, str]] = {
    "DEG_C": ("temperature", "degC"), "DEG_F": ("temperature", "degF"),
    "PERCENT_RH": ("humidity", "%"), "PERCENT": ("humidity", "%"),
    "FT3-PER-MIN": ("airflow", "cfm"), "L-PER-SEC": ("airflow", "L/s"), "M3-PER-SEC": ("airflow", "m3/s"),
    "M3-PER-HR": ("airflow", "m3/h"),
    "W": ("power", "W"), "KiloW": ("power", "kW"),
    "KiloW-HR": ("energy", "kWh"), "W-HR": ("energy", "Wh"), "MegaW-HR": ("energy", "MWh"), "J": ("energy", "J"),
    "MegaJ": ("energy", "MJ"),
    "NUM": ("count", "people"), "UNITLESS": ("count", "people"),
}
NATIVE_UNITS = {"temperature": "degC", "humidity": "%", "airflow": "cfm", "power": "W", "energy": "kWh",
                "count": "people"}
POINT_QUANTITY = {
    "zone_air_temp_c": "temperature", "supply_air_temp_c": "temperature", "heating_setpoint_c": "temperature",
    "cooling_setpoint_c": "temperature", "heating_setpoint": "temperature", "cooling_setpoint": "temperature",
    "outdoor_air_temp_c": "temperature", "zone_rh_pct": "humidity", "outdoor_rh_pct": "humidity",
    "supply_airflow_cfm": "airflow", "supply_airflow_setpoint_cfm": "airflow", "supply_airflow_setpoint": "airflow",
    "occupancy_people": "count", "reheat_power_w": "power", "hvac_electricity_kwh": "energy", "hvac_gas_kwh": "energy",
    "sat_setpoint_c": "temperature", "sat_setpoint": "temperature", "mixed_air_temp_c": "temperature",
    "fan_power_w": "power",
}
AREA_M2 = {"M2": 1.0, "FT2": 0.09290304}
VOLUME_M3 = {"M3": 1.0, "FT3": 0.028316846592}
AIRFLOW_CFM = {"FT3-PER-MIN": 1.0, "L-PER-SEC": 2.118880003, "M3-PER-SEC": 2118.880003,
               "M3-PER-HR": 2118.880003 / 3600.0}
_ID = re.compile(r"^[A-Za-z0-9_.\-]{1,64}$")


class BrickMappingError(ValueError):
    """The Brick model cannot become a site file; the message names the offending URIs."""


@dataclass
class BrickDraft:
    """The site-file data, what could not be mapped, and the equipment found."""

    data: dict[str, Any]
    not_mapped: list[dict[str, str]] = field(default_factory=list)
    equipment: list[dict[str, Any]] = field(default_factory=list)
    air_handlers: list[dict[str, Any]] = field(default_factory=list)
    coverage: dict[str, Any] = field(default_factory=dict)
    source: str = ""

    def report(self) -> dict[str, Any]:
        return {"source": self.source, "coverage": self.coverage, "not_mapped": self.not_mapped,
                "zones": self.equipment, "ahus": self.air_handlers}


def _local(uri: Any) -> str:
    s = str(uri)
    return re.split(r"[#/:]", s)[-1] if not s.endswith(("#", "/")) else s


@functools.lru_cache(maxsize=1)
def _ontology():
    """Brick's class hierarchy (loaded once per process: a few seconds)."""
    import brickschema

    return brickschema.Graph(load_brick=True, brick_version=BRICK_VERSION)


class _Model:
    """The instance graph plus the Brick class hierarchy (subclasses and equivalent classes)."""

    def __init__(self, path: Path):
        import rdflib

        self.rdflib = rdflib
        self.g = rdflib.Graph()
        try:
            self.g.parse(str(path), format="turtle")
        except FileNotFoundError:
            raise BrickMappingError(f"{path}: no such file") from None
        except Exception as exc:  # noqa: BLE001 - rdflib raises many types for bad syntax
            msg = str(exc).strip().splitlines()
            raise BrickMappingError(f"{path}: not a Turtle file ({type(exc).__name__}: "
                                    f"{' '.join(msg)[:400]})") from None
        self.onto = _ontology()
        self._closure: dict[str, frozenset] = {}
        self.N = rdflib.Namespace

    def uri(self, ns: str, name: str):
        return self.rdflib.URIRef(ns + name)

    def classes(self, *names: str) -> frozenset:
        """The Brick classes ``names`` with every subclass and equivalent class."""
        key = "|".join(names)
        if key not in self._closure:
            RDFS, OWL = self.rdflib.RDFS, self.rdflib.OWL
            todo = [self.uri(BRICK, n) for n in names]
            seen: set = set()
            while todo:
                c = todo.pop()
                if c in seen:
                    continue
                seen.add(c)
                todo.extend(self.onto.subjects(RDFS.subClassOf, c))
                todo.extend(self.onto.subjects(OWL.equivalentClass, c))
                todo.extend(self.onto.objects(c, OWL.equivalentClass))
                todo.extend(self.g.subjects(RDFS.subClassOf, c))  # the model's own subclasses
            self._closure[key] = frozenset(seen)
        return self._closure[key]

    def types(self, node) -> set:
        return set(self.g.objects(node, self.rdflib.RDF.type))

    def is_a(self, node, *names: str) -> bool:
        return bool(self.types(node) & self.classes(*names))

    def instances(self, *names: str) -> list:
        cls = self.classes(*names)
        out = {s for c in cls for s in self.g.subjects(self.rdflib.RDF.type, c)}
        return sorted(out, key=str)

    def related(self, node, forward: str, inverse: str) -> list:
        """Objects of ``node forward ?x`` and subjects of ``?x inverse node`` (Brick's inverse pairs)."""
        f, i = self.uri(BRICK, forward), self.uri(BRICK, inverse)
        return sorted(set(self.g.objects(node, f)) | set(self.g.subjects(i, node)), key=str)

    def value(self, node, prop: str, ns: str = BRICK):
        return next(iter(self.g.objects(node, self.uri(ns, prop))), None)

    def quantity(self, node, props: Iterable[str]) -> tuple[float, str] | None | str:
        """(value, QUDT unit name) of the first of ``props`` present; a string says why it is unusable."""
        for prop in props:
            q = self.value(node, prop)
            if q is None:
                continue
            v = self.value(q, "value")
            u = self.value(q, "hasUnit") or self.value(node, "hasUnit")
            if v is None:
                return f"brick:{prop} has no brick:value"
            try:
                val = float(v)
            except (TypeError, ValueError):
                return f"brick:{prop} value {v!r} is not a number"
            if u is None:
                return f"brick:{prop} has no brick:hasUnit"
            return val, _local(u)
        return None


def _convert(q: tuple[float, str] | str | None, table: dict[str, float], what: str) -> tuple[float | None, str]:
    if q is None:
        return None, f"no {what}"
    if isinstance(q, str):
        return None, q
    val, unit = q
    if unit not in table:
        return None, f"{what} in unit {unit!r}, not one of {', '.join(table)}"
    return val * table[unit], ""


class _BACnet:
    """External BACnet references of points, and the devices they live on."""

    def __init__(self, m: _Model):
        self.m = m
        self.devices: dict[str, dict[str, Any]] = {}  # name -> {address, instance}
        self.device_names: dict[Any, str] = {}
        self.by_instance: dict[int, Any] = {}
        for dev in m.g.subjects(m.rdflib.RDF.type, m.uri(BACNET, "BACnetDevice")):
            inst = m.value(dev, "device-instance", BACNET)
            if inst is not None:
                try:
                    self.by_instance[int(inst)] = dev
                except (TypeError, ValueError):
                    pass

    def device(self, dev) -> tuple[str | None, str]:
        if dev in self.device_names:
            return self.device_names[dev], ""
        m = self.m
        if not m.types(dev) & {m.uri(BACNET, "BACnetDevice")}:
            return None, f"device {dev} is not a bacnet:BACnetDevice"
        addr = m.value(dev, "hasAddress", BACNET)
        inst = m.value(dev, "device-instance", BACNET)
        if addr is None:
            return None, f"device {dev} has no bacnet:hasAddress (HOST:PORT)"
        name = _local(dev)
        if not _ID.match(name) or name in self.devices:
            return None, f"device {dev}: its local name {name!r} is not a usable device name"
        from adapters.bacnet import DeviceOptions

        try:
            opts = DeviceOptions(address=str(addr), instance=int(inst) if inst is not None else None)
        except Exception as exc:  # noqa: BLE001 - pydantic / int errors, reported
            return None, f"device {dev}: {exc}".replace("\n", " ")
        self.devices[name] = opts.model_dump(exclude_none=True, exclude_defaults=True) | {"address": opts.address}
        self.device_names[dev] = name
        return name, ""

    def reference(self, point) -> tuple[tuple[str, str] | None, str]:
        """((device name, 'object-type,instance'), '') or (None, why)."""
        from adapters.bacnet import parse_object_id  # re-exported there before and after the adapters split

        m = self.m
        refs = [r for r in m.g.objects(point, m.uri(REF, "hasExternalReference"))
                if m.uri(REF, "BACnetReference") in m.types(r)
                or m.value(r, "object-identifier", BACNET) is not None or m.value(r, "BACnetURI", REF) is not None]
        if not refs:
            return None, "no external BACnet reference (ref:hasExternalReference -> ref:BACnetReference)"
        if len(refs) > 1:
            return None, f"{len(refs)} BACnet references (ambiguous)"
        r = refs[0]
        obj, dev = m.value(r, "object-identifier", BACNET), m.value(r, "objectOf", BACNET)
        uri = m.value(r, "BACnetURI", REF)
        if (obj is None or dev is None) and uri is not None:  # bacnet://<device instance>/<object>[/...]
            mt = re.match(r"^bacnet://(\d+)/([^/]+)", str(uri))
            if not mt:
                return None, f"ref:BACnetURI {str(uri)!r} is not bacnet://<device>/<object>"
            dev = self.by_instance.get(int(mt.group(1)))
            obj = mt.group(2)
            if dev is None:
                return None, f"ref:BACnetURI {str(uri)!r}: no bacnet:BACnetDevice with instance {mt.group(1)}"
        if obj is None:
            return None, "BACnet reference without bacnet:object-identifier"
        if dev is None:
            return None, "BACnet reference without bacnet:objectOf (the device)"
        try:
            oid = str(parse_object_id(str(obj)))
        except ValueError as exc:
            return None, str(exc)
        name, why = self.device(dev)
        if name is None:
            return None, why
        return (name, oid), ""


def _point_spec(m: _Model, point, regula: str, oid: str) -> tuple[Any, str]:
    """The site-file point: the object id, with units when the model's unit is not Regula's."""
    unit = m.value(point, "hasUnit")
    quantity = POINT_QUANTITY[regula]
    if unit is None:
        if quantity == "count":
            return oid, ""
        return None, "no brick:hasUnit (the unit is never assumed)"
    known = QUDT_UNITS.get(_local(unit))
    if known is None or known[0] != quantity:
        return None, f"unit {_local(unit)!r} is not a {quantity} unit Regula converts"
    return (oid if known[1] == NATIVE_UNITS[quantity] else {"object": oid, "units": known[1]}), ""


def _limit_value(m: _Model, limit) -> tuple[float, str] | str | None:
    """A limit point's configured value: ``brick:lastKnownValue [brick:value; brick:hasUnit]`` or a literal
    ``brick:value`` with the point's ``brick:hasUnit``."""
    q = m.quantity(limit, ("lastKnownValue",))
    if q is not None:
        return q
    v, u = m.value(limit, "value"), m.value(limit, "hasUnit")
    if v is None:
        return "no value (brick:lastKnownValue or brick:value)"
    if u is None:
        return "brick:value without brick:hasUnit"
    try:
        return float(v), _local(u)
    except (TypeError, ValueError):
        return f"brick:value {v!r} is not a number"


def _on_device(spec: Any, device: str, default: str | None) -> Any:
    """A point spec on ``device``: as is on the default device, else naming its device."""
    if device == default:
        return spec
    return {"object": spec, "device": device} if isinstance(spec, str) else {**spec, "device": device}


def _ahu_owned(m: _Model) -> set:
    """Every point of an AHU or of its parts (an AHU's outdoor air sensor is not the site's)."""
    out: set = set()
    for ahu in m.instances("AHU"):
        for o in [ahu, *m.related(ahu, "hasPart", "isPartOf")]:
            out.update(m.related(o, "hasPoint", "isPointOf"))
    return out


def _map_ahus(m: _Model, bac: _BACnet | None, zone_data: list[dict[str, Any]], equipment: list[dict[str, Any]],
              miss) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    """``[[ahus]]`` entries (in AHU id order) and the report's AHU list."""
    mapped_zones = [zd["id"] for zd in zone_data]
    ahus_out, report = [], []
    for ahu in sorted(m.instances("AHU"), key=lambda a: _local(a)):
        aid = _local(ahu)
        served = [zid for zid in mapped_zones
                  if any(str(ahu) in e["ahu"] for e in equipment if e["id"] == zid)]
        entry: dict[str, Any] = {"ahu": str(ahu), "id": aid, "zones": served, "points_mapped": []}
        report.append(entry)
        if not _ID.match(aid):
            miss(ahu, "air handler", f"local name {aid!r} is not an AHU id (letters, digits, _ . -)")
            continue
        if not served:
            miss(ahu, "air handler", "feeds none of the mapped zones")
            continue
        owners = [ahu, *m.related(ahu, "hasPart", "isPartOf")]
        points = sorted({p for o in owners for p in m.related(o, "hasPoint", "isPointOf")}, key=str)
        used: set = set()
        ad: dict[str, Any] = {"id": aid, "zones": served}
        for cls, fld in AHU_LIMITS.items():
            limits = [p for p in points if m.is_a(p, cls)]
            if len(limits) != 1:
                miss(ahu, f"{aid}.{fld}", f"{len(limits)} brick:{cls} (need one, with a value); the site default applies")
                continue
            used.add(limits[0])
            q = _limit_value(m, limits[0])
            if isinstance(q, tuple) and q[1] in TEMPERATURE_C:
                k, off = TEMPERATURE_C[q[1]]
                ad[fld] = round(q[0] * k + off, 4)
            else:
                miss(limits[0], f"{aid}.{fld}", q if isinstance(q, str) else
                     f"unit {q[1]!r} is not a temperature unit Regula converts" if q else "no value")
        pts: dict[str, tuple[Any, str]] = {}
        for regula, (classes, kind) in AHU_POINTS.items():
            cands = [p for p in points if m.is_a(p, *classes)]
            if bac is not None and kind is not None:
                cands = [p for p in cands if (ref := bac.reference(p)[0]) is not None
                         and (("input" in ref[1]) == (kind == "read"))]
            if not cands:
                miss(ahu, f"{aid}.{regula}", f"no point of class {' / '.join('brick:' + c for c in classes)}"
                     + (f" served by a BACnet {'input' if kind == 'read' else 'value or output'} object"
                        if bac is not None and kind else ""))
                continue
            if len(cands) > 1:
                miss(ahu, f"{aid}.{regula}", f"{len(cands)} candidate points (ambiguous): {', '.join(map(str, cands))}")
                continue
            p = cands[0]
            used.add(p)
            entry["points_mapped"].append(regula)
            if bac is None:
                continue
            ref, why = bac.reference(p)
            spec, why = _point_spec(m, p, regula, ref[1]) if ref is not None else (None, why)
            if spec is None:
                entry["points_mapped"].remove(regula)
                miss(p, f"{aid}.{regula}", why)
                continue
            pts[regula] = (spec, ref[0])
        for p in points:
            if p not in used:
                miss(p, f"{aid} point", "a point of a class Regula does not use: " +
                     ", ".join(sorted(_local(t) for t in m.types(p))))
        if bac is not None:
            lacking = [" or ".join(need) for need in (("supply_air_temp_c",), ("sat_setpoint_c", "sat_setpoint"))
                       if not any(n in pts for n in need)]
            if lacking:
                miss(ahu, "air handler", f"no usable {', '.join(lacking)} point: not declared ([[ahus]] over "
                                         "BACnet needs its measured SAT and SAT setpoint)")
                continue
            dev = pts["supply_air_temp_c"][1]
            ad["points"] = {"device": dev, **{k: _on_device(spec, d, dev) for k, (spec, d) in pts.items()}}
        ahus_out.append(ad)
    return ahus_out, report


def draft_from_brick(path: str | Path, *, bacnet: bool = False, site_name: str | None = None,
                     timezone: str | None = None, local_address: str = "0.0.0.0",
                     local_port: int = 47808) -> BrickDraft:
    """Map the Brick model at ``path``; raise :class:`BrickMappingError` when no valid site file results."""
    path = Path(path)
    m = _Model(path)
    bac = _BACnet(m) if bacnet else None
    not_mapped: list[dict[str, str]] = []
    errors: list[str] = []

    def miss(uri: Any, what: str, why: str) -> None:
        not_mapped.append({"uri": str(uri), "what": what, "why": why})

    zones = m.instances("HVAC_Zone")
    if not zones:
        raise BrickMappingError(f"{path}: no brick:HVAC_Zone in the model ({len(m.g)} triples)")
    zone_data, equipment = [], []
    used_points: set = set()
    ids: dict[str, Any] = {}
    for z in zones:
        zid = _local(z)
        if not _ID.match(zid):
            errors.append(f"{z}: local name {zid!r} is not a zone id (letters, digits, _ . -)")
            continue
        if zid in ids:
            errors.append(f"{z} and {ids[zid]}: the same zone id {zid!r}")
            continue
        ids[zid] = z
        problems: list[str] = []
        vavs = [v for v in m.related(z, "isFedBy", "feeds") if m.is_a(v, "VAV")]
        ahus = sorted({a for v in vavs for a in m.related(v, "isFedBy", "feeds") if m.is_a(a, "AHU")}
                      | {a for a in m.related(z, "isFedBy", "feeds") if m.is_a(a, "AHU")}, key=str)
        if not vavs:
            miss(z, "VAV box", "no brick:VAV feeds the zone")
        if not ahus:
            miss(z, "air handler", "no brick:AHU feeds the zone or its VAV box")
        floors = [f for f in m.related(z, "isPartOf", "hasPart") if m.is_a(f, "Floor")]
        floor = None
        if len(floors) != 1:
            problems.append(f"part of {len(floors)} brick:Floor (need exactly one)")
        else:
            lvl = m.value(floors[0], "levelNumber", REC)
            try:
                floor = int(lvl) if lvl is not None else None
            except (TypeError, ValueError):
                floor = None
            if floor is None:
                problems.append(f"its floor {floors[0]} has no integer rec:levelNumber")
        area, why_a = _convert(m.quantity(z, ("area", "netArea", "grossArea")), AREA_M2, "brick:area")
        if area is None:
            problems.append(why_a)
        volume, why_v = _convert(m.quantity(z, ("volume",)), VOLUME_M3, "brick:volume")
        if volume is None:
            problems.append(why_v)
        occ = m.value(z, "personCapacity", REC)
        try:
            occupancy = float(occ) if occ is not None else None
        except (TypeError, ValueError):
            occupancy = None
        if occupancy is None:
            problems.append("no numeric rec:personCapacity (design occupancy)")
        # points of the zone, its boxes and the boxes' parts
        owners = [z, *vavs]
        for v in vavs:
            owners.extend(m.related(v, "hasPart", "isPartOf"))
        points = sorted({p for o in owners for p in m.related(o, "hasPoint", "isPointOf")}, key=str)
        limits = [p for p in points if m.is_a(p, "Max_Air_Flow_Setpoint_Limit")]
        max_cfm = None
        if len(limits) != 1:
            problems.append(f"{len(limits)} brick:Max_Air_Flow_Setpoint_Limit on its VAV box (need one, with a value)")
        else:
            max_cfm, why_f = _convert(_limit_value(m, limits[0]), AIRFLOW_CFM, "maximum airflow value")
            if max_cfm is None:
                problems.append(f"{limits[0]}: {why_f}")
            used_points.add(limits[0])
        pts: dict[str, Any] = {}  # regula point -> (site-file spec, device name) or the point URI
        for regula, (classes, kind) in ZONE_POINTS.items():
            cands = [p for p in points if m.is_a(p, *classes)]
            if bac is not None and kind is not None:
                keep = []
                for p in cands:
                    ref, _ = bac.reference(p)
                    if ref is not None and (("input" in ref[1]) == (kind == "read")):
                        keep.append(p)
                cands = keep
            if not cands:
                miss(z, regula, f"no point of class {' / '.join('brick:' + c for c in classes)}"
                     + (f" served by a BACnet {'input' if kind == 'read' else 'value or output'} object"
                        if bac is not None and kind else ""))
                continue
            if len(cands) > 1:
                miss(z, regula, f"{len(cands)} candidate points (ambiguous): {', '.join(map(str, cands))}")
                continue
            p = cands[0]
            used_points.add(p)
            if bac is None:
                pts[regula] = str(p)  # for the report only: no adapter points without --bacnet
                continue
            ref, why = bac.reference(p)
            if ref is None:
                miss(p, f"{zid}.{regula}", why)
                continue
            spec, why = _point_spec(m, p, regula, ref[1])
            if spec is None:
                miss(p, f"{zid}.{regula}", why)
                continue
            pts[regula] = (spec, ref[0])
        for req in REQUIRED_ZONE_POINTS:
            if req not in pts:
                whys = [f"{n['why']} [{n['uri']}]" for n in not_mapped
                        if (n["what"] == req and n["uri"] == str(z)) or n["what"] == f"{zid}.{req}"]
                problems.append(f"no usable {req} point: {'; '.join(whys)}")
        for p in points:
            if p not in used_points:
                miss(p, f"{zid} point", "a point of a class Regula does not use: " +
                     ", ".join(sorted(_local(t) for t in m.types(p))))
        equipment.append({"zone": str(z), "id": zid, "vav": [str(v) for v in vavs], "ahu": [str(a) for a in ahus],
                          "floor": floor, "points_mapped": sorted(pts)})
        if problems:
            errors.append(f"{z}: " + "; ".join(problems))
            continue
        zd: dict[str, Any] = {"id": zid, "floor": floor, "area_m2": round(area, 4),
                              "height_m": round(volume / area, 4), "design_occupancy_people": occupancy,
                              "supply_airflow_max_cfm": round(max_cfm, 4)}
        if bac is not None:
            dev = pts["zone_air_temp_c"][1]  # the zone's device; a point on another one names its own
            zd["points"] = {"device": dev, **{k: _on_device(spec, d, dev) for k, (spec, d) in pts.items()}}
        zone_data.append(zd)
    if errors:
        raise BrickMappingError(f"{path}: {len(errors)} zone(s) cannot be mapped, nothing written:\n  "
                                + "\n  ".join(errors))

    buildings = m.instances("Building")
    name = site_name
    if name is None:
        labels = [str(lb) for b in buildings for lb in m.g.objects(b, m.rdflib.RDFS.label)]
        if len(labels) == 1:
            name = labels[0]
        else:
            name = f"Brick model {path.stem}"
            miss(buildings[0] if buildings else path, "site name",
                 f"{len(labels)} labelled brick:Building (need one); named after the file")
    site: dict[str, Any] = {"name": name[:200]}
    if timezone:
        site["timezone"] = timezone
    else:
        miss(path, "site.timezone", "Brick has no time zone; pass --timezone (the site file's default is UTC)")
    data: dict[str, Any] = {"site": site}
    n_site = 0
    if bac is not None:
        site_points: dict[str, Any] = {}
        site_devices: set[str] = set()
        ahu_owned = _ahu_owned(m)
        for regula, (classes, meters) in SITE_POINTS.items():
            cands = [p for p in m.instances(*classes) if p not in ahu_owned]
            if meters is not None:
                cands = [p for p in cands
                         if any(m.is_a(o, *meters) for o in m.related(p, "isPointOf", "hasPoint"))]
            if len(cands) != 1:
                miss(path, f"site point {regula}",
                     f"{len(cands)} points of class {' / '.join(classes)}"
                     + (f" on a {' / '.join(meters)}" if meters else "") + (": " + ", ".join(map(str, cands))
                                                                             if cands else ""))
                continue
            ref, why = bac.reference(cands[0])
            spec, why2 = _point_spec(m, cands[0], regula, ref[1]) if ref else (None, why)
            if spec is None:
                miss(cands[0], f"site point {regula}", why2)
                continue
            site_devices.add(ref[0])
            site_points[regula] = (spec, ref[0])
        n_site = len(site_points)
        site_dev = sorted(site_devices)[0] if len(site_devices) == 1 else None
        opts: dict[str, Any] = {"local_address": local_address, "local_port": local_port, "priority": 13,
                                "devices": dict(sorted(bac.devices.items()))}
        if site_dev is not None:
            opts["site_device"] = site_dev
        opts["site_points"] = {k: _on_device(spec, d, site_dev) for k, (spec, d) in site_points.items()}
        for what in ("heartbeat_point", "clock_point", "finished_point", "tick_ack_point"):
            miss(path, f"adapter.options.{what}", "a Regula integration point, not part of a Brick model: add it "
                                                   "by hand where the BMS provides one")
        data["adapter"] = {"kind": "bacnet", "options": opts}
    else:
        miss(path, "adapter", "without --bacnet no adapter is drafted: add [adapter] and each zone's points")
    data["zones"] = zone_data
    ahu_data, ahu_report = _map_ahus(m, bac, zone_data, equipment, miss)
    if ahu_data:
        data["ahus"] = ahu_data

    from service.site import SiteFileError, parse_site

    try:
        parsed = parse_site(data, path.with_suffix(".toml"))
        if bac is not None:
            from adapters.bacnet import BACnetOptions, load_point_map

            load_point_map(parsed, BACnetOptions.parse(data["adapter"]["options"]))
    except (SiteFileError, ValueError) as exc:
        raise BrickMappingError(f"{path}: the drafted site file does not validate, nothing written:\n{exc}") from None

    n_zone_pts = sum(len(e["points_mapped"]) for e in equipment)
    coverage = {
        "zones": len(zone_data), "vav_boxes": len({v for e in equipment for v in e["vav"]}),
        "air_handlers": len({a for e in equipment for a in e["ahu"]}),
        "floors": len({e["floor"] for e in equipment}),
        "zone_points_mapped": n_zone_pts, "zone_points_possible": len(zone_data) * len(ZONE_POINTS),
        "zone_points_share": round(n_zone_pts / max(1, len(zone_data) * len(ZONE_POINTS)), 4),
        "site_points_mapped": n_site if bac is not None else None, "site_points_possible": len(SITE_POINTS),
        "ahus": len(ahu_data),
        "ahu_points_mapped": sum(len(a["points_mapped"]) for a in ahu_report),
        "ahu_points_possible": len(ahu_data) * len(AHU_POINTS),
        "bacnet_devices": len(bac.devices) if bac is not None else None,
        "not_mapped": len(not_mapped),
    }
    digest = hashlib.sha256(path.read_bytes()).hexdigest()
    return BrickDraft(data=data, not_mapped=not_mapped, equipment=equipment, air_handlers=ahu_report, coverage=coverage,
                      source=f"{path} (sha256 {digest[:16]}, {len(m.g)} triples)")


def render(draft: BrickDraft) -> str:
    """The draft as TOML, its header listing the equipment and everything not mapped."""
    import tomli_w

    lines = ["# Draft site file from a Brick model: regula site from-brick", f"# source: {draft.source}",
             "# coverage: " + ", ".join(f"{k} {v}" for k, v in draft.coverage.items() if v is not None),
             "#", "# zone <- VAV box <- air handler:"]
    for e in draft.equipment:
        lines.append(f"#   {e['id']} <- {', '.join(map(_local, e['vav'])) or '-'} <- "
                     f"{', '.join(map(_local, e['ahu'])) or '-'}")
    if draft.not_mapped:
        lines += ["#", "# not mapped (never guessed; fill in by hand where needed):"]
        for n in draft.not_mapped:
            lines.append(f"#   {n['what']}: {n['why']}  [{n['uri']}]")
    return "\n".join(lines) + "\n\n" + tomli_w.dumps(draft.data)
