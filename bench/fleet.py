"""Sizing the portfolio's nightly learning: fleet retrain jobs on a local Ray cluster, measured, and the
workers that 1,000 sites x 4 zone groups would need inside a 4-hour window, computed from the measurement.

    python bench/fleet.py [--sites 6] [--zones 15] [--zones-per-group 5] [--days 7] [--algo bcm]
        [--steps 500 2000] [--cpus 2] [--serial-jobs 2] [--seed 0] [--json docs/bench/fleet.json] [--quick]

Each site is a synthetic building (bench/synthetic.py) whose history is the real control loop's
(RBC with operator-like noise, ISO PMV) over ``--days``; its zone groups are floors of
``--zones-per-group`` zones. All sites live in one fresh PostgreSQL database; every job is the real
fleet job (service.learning.fleet.run_job: export, train in a child process, gate, register and
promote or reject), submitted by ``retrain_fleet`` to a local Ray cluster of ``--cpus`` CPUs (one
CPU declared per job). Per ``--steps`` value the whole fleet runs once (a night of its own).

Measured, per job size: wall time of the run, jobs/hour, CPU seconds per job (the Ray worker's and
its training child's, from getrusage), the training child's peak RSS; and, as the baseline in the
same process, ``--serial-jobs`` of the same jobs run one after another without Ray (the single-site
nightly job's way): the ratio of the fleet's jobs/hour to the serial one.

Computed (labelled as such, with its assumptions): the 1-CPU job slots and 4-CPU / 16 GiB Ray worker
pods (deploy/k8s/40-fleet-ray.yaml) needed for ``--target-sites`` x ``--target-groups`` jobs in
``--window-h`` hours, from the measured jobs/hour per slot and from the measured CPU seconds per job;
with two or more ``--steps``, a linear fit of CPU seconds on steps projects the default 20,000-step
job (a projection, not a measurement).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import sys
import tempfile
import time
import uuid
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from bench.provenance import commit_label  # noqa: E402

ADMIN_URL = os.environ.get("REGULA_BENCH_PG_ADMIN_URL", "postgresql+psycopg://postgres@127.0.0.1:5432/test")
POD_CPUS, POD_MEMORY_MB = 4, 16 * 1024  # the RayCluster's worker group "train"
DEFAULT_STEPS = 20_000  # RetrainConfig.steps / REGULA_RETRAIN_STEPS


def site_dict(name: str, zones: int, per_group: int) -> dict:
    return {"site": {"name": name, "comfort_model": "iso"}, "adapter": {"kind": "bacnet", "options": {}},
            "zones": [{"id": f"z{i:03d}", "floor": 1 + i // per_group, "area_m2": 150.0, "height_m": 3.0,
                       "design_occupancy_people": 8.0, "supply_airflow_max_cfm": 1500.0} for i in range(zones)]}


def history(site, days: float, seed: int) -> list[dict]:
    """The transitions the real control loop logs on a synthetic building over ``days``."""
    from bench.fleet_ingest import _Capture
    from bench.synthetic import SyntheticBuilding
    from policies.comfort import IsoPmvComfort
    from service.loop import ControlLoop
    from service.sim.behaviour import BehaviourNoise

    cap = _Capture()
    loop = ControlLoop(site, SyntheticBuilding(site, seed), None, site_id=0, comfort=IsoPmvComfort(),
                       controller="rbc", persister=cap, behaviour=BehaviourNoise(seed=seed, scale=1.0))
    for _ in range(int(days * 24 * 60 / site.site.tick_minutes)):
        loop.tick()
    return [t for b in cap.batches for t in b.transitions]


def _stats(rows: list[dict], key: str) -> dict:
    v = sorted(float(r[key]) for r in rows if r.get(key) is not None)
    if not v:
        return {}
    return {"median": round(statistics.median(v), 2), "mean": round(statistics.fmean(v), 2),
            "p90": round(v[min(len(v) - 1, int(0.9 * len(v)))], 2), "max": round(v[-1], 2), "n": len(v)}


def sizing(jobs_per_hour_per_slot: float, cpu_s_per_job: float, peak_rss_mb: float, target_jobs: int,
           window_h: float) -> dict:
    """Slots and pods for ``target_jobs`` in ``window_h`` hours (computed, not measured)."""
    by_wall = math.ceil(target_jobs / (window_h * jobs_per_hour_per_slot))
    by_cpu = math.ceil(target_jobs * cpu_s_per_job / (window_h * 3600.0))
    # A pod runs as many jobs as its CPUs, or fewer where the jobs' memory does not fit.
    jobs_per_pod = max(1, min(POD_CPUS, int(POD_MEMORY_MB // max(1.0, peak_rss_mb * 1.5))))
    return {"job_slots_from_measured_throughput": by_wall, "job_slots_from_measured_cpu_s": by_cpu,
            "jobs_per_pod": jobs_per_pod,
            "worker_pods_from_measured_throughput": math.ceil(by_wall / jobs_per_pod),
            "worker_pods_from_measured_cpu_s": math.ceil(by_cpu / jobs_per_pod)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sites", type=int, default=6)
    ap.add_argument("--zones", type=int, default=15, help="Zones per site (the example office has 15)")
    ap.add_argument("--zones-per-group", type=int, default=5)
    ap.add_argument("--days", type=float, default=7.0, help="Days of history per site")
    ap.add_argument("--algo", default="bcm")
    ap.add_argument("--steps", type=int, nargs="+", default=[500, 2000])
    ap.add_argument("--fqe-steps", type=int, default=2000, help="The gate's FQE steps (GateConfig default 20,000)")
    ap.add_argument("--cpus", type=int, default=2, help="CPUs of the local Ray cluster")
    ap.add_argument("--serial-jobs", type=int, default=2, help="Jobs of the baseline run without Ray")
    ap.add_argument("--target-sites", type=int, default=1000)
    ap.add_argument("--target-groups", type=int, default=4)
    ap.add_argument("--window-h", type=float, default=4.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--quick", action="store_true", help="A fresh clone's smoke run: 3 sites of 4 zones, 20/60 steps")
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--png", type=Path, default=None)
    ap.add_argument("--recompute", type=Path, default=None,
                    help="Measure nothing: recompute the computed part (and the PNG) from this earlier JSON's "
                         "measurements")
    args = ap.parse_args()
    if args.recompute is not None:
        earlier = json.loads(args.recompute.read_text())
        report(argparse.Namespace(**{**earlier["args"], "json": args.json, "png": args.png,
                                     "recompute": str(args.recompute)}),
               earlier["measured"], earlier["sites"], earlier, measured_at=earlier["commit"])
        return
    if args.quick:
        args.sites, args.zones, args.zones_per_group, args.days = 3, 4, 4, 1.5
        args.algo, args.steps, args.fqe_steps, args.serial_jobs = "bcq", [20, 60], 50, 1
    if args.zones_per_group < 1 or args.zones < args.zones_per_group:
        ap.error("need 1 <= --zones-per-group <= --zones")
    import ray
    from sqlalchemy import create_engine, insert, text

    from policies.rl.fqe import FQEConfig
    from service.learning.fleet import FleetConfig, FleetJob, retrain_fleet, run_job
    from service.learning.gate import GateConfig
    from service.learning.retrain import RetrainConfig
    from service.site import parse_site
    from service.store.db import Store
    from service.store.models import Transition

    load_before = os.getloadavg()
    admin = create_engine(ADMIN_URL, isolation_level="AUTOCOMMIT")
    dbname = f"regula_bench_fleet_{uuid.uuid4().hex[:8]}"
    with admin.connect() as c:
        c.execute(text(f'CREATE DATABASE "{dbname}"'))
    url = ADMIN_URL.rsplit("/", 1)[0] + f"/{dbname}"
    models = Path(tempfile.mkdtemp(prefix="regula-bench-fleet-"))
    store = Store(url)
    results = []
    try:
        store.upgrade()
        sites = {f"bench-{k:03d}": parse_site(site_dict(f"bench-{k:03d}", args.zones, args.zones_per_group))
                 for k in range(args.sites)}
        t = time.perf_counter()
        rows = history(next(iter(sites.values())), args.days, args.seed)
        history_s = time.perf_counter() - t
        ids = {}
        for name, site in sites.items():
            ids[name] = sid = store.ensure_site(site, controller="auto")
            store.ensure_partitions(sid, {r["tick_time"] for r in rows})
            with store.engine.begin() as c:
                c.execute(insert(Transition), [{**r, "site_id": sid} for r in rows])
        groups = sorted({z.group for z in next(iter(sites.values())).zones})
        gate = GateConfig(fqe=FQEConfig(steps=args.fqe_steps))
        for k in range(3):  # again if the raylet misses Ray's fixed 30 s start-up wait (a loaded machine)
            try:
                ray.init(num_cpus=args.cpus, include_dashboard=False, log_to_driver=False)
                break
            except Exception:  # noqa: BLE001
                ray.shutdown()
                if k == 2:
                    raise
        for i, steps in enumerate(args.steps):
            cfg = RetrainConfig(algorithm=args.algo, steps=steps, seed=args.seed, holdout_days=min(1.0, args.days / 4),
                                min_transitions=50, gate=gate)
            fleet_cfg = FleetConfig(retrain=cfg, job_budget_s=3600, job_memory_mb=1024)
            run_report = retrain_fleet(store, sites, models, fleet_cfg, night=f"bench-{steps}-{i}")
            jobs = run_report["jobs"]
            done = [r for r in jobs if r["outcome"] in ("promoted", "rejected")]
            jph = len(done) / run_report["wall_s"] * 3600.0
            # The baseline in this process: the same jobs, one after another, without Ray.
            base = []
            for name in list(sites)[: args.serial_jobs]:
                job = FleetJob(name, ids[name], groups[0], f"serial-{steps}-{i}")
                base.append(run_job(job, sites[name], url, str(models), cfg))
            serial_jph = len(base) / sum(r["wall_s"] for r in base) * 3600.0 if base else None
            results.append({
                "steps": steps, "jobs": len(jobs), "outcomes": run_report["outcomes"], "wall_s": run_report["wall_s"],
                "jobs_per_hour": round(jph, 1), "jobs_per_hour_per_cpu": round(jph / args.cpus, 2),
                "job_wall_s": _stats(done, "wall_s"), "job_cpu_s": _stats(done, "cpu_s"),
                "child_peak_rss_mb": _stats(done, "child_peak_rss_mb"),
                "train_transitions": _stats([{"n": (r.get("transitions") or {}).get("train")} for r in done], "n"),
                "serial_baseline": {"jobs": len(base), "jobs_per_hour": round(serial_jph, 1) if serial_jph else None,
                                    "job_wall_s": _stats(base, "wall_s"), "job_cpu_s": _stats(base, "cpu_s")},
                "ratio_jobs_per_hour_to_serial": round(jph / serial_jph, 3) if serial_jph else None,
                "failures": [{k: r.get(k) for k in ("site", "group", "outcome", "failing_check")}
                             for r in jobs if r["outcome"] not in ("promoted", "rejected")],
            })
        ray.shutdown()
    finally:
        store.close()
        with admin.connect() as c:
            c.execute(text(f"SELECT pg_terminate_backend(pid) FROM pg_stat_activity WHERE datname = '{dbname}'"))
            c.execute(text(f'DROP DATABASE IF EXISTS "{dbname}"'))
        admin.dispose()
        import shutil

        shutil.rmtree(models, ignore_errors=True)

    sites_info = {"count": args.sites, "zones": args.zones,
                  "zone_groups": math.ceil(args.zones / args.zones_per_group), "history_days": args.days,
                  "transitions_per_site": len(rows), "history_generation_s": round(history_s, 1)}
    report(args, results, sites_info, {"load_average_before": [round(x, 2) for x in load_before],
                                       "load_average_after": [round(x, 2) for x in os.getloadavg()]})


def report(args, results: list[dict], sites_info: dict, load: dict, measured_at: str | None = None) -> None:
    """The computed sizing beside the measurements; prints and writes the JSON and the PNG."""
    target_jobs = args.target_sites * args.target_groups
    computed = []
    for r in results:
        if not r["job_cpu_s"]:
            continue
        computed.append({"job_size_steps": r["steps"], **sizing(r["jobs_per_hour_per_cpu"], r["job_cpu_s"]["mean"],
                                                                r["child_peak_rss_mb"].get("max", 1024.0),
                                                                target_jobs, args.window_h)})
    projection = None
    pts = [(r["steps"], r["job_cpu_s"]["mean"]) for r in results if r["job_cpu_s"]]
    slope = None
    if len({s for s, _ in pts}) >= 2:
        xs, ys = zip(*pts)
        mx, my = statistics.fmean(xs), statistics.fmean(ys)
        slope = sum((x - mx) * (y - my) for x, y in pts) / sum((x - mx) ** 2 for x in xs)
    if slope is not None and slope <= 0:
        projection = {"what": "not projected: the measured CPU s per job did not grow with steps between the "
                              f"measured sizes ({sorted({s for s, _ in pts})}): fixed costs dominate them"}
    elif slope is not None:
        fixed = my - slope * mx
        cpu_default = fixed + slope * DEFAULT_STEPS
        peak = max(r["child_peak_rss_mb"].get("max", 1024.0) for r in results)
        # Throughput per slot at the projected size: the measured CPU efficiency carried over.
        eff = statistics.fmean(r["jobs_per_hour_per_cpu"] * r["job_cpu_s"]["mean"] / 3600.0 for r in results)
        projection = {"what": f"linear fit of the measured CPU s per job on steps, evaluated at {DEFAULT_STEPS} steps "
                              "(a projection beyond the measured sizes, not a measurement)",
                      "cpu_s_fixed": round(fixed, 2), "cpu_s_per_step": round(slope, 5),
                      "cpu_s_per_job_at_default_steps": round(cpu_default, 1),
                      **sizing(eff * 3600.0 / cpu_default, cpu_default, peak, target_jobs, args.window_h)}
    summary = {
        "args": vars(args) | {"json": str(args.json) if args.json else None, "png": str(args.png) if args.png else None},
        "commit": measured_at or commit_label(), "cpu_count": os.cpu_count(),
        **({"computed_at_commit": commit_label()} if measured_at else {}),
        "load_average_before": load.get("load_average_before"), "load_average_after": load.get("load_average_after"),
        "seeds": {"history": args.seed, "training": args.seed}, "sites": sites_info,
        "measured": results,
        "computed": {
            "target": {"sites": args.target_sites, "zone_groups_per_site": args.target_groups, "jobs": target_jobs,
                       "window_h": args.window_h},
            "assumptions": [
                "one job per (site, zone group), 1 CPU each (FleetConfig.job_cpus), jobs independent",
                "a production job costs what the measured job of the same size cost here (same algorithm, steps, "
                "history size and gate); a bigger history or more steps costs more",
                "from throughput: the measured jobs/hour per CPU of this machine's local cluster (includes Ray, "
                "worker start, queueing; and this machine's load from other processes, so conservative)",
                "from CPU s: a dedicated core per slot, no overhead beyond what the jobs' own CPU time measured",
                f"a worker pod is the RayCluster's worker group: {POD_CPUS} CPUs, {POD_MEMORY_MB} MiB; a job needs "
                "1.5 x the training child's measured peak RSS",
            ],
            "per_measured_job_size": computed,
            "projection_to_default_steps": projection,
        },
    }
    text_out = json.dumps(summary, indent=2)
    print(text_out)
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(text_out + "\n")
    png = args.png or (args.json.with_suffix(".png") if args.json else None)
    if png and results:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, (a1, a2) = plt.subplots(1, 2, figsize=(10, 3.8))
        steps = [r["steps"] for r in results]
        x = range(len(steps))
        a1.bar([i - 0.2 for i in x], [r["jobs_per_hour"] for r in results], 0.4, label=f"Ray, {args.cpus} CPUs")
        a1.bar([i + 0.2 for i in x], [r["serial_baseline"]["jobs_per_hour"] or 0 for r in results], 0.4,
               label="serial, no Ray")
        a1.set_xticks(list(x), [f"{s} steps" for s in steps])
        a1.set_ylabel("jobs / hour (measured)")
        a1.legend(fontsize=7)
        a1.set_title(f"{args.sites} sites x {sites_info['zone_groups']} groups, {args.algo}", fontsize=9)
        for c in computed:
            a2.bar(f"{c['job_size_steps']} steps\n(measured size)", c["worker_pods_from_measured_cpu_s"], color="C0")
        if projection and "worker_pods_from_measured_cpu_s" in projection:
            a2.bar(f"{DEFAULT_STEPS} steps\n(projected)", projection["worker_pods_from_measured_cpu_s"], color="C1")
        a2.set_ylabel(f"{POD_CPUS}-CPU worker pods (computed)")
        a2.set_title(f"{target_jobs} jobs in {args.window_h:g} h, from measured CPU s/job", fontsize=9)
        fig.tight_layout()
        fig.savefig(png, dpi=110)
        print(f"wrote {png}", file=sys.stderr)




if __name__ == "__main__":
    main()
