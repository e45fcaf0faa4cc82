"""Write the Brick model (Turtle) of the example medium office: ``sites/medium-office-brick.ttl``.

The building as Brick describes it: 3 floors, one AHU per floor (named after its air loop, ``vav_1``..``vav_3``
as in the site files, with a supply fan, its SAT setpoint limits and points) feeding one VAV box (with a reheat
coil) per zone, 15 HVAC zones with their area, volume and design occupancy, and every point ``regula bms-sim``
serves with its external BACnet reference (``ref:hasExternalReference`` / ``ref:BACnetReference``: the object
identifier and the device it lives on). Geometry and numbering come from ``sites/medium-office-chicago.toml``
and :func:`service.sim.bms_sim.bacnet_site` (one device, 127.0.0.1:47808, instance 1001), so the model and
``sites/medium-office-bacnet.toml`` describe the same objects.

    python scripts/brick_medium_office.py [--out sites/medium-office-brick.ttl]

Terms: Brick 1.4 (classes, ``brick:area`` / ``brick:volume`` with ``brick:value`` and ``brick:hasUnit``,
``brick:lastKnownValue`` for the VAV's configured maximum airflow), QUDT units, the BACnet 2020 ontology
terms Brick uses (``bacnet:objectOf``, ``bacnet:object-identifier``; ``bacnet:device-instance`` and
``bacnet:hasAddress`` as brickschema's own BACnet scan writes them) and RealEstateCore (``rec:levelNumber``
of a floor, ``rec:personCapacity`` of a zone), which Brick aligns with.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

FLOOR_NAMES = {1: "bot", 2: "mid", 3: "top"}

# bms-sim object name -> (Brick class, QUDT unit, on the VAV box (else the zone), part)
POINTS = {
    "zone_air_temp_c": ("Zone_Air_Temperature_Sensor", "DEG_C", False),
    "zone_rh_pct": ("Zone_Air_Humidity_Sensor", "PERCENT_RH", False),
    "supply_airflow_cfm": ("Supply_Air_Flow_Sensor", "FT3-PER-MIN", True),
    "supply_air_temp_c": ("Supply_Air_Temperature_Sensor", "DEG_C", True),
    "occupancy_people": ("Occupancy_Count_Sensor", "NUM", False),
    "reheat_power_w": ("Electric_Power_Sensor", "W", "coil"),
    "heating_setpoint_c": ("Zone_Air_Heating_Temperature_Setpoint", "DEG_C", False),
    "cooling_setpoint_c": ("Zone_Air_Cooling_Temperature_Setpoint", "DEG_C", False),
    "supply_airflow_setpoint_cfm": ("Supply_Air_Flow_Setpoint", "FT3-PER-MIN", True),
    "heating_setpoint": ("Zone_Air_Heating_Temperature_Setpoint", "DEG_C", False),
    "cooling_setpoint": ("Zone_Air_Cooling_Temperature_Setpoint", "DEG_C", False),
    "supply_airflow_setpoint": ("Supply_Air_Flow_Setpoint", "FT3-PER-MIN", True),
}
# bms-sim AHU object name -> (Brick class, QUDT unit, on the supply fan (else the AHU))
AHU_POINTS = {
    "sat_setpoint_c": ("Supply_Air_Temperature_Setpoint", "DEG_C", False),
    "supply_air_temp_c": ("Supply_Air_Temperature_Sensor", "DEG_C", False),
    "mixed_air_temp_c": ("Mixed_Air_Temperature_Sensor", "DEG_C", False),
    "outdoor_air_temp_c": ("Outside_Air_Temperature_Sensor", "DEG_C", False),
    "fan_power_w": ("Electric_Power_Sensor", "W", True),
    "supply_airflow_cfm": ("Supply_Air_Flow_Sensor", "FT3-PER-MIN", False),
    "sat_setpoint": ("Supply_Air_Temperature_Setpoint", "DEG_C", False),
}
SITE = {
    "outdoor_air_temp_c": ("Outside_Air_Temperature_Sensor", "DEG_C", "weather"),
    "outdoor_rh_pct": ("Outside_Air_Humidity_Sensor", "PERCENT_RH", "weather"),
    "hvac_electricity_kwh": ("Electric_Energy_Sensor", "KiloW-HR", "elec_meter"),
    "hvac_gas_kwh": ("Energy_Sensor", "KiloW-HR", "gas_meter"),
}


def build(site_file: Path):
    from rdflib import RDF, RDFS, XSD, BNode, Graph, Literal, Namespace

    from service.sim.bms_sim import bacnet_site
    from service.site import load_site

    BRICK = Namespace("https://brickschema.org/schema/Brick#")
    REF = Namespace("https://brickschema.org/schema/Brick/ref#")
    BACNET = Namespace("http://data.ashrae.org/bacnet/2020#")
    UNIT = Namespace("http://qudt.org/vocab/unit/")
    REC = Namespace("https://w3id.org/rec#")
    B = Namespace("urn:regula:medium-office#")

    base = load_site(site_file)
    data = bacnet_site(base)  # one device; the numbering regula bms-sim serves
    g = Graph()
    for p, ns in (("brick", BRICK), ("ref", REF), ("bacnet", BACNET), ("unit", UNIT), ("rec", REC), ("bldg", B)):
        g.bind(p, ns)

    def quantity(entity, prop, value: float, unit: str) -> None:
        node = BNode()
        g.add((entity, BRICK[prop], node))
        g.add((node, BRICK.value, Literal(value, datatype=XSD.double)))
        g.add((node, BRICK.hasUnit, UNIT[unit]))

    def bacnet_ref(point, device, obj: str, name: str) -> None:
        r = BNode()
        g.add((point, REF.hasExternalReference, r))
        g.add((r, RDF.type, REF.BACnetReference))
        g.add((r, BACNET["object-identifier"], Literal(obj)))
        g.add((r, BACNET["object-name"], Literal(name)))
        g.add((r, BACNET.objectOf, device))

    bldg = B.medium_office
    g.add((bldg, RDF.type, BRICK.Building))
    g.add((bldg, RDFS.label, Literal(base.site.name)))
    devices = {}
    for name, d in data["adapter"]["options"]["devices"].items():
        dev = B[name]
        devices[name] = dev
        g.add((dev, RDF.type, BACNET.BACnetDevice))
        g.add((dev, BACNET["device-instance"], Literal(d["instance"])))
        g.add((dev, BACNET.hasAddress, Literal(d["address"])))
        g.add((dev, RDFS.label, Literal(f"BMS controller {name}")))
    site_dev = devices[data["adapter"]["options"]["site_device"]]

    for floor in sorted({z.floor for z in base.zones}):
        f = B[f"floor_{floor}"]
        g.add((f, RDF.type, BRICK.Floor))
        g.add((f, REC.levelNumber, Literal(floor)))
        g.add((f, RDFS.label, Literal(f"Floor {floor}")))
        g.add((f, BRICK.isPartOf, bldg))
    ahu_of_zone = {}
    for a, ad in zip(base.ahus, data.get("ahus", [])):
        ahu, fan = B[a.id], B[f"{a.id}_supply_fan"]
        floor = base.zone(a.zones[0]).floor
        for zid in a.zones:
            ahu_of_zone[zid] = ahu
        g.add((ahu, RDF.type, BRICK.AHU))
        g.add((ahu, RDFS.label, Literal(f"PACU {a.points.get('air_loop', a.id)} "
                                        f"{FLOOR_NAMES.get(floor, floor)} (floor {floor})")))
        g.add((fan, RDF.type, BRICK.Supply_Fan))
        g.add((fan, BRICK.isPartOf, ahu))
        for cls, value in (("Min_Supply_Air_Temperature_Setpoint_Limit", a.sat_min_c),
                           ("Max_Supply_Air_Temperature_Setpoint_Limit", a.sat_max_c)):
            limit = B[f"{a.id}_{cls.split('_')[0].lower()}_sat"]
            g.add((limit, RDF.type, BRICK[cls]))
            g.add((ahu, BRICK.hasPoint, limit))
            g.add((limit, BRICK.hasUnit, UNIT.DEG_C))
            quantity(limit, "lastKnownValue", value, "DEG_C")
        dev = devices[ad["points"]["device"]]
        for name, obj in ad["points"].items():
            if name == "device":
                continue
            cls, unit, on_fan = AHU_POINTS[name]
            p = B[f"{a.id}_{name}"]
            g.add((p, RDF.type, BRICK[cls]))
            g.add((p, BRICK.hasUnit, UNIT[unit]))
            g.add((fan if on_fan else ahu, BRICK.hasPoint, p))
            bacnet_ref(p, dev, obj, f"{a.id}/{name}")

    for z, zd in zip(base.zones, data["zones"]):
        zone, vav, coil = B[z.id], B[f"vav_{z.id}"], B[f"rhc_{z.id}"]
        dev = devices[zd["points"]["device"]]
        g.add((zone, RDF.type, BRICK.HVAC_Zone))
        g.add((zone, RDFS.label, Literal(z.id)))
        g.add((zone, BRICK.isPartOf, B[f"floor_{z.floor}"]))
        quantity(zone, "area", z.area_m2, "M2")
        quantity(zone, "volume", round(z.area_m2 * z.height_m, 4), "M3")
        g.add((zone, REC.personCapacity, Literal(z.design_occupancy_people, datatype=XSD.double)))
        g.add((vav, RDF.type, BRICK.VAV))
        g.add((vav, BRICK.feeds, zone))
        g.add((ahu_of_zone[z.id], BRICK.feeds, vav))
        g.add((coil, RDF.type, BRICK.Heating_Coil))
        g.add((coil, BRICK.isPartOf, vav))
        limit = B[f"{z.id}_max_air_flow"]
        g.add((limit, RDF.type, BRICK.Max_Air_Flow_Setpoint_Limit))
        g.add((vav, BRICK.hasPoint, limit))
        g.add((limit, BRICK.hasUnit, UNIT["FT3-PER-MIN"]))
        quantity(limit, "lastKnownValue", z.supply_airflow_max_cfm, "FT3-PER-MIN")
        for name, obj in zd["points"].items():
            if name == "device":
                continue
            cls, unit, where = POINTS[name]
            p = B[f"{z.id}_{name}"]
            g.add((p, RDF.type, BRICK[cls]))
            g.add((p, BRICK.hasUnit, UNIT[unit]))
            owner = coil if where == "coil" else vav if where else zone
            g.add((owner, BRICK.hasPoint, p))
            bacnet_ref(p, dev, obj, f"{z.id}/{name}")

    weather, elec, gas = B.weather_station, B.hvac_electricity_meter, B.hvac_gas_meter
    g.add((weather, RDF.type, BRICK.Weather_Station))
    g.add((elec, RDF.type, BRICK.Electrical_Meter))
    g.add((gas, RDF.type, BRICK.Gas_Meter))
    for m in (elec, gas):
        g.add((m, BRICK.isPartOf, bldg))
        for ahu in sorted(set(ahu_of_zone.values())):
            g.add((m, BRICK.meters, ahu))
    owners = {"weather": weather, "elec_meter": elec, "gas_meter": gas}
    for name, obj in data["adapter"]["options"]["site_points"].items():
        cls, unit, owner = SITE[name]
        p = B[f"site_{name}"]
        g.add((p, RDF.type, BRICK[cls]))
        g.add((p, BRICK.hasUnit, UNIT[unit]))
        g.add((owners[owner], BRICK.hasPoint, p))
        bacnet_ref(p, site_dev, obj, f"site/{name}")
    return g


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--site", type=Path, default=ROOT / "sites" / "medium-office-chicago.toml")
    ap.add_argument("--out", type=Path, default=ROOT / "sites" / "medium-office-brick.ttl")
    a = ap.parse_args(argv)
    g = build(a.site)
    header = ("# Brick model of the DOE medium office (sites/medium-office-chicago.toml) with the BACnet objects\n"
              "# of `regula bms-sim` (one device, 127.0.0.1:47808). Written by scripts/brick_medium_office.py.\n"
              "# Turn it into a site file: regula site from-brick sites/medium-office-brick.ttl --bacnet --out site.toml\n")
    a.out.write_text(header + g.serialize(format="turtle"))
    print(f"{a.out}: {len(g)} triples")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
