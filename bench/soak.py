"""Soak: a simulated month of the daemon in accelerated time with injected faults, then an audit.

    python bench/soak.py --json out/soak.json [--days 30] [--seed 1] [--quick]

Faults: the database cut off (a TCP proxy between the daemon and PostgreSQL drops every
connection) for several windows, BMS read timeouts, partial reads, impossible jumps and write
errors (adapters.faults, seeded), and one SIGKILL of the daemon mid-run followed by a restart.
The daemon logs in JSON (``REGULA_LOG_FORMAT=json``), one log file per process.

The audit derives what the store *should* hold without reading it (bench/soak_audit.py): the
ticks attempted are the simulated building's schedule (every reading of the run period is read,
a fault or not, and the restart after the SIGKILL replays from the first), and the faults are
those the fault adapter reports it injected (its ``fault_injected`` events, per tick and zone;
the restarted run must report the killed run's faults again, up to where it was killed), and the
building's own unusable readings the same adapter reports (``building_reading_unusable``, checked
on the raw reading before any fault; the restarted run, replaying the stored commands, must read
the same ones). From
them: the ticks expected (all but the read timeouts), the transitions expected per zone (valid
at t and t+1, no write error at t), the degraded readings and rejected writes expected. Then
the store: ticks and transitions lost, unexpected and duplicated (none allowed, the tick in flight
at the SIGKILL included: see soak_audit.compare), unsafe writes (stored decisions marked written
whose values fail the guard's post-check), and the decisions left unconfirmed by the kill.

The JSON records the run's arguments (argv and parsed), the git commit, the seeds and the
injected-fault counts.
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
from datetime import datetime
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from sqlalchemy import create_engine, func, select, text  # noqa: E402

from bench import soak_audit  # noqa: E402
from bench.provenance import commit_label  # noqa: E402
from service.site import load_site  # noqa: E402
from service.store.models import Decision, Observation, Site, Tick, Transition  # noqa: E402
from service.store.spool import UNCONFIRMED  # noqa: E402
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


def read_events(path: Path) -> list[dict]:
    """The JSON lines of a daemon's log (a line torn by the SIGKILL, or not JSON, is skipped)."""
    out = []
    for line in path.read_bytes().splitlines():
        try:
            rec = json.loads(line)
        except ValueError:
            continue
        if isinstance(rec, dict):
            out.append(rec)
    return out


def schedule_of(site) -> list:
    from adapters.energyplus.options import SIM_YEAR

    o = site.adapter.options
    start = datetime(SIM_YEAR, o.get("start_month", 1), o.get("start_day", 1))
    return soak_audit.schedule(start, int(o["days"]), site.site.tick_minutes)


