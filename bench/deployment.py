"""Deployment protocol (issue #15, item 5): the daemon's own learning loop on unseen weather.

Two daemons, each ``python -m service.cli run --accelerated`` (the product, its HTTP server and
its SQLite store in a temporary data directory), on the shipped medium office with the weather
it was not sized for (Champaign IL, University of Illinois-Willard TMY3, the HVAC hard-sized from
the Chicago design, as bench/control.py and bench/rules_year.py) and the site's rule ``--rule``
(the best rule of docs/bench/rules-year.json, rbc_min_airflow, by default):

* ``deployment``: starts with no learned policy and the product's default learning settings
  (service/settings.py): commissioning exploration for ``explore_days``, the weekly full retrain
  (RUBICON by default), the nightly warm-started fine-tune, the promotion gate; learning jobs hold the simulated
  clock (a night lasts as long as its job);
* ``rule_alone``: the same period under the rule alone (retrain and exploration off).

Both run side by side. Read back from each store, per month (per week for runs under 60 days):
metered HVAC energy (electricity + gas), tdis (K.h per zone outside the seasonal band while
occupied, as service.sim.kpi), the share of zone-ticks decided by the policy / explored / by the
rule, the promotions and the rejections with their failing checks (at the site time they
happened), unsafe writes (written commands outside the guard's box, and the actuator's post-check
counter), lost transitions (formed by the loop against the rows stored, both over the whole run:
the formed count is the daemon's own once it stopped ticking, its ``stop`` event, as a /metrics
scrape while it ticks can fall between a tick's write and its counter), and delivered airflow as
service.sim.kpi counts it: ``safe_airflow_violations`` (occupied zone-ticks whose measured supply
airflow was above 0 but below the safe floor) apart from ``occupied_no_supply_air_zone_ticks`` (no
air at all: the building's fan schedule off, 22:00-01:00, while its occupancy schedule still holds
people - outside a supervisor's authority; what the old ``delivered_below_floor_occupied`` counted).
Writes the JSON (arguments, git commit, comfort model, seeds, per-day wall and CPU cost, the load,
where the learning jobs' time went from their ``learning_job`` events, and the year it
extrapolates to) and a PNG.

    nice -n 10 python bench/deployment.py --days 28 --json docs/bench/deployment-28d.json
    python bench/deployment.py --json docs/bench/deployment.json          # a year
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
import urllib.request
from collections import Counter, defaultdict
from datetime import datetime, timedelta
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

SITE_FILE = ROOT / "sites" / "medium-office-chicago.toml"
CHICAGO = "USA_IL_Chicago-OHare.Intl.AP.725300_TMY3.epw"
CHAMPAIGN = "USA_IL_University.of.Illinois-Willard.AP.725315_TMY3.epw"
RULES = ("rbc", "rbc_min_airflow", "g36")


def _git_commit() -> str | None:
    try:
        return subprocess.run(["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True, text=True,
                              check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return None


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def write_site(args, path: Path, name: str) -> Path:
    """The shipped site on unseen weather (HVAC sized with Chicago's), for ``args.days`` days."""
    import tomllib

    import tomli_w

    data = tomllib.loads(Path(args.site).read_text())
    m, d = args.start
    data["site"].update(name=name, fallback_controller=args.rule, comfort_model=args.comfort)
    data["site"].pop("initial_policy", None)  # the protocol starts with no learned policy
    data["adapter"]["options"].update(weather=CHAMPAIGN, sizing_weather=CHICAGO, start_month=m, start_day=d,
                                      days=args.days, prime_vav_minimum=True, seed=args.seed)
    path.write_text(tomli_w.dumps(data))
    return path


def comfort_artifact(args, work: Path) -> tuple[Path | None, dict]:
    """The GBDT comfort artifact, trained once into the work dir (each daemon gets a copy)."""
    if args.comfort == "iso":
        return None, {"kind": "iso"}
    from policies.comfort_gbdt import ensure_default_artifact

    target = ensure_default_artifact(work / "comfort-cache")
    meta = {}
    for f in sorted(target.glob("*.json")):
        try:
            meta[f.name] = json.loads(f.read_text())
        except ValueError:
            pass
    keep = {k: meta.get("meta.json", {}).get(k) for k in ("version", "created_at", "sha256", "data_sha256", "cv")}
    return target, {"kind": "gbdt", "artifact": {k: v for k, v in keep.items() if v is not None}}


class Daemon:
    """One ``regula run --accelerated`` child process and its data directory."""

    def __init__(self, args, label: str, work: Path, env_extra: dict[str, str], comfort_dir: Path | None):
        self.label = label
        self.data_dir = work / label
        shutil.rmtree(self.data_dir, ignore_errors=True)
        (self.data_dir / "models").mkdir(parents=True)
        if comfort_dir is not None:
            shutil.copytree(comfort_dir, self.data_dir / "models" / "comfort")
        self.site_file = write_site(args, self.data_dir / "site.toml", f"deployment bench [{label}]")
        self.port = _free_port()
        self.expected_ticks = int(round(args.days * 24 * 60 / 9.0))
        env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1", "REGULA_DATA_DIR": str(self.data_dir),
               "REGULA_SITE_FILE": str(self.site_file), "REGULA_API_PORT": str(self.port),
               "REGULA_ACCELERATED": "true", "REGULA_LOG_FORMAT": "json", **env_extra}
        self.env_extra = env_extra
        self.log = open(self.data_dir / "daemon.log", "w")
        self.t0 = time.perf_counter()
        self.proc = subprocess.Popen([sys.executable, "-m", "service.cli", "run", "--accelerated"], cwd=ROOT, env=env,
                                     stdout=self.log, stderr=subprocess.STDOUT, start_new_session=True)
        self.metrics: dict[str, float] = {}
        self.wall_s: float | None = None
        self.final: dict | None = None  # the daemon's own counts once it stopped ticking (its "stop" event)
        self.cpu_s: float | None = None  # the daemon's CPU and its reaped children's (training), at the end
        self.jobs: list[dict] = []  # its learning_job events

    def scrape(self) -> dict[str, float] | None:
        try:
            with urllib.request.urlopen(f"http://127.0.0.1:{self.port}/metrics", timeout=10) as r:
                text = r.read().decode()
        except OSError:
            return None
        out = {}
        for line in text.splitlines():
            if line.startswith("#") or not line.strip():
                continue
            m = re.match(r"^(\S+?)(\{.*\})?\s+(\S+)$", line)
            if m:
                out[m.group(1) + (m.group(2) or "")] = float(m.group(3))
        self.metrics = out
        return out

    def ticks(self) -> int:
        return int(sum(v for k, v in self.metrics.items() if k.startswith("regula_ticks_total")))

    def done(self) -> bool:
        if self.wall_s is not None:
            return True
        if self.proc.poll() is not None:
            raise RuntimeError(f"{self.label}: the daemon exited with {self.proc.returncode}; see {self.log.name}")
        if self.scrape() is not None and self.ticks() >= self.expected_ticks:
            self.wall_s = time.perf_counter() - self.t0
            return True
        return False

    def process_cpu_s(self) -> float | None:
        """User + system CPU of the daemon and of its children it has reaped (the training
        processes), from /proc (Linux); None elsewhere or once it has exited."""
        try:
            fields = Path(f"/proc/{self.proc.pid}/stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            return None
        return sum(int(x) for x in fields[11:15]) / os.sysconf("SC_CLK_TCK")  # utime stime cutime cstime

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.scrape()
            self.cpu_s = self.process_cpu_s()
            os.killpg(self.proc.pid, signal.SIGTERM)  # its own session: the daemon and its training child
            try:
                self.proc.wait(120)
            except subprocess.TimeoutExpired:
                os.killpg(self.proc.pid, signal.SIGKILL)
                self.proc.wait()
        self.log.close()
        self.final = stop_event(Path(self.log.name))


def log_events(log_path: Path, name: str) -> list[dict]:
    """The daemon's ``name`` events (one JSON object per line, REGULA_LOG_FORMAT=json), in order."""
    out = []
    for line in log_path.read_text(errors="replace").splitlines():
        if f'"event": "{name}"' not in line:
            continue
        try:
            rec = json.loads(line)
        except ValueError:
            continue
        if rec.get("event") == name:
            out.append({k: v for k, v in rec.items() if k not in ("level", "logger", "event", "message")})
    return out


def stop_event(log_path: Path) -> dict | None:
    """The daemon's counts once no tick ran any more (its last ``stop`` event:
    service.daemon.Daemon.final_counts); None if it never logged one."""
    stops = log_events(log_path, "stop")
    return {k: v for k, v in stops[-1].items() if k != "ts"} if stops else None


def learning_job_events(log_path: Path) -> list[dict]:
    """Every learning job the daemon logged (``learning_job``: kind, outcome, duration and, per group,
    the phases' timings), skipped and failed ones included."""
    return [{k: e.get(k) for k in ("ts", "kind", "outcome", "duration_s", "groups", "error", "reason")}
            for e in log_events(log_path, "learning_job")]


# ---------------------------------------------------------------------------- reading a store back

def _period_key(ts: datetime, start: datetime, by: str) -> str:
    if by == "month":
        return f"{ts:%Y-%m}"
    k = (ts - start).days // 7
    first = start + timedelta(days=7 * k)
    return f"week {k + 1} ({first:%m-%d})"


def last_tick_time(daemon: Daemon) -> datetime | None:
    from sqlalchemy import func, select

    from service.store.db import Store
    from service.store.models import Tick

    store = Store(f"sqlite:///{daemon.data_dir / 'regula.db'}")
    try:
        with store.sessions() as s:
            return s.scalar(select(func.max(Tick.tick_time)))
    finally:
        store.close()


def read_store(daemon: Daemon, args, by: str, until: datetime | None = None) -> dict:
    """Per-period KPIs and the learning events of one daemon's store (its SQLite file), up to the
    site time ``until`` (both runs are compared over the same ticks)."""
    from sqlalchemy import select

    from policies.rbc import SUMMER_BAND_C, WINTER_BAND_C
    from service.sim.kpi import AIRFLOW_TOL_REL
    from service.site import load_site
    from service.store.db import Store
    from service.store.models import AuditRecord, Decision, ModelRecord, Observation, Tick, Transition

    site = load_site(daemon.site_file)
    zones = {z.id: z for z in site.zones}
    tick_h = site.site.tick_minutes / 60.0
    store = Store(f"sqlite:///{daemon.data_dir / 'regula.db'}")
    start = datetime(2017, args.start[0], args.start[1])
    periods: dict[str, dict] = defaultdict(lambda: {"energy_kwh": 0.0, "electricity_kwh": 0.0, "gas_kwh": 0.0,
                                                    "tdis_kh": 0.0, "ticks": 0, "sources": Counter(),
                                                    "unsafe_written": 0, "delivered_below_floor": 0,
                                                    "no_supply_air": 0,
                                                    "promotions": [], "rejections": [], "transitions_stored": 0})
    wall_to_site: list[tuple[datetime, datetime]] = []
    end = until or datetime.max
    with store.sessions() as s:
        for t in s.execute(select(Tick.tick_time, Tick.started_at, Tick.hvac_electricity_kwh, Tick.hvac_gas_kwh)
                           .where(Tick.tick_time <= end).order_by(Tick.tick_time)):
            p = periods[_period_key(t.tick_time, start, by)]
            p["ticks"] += 1
            p["electricity_kwh"] += t.hvac_electricity_kwh or 0.0
            p["gas_kwh"] += t.hvac_gas_kwh or 0.0
            wall_to_site.append((t.started_at, t.tick_time))
        for o in s.execute(select(Observation.tick_time, Observation.zone_id, Observation.zone_air_temp_c,
                                  Observation.occupancy_people, Observation.valid, Observation.supply_airflow_cfm)
                           .where(Observation.tick_time <= end)):
            if not o.valid or not (o.occupancy_people or 0) > 0 or o.zone_air_temp_c is None:
                continue
            lo, hi = SUMMER_BAND_C if o.tick_time.month in site.site.summer_months else WINTER_BAND_C
            p = periods[_period_key(o.tick_time, start, by)]
            p["tdis_kh"] += (max(lo - o.zone_air_temp_c, 0.0) + max(o.zone_air_temp_c - hi, 0.0)) * tick_h
            # as service.sim.kpi: delivered air below the floor while the zone got air at all; no
            # air (the building's fan schedule off while its occupancy schedule holds people) apart
            if o.supply_airflow_cfm is not None:
                if o.supply_airflow_cfm <= 0.0:
                    p["no_supply_air"] += 1
                elif o.supply_airflow_cfm < zones[o.zone_id].safe_airflow_floor_cfm * (1.0 - AIRFLOW_TOL_REL):
                    p["delivered_below_floor"] += 1
        g = site.guard
        for d in s.execute(select(Decision.tick_time, Decision.zone_id, Decision.source, Decision.written,
                                  Decision.temp_setpoint_c, Decision.deadband_c, Decision.airflow_setpoint_cfm)
                           .where(Decision.tick_time <= end)):
            p = periods[_period_key(d.tick_time, start, by)]
            p["sources"][d.source] += 1
            if d.written and d.airflow_setpoint_cfm is not None:
                z = zones[d.zone_id]
                unsafe = (d.airflow_setpoint_cfm < z.safe_airflow_floor_cfm - 1e-6
                          or d.airflow_setpoint_cfm > z.supply_airflow_max_cfm + 1e-6
                          or not (z.setpoint_min_c - 1e-6 <= d.temp_setpoint_c <= z.setpoint_max_c + 1e-6)
                          or not (g.min_deadband_c - 1e-6 <= d.deadband_c <= g.max_deadband_c + 1e-6))
                p["unsafe_written"] += int(unsafe)
        stored_all = 0  # every row, for the lost-transition count (the loop formed them over the whole run)
        for (tt,) in s.execute(select(Transition.tick_time)):
            stored_all += 1
            if tt <= end:
                periods[_period_key(tt, start, by)]["transitions_stored"] += 1
        promoted_ids = {a.target for a in s.scalars(select(AuditRecord).where(AuditRecord.action == "model.promote"))}
        models = list(s.scalars(select(ModelRecord).where(ModelRecord.kind == "policy").order_by(ModelRecord.id)))
    store.close()

    import bisect

    walls = [w for w, _ in wall_to_site]

    def site_time(wall: datetime) -> datetime:  # the site time of the last tick that started before it
        k = bisect.bisect_right(walls, wall) - 1
        return wall_to_site[max(k, 0)][1]

    events = []
    for m in models:
        gate = (m.metrics or {}).get("gate") or {}
        kind = "finetune" if "parent_id" in (m.metrics or {}) else "retrain"
        at = site_time(m.created_at)
        ev = {"model_id": m.id, "kind": kind, "algorithm": m.algorithm, "zone_group": m.zone_group,
              "site_time": at.isoformat(), "promoted": f"model:{m.id}" in promoted_ids,
              "failed_checks": gate.get("failed_checks", []), "decision_share":
              (gate.get("checks", {}).get("simulation") or {}).get("decision_share"),
              "timings_s": (m.metrics or {}).get("timings_s"), "training": (m.metrics or {}).get("training")}
        events.append(ev)
        p = periods[_period_key(at, start, by)]
        (p["promotions"] if ev["promoted"] else p["rejections"]).append(
            {k: ev[k] for k in ("model_id", "kind", "zone_group", "site_time", "failed_checks")})
    n_zones = len(zones)
    rows = {}
    for key in sorted(periods, key=lambda k: (k.startswith("week"), int(k.split()[1]) if k.startswith("week") else 0, k)):
        p = periods[key]
        src = p["sources"]
        decided = sum(src[k] for k in ("policy", "rbc", "explore", "override"))
        rows[key] = {"energy_kwh": round(p["electricity_kwh"] + p["gas_kwh"], 3),
                     "electricity_kwh": round(p["electricity_kwh"], 3), "gas_kwh": round(p["gas_kwh"], 3),
                     "tdis_kh_per_zone": round(p["tdis_kh"] / n_zones, 3), "ticks": p["ticks"],
                     "policy_share": round(src["policy"] / decided, 5) if decided else 0.0,
                     "explore_share": round(src["explore"] / decided, 5) if decided else 0.0,
                     "rule_share": round(src["rbc"] / decided, 5) if decided else 0.0,
                     "decisions_by_source": dict(src), "promotions": p["promotions"], "rejections": p["rejections"],
                     "unsafe_writes": p["unsafe_written"], "safe_airflow_violations": p["delivered_below_floor"],
                     "occupied_no_supply_air_zone_ticks": p["no_supply_air"],
                     "transitions_stored": p["transitions_stored"]}
    return {"periods": rows, "learning_events": events, "transitions_stored_all": stored_all}


def _metric(metrics: dict[str, float], name: str, **labels) -> float:
    want = ",".join(f'{k}="{v}"' for k, v in labels.items())
    return sum(v for k, v in metrics.items() if k.split("{")[0] == name and (not want or want in k))


def summarize(dep: dict, rule: dict, d: Daemon, r: Daemon, args, days: float, load: dict | None = None) -> dict:
    out = {"by_period": {}}
    for key, p in dep["periods"].items():
        q = rule["periods"].get(key)
        row = {"deployment": p, "rule_alone": q}
        if q and q["energy_kwh"]:
            row["energy_vs_rule_pct"] = round(100.0 * (p["energy_kwh"] / q["energy_kwh"] - 1.0), 2)
            row["tdis_vs_rule_kh_per_zone"] = round(p["tdis_kh_per_zone"] - q["tdis_kh_per_zone"], 3)
        out["by_period"][key] = row
    tot = {}
    for label, res in (("deployment", dep), ("rule_alone", rule)):
        ps = res["periods"].values()
        src = Counter()
        for p in ps:
            src.update(p["decisions_by_source"])
        decided = sum(src[k] for k in ("policy", "rbc", "explore", "override"))
        tot[label] = {"energy_kwh": round(sum(p["energy_kwh"] for p in ps), 3),
                      "tdis_kh_per_zone": round(sum(p["tdis_kh_per_zone"] for p in ps), 3),
                      "source_shares": {k: round(v / decided, 5) for k, v in sorted(src.items())} if decided else {},
                      "unsafe_writes_stored": sum(p["unsafe_writes"] for p in ps),
                      "safe_airflow_violations": sum(p["safe_airflow_violations"] for p in ps),
                      "occupied_no_supply_air_zone_ticks": sum(p["occupied_no_supply_air_zone_ticks"] for p in ps),
                      "transitions_stored": sum(p["transitions_stored"] for p in ps)}
    for label, dm in (("deployment", d), ("rule_alone", r)):
        m = dm.metrics
        # The daemon's own counts once it stopped ticking (its "stop" event): a scrape while it ticks
        # can fall between a tick's store write and its counter (the last 28-day run's -15), and the
        # store holds every row of the whole run, the rule-alone run's ticks past the deployment's too.
        final = dm.final or {}
        formed = final.get("transitions_formed", _metric(m, "regula_transitions_formed_total"))
        stored_all = (dep if label == "deployment" else rule)["transitions_stored_all"]
        tot[label].update(transitions_formed=int(formed), transitions_written=final.get("transitions_written"),
                          transitions_stored_whole_run=stored_all, lost_transitions=int(formed - stored_all),
                          counts_from="stop event" if dm.final else "last /metrics scrape (no stop event logged)",
                          unsafe_writes_post_check=int(final.get("unsafe_writes",
                                                                 _metric(m, "regula_unsafe_writes_total"))),
                          wall_s=round(dm.wall_s or 0.0, 1), ticks=int(final.get("ticks", dm.ticks())),
                          cpu_s=round(dm.cpu_s, 1) if dm.cpu_s is not None else None)
    ev = dep["learning_events"]
    tot["deployment"]["promotions"] = sum(e["promoted"] for e in ev)
    tot["deployment"]["rejections"] = sum(not e["promoted"] for e in ev)
    tot["deployment"]["rejections_by_check"] = dict(Counter(c for e in ev if not e["promoted"] for c in e["failed_checks"]))
    m = d.metrics
    jobs = {}
    for kind in ("retrain", "finetune"):
        n = _metric(m, "regula_retrain_duration_seconds_count", kind=kind)
        jobs[kind] = {"runs": int(n), "wall_s": round(_metric(m, "regula_retrain_duration_seconds_sum", kind=kind), 1),
                      "by_outcome": {o: int(_metric(m, "regula_retrain_runs_total", kind=kind, outcome=o))
                                     for o in ("promoted", "rejected", "skipped", "failed")}}
    phases: dict[str, dict[str, float]] = {}
    for job in d.jobs:
        for g in job.get("groups") or []:
            for name, sec in (g.get("timings_s") or {}).items():
                phases.setdefault(job["kind"], {}).setdefault(name, 0.0)
                phases[job["kind"]][name] += sec
            for name, sec in ((g.get("training") or {}).items()):
                if name in ("update_s", "ood_s"):
                    phases.setdefault(job["kind"], {}).setdefault(f"train_{name}", 0.0)
                    phases[job["kind"]][f"train_{name}"] += sec
    for kind in jobs:
        jobs[kind]["phases_wall_s"] = {k: round(v, 1) for k, v in sorted(phases.get(kind, {}).items())}
    tot["deployment"]["learning_jobs"] = jobs
    if tot["rule_alone"]["energy_kwh"]:
        tot["energy_vs_rule_pct"] = round(100.0 * (tot["deployment"]["energy_kwh"] / tot["rule_alone"]["energy_kwh"]
                                                   - 1.0), 2)
    # Cost: the ticks themselves (the rule-alone daemon's wall time per day, run beside it on the
    # same cores), one weekly retrain, one nightly fine-tune; a year = 365 days, 52 retrains, 313 fine-tunes.
    per_day_ticks = (r.wall_s or 0.0) / max(r.ticks() * 9.0 / 1440, 1e-9)
    per_retrain = jobs["retrain"]["wall_s"] / max(jobs["retrain"]["runs"], 1)
    per_ft = jobs["finetune"]["wall_s"] / max(jobs["finetune"]["runs"], 1)
    rule_days = max(r.ticks() * 9.0 / 1440, 1e-9)
    tot["cost"] = {"deployment_wall_s_per_day": round((d.wall_s or 0.0) / days, 1),
                   "rule_alone_wall_s_per_day": round(per_day_ticks, 1),
                   "deployment_cpu_s_per_day": round(d.cpu_s / days, 1) if d.cpu_s is not None else None,
                   "rule_alone_cpu_s_per_day": round(r.cpu_s / rule_days, 1) if r.cpu_s is not None else None,
                   "year_estimate_cpu_h": round(365 * d.cpu_s / days / 3600.0, 2) if d.cpu_s is not None else None,
                   "load_avg_1min": load,
                   "wall_s_per_retrain": round(per_retrain, 1), "wall_s_per_finetune": round(per_ft, 1),
                   "year_estimate_h": round((365 * (d.wall_s or 0.0) / days) / 3600.0, 2),
                   "year_estimate_h_by_parts": round((365 * per_day_ticks + 52 * per_retrain + 313 * per_ft) / 3600.0, 2),
                   "note": "year_estimate_h scales this run's wall time per day; by_parts = 365 days of ticks "
                           "(rule-alone wall time per day) + 52 weekly retrains + 313 nightly fine-tunes at this "
                           "run's mean job times (later retrains train on more data, with the same steps); cpu = "
                           "the daemon's user + system CPU with its training children's, per simulated day; "
                           "load_avg_1min: the machine's 1-minute load average sampled every minute of the run"}
    out["totals"] = tot
    return out


def plot(summary: dict, path: Path, by: str) -> str:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    keys = list(summary["by_period"])
    dep = [summary["by_period"][k]["deployment"] for k in keys]
    rule = [summary["by_period"][k]["rule_alone"] or {} for k in keys]
    x = range(len(keys))
    fig, ax = plt.subplots(3, 1, figsize=(9, 9), sharex=True)
    ax[0].bar([i - 0.2 for i in x], [p["energy_kwh"] / 1000 for p in dep], 0.4, label="deployment (daemon)")
    ax[0].bar([i + 0.2 for i in x], [p.get("energy_kwh", 0) / 1000 for p in rule], 0.4, label="rule alone")
    ax[0].set_ylabel("HVAC energy, MWh")
    ax[0].legend(fontsize=8)
    ax[1].plot(x, [p["tdis_kh_per_zone"] for p in dep], "o-", label="deployment")
    ax[1].plot(x, [p.get("tdis_kh_per_zone", 0) for p in rule], "s--", label="rule alone")
    ax[1].set_ylabel("tdis, K.h / zone")
    ax[1].legend(fontsize=8)
    ax[2].bar(x, [p["policy_share"] for p in dep], label="policy")
    ax[2].bar(x, [p["explore_share"] for p in dep], bottom=[p["policy_share"] for p in dep], label="explore")
    for i, p in enumerate(dep):
        if p["promotions"] or p["rejections"]:
            ax[2].annotate(f"+{len(p['promotions'])}/-{len(p['rejections'])}", (i, 1.02), ha="center", fontsize=7)
    ax[2].set_ylim(0, 1.12)
    ax[2].set_ylabel("share of zone-ticks")
    ax[2].legend(fontsize=8, loc="center right")
    ax[2].set_xticks(list(x))
    ax[2].set_xticklabels(keys, rotation=45, ha="right", fontsize=7)
    fig.suptitle(f"Deployment protocol: the daemon's learning loop on unseen weather, by {by}\n"
                 "(+promoted / -rejected candidates above the bars)", fontsize=10)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return str(path.relative_to(ROOT)) if path.is_relative_to(ROOT) else str(path)


def _start(text: str) -> tuple[int, int]:
    try:
        m, d = text.split("-")
        return int(m), int(d)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--start wants M-D, got {text!r}") from None


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--days", type=int, default=365, help="simulated days (default a year)")
    ap.add_argument("--start", type=_start, default=(1, 1), help="M-D of the first simulated day (2017)")
    ap.add_argument("--rule", default="rbc_min_airflow", choices=RULES, help="the site's rule (fallback)")
    ap.add_argument("--comfort", default="gbdt", choices=("gbdt", "iso"), help="the site's comfort model")
    ap.add_argument("--seed", type=int, default=0, help="the simulation's seed (sensor noise); training seeds are 0")
    ap.add_argument("--site", default=str(SITE_FILE))
    ap.add_argument("--explore-days", type=float, default=14.0,
                    help="commissioning exploration of the deployment run (REGULA_EXPLORE_DAYS; the product default is off)")
    ap.add_argument("--set", action="append", default=[], metavar="REGULA_X=V",
                    help="a setting for the deployment daemon (repeatable); default: the product's defaults")
    ap.add_argument("--max-wall-s", type=float, default=None,
                    help="stop both daemons after this much wall time; the report covers the days done by then")
    ap.add_argument("--workdir", default=None, help="keeps both data directories (default: a temporary one)")
    ap.add_argument("--json", help="write the result JSON here")
    ap.add_argument("--png", help="the plot (default: next to --json)")
    args = ap.parse_args(argv)
    commit = _git_commit()
    by = "month" if args.days >= 60 else "week"
    work = Path(args.workdir) if args.workdir else Path(tempfile.mkdtemp(prefix="regula-deploy-bench-"))
    work.mkdir(parents=True, exist_ok=True)
    extra = {"REGULA_EXPLORE_DAYS": str(args.explore_days), **dict(kv.split("=", 1) for kv in args.set)}
    from service.settings import Settings

    defaults = Settings()
    learning = {k: getattr(defaults, k) for k in (
        "retrain_algorithm", "retrain_steps", "retrain_ood_warm_start", "retrain_every_days", "retrain_hour", "retrain_holdout_days",
        "retrain_short_history_days", "retrain_short_holdout_days", "retrain_time_budget_s", "finetune_steps",
        "finetune_holdout_days", "finetune_max_window_days", "finetune_every_hours", "explore_days",
        "explore_hold_ticks", "explore_seed", "accelerated_jobs_hold_clock", "exploration_noise")}
    comfort_dir, comfort_info = comfort_artifact(args, work)
    t0 = time.perf_counter()
    dep = Daemon(args, "deployment", work, extra, comfort_dir)
    rule = Daemon(args, "rule_alone", work, {"REGULA_RETRAIN_ENABLED": "false", "REGULA_EXPLORE_DAYS": "0"},
                  comfort_dir)
    try:
        last = 0.0
        stopped_early = False
        loads: list[float] = []
        while not (dep.done() & rule.done()):
            if args.max_wall_s is not None and time.perf_counter() - t0 > args.max_wall_s:
                stopped_early = True
                dep.wall_s = dep.wall_s or time.perf_counter() - t0
                rule.wall_s = rule.wall_s or time.perf_counter() - t0
                break
            if time.perf_counter() - last > 60:
                last = time.perf_counter()
                loads.append(os.getloadavg()[0])
                print(f"[{time.perf_counter() - t0:7.0f} s] deployment {dep.ticks()}/{dep.expected_ticks} ticks, "
                      f"rule alone {rule.ticks()}/{rule.expected_ticks}", file=sys.stderr, flush=True)
            time.sleep(5)
    finally:
        dep.stop()
        rule.stop()
    dep_until = last_tick_time(dep)
    res_dep, res_rule = read_store(dep, args, by), read_store(rule, args, by, until=dep_until)
    done_days = round(dep.ticks() * 9.0 / (24 * 60), 3)
    dep.jobs = learning_job_events(Path(dep.log.name))
    load = {"mean": round(sum(loads) / len(loads), 2), "min": round(min(loads), 2), "max": round(max(loads), 2),
            "samples": len(loads)} if loads else None
    summary = summarize(res_dep, res_rule, dep, rule, args, done_days, load)
    png = Path(args.png) if args.png else (Path(args.json).with_suffix(".png") if args.json else work / "deployment.png")
    out = {
        "benchmark": "bench/deployment.py",
        "argv": sys.argv[1:] if argv is None else argv,
        "git_commit": commit,
        "completed": {"days_simulated": done_days, "stopped_at_max_wall_s": stopped_early,
                      "last_tick": dep_until.isoformat() if dep_until else None,
                      "note": "the rule-alone run is compared over the same ticks (up to last_tick)"},
        "settings": {"days": args.days, "start": f"2017-{args.start[0]:02d}-{args.start[1]:02d}", "by": by,
                     "rule": args.rule, "weather": CHAMPAIGN, "sizing_weather": CHICAGO, "prime_vav_minimum": True,
                     "site": str(Path(args.site).relative_to(ROOT)) if Path(args.site).is_relative_to(ROOT) else args.site,
                     "simulation_seed": args.seed, "training_seed": 0, "explore_seed": learning["explore_seed"],
                     "deployment_overrides": extra, "learning_defaults": learning,
                     "comfort_model": comfort_info},
        **summary,
        "learning_events": res_dep["learning_events"],
        "learning_jobs_log": dep.jobs,
        "png": plot(summary, png, by),
        "wall_s": round(time.perf_counter() - t0, 1),
    }
    text = json.dumps(out, indent=2, default=str)
    print(text)
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(text + "\n")
    if not args.workdir:
        shutil.rmtree(work, ignore_errors=True)
    return out


if __name__ == "__main__":
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    main()
