"""The soak audit's expectation arithmetic (bench/soak_audit.py): what the store should hold,
from the schedule and the injected faults alone; then the comparison with what it holds."""

from __future__ import annotations

import dataclasses
import json
import logging
from datetime import datetime, timedelta

import pytest

from adapters.base import AdapterError, SiteReading, WriteResult, ZoneCommand, ZoneReading
from adapters.faults import FaultInjectingAdapter, FaultInjection
from bench.soak_audit import compare, expected, faults_from_events, replay_agrees, schedule
from service.control.readings import PLAUSIBLE
from service.console_out import JsonFormatter

T0 = datetime(2006, 1, 1)
P = timedelta(minutes=9)
ZONES = ["a", "b", "c"]


def _t(k: int) -> datetime:
    return T0 + k * P


def _ev(kind: str, k: int, zones=()) -> dict:
    return {"event": "fault_injected", "kind": kind, "tick_time": _t(k).isoformat(), "zones": list(zones)}


def test_schedule_counts_both_midnights():
    ticks = schedule(T0, 1, 9.0)
    assert len(ticks) == 161  # 00:00 ... 24:00, as the simulated building reads them
    assert ticks[0] == T0 and ticks[-1] == T0 + timedelta(days=1)


def test_no_faults_every_zone_every_step():
    ticks = [_t(k) for k in range(5)]
    exp_ticks, exp_tr, counts = expected(ticks, ZONES, faults_from_events([]))
    assert exp_ticks == set(ticks)
    assert len(exp_tr) == 3 * 4  # 4 steps per zone: the last tick completes but starts none
    assert counts == {"degraded_zone_readings": 0, "write_errors": 0}


def test_each_fault_removes_what_the_daemon_cannot_form():
    ticks = [_t(k) for k in range(10)]
    events = [
        _ev("read_timeout", 2),             # no tick 2: steps 1->2 and 2->3 gone for all 3 zones
        _ev("partial_read", 5, ["a"]),      # a invalid at 5: a's 4->5 and 5->6 gone
        _ev("jump", 7, ["b"]),              # b invalid at 7: b's 6->7 and 7->8 gone
        _ev("write_error", 8, ZONES),       # nothing in force at 8: 8->9 gone for all
        _ev("jump", 8, ["c"]),              # the same tick, again (the restarted run's replay): once
        _ev("jump", 8, ["c"]),
    ]
    exp_ticks, exp_tr, counts = expected(ticks, ZONES, faults_from_events(events))
    assert exp_ticks == set(ticks) - {_t(2)}
    assert len(exp_tr) == 3 * 9 - 3 * 2 - 2 - 2 - 3 - 1  # c's 7->8 falls to the jump at 8
    assert ("a", _t(4)) not in exp_tr and ("a", _t(5)) not in exp_tr and ("a", _t(3)) in exp_tr
    assert ("b", _t(6)) not in exp_tr and ("b", _t(7)) not in exp_tr
    assert not {(z, _t(8)) for z in ZONES} & exp_tr
    assert counts == {"degraded_zone_readings": 3, "write_errors": 3}


def _unusable(k: int, zones) -> dict:
    return {"event": "building_reading_unusable", "tick_time": _t(k).isoformat(), "zones": list(zones),
            "fields": dict.fromkeys(zones, "supply_air_temp_c")}


def test_the_buildings_own_unusable_reading_degrades_the_zone_like_a_dropped_one():
    ticks = [_t(k) for k in range(6)]
    events = [_unusable(2, ["a", "b"]), _ev("partial_read", 2, ["a"]),  # a: both at once, degraded once
              _unusable(4, ["c"]), _unusable(4, ["c"])]  # the restarted run's replay reports it again
    exp_ticks, exp_tr, counts = expected(ticks, ZONES, faults_from_events(events))
    assert exp_ticks == set(ticks)  # the tick is stored: only its unusable zones are degraded
    gone = {("a", _t(1)), ("a", _t(2)), ("b", _t(1)), ("b", _t(2)), ("c", _t(3)), ("c", _t(4))}
    assert exp_tr == {(z, _t(k)) for z in ZONES for k in range(5)} - gone
    assert counts == {"degraded_zone_readings": 3, "write_errors": 0}
    # Not an injected fault: the adapter's fault counts stay the faults'.
    assert faults_from_events(events).counts() == {"read_timeout": 0, "partial_read": 1, "jump": 0, "write_error": 0}


