"""Fleet learning on Ray: the night's retrain of every (site, zone group) of one shared store, fanned out
as Ray tasks (``regula fleet retrain``).

A job is the single-site nightly job itself - :func:`service.learning.retrain.retrain_site` for one
zone group: export, train in a child process within its budget, gate, register and promote or reject
in that site's registry - run in a Ray worker that declares its CPUs and memory. Around it:

* **due**: a (site, group) is due unless a candidate of this night is already in its registry
  (``metrics.fleet_night``); a rerun the same night skips those (``already_done``) and retries
  only what failed, so nothing is promoted twice;
* **budget**: the job's training gets the job's budget (the child is killed at it and its bundle
  removed); the driver kills a job still running ``kill_grace_s`` later (export or gate overrunning),
  and removes what it left; jobs still running when the night window closes are killed the same way;
* **lost workers**: Ray retries a task whose worker died (``max_retries``); the retry removes the
  unregistered bundle its predecessor left, and finishes a promotion its predecessor had passed the
  gate for but not made;
* **isolation**: a job's failure is its row in the report; every other job runs on.

Ray is an optional extra (``pip install 'regula[fleet]'``): it is imported only here, in functions.
"""

from __future__ import annotations

import logging
import os
import re
import resource
import shutil
import socket
import time
from collections import Counter
from dataclasses import asdict, dataclass, field, replace
from datetime import datetime, timedelta
from pathlib import Path
from urllib.parse import urlparse

from service.learning.registry import ALL_GROUPS, PolicyRegistry
from service.learning.retrain import RetrainConfig, retrain_site
from service.site import SiteConfig, SiteFileError, load_site
from service.store.db import Store
from service.store.models import ModelRecord
from service.store.queries import list_sites

log = logging.getLogger(__name__)

FLEET_ACTOR = "fleet"
NIGHT_KEY = "fleet_night"  # in the registered candidate's metrics: the night whose job made it
# A night runs from noon to noon UTC: a run at 02:00 and a rerun at 05:00 belong to the same night.
NIGHT_ROLLOVER = timedelta(hours=12)
LIVE_CONTROLLER = "auto"  # the store's rows of live daemons (simulation runs carry their controller)


class FleetError(RuntimeError):
    """The fleet run cannot start (Ray missing or unreachable, no store); nothing was changed."""


@dataclass(frozen=True)
class FleetConfig:
    retrain: RetrainConfig = field(default_factory=RetrainConfig)
    job_budget_s: float = 3600.0  # one job: export + train + gate + register
    kill_grace_s: float = 30.0  # past the budget, the driver kills the worker (training stops at the budget)
    job_cpus: float = 1.0
    # Declared to Ray's scheduler; the training child's own limit is retrain.memory_limit_mb.
    job_memory_mb: int = 8192
    max_retries: int = 2  # retries of a job whose worker died (node lost, OOM-killed, SIGKILL)
    window_s: float | None = None  # the night window: what still runs when it closes is killed
    poll_s: float = 1.0


@dataclass(frozen=True)
class FleetJob:
    site_name: str
    site_id: int
    group: str
    night: str

    @property
    def key(self) -> str:
        return f"{self.site_name}/{self.group}"


def night_of(now: datetime) -> str:
    """The night a run at ``now`` (UTC) belongs to."""
    return (now - NIGHT_ROLLOVER).date().isoformat()


def site_model_dir(model_root: Path, site_name: str) -> Path:
    """Where a site's fleet-trained bundles live (on the volume the workers and daemons share)."""
    return Path(model_root) / "sites" / re.sub(r"[^A-Za-z0-9_.\-]", "_", site_name)


def _bundles_dir(site_dir: Path, group: str) -> Path:
    return site_dir / "bundles" / group.replace("*", "all")  # as retrain._new_bundle_dir names it


def _zone_group(group: str) -> str | None:
    return None if group == ALL_GROUPS else group


def tonight_record(registry: PolicyRegistry, group: str, night: str) -> ModelRecord | None:
    """The candidate this night's job registered for ``group``, if any."""
    rows = [m for m in registry.list() if m.kind == "policy" and m.zone_group == _zone_group(group)
            and (m.metrics or {}).get(NIGHT_KEY) == night]
    return rows[-1] if rows else None


def _resumable(rec: ModelRecord) -> bool:
    """Registered, passed the gate, never promoted: its job died between register and promote."""
    gate = (rec.metrics or {}).get("gate") or {}
    return rec.status == "registered" and rec.promoted_at is None and bool(gate.get("passed"))


def sweep_unregistered(registry: PolicyRegistry, site_dir: Path, group: str) -> list[str]:
    """Remove the group's bundle directories no registry row names: what a killed job left half-written."""
    bundles = _bundles_dir(site_dir, group)
    if not bundles.is_dir():
        return []
    known = {str(Path(m.path).resolve()) for m in registry.list()}
    removed = []
    for d in sorted(bundles.iterdir()):
        if str(d.resolve()) not in known:
            shutil.rmtree(d, ignore_errors=True)
            removed.append(str(d))
    return removed


