"""AHU supply-air temperature on the real EnergyPlus medium office (one simulated day, ~10 s)."""

from __future__ import annotations

import math
from pathlib import Path

import pytest

pytest.importorskip("pyenergyplus")

from adapters.base import AdapterError, AhuAdapter, AhuCommand  # noqa: E402
from adapters.energyplus import EnergyPlusBuilding, _convert_to_epjson, EnergyPlusOptions  # noqa: E402
from adapters.energyplus.ahu import discover_air_loops  # noqa: E402
from service.site import load_site, parse_site  # noqa: E402

SITE_FILE = Path(__file__).resolve().parents[1] / "sites" / "medium-office-chicago.toml"
WRITE_TICK = 66  # Wednesday Jan 4, 09:54: fans on
RELINQUISH_TICK = 80  # 12:00


def _site(ahus=None, **options):
    data = load_site(SITE_FILE).model_dump(mode="python")
    data["adapter"]["options"].update({"days": 1, "start_month": 1, "start_day": 4, **options})
    if ahus is not None:
        data["ahus"] = ahus
    return parse_site(data)


def test_air_loops_of_the_model(tmp_path):
    loops = discover_air_loops(_convert_to_epjson(EnergyPlusOptions().model_path(), tmp_path))
    assert sorted(m.loop for m in loops.values()) == ["VAV_1", "VAV_2", "VAV_3"]
    m = loops["VAV_2"]
    assert m.own_schedule == "Seasonal-Reset-Supply-Air-Temp-Sch" and m.schedule_type == "Schedule:Compact"
    assert m.supply_outlet_node == "VAV_2 Supply Equipment Outlet Node"
    assert m.mixed_air_node and m.outdoor_air_node and m.fan == "VAV_2_Fan"
    assert sorted(m.zones) == ["Core_mid"] + [f"Perimeter_mid_ZN_{k}" for k in range(1, 5)]


@pytest.fixture(scope="module")
def day():
    b = EnergyPlusBuilding(_site())
    readings = []
    try:
        assert isinstance(b, AhuAdapter)
        for k in range(RELINQUISH_TICK + 6):
            readings.append(b.read_zones())
            if k == WRITE_TICK:
                res = b.write_ahus([AhuCommand("vav_1", 16.0), AhuCommand("nope", 15.0),
                                    AhuCommand("vav_2", math.nan)])
                assert res.written == ("vav_1",)
                assert set(res.failed) == {"nope", "vav_2"}
            if k == RELINQUISH_TICK:
                b.relinquish_ahus(["vav_1"])
        with pytest.raises(AdapterError, match="unknown ahu"):
            b.relinquish_ahus(["nope"])
        # relinquish() of every zone hands the AHUs back as well (SIGTERM path).
        b.write_ahus([AhuCommand("vav_3", 17.0)])
        readings.append(b.read_zones())
        b.relinquish()
        readings.append(b.read_zones())
    finally:
        b.close()
    return readings


def test_every_ahu_reads_finite_points(day):
    r = day[WRITE_TICK]
    assert set(r.ahus) == {"vav_1", "vav_2", "vav_3"}
    for a in r.ahus.values():
        for v in (a.sat_setpoint_c, a.supply_air_temp_c, a.mixed_air_temp_c, a.outdoor_air_temp_c,
                  a.fan_power_w, a.supply_airflow_cfm):
            assert v is not None and math.isfinite(v)
        assert a.sat_setpoint_c == pytest.approx(12.8)  # the model's own schedule
        assert a.supply_air_temp_c == pytest.approx(12.8, abs=0.05)
        assert a.fan_power_w > 100 and a.supply_airflow_cfm > 1000  # fans on at 09:54
    # The outdoor-air inlet node carries the site's outdoor air temperature.
    assert r.ahus["vav_1"].outdoor_air_temp_c == pytest.approx(r.outdoor_air_temp_c, abs=0.01)


def test_a_written_sat_is_measured_within_one_tick_and_relinquish_restores_the_schedule(day):
    after = day[WRITE_TICK + 1].ahus
    assert after["vav_1"].sat_setpoint_c == pytest.approx(16.0)
    assert after["vav_1"].supply_air_temp_c == pytest.approx(16.0, abs=0.1)
    # The other loops keep their own schedule: one SAT per loop.
    for other in ("vav_2", "vav_3"):
        assert after[other].sat_setpoint_c == pytest.approx(12.8)
        assert after[other].supply_air_temp_c == pytest.approx(12.8, abs=0.05)
    for k in range(WRITE_TICK + 1, RELINQUISH_TICK + 1):
        assert day[k].ahus["vav_1"].supply_air_temp_c == pytest.approx(16.0, abs=0.1)
    back = day[RELINQUISH_TICK + 1].ahus["vav_1"]
    assert back.sat_setpoint_c == pytest.approx(12.8)
    assert back.supply_air_temp_c == pytest.approx(12.8, abs=0.1)


def test_relinquish_all_zones_hands_the_ahus_back(day):
    assert day[-2].ahus["vav_3"].sat_setpoint_c == pytest.approx(17.0)
    assert day[-1].ahus["vav_3"].sat_setpoint_c == pytest.approx(12.8)


def test_bad_ahu_points_are_refused_before_running():
    zones5 = ["core_bot", "perim_bot_1"]
    with pytest.raises(ValueError, match="'VAV_9' is not an air loop .* valid air loops: VAV_1, VAV_2, VAV_3"):
        EnergyPlusBuilding(_site([{"id": "x", "zones": zones5, "points": {"air_loop": "VAV_9"}}]))
    with pytest.raises(ValueError, match="points.air_loop must name"):
        EnergyPlusBuilding(_site([{"id": "x", "zones": zones5, "points": {}}]))
    with pytest.raises(ValueError, match=r"air loop 'VAV_2' does not serve \['Core_bottom'"):
        EnergyPlusBuilding(_site([{"id": "x", "zones": zones5, "points": {"air_loop": "VAV_2"}}]))
    with pytest.raises(ValueError, match="both name air loop 'VAV_1'"):
        EnergyPlusBuilding(_site([{"id": "x", "zones": ["core_bot"], "points": {"air_loop": "VAV_1"}},
                                  {"id": "y", "zones": ["perim_bot_1"], "points": {"air_loop": "VAV_1"}}]))