def test_a_jump_on_a_zones_first_valid_reading_is_not_degraded():
    # The validator compares with the last valid temperature: on the first there is none.
    ticks = [_t(k) for k in range(3)]
    _, exp_tr, counts = expected(ticks, ZONES, faults_from_events([_ev("jump", 0, ["a"])]))
    assert ("a", _t(0)) in exp_tr and counts["degraded_zone_readings"] == 0


def test_compare_lost_unexpected_duplicated():
    ticks = [_t(k) for k in range(4)]
    exp_ticks, exp_tr, _ = expected(ticks, ["a"], faults_from_events([]))
    stored_tr = [("a", _t(0)), ("a", _t(0)), ("a", _t(2)), ("a", _t(3))]  # 1 lost, 1 twice, 1 unexpected
    out = compare(exp_ticks, exp_tr, ticks[:3], stored_tr)
    assert out["ticks"] == {"expected": 4, "stored": 3, "lost": 1, "unexpected": 0, "duplicates": 0,
                            "lost_first": [_t(3).isoformat()], "unexpected_first": []}
    tr = out["transitions"]
    assert (tr["expected"], tr["stored"], tr["lost"], tr["unexpected"], tr["duplicates"]) == (3, 4, 1, 1, 1)
    assert tr["lost_first"] == [["a", _t(1).isoformat()]]
    assert tr["unexpected_first"] == [["a", _t(3).isoformat()]]
    assert tr["per_zone"] == {"a": {"expected": 3, "stored": 4, "lost": 1, "unexpected": 1}}


def test_replay_must_report_the_killed_runs_faults_again():
    killed = [_ev("jump", 1, ["a"]), _ev("read_timeout", 3)]
    assert replay_agrees(killed, killed + [_ev("write_error", 5, ZONES)])["disagreements"] == 0
    # The restarted run saw no jump at 1 and a timeout it should not have had at 2: two disagreements.
    assert replay_agrees(killed, [_ev("read_timeout", 2), _ev("read_timeout", 3)])["disagreements"] == 2


def test_replay_must_read_the_buildings_unusable_readings_again():
    # A replay that reproduces the building's trajectory reads the same unusable zones at the same
    # ticks; one that does not (a stored command not re-applied) reads others.
    killed = [_ev("jump", 1, ["a"]), _unusable(4, ["b", "c"])]
    same = replay_agrees(killed, killed + [_unusable(6, ["a"])])
    assert (same["disagreements"], same["building_disagreements"]) == (0, 0)
    assert same["killed_run_last_reported_tick"] == _t(4).isoformat()
    other = replay_agrees(killed, [_ev("jump", 1, ["a"]), _unusable(3, ["a"]), _unusable(4, ["b"])])
    assert (other["disagreements"], other["building_disagreements"]) == (0, 2)  # an extra at 3, c missing at 4


class _Building:
    """A building that reads the same every tick (the wrapper, not the building, is under test);
    ``supply_air_c`` overrides a zone's supply air temperature (the building's own bad reading)."""

    def __init__(self, supply_air_c: dict[str, float] | None = None):
        self.k = 0
        self.supply_air_c = supply_air_c or {}

    def read_zones(self) -> SiteReading:
        self.k += 1
        zones = {z: ZoneReading(z, 21.0, 40.0, 500.0, self.supply_air_c.get(z, 14.0), 3.0, 20.0, 24.0, 300.0)
                 for z in ZONES}
        return SiteReading(_t(self.k), -5.0, 70.0, zones)

    def write_setpoints(self, commands) -> WriteResult:
        return WriteResult(written=tuple(c.zone_id for c in commands))