def _store_url(driver_url: str) -> str:
    """The store a worker opens: its own ``REGULA_DATABASE_URL`` when it has one (the Secret on a
    cluster; the driver sends no password), which must name the driver's store; else the driver's."""
    from sqlalchemy.engine import make_url

    own = os.environ.get("REGULA_DATABASE_URL")
    if not own:
        return driver_url
    mine, theirs = make_url(own), make_url(driver_url)
    if (mine.drivername, mine.host, mine.port, mine.database) != (theirs.drivername, theirs.host, theirs.port,
                                                                   theirs.database):
        raise FleetError(f"this worker's store {mine.render_as_string(hide_password=True)} is not the "
                         f"driver's {theirs.render_as_string(hide_password=True)}")
    return own


def _summary(g: dict) -> dict:
    """A job's row from the group report of retrain_site."""
    outcome = g.get("outcome", "failed")
    gate = g.get("gate") or {}
    failing = {"rejected": ", ".join(gate.get("failed_checks", [])), "failed": g.get("error"),
               "skipped": g.get("reason")}.get(outcome)
    data = g.get("data") or {}
    return {"outcome": outcome, "failing_check": failing or None, "candidate": g.get("candidate"),
            "incumbent": g.get("incumbent"),
            "gate_checks": {k: bool(v.get("passed")) for k, v in (gate.get("checks") or {}).items()},
            "transitions": {"train": (data.get("train") or {}).get("transitions"),
                            "holdout": (data.get("holdout") or {}).get("transitions")},
            "train_s": g.get("duration_s")}


def run_job(job: FleetJob, site: SiteConfig, database_url: str, model_root: str, cfg: RetrainConfig,
            clock=None, threads: int = 1) -> dict:
    """One (site, group) job, in a Ray worker (or in-process). Never raises: the row says what happened."""
    t0 = time.perf_counter()
    cpu0 = _cpu_s()
    row: dict = {"site": job.site_name, "group": job.group, "night": job.night, "pid": os.getpid()}
    if clock is not None:
        import ray

        row["attempt"] = ray.get(clock.start.remote(job.key, os.getpid()))
    store = None
    try:
        import torch

        torch.set_num_threads(max(1, threads))  # the job's declared CPUs, not the node's
        store = Store(_store_url(database_url))
        registry = PolicyRegistry(store, job.site_id)
        site_dir = site_model_dir(Path(model_root), job.site_name)
        row["removed_leftovers"] = sweep_unregistered(registry, site_dir, job.group)
        done = tonight_record(registry, job.group, job.night)
        if done is not None and _resumable(done):
            registry.promote(done.id, actor=FLEET_ACTOR, zone_group=done.zone_group)
            row.update(outcome="promoted", failing_check=None, resumed=True,
                       candidate={"id": done.id, "version": done.version, "path": done.path})
        elif done is not None:
            row.update(outcome="already_done", failing_check=None,
                       candidate={"id": done.id, "version": done.version, "status": done.status})
        else:
            comfort = None
            if site.adapter.kind == "energyplus":  # the gate's closed-loop replay scores comfort with it
                from policies.comfort_gbdt import load_default_comfort

                comfort, _ = load_default_comfort(Path(model_root), site.site.comfort_model)
            report = retrain_site(store, site, job.site_id, registry, cfg, site_dir, groups=[job.group],
                                  comfort=comfort, actor=FLEET_ACTOR, extra_metrics={NIGHT_KEY: job.night})
            row.update(_summary(report["groups"][0]))
    except Exception as exc:  # noqa: BLE001 - one site's failure is its own row, never the fleet's
        row.update(outcome="failed", failing_check=f"{type(exc).__name__}: {exc}")
    finally:
        if store is not None:
            store.close()
        row["wall_s"] = round(time.perf_counter() - t0, 2)
        # CPU time of the job: this worker's and its training child's (waited for, so counted)
        row["cpu_s"] = round(_cpu_s() - cpu0, 2)
        row["child_peak_rss_mb"] = round(resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024, 1)
    return row


def _cpu_s() -> float:
    me, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return me.ru_utime + me.ru_stime + kids.ru_utime + kids.ru_stime


class JobClock:
    """A Ray actor: when each job's current attempt started and how many attempts it had (the
    driver enforces the budget from the worker's start, not from the submission)."""

    def __init__(self):
        self.started: dict[str, tuple[float, int]] = {}
        self.attempts: Counter = Counter()

    def start(self, key: str, pid: int) -> int:
        self.attempts[key] += 1
        self.started[key] = (time.time(), pid)
        return self.attempts[key]

    def elapsed(self) -> dict[str, tuple[float, int, int]]:
        now = time.time()
        return {k: (now - t, pid, self.attempts[k]) for k, (t, pid) in self.started.items()}


