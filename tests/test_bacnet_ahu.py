"""Air handlers over BACnet/IP on loopback: `bms-sim`'s AHU objects and the adapter's AHU discipline.

1. The adapter in-process against bms-sim: AHU readings (and a missing / a mis-scaled point degrading
   that AHU only), the SAT written at priority 13 and nowhere else, deadband, outranked by an operator's
   priority 8 (not written, our slot left alone), relinquish back to the AHU's own schedule (12.8 degC).
2. The daemon with the g36 rule on bms-sim (separate processes): it writes every AHU's SAT at 13; an
   operator's priority 8 outranks it (logged once, with the AHU and the priority; not fought); released,
   the daemon writes again; SIGTERM relinquishes and the AV falls back to its relinquish default; a
   second daemon killed with SIGKILL leaves its slots to the BMS watchdog, which clears them.

Both run against one simulator (its start, EnergyPlus sizing and warm-up, is most of the wall time).
Everything waits on conditions with deadlines (no fixed sleeps to let things happen).
"""

from __future__ import annotations

import re
import signal
import threading
import time
import tomllib
from datetime import datetime, timedelta
from pathlib import Path

import pytest
import tomli_w

from adapters.bacnet.client import priority_slots
from tests.test_bacnet_loopback import Operator, _stop, free_udp_ports, start_daemon, start_sim, write_site

AHU_IDS = ("vav_1", "vav_2", "vav_3")
OWN_SCHEDULE_SAT_C = 12.8  # Seasonal-Reset-Supply-Air-Temp-Sch of the reference model


def ahu_points(site_path: Path) -> dict[str, tuple[str, str]]:
    """AHU id -> (device address, its commandable SAT setpoint object) from a site file."""
    data = tomllib.loads(site_path.read_text())
    devs = data["adapter"]["options"]["devices"]
    return {a["id"]: (devs[a["points"]["device"]]["address"], a["points"]["sat_setpoint"]) for a in data["ahus"]}


def _patiently(request, what: str, patience_s: float = 60.0):
    """A request's result; a timeout is retried (a simulator stepping EnergyPlus on a loaded machine can
    be seconds late; reads and these writes are idempotent), any other error fails."""
    deadline = time.monotonic() + patience_s
    while True:
        r = request()
        if r.ok:
            return r.value
        if r.kind != "timeout" or time.monotonic() > deadline:
            pytest.fail(f"{what}: {r.describe()}")


def read(op, addr: str, obj: str, prop: str = "present-value"):
    c = getattr(op, "c", op)  # an Operator or a BACnetClient
    return _patiently(lambda: c.read_sync(addr, obj, prop, timeout_s=5.0), f"{prop} of {obj}@{addr}")


def write(op, addr: str, obj: str, value: float | None, priority: int) -> None:
    c = getattr(op, "c", op)
    _patiently(lambda: c.write_sync(addr, obj, value, priority, timeout_s=5.0), f"write {value} @{priority} to {obj}")


def sim_clock(op) -> datetime:
    return datetime.fromisoformat(read(op, op.dev0, "characterstring-value,1"))


def active(slots: list) -> list[int]:
    return [i + 1 for i, v in enumerate(slots) if v is not None]


def wait_for(cond, what: str, timeout: float, proc=None, every: float = 0.1, log=None):
    """Poll ``cond()`` until it returns something truthy (returned), or fail after ``timeout`` s (with the
    tail of ``log``, a :class:`LogTail`)."""
    deadline = time.monotonic() + timeout
    while True:
        got = cond()
        if got:
            return got
        tail = f"\n{log.text[-4000:]}" if log is not None else ""
        if proc is not None and proc.poll() is not None:
            pytest.fail(f"process exited ({proc.returncode}) while waiting for {what}{tail}")
        if time.monotonic() > deadline:
            pytest.fail(f"timed out after {timeout:.0f} s waiting for {what}{tail}")
        time.sleep(every)


class _Operator(Operator):
    """The loopback tests' operator workstation, patient with a loaded machine at its start."""

    def __init__(self, port: int, sim_port: int):
        from adapters.bacnet.client import BACnetClient

        self.c = BACnetClient("127.0.0.1", port, 4194000, "operator", start_timeout_s=120)
        self.dev0 = f"127.0.0.1:{sim_port}"


