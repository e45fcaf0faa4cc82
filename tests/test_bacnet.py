"""BACnet adapter without a network: options, the point map (TOML and CSV), units."""

from __future__ import annotations

import pytest

from adapters.bacnet import BACnetOptions, PointSpec, load_point_map
from service.sim.bms_sim import bacnet_site
from service.site import load_site, parse_site
from tests.conftest import EXAMPLE_SITE

BACNET_SITE = EXAMPLE_SITE.parent / "medium-office-bacnet.toml"


@pytest.fixture(scope="module")
def base():
    return load_site(EXAMPLE_SITE)


def _map(site):
    return load_point_map(site, BACnetOptions.parse(site.adapter.options))


def test_example_site_point_map():
    site = load_site(BACNET_SITE)
    pm = _map(site)
    assert set(pm.zones) == set(site.zone_ids)
    assert pm.devices["bms0"].address == "127.0.0.1:47808"
    core = pm.zones["core_bot"]
    assert core["zone_air_temp_c"][1].object == "analog-input,101"
    assert core["heating_setpoint"][1].object == "analog-value,101"
    assert {"outdoor_air_temp_c", "outdoor_rh_pct", "hvac_electricity_kwh"} <= set(pm.site)
    assert pm.heartbeat is not None and pm.clock is not None
    opts = BACnetOptions.parse(site.adapter.options)
    assert opts.priority == 13 and opts.local_port != 47808  # never the device's port


@pytest.mark.parametrize("bad, needle", [
    ({"priority": 8}, "priority"),
    ({"priority": 17}, "priority"),
    ({"no_such_option": 1}, "no_such_option"),
    ({"devices": {"a": {"address": "10.0.0.1"}}}, "HOST:PORT"),
    ({"site_points": {"wind_speed": "analog-input,1"}}, "wind_speed"),
    ({"heartbeat_point": "analog-thing,1"}, "unknown object type"),
])
def test_bad_options_are_named(bad, needle):
    with pytest.raises(ValueError, match=needle):
        BACnetOptions.parse(bad)


def test_bad_points_are_named(base):
    data = bacnet_site(base, port=47000)
    data["zones"][0]["points"]["zone_air_temp_c"] = {"object": "analog-input,101", "units": "furlongs"}
    data["zones"][1]["points"]["fan_speed"] = "analog-input,5"
    data["zones"][2]["points"]["supply_airflow_cfm"] = {"object": "analog-input,303", "units": "degF"}
    data["zones"][3]["points"]["device"] = "nowhere"
    with pytest.raises(ValueError) as exc:
        _map(parse_site(data))
    msg = str(exc.value)
    assert "furlongs" in msg and "fan_speed" in msg and "not a airflow" in msg and "nowhere" in msg


def test_units_round_trip():
    f = PointSpec.model_validate({"object": "analog-value,1", "units": "degF"})
    assert f.to_regula(68.0) == pytest.approx(20.0)
    assert f.from_regula(20.0) == pytest.approx(68.0)
    ls = PointSpec.model_validate({"object_type": "analog-input", "object_instance": 3, "units": "L/s", "scale": 0.1})
    assert ls.object == "analog-input,3"
    assert ls.to_regula(1000.0) == pytest.approx(100 * 2.118880003)
    assert ls.from_regula(ls.to_regula(1234.0)) == pytest.approx(1234.0)


def test_csv_point_list(base, tmp_path):
    rows = ["zone_id,point,device_address,device_instance,object_type,object_instance,units,scale,offset"]
    for i, z in enumerate(base.zones):
        n = 100 * (i + 1)
        rows.append(f"{z.id},zone_air_temp_c,127.0.0.1:47001,7,analog-input,{n + 1},degF,,")
        rows.append(f"{z.id},heating_setpoint,127.0.0.1:47001,7,analog-value,{n + 1},,,")
    rows.append("site,outdoor_air_temp_c,127.0.0.1:47001,7,analog-input,1,,1.0,0.5")
    for k, a in enumerate(base.ahus):  # an AHU's rows carry its id in zone_id
        n = 10000 + 100 * (k + 1)
        rows.append(f"{a.id},supply_air_temp_c,127.0.0.1:47001,7,analog-input,{n + 2},,,")
        rows.append(f"{a.id},sat_setpoint,127.0.0.1:47001,7,analog-value,{n + 1},degF,,")
    csv_path = tmp_path / "points.csv"
    csv_path.write_text("\n".join(rows) + "\n")
    data = bacnet_site(base, port=47000)
    for z in data["zones"] + data["ahus"]:
        z["points"] = {}
    data["adapter"]["options"] = {"point_list": str(csv_path), "local_port": 47002}
    pm = _map(parse_site(data))
    assert pm.devices["127.0.0.1:47001"].instance == 7
    spec = pm.zones["core_bot"]["zone_air_temp_c"][1]
    assert spec.units == "degF" and spec.object == "analog-input,101"
    assert pm.site["outdoor_air_temp_c"][1].offset == 0.5
    sat = pm.ahus["vav_2"]["sat_setpoint"][1]
    assert sat.object == "analog-value,10201" and sat.units == "degF"
    assert pm.ahus["vav_3"]["supply_air_temp_c"][1].object == "analog-input,10302"
    # the same point twice is an error, naming the line
    csv_path.write_text("\n".join(rows + [rows[1]]) + "\n")
    with pytest.raises(ValueError, match="defined twice"):
        _map(parse_site(data))
