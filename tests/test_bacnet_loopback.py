"""Regula over BACnet/IP on loopback: `bms-sim` and the daemon as separate processes, each on its
own UDP port (bacpypes3 binds with reuse_port: two processes on one port steal each other's
traffic), plus a test "operator" client on a third port.

One simulated day at x1800 (0.3 s per 9-minute tick) drives the daemon end to end: priority
arrays, a priority-8 operator override, a device that stops answering, relinquish on exit; a second
run checks relinquish on SIGTERM; a third, the ReadProperty fallback and error classes directly.
"""

from __future__ import annotations

import os
import random
import signal
import socket
import sqlite3
import subprocess
import sys
import time
from datetime import datetime, timedelta
from pathlib import Path

import pytest
import tomli_w

from adapters.bacnet.client import BACnetClient, priority_slots
from service.sim.bms_sim import bacnet_site
from service.site import load_site
from tests.conftest import EXAMPLE_SITE, REPO

ACCELERATE = 1800  # 540 / 1800 = 0.3 s of wall time per simulated tick


def _udp_free(port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True


def free_udp_ports(n: int) -> int:
    """n consecutive free UDP ports (the simulator's devices, then Regula's own)."""
    for _ in range(200):
        p = random.randrange(20000, 60000 - n)
        if all(_udp_free(p + k) for k in range(n)):
            return p
    raise RuntimeError("no free UDP ports")


def free_tcp_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start_sim(port: int, devices: int, *extra: str) -> subprocess.Popen:
    p = subprocess.Popen([sys.executable, "-m", "service.cli_bacnet", "bms-sim", "--address", "127.0.0.1",
                          "--port", str(port), "--devices", str(devices), "--accelerate", str(ACCELERATE),
                          "--days", "1", "--hold-until-heartbeat", "--lockstep", *extra],
                         cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    line = p.stdout.readline()
    if "serving" not in line:
        p.kill()
        pytest.fail(f"bms-sim did not start: {line}{p.stdout.read()}")
    return p


def write_site(tmp_path: Path, port: int, devices: int, **options) -> Path:
    base = load_site(EXAMPLE_SITE)
    data = bacnet_site(base, port=port, devices=devices, local_port=port + devices, clock_wait_s=10.0,
                       heartbeat_interval_s=1.0, timeout_s=1.0, retries=0,
                       tick_ack_point="analog-value,2", **options)
    data["site"]["comfort_model"] = "iso"  # keeps the daemon from training the GBDT
    path = tmp_path / "site-bacnet.toml"
    path.write_text(tomli_w.dumps(data))
    return path


def start_daemon(tmp_path: Path, site: Path) -> subprocess.Popen:
    env = {**os.environ, "REGULA_DATA_DIR": str(tmp_path), "REGULA_SITE_FILE": str(site),
           "REGULA_API_PORT": str(free_tcp_port()), "REGULA_LOG_LEVEL": "WARNING"}
    return subprocess.Popen([sys.executable, "-m", "service.cli", "run", "--accelerated", "--exit-when-done"],
                            cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


class Operator:
    """Another BACnet client (an operator workstation) on its own port."""

    def __init__(self, port: int, sim_port: int):
        self.c = BACnetClient("127.0.0.1", port, 4194000, "operator")
        self.dev0 = f"127.0.0.1:{sim_port}"

    def clock(self, addr: str | None = None) -> datetime:
        r = self.c.read_sync(addr or self.dev0, "characterstring-value,1")
        assert r.ok, r
        return datetime.fromisoformat(r.value)

    def wait_clock(self, t: datetime, proc: subprocess.Popen, timeout: float = 90) -> datetime:
        deadline = time.time() + timeout
        while time.time() < deadline:
            if proc.poll() is not None:
                pytest.fail(f"daemon exited early ({proc.returncode}): {proc.stdout.read()[-3000:]}")
            now = self.clock()
            if now >= t:
                return now
            time.sleep(0.05)
        pytest.fail(f"simulated clock never reached {t}")

    def wait_silent(self, addr: str, obj: str, timeout: float = 30) -> None:
        """Until ``addr`` stops answering: the sim handles SIGUSR1 on its event loop, between steps,
        so under load a tick or two can still be answered after the signal was sent."""
        deadline = time.time() + timeout
        while time.time() < deadline:
            if not self.c.read_sync(addr, obj, timeout_s=0.3).ok:
                return
            time.sleep(0.02)
        pytest.fail(f"{addr} still answers {timeout:.0f} s after it was muted")

    def slots(self, addr: str, obj: str) -> list:
        r = self.c.read_sync(addr, obj, "priority-array")
        assert r.ok, (obj, r)
        return priority_slots(r.value)

    def close(self):
        self.c.close()


def writable_points(site_path: Path) -> list[tuple[str, str, str]]:
    import tomllib

    data = tomllib.loads(site_path.read_text())
    devs = data["adapter"]["options"]["devices"]
    out = []
    for z in data["zones"]:
        addr = devs[z["points"]["device"]]["address"]
        for w in ("heating_setpoint", "cooling_setpoint", "supply_airflow_setpoint"):
            out.append((z["id"], addr, z["points"][w]))
    return out


def _stop(p: subprocess.Popen) -> str:
    if p.poll() is None:
        p.send_signal(signal.SIGTERM)
        try:
            p.wait(20)
        except subprocess.TimeoutExpired:
            p.kill()
    try:
        return p.stdout.read() if p.stdout else ""
    except ValueError:  # already read by communicate()
        return ""


def test_daemon_controls_bms_sim_for_a_day(tmp_path):
    port = free_udp_ports(4)  # sim devices P, P+1; Regula P+2; operator P+3
    sim = start_sim(port, 2)
    site = write_site(tmp_path, port, 2)
    points = writable_points(site)
    dev1 = f"127.0.0.1:{port + 1}"
    op = Operator(port + 3, port)
    daemon = start_daemon(tmp_path, site)
    t_start = time.time()
    try:
        day = datetime(2017, 1, 1)
        # 1. Regula's values sit at priority 13 and nowhere else.
        op.wait_clock(day + timedelta(hours=1, minutes=30), daemon)
        held = 0
        for zid, addr, obj in points:
            slots = op.slots(addr, obj)
            active = [i + 1 for i, v in enumerate(slots) if v is not None]
            assert set(active) <= {13}, (zid, obj, active)
            held += active == [13]
        assert held == len(points), f"only {held}/{len(points)} points commanded at 13"
        hb = op.slots(op.dev0, "analog-value,1")
        assert [i + 1 for i, v in enumerate(hb) if v is not None] == [13]

        # 2. An operator command at priority 8 is respected, then Regula resumes.
        zid, addr, obj = next(p for p in points if p[0] == "core_bot" and p[2].startswith("analog-value,101"))
        r = op.c.write_sync(addr, obj, 30.0, 8)
        assert r.ok, r
        t_override = op.clock()
        before13 = op.slots(addr, obj)[12]
        t_release = op.wait_clock(t_override + timedelta(minutes=45), daemon)
        assert op.slots(addr, obj)[12] == before13  # untouched while outranked
        assert op.c.write_sync(addr, obj, None, 8).ok
        t_resumed = op.wait_clock(t_release + timedelta(minutes=45), daemon)

        # 3. A device stops answering: its zones degrade at once and recover when it returns.
        sim.send_signal(signal.SIGUSR1)
        op.wait_silent(dev1, next(o for _z, a, o in points if a == dev1))
        t_mute = op.clock()
        # The daemon's tick in flight when the mute landed may carry a time past the operator's clock
        # read (its reading came from the device before it went silent): judge from the next tick on.
        t_mute_tick = t_mute + timedelta(minutes=9)
        op.wait_clock(t_mute + timedelta(minutes=36), daemon)
        sim.send_signal(signal.SIGUSR2)
        t_unmute = op.clock()

        out, _ = daemon.communicate(timeout=150)
        assert daemon.returncode == 0, out[-3000:]
        wall = time.time() - t_start

        # 4. After the daemon stopped, every slot it wrote is relinquished (and the heartbeat).
        for zid_, addr_, obj_ in points:
            assert op.slots(addr_, obj_)[12] is None, (zid_, obj_)
        assert op.slots(op.dev0, "analog-value,1")[12] is None
    finally:
        op.close()
        _stop(daemon)
        _stop(sim)

    con = sqlite3.connect(tmp_path / "regula.db")
    q = lambda sql, *a: con.execute(sql, a).fetchall()  # noqa: E731
    n_ticks = q("select count(*) from ticks")[0][0]
    times = [datetime.fromisoformat(t) for (t,) in q("select tick_time from ticks order by tick_time")]
    assert times[0] == day and times[-1] == day + timedelta(days=1), (times[0], times[-1])
    assert n_ticks == 161, f"{n_ticks} ticks of 161 ({wall:.0f} s wall)"  # lockstep: none missed
    # as with the direct adapter, less the zones degraded while their device was silent
    n_deg = q("select count(*) from observations where valid=0")[0][0]
    n_tr = q("select count(*) from transitions")[0][0]
    assert n_tr >= 160 * 15 - 2 * n_deg, (n_tr, n_deg)

    def decisions(z, t0, t1):
        return q("select tick_time, written, write_error from decisions where zone_id=? and tick_time>? "
                 "and tick_time<=? order by tick_time", z, str(t0).replace("T", " "), str(t1).replace("T", " "))

    during = decisions("core_bot", t_override + timedelta(minutes=9), t_release)
    assert during and all(not w and e and e.startswith("outranked:") for _t, w, e in during), during
    after = decisions("core_bot", t_release + timedelta(minutes=18), t_resumed)
    assert after and all(w and not e for _t, w, e in after), after

    dev1_zones = {z for z, a, _o in points if a == dev1}
    dev0_zones = {z for z, _a, _o in points} - dev1_zones
    rows = q("select zone_id, tick_time, valid, degraded_reason from observations where tick_time>? and tick_time<=?",
             str(t_mute_tick).replace("T", " "), str(t_unmute).replace("T", " "))
    first_tick = min(t for _z, t, _v, _r in rows)
    for z, t, valid, reason in rows:
        if z in dev1_zones:
            assert not valid and "timeout" in reason, (z, t, reason)
        else:
            assert valid, (z, t, reason)
    assert {z for z, t, _v, _r in rows if t == first_tick} >= dev1_zones  # within one tick
    later = q("select zone_id, valid from observations where tick_time>?",
              str(t_unmute + timedelta(minutes=27)).replace("T", " "))
    assert later and all(v for _z, v in later if _z in dev1_zones | dev0_zones)


def test_sigterm_relinquishes_every_slot(tmp_path):
    port = free_udp_ports(3)
    sim = start_sim(port, 1)
    site = write_site(tmp_path, port, 1)
    points = writable_points(site)
    op = Operator(port + 2, port)
    daemon = start_daemon(tmp_path, site)
    try:
        op.wait_clock(datetime(2017, 1, 1, 0, 45), daemon)
        assert sum(op.slots(a, o)[12] is not None for _z, a, o in points) == len(points)
        daemon.send_signal(signal.SIGTERM)
        out, _ = daemon.communicate(timeout=60)
        assert daemon.returncode in (0, 143), out[-3000:]  # 143: terminated by SIGTERM, cleanly
        for z, a, o in points:
            assert op.slots(a, o)[12] is None, (z, o)
        assert op.slots(op.dev0, "analog-value,1")[12] is None  # heartbeat
        assert op.slots(op.dev0, "analog-value,2")[12] is None  # tick_ack
        # and the process log says so, once, naming the zones and the priority
        assert out.count("shutdown: relinquished priority 13 on 15 zones (") == 1, out[-3000:]
    finally:
        op.close()
        _stop(daemon)
        _stop(sim)


def test_readproperty_fallback_and_error_classes(tmp_path):
    """A device that rejects RPM is read point by point; unknown objects are missing, never invented;
    a write to a non-commandable point fails cleanly; a dead device is a timeout."""
    from adapters.bacnet import BACnetAdapter
    from adapters.base import ZoneCommand
    from service.site import parse_site

    port = free_udp_ports(4)
    sim = start_sim(port, 2, "--no-rpm-device", "1")
    base = load_site(EXAMPLE_SITE)
    data = bacnet_site(base, port=port, devices=2, local_port=port + 2, timeout_s=0.5, retries=0,
                       clock_point=None, finished_point=None, heartbeat_interval_s=0.5)
    data["zones"][0]["points"]["zone_rh_pct"] = "analog-input,9999"  # not on the device
    data["zones"][1]["points"]["heating_setpoint"] = "analog-input,201"  # read-only sensor
    adapter = BACnetAdapter(parse_site(data))
    try:
        r = adapter.read_zones()
        assert len(r.zones) == 15
        assert "analog-input,9999" in r.zone_errors["core_bot"] and "unknown-object" in r.zone_errors["core_bot"]
        assert r.zones["core_bot"].zone_rh_pct is None and r.zones["core_bot"].zone_air_temp_c is not None
        dev1_zone = next(z for z in data["zones"] if z["points"]["device"] == "bms1")["id"]
        assert r.zones[dev1_zone].zone_air_temp_c is not None  # read with ReadProperty
        assert f"bms1" in adapter._no_rpm  # noqa: SLF001
        w = adapter.write_setpoints([ZoneCommand("perim_bot_1", 21.0, 3.0, 800.0), ZoneCommand("core_bot", 21.0, 3.0, 900.0)])
        assert w.written == ("core_bot",)
        assert "perim_bot_1" in w.failed and "priority" in w.failed["perim_bot_1"]
        dev0 = f"127.0.0.1:{port}"
        c = adapter.client
        assert c.read_sync(dev0, "analog-value,101", "priority-array").value[12] == pytest.approx(19.5)
        # within the deadband: nothing written; beyond it: written
        adapter.read_zones()
        n = adapter.stats.writes
        adapter.write_setpoints([ZoneCommand("core_bot", 21.02, 3.0, 901.0)])
        assert adapter.stats.writes == n
        adapter.write_setpoints([ZoneCommand("core_bot", 21.5, 3.0, 901.0)])
        assert adapter.stats.writes == n + 2  # the two temperatures, not the airflow
        # a zone handed back to the BMS: our slots are empty again
        adapter.relinquish(["core_bot"])
        for inst in (101, 102, 103):
            assert c.read_sync(dev0, f"analog-value,{inst}", "priority-array").value[12] is None
        # the heartbeat runs on its own interval
        hb1 = c.read_sync(dev0, "analog-value,1").value
        time.sleep(1.2)
        assert c.read_sync(dev0, "analog-value,1").value >= hb1 + 1
        # discovery drafts a point map that names the zones' points
        from service.cli.bacnet import _as_csv, _discover

        rows = _discover(dev0, f"127.0.0.1:{port + 3}", 2.0)
        known = {(r["zone_id"], r["point"]) for r in rows if r["known"] == "yes"}
        assert ("core_bot", "zone_air_temp_c") in known and ("core_bot", "heating_setpoint") in known
        assert ("site", "outdoor_air_temp_c") in known
        assert _as_csv(rows).startswith("zone_id,point,device_address,device_instance,object_type,object_instance")
        sim.send_signal(signal.SIGUSR1)
        time.sleep(0.2)
        r = adapter.read_zones()
        assert dev1_zone not in r.zones and "timeout" in r.zone_errors[dev1_zone]
        assert "core_bot" in r.zones
        sim.send_signal(signal.SIGUSR2)
        time.sleep(0.2)
        assert dev1_zone in adapter.read_zones().zones
        # a second process on a port already taken is refused, not silently sharing it
        from adapters.base import AdapterError

        with pytest.raises(AdapterError, match="already in use"):
            BACnetAdapter(parse_site(data))
        adapter.relinquish(None)
    finally:
        adapter.close()
        _stop(sim)
