"""``regula site from-brick``: the shipped Brick model of the medium office becomes the hand-written BACnet site
file (same zones, geometry, devices and objects); what is not in the model is listed, never guessed; bad
input names the offending URIs and writes nothing; the generated file drives bms-sim over BACnet on loopback
as the hand-written one does."""

from __future__ import annotations

import json
import signal
import sqlite3
import tomllib
from datetime import datetime
from pathlib import Path

import pytest
import tomli_w
from typer.testing import CliRunner

from service.cli import app
from service.site import load_site
from tests.conftest import REPO, require_module

require_module("brickschema", "a declared dependency: pip install -e .")

BRICK_MODEL = REPO / "sites" / "medium-office-brick.ttl"
BACNET_SITE = REPO / "sites" / "medium-office-bacnet.toml"
INTEGRATION_POINTS = {f"adapter.options.{p}" for p in ("heartbeat_point", "clock_point", "finished_point",
                                                       "tick_ack_point")}
PREFIXES = """@prefix brick: <https://brickschema.org/schema/Brick#> .
@prefix ref: <https://brickschema.org/schema/Brick/ref#> .
@prefix bacnet: <http://data.ashrae.org/bacnet/2020#> .
@prefix unit: <http://qudt.org/vocab/unit/> .
@prefix rec: <https://w3id.org/rec#> .
@prefix rdfs: <http://www.w3.org/2000/01/rdf-schema#> .
@prefix : <urn:test#> .
"""


def _from_brick(model: Path, out: Path, *extra: str):
    return CliRunner().invoke(app, ["site", "from-brick", str(model), "--out", str(out), *extra])


def _zone(zid: str, *, points: str = "", geometry: bool = True, unit: str = "DEG_C", n: int = 1) -> str:
    geo = (f':{zid} brick:area [ brick:value 100.0 ; brick:hasUnit unit:M2 ] ; '
           f'brick:volume [ brick:value 3000.0 ; brick:hasUnit unit:FT3 ] ; rec:personCapacity 5.0 .\n'
           if geometry else "")
    tpts = "".join(
        f':{zid}_t{k} a brick:Zone_Air_Temperature_Sensor ; brick:isPointOf :{zid} ; brick:hasUnit unit:{unit} ;\n'
        f'  ref:hasExternalReference [ a ref:BACnetReference ; bacnet:object-identifier "analog-input,{100 * n + k}" ;'
        f' bacnet:objectOf :dev ] .\n' for k in range(1, 1 + (1 if points == "one" else 2 if points == "two" else 0)))
    return (f":{zid} a brick:HVAC_Zone ; brick:isPartOf :f1 .\n{geo}"
            f":vav_{zid} a brick:VAV ; brick:feeds :{zid} ; brick:hasPoint :{zid}_max .\n"
            f":{zid}_max a brick:Max_Air_Flow_Setpoint_Limit ; brick:value 900.0 ; brick:hasUnit unit:FT3-PER-MIN .\n"
            f":ahu brick:feeds :vav_{zid} .\n" + tpts)


def _model(tmp_path: Path, body: str) -> Path:
    p = tmp_path / "model.ttl"
    p.write_text(PREFIXES + ':b a brick:Building ; brick:hasPart :f1 ; rdfs:label "test" .\n'
                 ":f1 a brick:Floor ; rec:levelNumber 2 .\n:ahu a brick:AHU .\n"
                 ':dev a bacnet:BACnetDevice ; bacnet:device-instance 7 ; bacnet:hasAddress "127.0.0.1:47900" .\n'
                 + body)
    return p


@pytest.fixture(scope="module")
def generated(tmp_path_factory) -> tuple[Path, dict]:
    out = tmp_path_factory.mktemp("brick") / "site.toml"
    r = _from_brick(BRICK_MODEL, out, "--bacnet", "--timezone", "America/Chicago", "--local-address", "127.0.0.1",
                    "--local-port", "47809")
    assert r.exit_code == 0, r.output
    return out, json.loads(r.stdout)