def test_the_adapters_events_are_what_the_audit_reads(caplog):
    # Every read partial, every write rejected: the JSON lines the daemon logs give the audit
    # the tick, the zones and the adapter's own running count.
    adapter = FaultInjectingAdapter(_Building(), FaultInjection(seed=3, partial_read_prob=1.0, write_error_prob=1.0))
    with caplog.at_level(logging.WARNING, logger="adapters.faults"):
        for _ in range(2):
            reading = adapter.read_zones()
            with pytest.raises(AdapterError):
                adapter.write_setpoints([ZoneCommand(z, 22.0, 2.0, 400.0) for z in reading.zones])
    lines = [json.loads(JsonFormatter().format(r)) for r in caplog.records]
    assert [e["event"] for e in lines] == ["fault_injected"] * 4
    assert lines[-1]["injected"] == {"read_timeout": 0, "partial_read": 2, "jump": 0, "write_error": 2}
    f = faults_from_events(lines)
    assert set(f.dropped) == set(f.write_error) == {_t(1), _t(2)}
    for t in (_t(1), _t(2)):  # 3 zones: one dropped (len // 5, at least 1), the other two commanded
        assert len(f.dropped[t]) == 1 and f.write_error[t] == set(ZONES) - f.dropped[t]


def test_the_adapter_reports_the_buildings_own_unusable_readings_before_any_fault(caplog):
    # a's supply air above the published range, b's NaN; every read partial. The report is of the
    # raw reading: a dropped zone is still listed, a valid one never.
    hot = PLAUSIBLE["supply_air_temp_c"][1] + 10.0
    adapter = FaultInjectingAdapter(_Building({"a": hot, "b": float("nan")}),
                                    FaultInjection(seed=3, partial_read_prob=1.0))
    with caplog.at_level(logging.WARNING, logger="adapters.faults"):
        adapter.read_zones()
        adapter.read_zones()
    lines = [json.loads(JsonFormatter().format(r)) for r in caplog.records]
    unusable = [e for e in lines if e["event"] == "building_reading_unusable"]
    assert [e["tick_time"] for e in unusable] == [_t(1).isoformat(), _t(2).isoformat()]
    assert all(e["zones"] == ["a", "b"] and e["fields"] == {"a": "supply_air_temp_c", "b": "supply_air_temp_c"}
               for e in unusable)
    assert adapter.injected["partial_read"] == 2 and adapter.building_unusable_ticks == 2
    f = faults_from_events(lines)
    assert f.building == {_t(1): {"a", "b"}, _t(2): {"a", "b"}}
    # Inside the range (the reference model's 100-130 degC at a low VAV minimum): nothing reported.
    caplog.clear()
    quiet = FaultInjectingAdapter(_Building({"a": PLAUSIBLE["supply_air_temp_c"][1] - 20.0}), FaultInjection(seed=3))
    with caplog.at_level(logging.WARNING, logger="adapters.faults"):
        quiet.read_zones()
    assert not caplog.records and quiet.building_unusable_ticks == 0


def test_an_unusable_outdoor_reading_makes_every_zone_unusable_and_a_missing_zone_is_listed():
    from adapters.faults import building_unusable

    zones = {z: ZoneReading(z, 21.0, 40.0, 500.0, 14.0, 3.0, 20.0, 24.0, 300.0) for z in ("a", "b")}
    assert building_unusable(SiteReading(_t(0), -5.0, 70.0, zones)) == {}
    assert building_unusable(SiteReading(_t(0), float("nan"), 70.0, zones)) == {"a": "outdoor", "b": "outdoor"}
    lost = SiteReading(_t(0), -5.0, 70.0, {"a": zones["a"]}, zone_errors={"c": "timeout"})
    assert building_unusable(lost) == {"c": "missing"}
    low_rh = SiteReading(_t(0), -5.0, 70.0, {"a": dataclasses.replace(zones["a"], zone_rh_pct=-1.0)})
    assert building_unusable(low_rh) == {"a": "zone_rh_pct"}
