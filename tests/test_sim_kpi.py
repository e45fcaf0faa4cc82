"""service.sim.kpi: the safe-airflow KPI judges the delivered (measured) airflow, not the command."""

from __future__ import annotations

from datetime import datetime

import numpy as np

from adapters.base import ZoneCommand
from service.control.report import TickReport, ZoneOutcome
from service.sim.kpi import AIRFLOW_TOL_REL, KpiAccumulator

FLOORS = {"a": 100.0, "b": 200.0, "c": 50.0}


def _report(flow_cfm, occupancy, *, valid=(True, True, True), commands=(100.0, 200.0, 50.0), clamps=((), (), ())):
    ids = list(FLOORS)
    outcomes = [ZoneOutcome(zone_id=z, valid=v, reason=None, source="rbc", written=v, clamps=c,
                            command=ZoneCommand(zone_id=z, zone_temp_setpoint_c=22.5, deadband_c=3.0,
                                                supply_airflow_setpoint_cfm=cmd))
               for z, v, cmd, c in zip(ids, valid, commands, clamps)]
    n = len(ids)
    return TickReport(tick_time=datetime(2017, 1, 23, 10), outcome="ok", duration_s=0.0, zone_ids=ids,
                      valid=np.array(valid), comfort_index=np.zeros(n), iso_pmv=np.zeros(n),
                      occupancy_people=np.array(occupancy, dtype=float), zone_air_temp_c=np.full(n, 21.5),
                      power_estimate_w=np.zeros(n), month=1, tick_hours=0.15, hvac_electricity_kwh=1.0,
                      hvac_gas_kwh=0.5, outcomes=outcomes, supply_airflow_cfm=np.array(flow_cfm, dtype=float))


def test_delivered_airflow_below_the_floor_counts_while_occupied():
    k = KpiAccumulator(3, FLOORS)
    # every command is at the floor (the guard's view: no violation), but zone b got 150 of its 200 cfm
    k.add(_report([100.0, 150.0, 80.0], [5, 5, 5]))
    # within the conversion tolerance below the floor: at the floor
    k.add(_report([100.0 * (1 - AIRFLOW_TOL_REL / 2), 200.0, 50.0], [5, 5, 5]))
    # zone c below its floor but empty: not a ventilation shortfall
    k.add(_report([100.0, 200.0, 10.0], [5, 5, 0]))
    # zone a below its floor but unread / degraded this tick: not judged
    k.add(_report([np.nan, 200.0, 50.0], [5, 5, 5], valid=(False, True, True)))
    # the air system off (no air at all) while occupied: counted apart
    k.add(_report([0.0, 0.0, 0.0], [5, 5, 5]))
    r = k.result()
    assert r["safe_airflow_violations"] == 1
    assert r["occupied_no_supply_air_zone_ticks"] == 3
    assert r["airflow_commands_below_floor"] == 0
    assert r["occupied_zone_ticks"] == 13


def test_commands_below_the_floor_and_guard_clamps_are_counted_apart():
    k = KpiAccumulator(3, FLOORS)
    k.add(_report([100.0, 200.0, 50.0], [5, 5, 5], commands=(90.0, 200.0, 50.0),
                  clamps=(("rate_limit:heating_setpoint_c",), (), ("airflow_floor", "deadband_min"))))
    k.add(_report([100.0, 200.0, 50.0], [5, 5, 5]))
    r = k.result()
    assert r["safe_airflow_violations"] == 0  # what was delivered met every floor
    assert r["airflow_commands_below_floor"] == 1
    assert r["guard_clamp_share"] == round(2 / 6, 5)
    assert r["guard_clamps_by_reason"] == {"rate_limit": 1, "airflow_floor": 1, "deadband_min": 1}