class LogTail:
    """The daemon's combined output, read on a thread so it can be searched while the process runs."""

    def __init__(self, proc):
        self.proc, self.lines, self._lock = proc, [], threading.Lock()
        self._t = threading.Thread(target=self._read, daemon=True)
        self._t.start()

    def _read(self):
        for line in self.proc.stdout:
            with self._lock:
                self.lines.append(line)

    @property
    def text(self) -> str:
        with self._lock:
            return "".join(self.lines)

    def count(self, s: str) -> int:
        return self.text.count(s)

    def join(self, timeout: float = 30) -> str:
        self._t.join(timeout)
        return self.text


# 15 s: a loaded machine can hold a live daemon's heartbeat back for several seconds (its writes queue
# behind a tick's reads), and a watchdog that trips on a live daemon would clear what this test checks.
WATCHDOG_INTERVALS, WATCHDOG_INTERVAL_S = 15, 1.0


@pytest.fixture(scope="module")
def bms():
    """One bms-sim (with the BMS heartbeat watchdog) for the module: (its port, its output so far)."""
    port = free_udp_ports(3)  # sim P; Regula P+1; operator P+2
    sim = start_sim(port, 1, "--watchdog-intervals", str(WATCHDOG_INTERVALS),
                    "--watchdog-interval-s", str(WATCHDOG_INTERVAL_S))
    out = LogTail(sim)
    try:
        yield port, out
    finally:
        _stop(sim)


# --------------------------------------------------------------------------- the adapter, in-process


def test_adapter_reads_writes_and_relinquishes_ahu_points(bms):
    from adapters.bacnet import BACnetAdapter
    from adapters.base import AhuCommand
    from service.control.g36 import validate_ahu
    from service.sim.bms_sim import bacnet_site
    from service.site import load_site, parse_site
    from tests.conftest import EXAMPLE_SITE

    port, _sim_out = bms
    base = load_site(EXAMPLE_SITE)
    data = bacnet_site(base, port=port, devices=1, local_port=port + 1, timeout_s=5.0, retries=1,
                       clock_point=None, finished_point=None, heartbeat_interval_s=0.5)
    # vav_2's measured SAT is not on the device; vav_3's is mis-scaled (a raw count taken for degC)
    data["ahus"][1]["points"]["supply_air_temp_c"] = "analog-input,9999"
    data["ahus"][2]["points"]["supply_air_temp_c"] = {"object": data["ahus"][2]["points"]["supply_air_temp_c"],
                                                      "scale": 100.0}
    site = parse_site(data)
    adapter = BACnetAdapter(site)
    addr, sat_obj = f"127.0.0.1:{port}", data["ahus"][0]["points"]["sat_setpoint"]
    c = adapter.client

    def slots():
        return priority_slots(read(c, addr, sat_obj, "priority-array"))

    try:
        r = adapter.read_zones()
        tick = timedelta(minutes=9)
        a1 = r.ahus["vav_1"]
        assert a1.sat_setpoint_c == pytest.approx(OWN_SCHEDULE_SAT_C) and 5 < a1.supply_air_temp_c < 40
        assert a1.mixed_air_temp_c is not None and a1.outdoor_air_temp_c == pytest.approx(r.outdoor_air_temp_c, abs=1.5)
        assert a1.fan_power_w is not None and a1.supply_airflow_cfm is not None
        assert validate_ahu(a1, r.timestamp, tick) is None
        # the missing point degrades vav_2 with the point and the BACnet error; its zones read as ever
        assert "vav_2" not in r.ahus
        why = validate_ahu(None, r.timestamp, tick, r.ahu_errors["vav_2"])
        assert why.startswith("missing:supply_air_temp_c: analog-input,9999") and "unknown-object" in why, why
        assert all(z in r.zones for z in site.ahu("vav_2").zones)
        # a physically impossible value (1280 degC) degrades vav_3 in the loop's check
        assert validate_ahu(r.ahus["vav_3"], r.timestamp, tick) == "impossible:supply_air_temp_c"

        w = adapter.write_ahus([AhuCommand("vav_1", 16.0), AhuCommand("nope", 15.0)])
        assert w.written == ("vav_1",) and w.failed == {"nope": "unknown ahu id"}
        s = slots()
        assert active(s) == [13] and s[12] == pytest.approx(16.0)
        assert read(c, addr, sat_obj) == pytest.approx(16.0)
        n = adapter.stats.writes
        adapter.read_zones()
        assert adapter.write_ahus([AhuCommand("vav_1", 16.02)]).written == ("vav_1",)  # within the deadband
        assert adapter.stats.writes == n

        # an operator at priority 8: outranked, nothing written, our slot left as it is
        write(c, addr, sat_obj, 20.0, 8)
        adapter.read_zones()
        w = adapter.write_ahus([AhuCommand("vav_1", 17.0)])
        assert w.written == () and w.outranked["vav_1"].startswith("sat_setpoint held at priority 8"), w
        s = slots()
        assert s[7] == pytest.approx(20.0) and s[12] == pytest.approx(16.0)
        write(c, addr, sat_obj, None, 8)
        adapter.read_zones()
        assert adapter.write_ahus([AhuCommand("vav_1", 17.0)]).written == ("vav_1",)
        assert slots()[12] == pytest.approx(17.0)

        # relinquish: back to the AHU's own schedule
        adapter.relinquish_ahus(["vav_1"])
        assert active(slots()) == []
        assert read(c, addr, sat_obj, "relinquish-default") == pytest.approx(OWN_SCHEDULE_SAT_C)
        assert read(c, addr, sat_obj) == pytest.approx(OWN_SCHEDULE_SAT_C)
        with pytest.raises(Exception, match="unknown ahu id"):
            adapter.relinquish_ahus(["nope"])
        # relinquish of everything (the daemon's shutdown) and close() hand the AHUs back too
        adapter.write_ahus([AhuCommand("vav_1", 15.0)])
        assert active(slots()) == [13]
        adapter.relinquish(None)
        assert active(slots()) == []
        adapter.write_ahus([AhuCommand("vav_1", 15.0)])
        assert active(slots()) == [13]
    finally:
        adapter.close()
    reader = _Operator(port + 2, port)
    try:
        assert active(priority_slots(read(reader, addr, sat_obj, "priority-array"))) == []
    finally:
        reader.close()


