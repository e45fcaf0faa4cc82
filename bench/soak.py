"""Soak: a simulated month of the daemon in accelerated time with injected faults, then an audit.

    python bench/soak.py --json out/soak.json [--days 30] [--seed 1] [--quick]

Faults: the database cut off (a TCP proxy between the daemon and PostgreSQL drops every
connection) for several windows, BMS read timeouts, partial reads, impossible jumps and write
errors (adapters.faults, seeded), and one SIGKILL of the daemon mid-run followed by a restart.
The audit reads the store afterwards:

* transitions expected (consecutive stored ticks, zone valid at both, the step's action known to
  be in force) vs stored, and duplicates;
* unsafe writes: stored decisions marked written whose values fail the guard's post-check;
* ticks missed: ticks of the period absent from the store (an injected read timeout is a tick the
  daemon rightly did not record).
"""

from __future__ import annotations

import argparse
import json
import os
import random
import signal
import subprocess
import sys
import tempfile
import time
import uuid
from collections import defaultdict
from datetime import timedelta
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from sqlalchemy import create_engine, func, select, text  # noqa: E402

from service.site import load_site  # noqa: E402
from service.store.models import Decision, Observation, Site, Tick, Transition  # noqa: E402
from tests.faults import TcpProxy  # noqa: E402

PG_ADMIN = "postgresql+psycopg://postgres@127.0.0.1:5432/test"


def make_site_file(work: Path, days: int, seed: int, faults: dict) -> Path:
    src = (ROOT / "sites" / "medium-office-chicago.toml").read_text()
    src = src.replace("[site]\n", '[site]\ncomfort_model = "iso"\n', 1).replace("days = 365", f"days = {days}")
    fi = "\n[adapter.options.fault_injection]\n" + "\n".join(f"{k} = {v}" for k, v in {"seed": seed, **faults}.items()) + "\n"
    src = src.replace("\n[[zones]]", fi + "\n[[zones]]", 1)
    path = work / "soak-site.toml"
    path.write_text(src)
    load_site(path)  # fail early on a bad file
    return path