def audit(url: str, site, logs: list[Path]) -> dict:
    """The store against what the schedule and the injected faults say it should hold."""
    from policies.guard import SafetyGuard
    from adapters.base import ZoneCommand

    runs = [read_events(p) for p in logs]
    faults = soak_audit.faults_from_events(e for run in runs for e in run)
    ticks = schedule_of(site)
    exp_ticks, exp_tr, exp_counts = soak_audit.expected(ticks, [z.id for z in site.zones], faults)
    guard = SafetyGuard({z.id: z for z in site.zones}, site.guard, site.site.deadband_c)
    eng = create_engine(url)
    with eng.connect() as c:
        sid = c.scalar(select(Site.id).where(Site.name == site.site.name))
        stored_ticks = list(c.scalars(select(Tick.tick_time).where(Tick.site_id == sid)))
        stored_tr = [tuple(r) for r in c.execute(select(Transition.zone_id, Transition.tick_time)
                                                 .where(Transition.site_id == sid))]
        degraded = int(c.scalar(select(func.count()).select_from(Observation)
                                .where(Observation.site_id == sid, Observation.valid.is_(False))) or 0)
        unsafe = write_errors = unconfirmed = 0
        for d in c.execute(select(Decision).where(Decision.site_id == sid)).mappings():
            err = d["write_error"] or ""
            write_errors += err.startswith("write_error:")
            unconfirmed += err == UNCONFIRMED
            if d["written"]:
                cmd = ZoneCommand(d["zone_id"], d["temp_setpoint_c"], d["deadband_c"], d["airflow_setpoint_cfm"])
                unsafe += not guard.is_safe(cmd)
    eng.dispose()
    out = soak_audit.compare(exp_ticks, exp_tr, stored_ticks, stored_tr)
    out["ticks"]["attempted"] = len(ticks)  # the schedule
    out["ticks"]["read_timeouts"] = len(faults.read_timeout)
    out["degraded_zone_readings"] = {"expected": exp_counts["degraded_zone_readings"], "stored": degraded}
    out["rejected_zone_writes"] = {"expected": exp_counts["write_errors"], "stored": write_errors}
    out["unconfirmed_decisions"] = unconfirmed  # the tick in flight at the SIGKILL, if it was spooled
    out["unsafe_writes"] = unsafe
    # Per process: the adapter's own running count at its last fault (what it reported injecting).
    reported = [next((e["injected"] for e in reversed(run) if e.get("event") == "fault_injected"), None)
                for run in runs]
    out["injected_faults"] = {"distinct_by_tick": faults.counts(), "reported_by_process": reported}
    # Not injected: the building's own unusable readings (adapters.faults.building_unusable), which
    # the expectation counts as degraded like a dropped zone.
    out["building_unusable"] = {"ticks": len(faults.building),
                                "zone_readings": sum(len(z) for z in faults.building.values()),
                                "first": [[t.isoformat(), sorted(z)] for t, z in sorted(faults.building.items())[:10]]}
    out["replay"] = soak_audit.replay_agrees(runs[0], runs[1]) if len(runs) > 1 else None
    # The last process read the whole schedule (a restart replays from the first reading): its own
    # running count must be the faults of the whole run.
    last = out["injected_faults"]["reported_by_process"][-1] or dict.fromkeys(soak_audit.FAULT_KINDS, 0)
    out["injected_faults"]["last_process_agrees"] = last == faults.counts()
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--days", type=int, default=30)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--outages", type=int, default=3, help="database cut-offs")
    ap.add_argument("--outage-s", type=float, default=8.0, help="wall seconds per cut-off (many simulated minutes)")
    ap.add_argument("--quick", action="store_true", help="2 days, 1 outage: a smoke run")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()
    argv = list(sys.argv)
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
    env = {**os.environ, "REGULA_LOG_FORMAT": "json",
           "REGULA_DATABASE_URL": pg_url.replace("127.0.0.1:5432", f"127.0.0.1:{proxy.port}"),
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
    outages_planned = list(outage_at)
    logs: list[Path] = []

    def start():
        logs.append(work / f"daemon-{len(logs) + 1}.log")
        with open(logs[-1], "ab") as log:  # the child keeps its own descriptor
            return subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=log, stderr=log, start_new_session=True)

    proc = start()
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
                proc = start()
            if proc.poll() is not None and injected["kills"] > 0:
                break
            time.sleep(0.05)
        prog.update(task, completed=stored_ticks())
    rc = proc.wait()
    wall = time.time() - t_start
    proxy.close()
    eng.dispose()
    a = audit(pg_url, site, logs)
    parsed = {k: str(v) if isinstance(v, Path) else v for k, v in vars(args).items()}
    result = {"args": {"argv": argv, "parsed": parsed}, "commit": commit_label(),
              # harness: where the kill and the cut-offs fall (after so many stored ticks)
              "seeds": {"harness": args.seed, "fault_injection": args.seed,
                        "sensor_noise": site.adapter.options.get("seed")},
              "kill_after_stored_ticks": kill_at, "outages_after_stored_ticks": outages_planned,
              "days": args.days, "wall_s": round(wall, 1), "daemon_exit_code": rc,
              "injected": {**injected, "adapter_faults": a["injected_faults"]},
              "adapter_fault_probabilities": faults, **{k: v for k, v in a.items() if k != "injected_faults"},
              "daemon_logs": [str(p) for p in logs]}
    with admin.connect() as c:
        c.execute(text(f"SELECT pg_terminate_backend(pid) FROM pg_stat_activity WHERE datname = '{dbname}'"))
        c.execute(text(f'DROP DATABASE IF EXISTS "{dbname}"'))
    clean = all(result[part][k] == 0 for part in ("ticks", "transitions")
                for k in ("lost", "unexpected", "duplicates"))
    rp = result["replay"]
    replay_ok = (rp is None or rp["disagreements"] == rp["building_disagreements"] == 0) \
        and result["injected"]["adapter_faults"]["last_process_agrees"]
    result["ok"] = ok = clean and replay_ok and result["unsafe_writes"] == 0 and rc == 0
    text_out = json.dumps(result, indent=2)
    print(text_out)
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(text_out + "\n")
    sys.exit(0 if ok else 1)


if __name__ == "__main__":
    main()