# ------------------------------------------------------------------------------------------ the driver
def _probe(host: str, port: int, timeout_s: float) -> None:
    with socket.create_connection((host, port), timeout=timeout_s):
        pass


def connect(address: str, *, local_cpus: int | None = None, timeout_s: float = 10.0) -> bool:
    """Connect this process to Ray: ``local`` (start a cluster on this machine), ``auto`` (the one
    running here), ``ray://HOST:PORT`` (Ray client) or ``HOST:PORT`` (a head's GCS). FleetError,
    naming the address, if Ray is missing or the cluster does not answer within ``timeout_s``.
    Returns whether this call connected (False: the process already was, e.g. a test's cluster)."""
    u = None
    if address not in ("local", "auto"):
        try:
            u = urlparse(address if "://" in address else f"tcp://{address}")
            port = u.port
        except ValueError:
            u = port = None
        if u is None or not u.hostname or u.scheme not in ("ray", "tcp") or (u.scheme == "tcp" and not port):
            raise FleetError(f"not a Ray address: {address!r} (ray://HOST:PORT, HOST:PORT, auto or local)")
    try:
        import ray
    except ImportError:
        raise FleetError("Ray is not installed: pip install 'regula[fleet]'") from None
    try:
        if u is not None:  # fail fast on a dead address: ray.init would retry for a while
            _probe(u.hostname, port or 10001, timeout_s)
        if ray.is_initialized():
            return False
        if address == "local":
            ray.init(num_cpus=local_cpus, include_dashboard=False, log_to_driver=False)
            return True
        ray.init(address=address, log_to_driver=False)
    except FleetError:
        raise
    except Exception as exc:  # noqa: BLE001 - socket errors, Ray's ConnectionError, ...
        raise FleetError(f"Ray cluster unreachable at {address}: {type(exc).__name__}: {exc}") from None
    return True


def disconnect() -> None:
    import ray

    ray.shutdown()


def load_site_dir(site_dir: Path) -> tuple[dict[str, SiteConfig], list[str]]:
    """Every site TOML of ``site_dir`` by site name, and the files refused (with why)."""
    sites, refused = {}, []
    for path in sorted(Path(site_dir).glob("*.toml")):
        try:
            site = load_site(path)
        except SiteFileError as exc:
            refused.append(str(exc))
            continue
        if site.site.name in sites:
            refused.append(f"{path}: site {site.site.name!r} is already defined by another file")
            continue
        sites[site.site.name] = site
    return sites, refused


def _row(job: FleetJob | None, site: str, group: str, night: str, outcome: str, failing: str | None,
         **kw) -> dict:
    return {"site": job.site_name if job else site, "group": job.group if job else group, "night": night,
            "outcome": outcome, "failing_check": failing, "wall_s": 0.0, **kw}


def plan(store: Store, sites: dict[str, SiteConfig], night: str,
         names: list[str] | None = None) -> tuple[list[FleetJob], list[dict]]:
    """The night's due jobs, and the rows of those that are not (done earlier tonight, or no site file)."""
    rows_by_name = {r.name: r for r in (list_sites(store, names=names) if names
                                        else list_sites(store, controller=LIVE_CONTROLLER))}
    jobs, rows = [], []
    for name in names or []:
        if name not in rows_by_name:
            rows.append(_row(None, name, ALL_GROUPS, night, "failed", f"no site named {name!r} in the store"))
    for name, srow in rows_by_name.items():
        site = sites.get(name)
        if site is None:
            rows.append(_row(None, name, ALL_GROUPS, night, "failed", f"no site file for {name!r}"))
            continue
        registry = PolicyRegistry(store, srow.id)
        for group in sorted({z.group for z in site.zones}):
            job = FleetJob(name, srow.id, group, night)
            rec = tonight_record(registry, group, night)
            if rec is not None and not _resumable(rec):
                rows.append(_row(job, name, group, night, "already_done", None,
                                 candidate={"id": rec.id, "version": rec.version, "status": rec.status}))
            else:
                jobs.append(job)
    return jobs, rows