def audit(url: str, site_name: str, days: int, tick_minutes: float) -> dict:
    from policies.guard import SafetyGuard
    from adapters.base import ZoneCommand

    site = load_site(ROOT / "sites" / "medium-office-chicago.toml")
    guard = SafetyGuard({z.id: z for z in site.zones}, site.guard, site.site.deadband_c)
    eng = create_engine(url)
    period = timedelta(minutes=tick_minutes)
    with eng.connect() as c:
        sid = c.scalar(select(Site.id).where(Site.name == site_name))
        ticks = list(c.scalars(select(Tick.tick_time).where(Tick.site_id == sid).order_by(Tick.tick_time)))
        obs = defaultdict(dict)
        for z, t, valid in c.execute(select(Observation.zone_id, Observation.tick_time, Observation.valid)
                                     .where(Observation.site_id == sid)):
            obs[z][t] = valid
        decs = {}
        unsafe = 0
        for d in c.execute(select(Decision).where(Decision.site_id == sid)).mappings():
            decs[(d["zone_id"], d["tick_time"])] = d
            if d["written"]:
                cmd = ZoneCommand(d["zone_id"], d["temp_setpoint_c"], d["deadband_c"], d["airflow_setpoint_cfm"])
                unsafe += not guard.is_safe(cmd)
        stored = c.scalar(select(func.count()).select_from(Transition).where(Transition.site_id == sid))
        distinct = c.scalar(select(func.count()).select_from(
            select(Transition.zone_id, Transition.tick_time).where(Transition.site_id == sid).distinct().subquery()))
    eng.dispose()
    tick_set = set(ticks)
    expected = 0
    for z, by_t in obs.items():
        for t, valid in by_t.items():
            nxt = t + period
            d = decs.get((z, t))
            if not valid or nxt not in tick_set or not by_t.get(nxt):
                continue
            if d is not None and (d["written"] or d["source"] in ("native", "relinquish")):
                expected += 1
    total = int(days * 24 * 60 / tick_minutes)
    return {"ticks_stored": len(ticks), "ticks_in_period": total, "ticks_missed": total - len(ticks),
            "transitions_expected": expected, "transitions_stored": stored, "duplicates": stored - distinct,
            "transitions_lost": max(expected - stored, 0), "unsafe_writes": unsafe}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--days", type=int, default=30)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--outages", type=int, default=3, help="database cut-offs")
    ap.add_argument("--outage-s", type=float, default=8.0, help="wall seconds per cut-off (many simulated minutes)")
    ap.add_argument("--quick", action="store_true", help="2 days, 1 outage: a smoke run")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()
    if args.quick:
        args.days, args.outages, args.outage_s = 2, 1, 3.0
    from rich.progress import Progress

    rng = random.Random(args.seed)
    work = Path(tempfile.mkdtemp(prefix="regula-soak-"))
    faults = {"read_timeout_prob": 0.01, "partial_read_prob": 0.02, "jump_prob": 0.01, "write_error_prob": 0.01}
    site_file = make_site_file(work, args.days, args.seed, faults)
    site = load_site(site_file)
    total = int(args.days * 24 * 60 / site.site.tick_minutes)

    dbname = f"regula_soak_{uuid.uuid4().hex[:8]}"
    admin = create_engine(PG_ADMIN, isolation_level="AUTOCOMMIT")
    with admin.connect() as c:
        c.execute(text(f'CREATE DATABASE "{dbname}"'))
    pg_url = PG_ADMIN.rsplit("/", 1)[0] + f"/{dbname}"
    proxy = TcpProxy("127.0.0.1", 5432)
    proxy.start()
    env = {**os.environ, "REGULA_DATABASE_URL": pg_url.replace("127.0.0.1:5432", f"127.0.0.1:{proxy.port}"),
           "REGULA_DATA_DIR": str(work), "REGULA_SITE_FILE": str(site_file), "REGULA_API_PORT": "0"}
    cmd = [sys.executable, "-m", "service.cli", "run", "--accelerated", "--exit-when-done"]
    injected = {"db_outages": 0, "db_outage_wall_s": 0.0, "kills": 0}
    eng = create_engine(pg_url)

    def stored_ticks() -> int:
        try:
            with eng.connect() as c:
                return int(c.scalar(select(func.count()).select_from(Tick)) or 0)
        except Exception:  # noqa: BLE001 - schema not there yet
            return 0

    t_start = time.time()
    kill_at = rng.randint(total // 3, total // 2)
    outage_at = sorted(rng.sample(range(total // 10, total - total // 10), args.outages))
    log = open(work / "daemon.log", "ab")
    proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=log, stderr=log, start_new_session=True)
    with Progress() as prog:
        task = prog.add_task("soak", total=total)
        while proc.poll() is None or injected["kills"] == 0:
            n = stored_ticks()
            prog.update(task, completed=n)
            if outage_at and n >= outage_at[0]:
                outage_at.pop(0)
                proxy.cut()
                injected["db_outages"] += 1
                time.sleep(args.outage_s)
                injected["db_outage_wall_s"] += args.outage_s
                proxy.restore()
            if injected["kills"] == 0 and n >= kill_at:
                time.sleep(rng.uniform(0, 0.05))
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait()
                injected["kills"] += 1
                proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=log, stderr=log, start_new_session=True)
            if proc.poll() is not None and injected["kills"] > 0:
                break
            time.sleep(0.05)
        prog.update(task, completed=stored_ticks())
    rc = proc.wait()
    wall = time.time() - t_start
    proxy.close()
    eng.dispose()
    result = {"days": args.days, "seed": args.seed, "wall_s": round(wall, 1), "daemon_exit_code": rc,
              "injected": injected, "adapter_fault_probabilities": faults,
              **audit(pg_url, site.site.name, args.days, site.site.tick_minutes)}
    # Adapter faults the daemon saw, from its own counters in the store: degraded readings.
    with create_engine(pg_url).connect() as c:
        result["degraded_zone_readings"] = int(c.scalar(select(func.count()).select_from(Observation)
                                                        .where(Observation.valid.is_(False))) or 0)
        result["write_errors_recorded"] = int(c.scalar(select(func.count()).select_from(Decision)
                                                       .where(Decision.write_error.is_not(None))) or 0)
    with admin.connect() as c:
        c.execute(text(f"SELECT pg_terminate_backend(pid) FROM pg_stat_activity WHERE datname = '{dbname}'"))
        c.execute(text(f'DROP DATABASE IF EXISTS "{dbname}"'))
    text_out = json.dumps(result, indent=2)
    print(text_out)
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(text_out + "\n")
    ok = result["transitions_lost"] == 0 and result["duplicates"] == 0 and result["unsafe_writes"] == 0 and rc == 0
    sys.exit(0 if ok else 1)


if __name__ == "__main__":
    main()