def test_shipped_model_gives_the_hand_written_site(generated):
    out, report = generated
    a, b = load_site(out), load_site(BACNET_SITE)
    assert {z.id: z for z in a.zones} == {z.id: z for z in b.zones}  # geometry, floors, occupancy, every object
    assert a.ahus == b.ahus and len(a.ahus) == 3  # zones served, SAT bounds, every AHU object
    for key in ("devices", "site_points", "site_device", "local_address", "local_port", "priority"):
        assert a.adapter.options[key] == b.adapter.options[key], key
    assert a.site.timezone == b.site.timezone and a.adapter.kind == "bacnet"
    cov = report["coverage"]
    assert (cov["zones"], cov["vav_boxes"], cov["air_handlers"], cov["floors"]) == (15, 15, 3, 3)
    assert cov["zone_points_mapped"] == cov["zone_points_possible"] == 180 and cov["site_points_mapped"] == 4
    assert cov["ahus"] == 3 and cov["ahu_points_mapped"] == cov["ahu_points_possible"] == 21
    # what a Brick model cannot say is listed, and nothing else
    assert {n.split(":")[0] for n in report["not_mapped"]} == INTEGRATION_POINTS
    header = out.read_text().split("\n\n")[0]
    assert "core_bot <- vav_core_bot <- vav_1" in header and "heartbeat_point" in header