def test_point_map_refuses_an_ahu_without_its_sat_points():
    from adapters.bacnet import BACnetOptions, load_point_map
    from service.site import load_site
    from tests.conftest import REPO

    site = load_site(REPO / "sites" / "medium-office-bacnet.toml")
    data = site.model_dump(mode="json")
    del data["ahus"][0]["points"]["supply_air_temp_c"]
    data["ahus"][1]["points"]["sat_temp"] = "analog-input,1"
    from service.site import parse_site

    bad = parse_site(data)
    with pytest.raises(ValueError) as e:
        load_point_map(bad, BACnetOptions.parse(bad.adapter.options))
    msg = str(e.value)
    assert "ahus.vav_1.points: no supply_air_temp_c point" in msg
    assert "ahus.vav_2.points: unknown AHU point 'sat_temp'" in msg


# --------------------------------------------------------------------------- the daemon with g36


@pytest.mark.timeout(900)  # a minute or two on an idle machine; the limit is for a loaded one
def test_daemon_g36_writes_ahus_yields_to_an_operator_and_hands_back(tmp_path, bms):
    port, sim_out = bms
    site = write_site(tmp_path, port, 1)
    data = tomllib.loads(site.read_text())
    data["site"]["fallback_controller"] = "g36"  # the daemon's rule: zones and AHU supply air
    # A loaded machine: the simulator answers nothing while it steps EnergyPlus (seconds, then)
    data["adapter"]["options"].update(timeout_s=5.0, retries=1, clock_wait_s=60.0)
    site.write_text(tomli_w.dumps(data))
    ahus = ahu_points(site)
    assert sorted(ahus) == list(AHU_IDS)
    op = _Operator(port + 2, port)
    d1 = d2 = None

    def slots(aid):
        return priority_slots(read(op, *ahus[aid], "priority-array"))

    def all_held():
        return all(active(slots(a)) == [13] for a in AHU_IDS)

    try:
        (tmp_path / "d1").mkdir()
        d1 = start_daemon(tmp_path / "d1", site)
        log1 = LogTail(d1)
        # 1. g36 writes each AHU's SAT at priority 13 and nowhere else, within the AHU's bounds
        wait_for(all_held, "every AHU's SAT commanded at 13", 400, d1, log=log1)
        for a in AHU_IDS:
            assert 12.8 - 1e-6 <= slots(a)[12] <= 35.0 + 1e-6, (a, slots(a))

        # 2. an operator's priority 8 outranks it: seen, logged once, not fought
        addr, obj = ahus["vav_1"]
        write(op, addr, obj, 20.0, 8)
        line = "ahu vav_1 outranked: held at priority 8 (Regula writes at 13)"
        wait_for(lambda: log1.count(line), "the outranked line", 180, d1, log=log1)
        ours = slots("vav_1")[12]  # after the daemon saw priority 8 (a write in flight may have landed before)
        assert ours is not None
        t = sim_clock(op)
        wait_for(lambda: sim_clock(op) >= t + timedelta(minutes=27), "three more ticks outranked", 240, d1)
        s = slots("vav_1")
        assert s[7] == pytest.approx(20.0) and s[12] == ours, (s, sim_out.text[-2000:])  # untouched while outranked
        assert read(op, addr, obj) == pytest.approx(20.0)
        assert log1.count(line) == 1, log1.text[-3000:]  # once per change, not once per tick
        # the other AHUs carry on
        assert all(active(slots(a)) == [13] for a in ("vav_2", "vav_3"))

        # 3. released: the daemon writes again, and says so once
        write(op, addr, obj, None, 8)
        back = "ahu vav_1 no longer outranked (was held at priority 8)"
        wait_for(lambda: log1.count(back), "the released line", 180, d1, log=log1)
        assert active(slots("vav_1")) == [13]

        # 4. SIGTERM: every AHU slot relinquished; the AV falls back to the AHU's own schedule
        d1.send_signal(signal.SIGTERM)
        d1.wait(180)
        out1 = log1.join()
        assert d1.returncode in (0, 143), out1[-3000:]
        for a in AHU_IDS:
            assert active(slots(a)) == [], (a, slots(a))
            a_addr, a_obj = ahus[a]
            assert read(op, a_addr, a_obj, "relinquish-default") == pytest.approx(OWN_SCHEDULE_SAT_C)
            assert read(op, a_addr, a_obj) == pytest.approx(OWN_SCHEDULE_SAT_C)
        assert out1.count("shutdown: relinquished priority 13 on 3 AHUs (vav_1, vav_2, vav_3)") == 1, out1[-3000:]
        assert out1.count(back) == 1

        # 5. a second daemon killed with SIGKILL cannot relinquish: the BMS watchdog clears its AHU slots
        (tmp_path / "d2").mkdir()
        d2 = start_daemon(tmp_path / "d2", site)
        log2 = LogTail(d2)
        wait_for(all_held, "the second daemon's SAT commands at 13", 400, d2, log=log2)
        d2.send_signal(signal.SIGKILL)
        d2.wait(10)
        t_kill = time.monotonic()
        wait_for(lambda: all(active(slots(a)) == [] for a in AHU_IDS), "the watchdog to clear the AHU slots",
                 WATCHDOG_INTERVALS * WATCHDOG_INTERVAL_S + 30)
        waited = time.monotonic() - t_kill
        assert waited >= WATCHDOG_INTERVALS * WATCHDOG_INTERVAL_S - 1.5, waited  # not before its timeout
        for a in AHU_IDS:
            assert read(op, *ahus[a]) == pytest.approx(OWN_SCHEDULE_SAT_C)
        # the watchdog supervises the 45 zone points and the 3 AHU SAT setpoints
        trips = wait_for(lambda: [int(n) for n in re.findall(r"cleared priority 13 on (\d+) of 48 supervised points",
                                                             sim_out.text) if int(n) >= len(AHU_IDS)],
                         "the watchdog's log line", 30)
        assert trips, sim_out.text[-3000:]
        log2.join()
    finally:
        op.close()
        for d in (d1, d2):
            if d is not None:
                _stop(d)


def test_ahu_outrank_log_once_per_change(caplog):
    """The actuator's AHU log: one line when an AHU becomes outranked (with the holding priority), none
    while it stays so, one when it is written again; the shutdown line names the AHUs."""
    import logging

    from service.control.write_log import OutrankLog, log_relinquish

    lg = OutrankLog("ahu")
    with caplog.at_level(logging.WARNING, logger="service.loop"):
        for _ in range(3):
            lg.update((), {"vav_1": "sat_setpoint held at priority 8 (20)"}, 13)
        lg.update(("vav_2",), {"vav_1": "sat_setpoint held at priority 8 (20.5)"}, 13)
        lg.update(("vav_1",), {}, 13)
        log_relinquish(["vav_2", "vav_1"], 13, "shutdown", {}, "AHUs")
    msgs = [r.getMessage() for r in caplog.records]
    assert msgs[0].startswith("ahu vav_1 outranked: held at priority 8 (Regula writes at 13)")
    assert msgs[1] == "ahu vav_1 no longer outranked (was held at priority 8): written again (Regula writes at 13)"
    assert msgs[2] == "shutdown: relinquished priority 13 on 2 AHUs (vav_1, vav_2)"
    assert len(msgs) == 3