def retrain_fleet(store: Store, sites: dict[str, SiteConfig], model_root: Path, cfg: FleetConfig, *,
                  names: list[str] | None = None, night: str | None = None, now: datetime | None = None,
                  metrics=None) -> dict:
    """Plan the night's jobs and run them on the connected Ray cluster (see :func:`connect`)."""
    import ray
    from ray.exceptions import RayError, TaskCancelledError
    from sqlalchemy.engine import make_url

    t0 = time.perf_counter()
    started_at = (now or datetime.utcnow())
    night = night or night_of(started_at)
    jobs, rows = plan(store, sites, night, names)
    # The driver never sends the store's password: a cluster's workers have it (REGULA_DATABASE_URL).
    url = make_url(store.url).set(password=None).render_as_string(hide_password=False) \
        if not store.url.startswith("sqlite") else store.url
    retrain_cfg = replace(cfg.retrain, time_budget_s=min(cfg.retrain.time_budget_s, cfg.job_budget_s))
    clock = ray.remote(num_cpus=0)(JobClock).remote()
    task = ray.remote(run_job)
    pending: dict = {}
    for job in jobs:
        opts = task.options(num_cpus=cfg.job_cpus, memory=int(cfg.job_memory_mb * 1024 * 1024),
                            max_retries=cfg.max_retries, retry_exceptions=False, name=f"regula-fleet:{job.key}")
        ref = opts.remote(job, sites[job.site_name], url, str(model_root), retrain_cfg, clock,
                          max(1, int(cfg.job_cpus)))
        pending[ref] = job
    killed: dict = {}
    elapsed: dict = {}
    while pending:
        ready, _ = ray.wait(list(pending), num_returns=len(pending), timeout=cfg.poll_s)
        for ref in ready:
            job = pending.pop(ref)
            rows.append(_collect(ref, job, killed.get(ref), elapsed.get(job.key), ray, RayError,
                                 TaskCancelledError))
            if ref in killed:  # the worker died mid-job: what it wrote and nobody registered goes
                _sweep_after_kill(store, model_root, job, rows[-1])
        if not pending:
            break
        elapsed = ray.get(clock.elapsed.remote())
        window_closed = cfg.window_s is not None and time.perf_counter() - t0 > cfg.window_s
        for ref, job in pending.items():
            if ref in killed:
                continue
            e = elapsed.get(job.key)
            if e is not None and e[0] > cfg.job_budget_s + cfg.kill_grace_s:
                killed[ref] = (f"killed over its budget of {cfg.job_budget_s:g} s "
                               f"(+{cfg.kill_grace_s:g} s grace)")
            elif window_closed:
                killed[ref] = (f"killed: the night window of {cfg.window_s:g} s closed"
                               + ("" if e is not None else " before it started"))
            else:
                continue
            ray.cancel(ref, force=True, recursive=True)
    attempts = ray.get(clock.elapsed.remote())
    ray.kill(clock)
    for r in rows:
        a = attempts.get(f"{r['site']}/{r['group']}")
        if a is not None:
            r["attempts"] = a[2]
    rows.sort(key=lambda r: (r["site"], r["group"]))
    wall = time.perf_counter() - t0
    if metrics is not None:
        for r in rows:
            metrics.observe_job(r["outcome"], r.get("wall_s") or 0.0)
        metrics.observe_run(wall)
    outcomes = Counter(r["outcome"] for r in rows)
    ran = [r for r in rows if r["outcome"] in ("promoted", "rejected", "skipped", "failed", "timeout")
           and r.get("wall_s")]
    return {"night": night, "started_at": started_at.isoformat(), "wall_s": round(wall, 2), "jobs": rows,
            "outcomes": dict(sorted(outcomes.items())), "jobs_submitted": len(jobs),
            "jobs_per_hour": round(len(ran) / wall * 3600.0, 1) if ran and wall > 0 else None,
            "cluster": {k: v for k, v in ray.cluster_resources().items() if k in ("CPU", "memory")},
            "config": _json_config(cfg)}


def _collect(ref, job: FleetJob, killed: str | None, elapsed, ray, RayError, TaskCancelledError) -> dict:
    try:
        return ray.get(ref)
    except TaskCancelledError:
        return _row(job, "", "", job.night, "timeout", killed or "cancelled",
                    wall_s=round(elapsed[0], 2) if elapsed else 0.0)
    except RayError as exc:  # the worker died more often than max_retries allows, or the task could not run
        text = str(exc).strip().splitlines()
        lost = type(exc).__name__ in ("WorkerCrashedError", "NodeDiedError", "OutOfMemoryError",
                                      "RaySystemError", "LocalRayletDiedError", "ObjectLostError")
        return _row(job, "", "", job.night, "lost" if lost else "failed",
                    f"{type(exc).__name__}: {text[0] if text else ''}"[:500])


def _sweep_after_kill(store: Store, model_root: Path, job: FleetJob, row: dict) -> None:
    try:
        site_dir = site_model_dir(Path(model_root), job.site_name)
        row["removed_leftovers"] = sweep_unregistered(PolicyRegistry(store, job.site_id), site_dir, job.group)
    except Exception as exc:  # noqa: BLE001 - the next run's job sweeps again
        log.warning("could not remove what %s left: %s", job.key, exc)


def _json_config(cfg: FleetConfig) -> dict:
    import json

    return json.loads(json.dumps(asdict(cfg), default=str))
