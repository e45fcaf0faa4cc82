"""The BMS-side heartbeat watchdog of ``regula bms-sim``: the daemon is killed with SIGKILL (no
relinquish, the heartbeat freezes), and the watchdog clears priority 13 on every supervised point
after its timeout, and not before; operator slots above are untouched. Same loopback machinery as
tests/test_bacnet_loopback.py (separate processes, own UDP ports)."""

from __future__ import annotations

import signal
import time
from datetime import datetime, timedelta

from service.site import load_site
from tests.test_bacnet_loopback import Operator, _stop, free_udp_ports, start_daemon, start_sim, write_site, writable_points

INTERVALS, INTERVAL_S = 3, 1.0  # the site's heartbeat_interval_s is 1 s (write_site)


def test_watchdog_clears_priority_13_after_sigkill(tmp_path):
    port = free_udp_ports(3)
    sim = start_sim(port, 1, "--watchdog-intervals", str(INTERVALS), "--watchdog-interval-s", str(INTERVAL_S))
    site = write_site(tmp_path, port, 1)
    points = writable_points(site)
    op = Operator(port + 2, port)
    daemon = start_daemon(tmp_path, site)
    try:
        op.wait_clock(datetime(2017, 1, 1, 0, 45), daemon)
        assert sum(op.slots(a, o)[12] is not None for _z, a, o in points) == len(points)
        # an operator holds one zone at priority 8 for a while, then releases it: the daemon's log
        # says so once each way (checked below)
        ozid, oaddr, oobj = points[0]
        assert op.c.write_sync(oaddr, oobj, 30.0, 8).ok
        op.wait_clock(op.clock() + timedelta(minutes=36), daemon)
        assert op.c.write_sync(oaddr, oobj, None, 8).ok
        op.wait_clock(op.clock() + timedelta(minutes=36), daemon)
        # an operator's command at 8 on another zone: the watchdog must leave it alone
        zid, addr, obj = next(p for p in points if p[0] != ozid)
        assert op.c.write_sync(addr, obj, 23.5, 8).ok
        hb_before = op.c.read_sync(op.dev0, "analog-value,1").value
        daemon.send_signal(signal.SIGKILL)
        daemon.wait(10)
        daemon_out = daemon.stdout.read()
        t_kill = time.monotonic()
        # the heartbeat is frozen and the slots are still held: the daemon could not relinquish
        held = [op.slots(a, o)[12] is not None for _z, a, o in points[:6]]
        if time.monotonic() - t_kill < INTERVALS * INTERVAL_S:  # read before the timeout could pass
            assert all(held), held
        time.sleep(1.5)
        assert op.c.read_sync(op.dev0, "analog-value,1").value in (hb_before, hb_before + 1)
        # cleared after the timeout (N scans; one more scan and some slack for a loaded machine)
        deadline = t_kill + INTERVALS * INTERVAL_S + 15
        while time.monotonic() < deadline:
            left = [(z, o) for z, a, o in points if op.slots(a, o)[12] is not None]
            if not left:
                break
            time.sleep(0.5)
        waited = time.monotonic() - t_kill
        assert not left, f"{len(left)} points still held at 13 {waited:.1f} s after SIGKILL: {left[:5]}"
        assert waited >= INTERVALS * INTERVAL_S - 1.0, waited  # not before the timeout
        slots = op.slots(addr, obj)
        assert slots[7] == 23.5 and slots[12] is None  # the operator's slot stays
        assert op.c.write_sync(addr, obj, None, 8).ok
    finally:
        op.close()
        _stop(daemon)
        out = _stop(sim)
    assert "watchdog: heartbeat unchanged" in out, out[-3000:]
    # every zone's commandable points and each AHU's SAT setpoint: the site's rule is G36 (it declares
    # AHUs), which writes the supply air too
    n_ahus = len(load_site(site).ahus)
    assert n_ahus == 3 and load_site(site).site.fallback_controller == "g36"
    n = len(points) + n_ahus
    assert f"cleared priority 13 on {n} of {n} supervised points" in out, out[-3000:]
    # the daemon logged the outranked zone once, with the priority holding it, and its release once
    assert daemon_out.count(f"zone {ozid} outranked: held at priority 8 (Regula writes at 13)") == 1, daemon_out[-3000:]
    assert daemon_out.count(f"zone {ozid} no longer outranked (was held at priority 8)") == 1, daemon_out[-3000:]


def test_watchdog_logic_arms_trips_and_rearms():
    """The program's state machine on local objects (no network): not armed before a first write,
    trips after N unchanged scans, re-clears while tripped, re-arms when the heartbeat moves."""
    from bacpypes3.local.analog import AnalogValueObjectCmd

    from service.sim.bms_watchdog import HeartbeatWatchdog

    def av(inst):
        return AnalogValueObjectCmd(objectIdentifier=("analog-value", inst), objectName=f"av{inst}", presentValue=0.0,
                                    relinquishDefault=0.0, statusFlags=[0, 0, 0, 0])

    hb, a, b = av(1), av(2), av(3)
    w = HeartbeatWatchdog(hb, [("a", a), ("b", b)], intervals=2, interval_s=1.0, priority=13)
    for _ in range(5):
        assert w.scan() == 0 and not w.armed  # nothing written yet: nothing supervised

    def write(obj, v, prio=13):
        from bacpypes3.basetypes import PriorityValue
        from bacpypes3.primitivedata import Real

        obj.priorityArray[prio - 1] = PriorityValue(real=Real(v))

    write(hb, 1.0)
    write(a, 21.0)
    write(b, 22.0)
    write(b, 25.0, prio=8)
    assert w.scan() == 0 and w.armed
    write(hb, 2.0)
    assert w.scan() == 0 and w.unchanged == 0
    assert w.scan() == 0 and w.unchanged == 1
    assert w.scan() == 2 and w.tripped and w.trips == 1
    assert float(a.presentValue) == 0.0 and float(b.presentValue) == 25.0  # 8 still holds b
    write(a, 21.5)  # a half-alive supervisor writes a setpoint but no heartbeat
    assert w.scan() == 1 and float(a.presentValue) == 0.0
    write(hb, 3.0)
    assert w.scan() == 0 and not w.tripped and w.trips == 1