def test_shipped_model_is_what_the_generator_writes(tmp_path):
    import importlib.util

    from rdflib import Graph
    from rdflib.compare import isomorphic

    spec = importlib.util.spec_from_file_location("brick_medium_office", REPO / "scripts" / "brick_medium_office.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    assert mod.main(["--out", str(tmp_path / "m.ttl")]) == 0
    assert isomorphic(Graph().parse(tmp_path / "m.ttl"), Graph().parse(BRICK_MODEL))


def test_not_turtle_is_refused_and_nothing_written(tmp_path):
    bad = tmp_path / "model.ttl"
    bad.write_text("<zones>\n  <zone id='core_bot'/>\n</zones>\n")  # XML, not Turtle
    out = tmp_path / "site.toml"
    r = _from_brick(bad, out, "--bacnet")
    assert r.exit_code == 2 and "not a Turtle file" in r.output and str(bad) in r.output
    assert not out.exists() and not list(tmp_path.glob("*.partial"))


def test_zones_without_points_or_geometry_name_their_uris(tmp_path):
    m = _model(tmp_path, _zone("z_ok", points="one") + _zone("z_nopoints", n=2) + _zone("z_nogeo", points="one",
                                                                                         geometry=False, n=3))
    out = tmp_path / "site.toml"
    r = _from_brick(m, out, "--bacnet")
    assert r.exit_code == 2, r.output
    assert "urn:test#z_nopoints" in r.output and "zone_air_temp_c" in r.output
    assert "urn:test#z_nogeo" in r.output and "brick:area" in r.output
    assert "urn:test#z_ok:" not in r.output and "2 zone(s) cannot be mapped" in r.output
    assert not out.exists()


def test_units_are_converted_or_refused_never_assumed(tmp_path):
    out = tmp_path / "site.toml"
    r = _from_brick(_model(tmp_path, _zone("z_f", points="one", unit="DEG_F")), out, "--bacnet")
    assert r.exit_code == 0, r.output
    z = tomllib.loads(out.read_text())["zones"][0]
    assert z["points"]["zone_air_temp_c"] == {"object": "analog-input,101", "units": "degF"}
    assert z["floor"] == 2 and z["height_m"] == pytest.approx(3000 * 0.028316846592 / 100, rel=1e-4)
    assert z["supply_airflow_max_cfm"] == 900.0
    out.unlink()
    r = _from_brick(_model(tmp_path, _zone("z_cfm", points="one", unit="FT3-PER-MIN")), out, "--bacnet")
    assert r.exit_code == 2 and "not a temperature unit" in r.output and "urn:test#z_cfm_t1" in r.output
    assert "urn:test#z_cfm" in r.output and not out.exists()
    r = _from_brick(_model(tmp_path, _zone("z_two", points="two")), out, "--bacnet")
    assert r.exit_code == 2 and "ambiguous" in r.output and "urn:test#z_two_t2" in r.output and not out.exists()


def test_without_bacnet_a_geometry_draft_that_validates(tmp_path):
    out = tmp_path / "site.toml"
    r = _from_brick(BRICK_MODEL, out, "--report", str(tmp_path / "r.json"))
    assert r.exit_code == 0, r.output
    site = load_site(out)
    assert len(site.zones) == 15 and all(not z.points for z in site.zones)
    rep = json.loads((tmp_path / "r.json").read_text())
    assert any(n["what"] == "adapter" for n in rep["not_mapped"])
    # without the BACnet object types the read-back and the commandable setpoint cannot be told apart: listed
    assert all("zone_air_temp_c" in e["points_mapped"] and "heating_setpoint" not in e["points_mapped"]
               for e in rep["zones"])
    assert sum(n["what"] == "heating_setpoint_c" and "ambiguous" in n["why"] for n in rep["not_mapped"]) == 15


# --------------------------------------------------------------------------- over BACnet, on loopback


def _loopback_site(source: str, tmp_path: Path, port: int) -> Path:
    """The site the loopback test runs: hand-written (``bacnet_site``, as tests/test_bacnet_loopback.py) or
    generated from the Brick model, with the same test options and the simulator's port."""
    from tests.test_bacnet_loopback import write_site

    if source == "hand-written":
        return write_site(tmp_path, port, 1)
    out = tmp_path / "brick-site.toml"
    r = _from_brick(BRICK_MODEL, out, "--bacnet", "--timezone", "America/Chicago", "--local-address", "127.0.0.1",
                    "--local-port", str(port + 1))
    assert r.exit_code == 0, r.output
    data = tomllib.loads(out.read_text())
    opts = data["adapter"]["options"]
    opts["devices"]["bms0"]["address"] = f"127.0.0.1:{port}"
    # the integration points the report lists as not in Brick, as write_site sets them
    opts.update(heartbeat_point="analog-value,1", heartbeat_interval_s=1.0, clock_point="characterstring-value,1",
                clock_wait_s=10.0, finished_point="binary-value,1", tick_ack_point="analog-value,2", timeout_s=1.0,
                retries=0)
    data["site"]["comfort_model"] = "iso"
    out.write_text(tomli_w.dumps(data))
    return out


@pytest.mark.slow
@pytest.mark.timeout(480)
@pytest.mark.parametrize("source", ["hand-written", "brick"])
def test_site_drives_bms_sim_over_bacnet(tmp_path, source):
    from tests.test_bacnet_loopback import Operator, _stop, free_udp_ports, start_daemon, start_sim, writable_points

    port = free_udp_ports(3)  # sim P; Regula P+1; operator P+2
    sim = start_sim(port, 1)
    site = _loopback_site(source, tmp_path, port)
    points = writable_points(site)
    assert len(points) == 45
    op = Operator(port + 2, port)
    daemon = start_daemon(tmp_path, site)
    try:
        op.wait_clock(datetime(2017, 1, 1, 1, 30), daemon, timeout=240)  # a loaded machine is slow to start
        held = [(z, o) for z, a, o in points if [i + 1 for i, v in enumerate(op.slots(a, o)) if v is not None] == [13]]
        assert len(held) == len(points), f"{len(held)}/{len(points)} points commanded at priority 13 only"
        daemon.send_signal(signal.SIGTERM)
        out, _ = daemon.communicate(timeout=60)
        assert daemon.returncode in (0, 143), out[-3000:]
        for z, a, o in points:
            assert op.slots(a, o)[12] is None, (z, o)
        assert op.slots(op.dev0, "analog-value,1")[12] is None  # heartbeat
    finally:
        op.close()
        _stop(daemon)
        _stop(sim)
    con = sqlite3.connect(tmp_path / "regula.db")
    zones = {z for (z,) in con.execute("select distinct zone_id from decisions where written=1")}
    assert zones == {z.id for z in load_site(site).zones} and len(zones) == 15
    n_ticks = con.execute("select count(*) from ticks").fetchone()[0]
    per_zone = dict(con.execute("select zone_id, count(*) from transitions group by zone_id").fetchall())
    # every zone logs the same transitions (the count itself depends on where SIGTERM fell, on either site file)
    assert n_ticks >= 10 and set(per_zone) == zones and len(set(per_zone.values())) == 1 and min(per_zone.values()) > 0
