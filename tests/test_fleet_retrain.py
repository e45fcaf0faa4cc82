"""Fleet learning on a real local Ray cluster (2 CPUs) over ten small synthetic sites in one real
PostgreSQL store: every job finishes; a worker killed mid-training is retried and its retry completes,
leaving nothing half-written; a site with corrupt transitions fails alone, with its reason; a job
over its budget is killed and leaves no bundle; a rerun the same night (the CLI, a second driver on
the same cluster) promotes nothing twice; an unreachable address fails fast, naming it."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from datetime import datetime, timedelta
from pathlib import Path

import pytest
import tomli_w
from sqlalchemy import insert, select, text

from policies.comfort import IsoPmvComfort
from policies.rl.fqe import FQEConfig
from service.learning.fleet import FleetConfig, connect, night_of, retrain_fleet, site_model_dir
from service.learning.gate import GateConfig
from service.learning.registry import PolicyRegistry
from service.learning.retrain import RetrainConfig
from service.metrics import FleetMetrics
from service.site import parse_site
from service.store.db import Store
from service.store.models import ModelRecord, Transition
from tests.conftest import REPO, fresh_pg_database, require_module

# A job is the real nightly job (a training child process each): minutes on a loaded 2-core machine.
pytestmark = [pytest.mark.postgres, pytest.mark.timeout(1800)]
ray = require_module("ray", "pip install -e '.[fleet]'")

N_SITES = 10
CORRUPT = "site-09"  # its transitions were logged with an 18-feature state
VICTIM = "site-00"  # its worker is killed mid-training (first submitted: it starts at once)
NIGHT = "2026-12-15"
ZONES = 4
TICKS = 240  # 36 h of 9-minute ticks: ~950 transitions a site


def site_dict(name: str) -> dict:
    # A BACnet site: the gate's checks are FQE and safety on held-out data (no closed-loop replay).
    return {"site": {"name": name, "comfort_model": "iso"}, "adapter": {"kind": "bacnet", "options": {}},
            "zones": [dict(id=f"z{i}", floor=1, area_m2=150.0, height_m=3.0, design_occupancy_people=8.0,
                           supply_airflow_max_cfm=1500.0) for i in range(ZONES)]}


def history(seed: int) -> list[dict]:
    """The transitions of TICKS ticks of the real control loop (RBC with operator-like noise) on a
    synthetic building."""
    from bench.fleet_ingest import _Capture
    from bench.synthetic import SyntheticBuilding
    from service.loop import ControlLoop
    from service.sim.behaviour import BehaviourNoise

    site = parse_site(site_dict("template"))
    cap = _Capture()
    loop = ControlLoop(site, SyntheticBuilding(site, seed), None, site_id=0, comfort=IsoPmvComfort(),
                       controller="rbc", persister=cap, behaviour=BehaviourNoise(seed=seed, scale=1.0))
    for _ in range(TICKS):
        loop.tick()
    return [t for b in cap.batches for t in b.transitions]


def fast(**gate) -> RetrainConfig:
    """A few training and FQE steps: what is tested is the fleet around the job, not the learning."""
    g = {"fqe": FQEConfig(steps=30, n_bootstrap=2), "energy_tolerance_pct": 25.0, "tdis_tolerance_kh_per_zone": 1.0}
    return RetrainConfig(algorithm="bcq", steps=20, holdout_days=0.5, min_transitions=100, memory_limit_mb=8192,
                         hparams={"batch_size": 64}, gate=GateConfig(**{**g, **gate}))


@pytest.fixture(scope="module")
def fleet(tmp_path_factory):
    """A fresh database with ten live sites and their transitions, and a local Ray cluster."""
    with fresh_pg_database("regula_fleet") as url:
        yield from _fleet(url, tmp_path_factory)


def _fleet(url, tmp_path_factory):
    tmp = tmp_path_factory.mktemp("fleet")
    store = Store(url)
    store.upgrade()
    rows = history(0)
    t_last = max(r["tick_time"] for r in rows)
    site_dir = tmp / "sites"
    site_dir.mkdir()
    sites = {}
    for k in range(N_SITES):
        sname = f"site-{k:02d}"
        (site_dir / f"{sname}.toml").write_text(tomli_w.dumps(site_dict(sname)))
        sites[sname] = parse_site(site_dict(sname))
        sid = store.ensure_site(sites[sname], controller="auto")
        store.ensure_partitions(sid, {r["tick_time"] for r in rows})
        bad = sname == CORRUPT
        with store.engine.begin() as c:
            c.execute(insert(Transition), [{**r, "site_id": sid, **({"state": r["state"][:18]} if bad else {})}
                                           for r in rows])
    sim = store.ensure_site(sites["site-01"], controller="rbc", name="a simulation run")  # not a live site
    start_local_cluster(2)
    yield {"url": url, "store": store, "sites": sites, "site_dir": site_dir, "models": tmp / "models",
           "t_last": t_last, "sim_id": sim, "rows": rows}
    ray.shutdown()
    store.close()


def start_local_cluster(cpus: int, tries: int = 3) -> None:
    """ray.init of a local cluster; again when its raylet misses Ray's fixed 30 s start-up wait (a
    loaded machine), up to ``tries`` times."""
    for k in range(tries):
        try:
            ray.init(num_cpus=cpus, include_dashboard=False, log_to_driver=False)
            return
        except Exception:  # noqa: BLE001 - "The current node timed out during startup"
            ray.shutdown()
            if k == tries - 1:
                raise


def _training_children(marker: str) -> list[tuple[int, int]]:
    """(pid, parent pid) of the retrain_worker processes whose command line contains ``marker``."""
    out = []
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            cmd = (d / "cmdline").read_bytes().split(b"\0")
            if b"service.learning.retrain_worker" in cmd and any(marker.encode() in a for a in cmd):
                ppid = int((d / "stat").read_text().rsplit(")", 1)[1].split()[1])
                out.append((int(d.name), ppid))
        except (OSError, ValueError, IndexError):
            continue
    return out


def _alive(pid: int) -> bool:
    try:
        return (Path("/proc") / str(pid) / "stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def _leftovers(models: Path, store: Store, sites) -> list[str]:
    """Bundle directories on disk that no registry row names."""
    with store.sessions() as s:
        known = {str(Path(p).resolve()) for p in s.scalars(select(ModelRecord.path))}
    return [str(d) for name in sites for d in (site_model_dir(models, name) / "bundles").glob("*/*")
            if str(d.resolve()) not in known]


def _models(store: Store) -> list[tuple]:
    with store.sessions() as s:
        return [(m.id, m.site_id, m.status, m.zone_group) for m in s.scalars(select(ModelRecord).order_by(ModelRecord.id))]


def test_every_job_finishes_a_killed_worker_is_retried_and_corrupt_data_fails_alone(fleet):
    store, models = fleet["store"], fleet["models"]
    metrics = FleetMetrics()
    result: dict = {}
    run = threading.Thread(target=lambda: result.update(retrain_fleet(
        store, fleet["sites"], models, FleetConfig(retrain=fast(), job_budget_s=1200, max_retries=2), night=NIGHT,
        metrics=metrics)))
    run.start()
    killed = None
    deadline = time.monotonic() + 600
    while killed is None and run.is_alive() and time.monotonic() < deadline:
        found = _training_children(f"/sites/{VICTIM}/")
        if found:  # the victim is training: kill the Ray worker that runs its job
            child, worker = found[0]
            os.kill(worker, signal.SIGKILL)
            killed = (child, worker)
        time.sleep(0.1)
    run.join(timeout=1500)
    assert not run.is_alive(), "the fleet run did not finish"
    assert killed is not None, "the victim's training child was never seen"
    report = result
    rows = {r["site"]: r for r in report["jobs"]}
    assert set(rows) == set(fleet["sites"])  # the simulation run is not a live site: no job
    assert {r["group"] for r in report["jobs"]} == {"floor-1"}
    # Every job finished (promoted or rejected by the gate), except the corrupt one, alone, with its reason.
    for name, r in rows.items():
        if name != CORRUPT:
            assert r["outcome"] in ("promoted", "rejected"), json.dumps(r)[:2000]
            assert r["wall_s"] > 0 and r["candidate"]["id"]
    bad = rows[CORRUPT]
    assert bad["outcome"] == "failed" and "18-feature state" in bad["failing_check"], bad
    # The killed worker's job ran again, in another worker, and completed; the training child died with
    # its worker (no orphan went on writing) and what it left was removed by the retry.
    victim = rows[VICTIM]
    assert victim["attempts"] == 2 and victim["attempt"] == 2 and victim["pid"] != killed[1], victim
    assert all(f"/sites/{VICTIM}/" in p for p in victim["removed_leftovers"])
    for _ in range(50):
        if not _alive(killed[0]):
            break
        time.sleep(0.1)
    assert not _alive(killed[0]), "the training child outlived its killed worker"
    assert all(r.get("attempts") == 1 for n, r in rows.items() if n != VICTIM)
    assert _leftovers(models, store, fleet["sites"]) == []
    # One candidate per site registered tonight, tagged with the night; promoted ones serve their group.
    recs = [m for m in _models(store)]
    assert len(recs) == N_SITES - 1
    with store.sessions() as s:
        assert all(m.metrics["fleet_night"] == NIGHT for m in s.scalars(select(ModelRecord)))
    for name, r in rows.items():
        if r["outcome"] == "promoted":
            sid = store.site_id(name)
            assert PolicyRegistry(store, sid).promoted()["floor-1"].id == r["candidate"]["id"]
    # Metrics per outcome.
    sample = {(s.labels.get("outcome"), s.name): s.value for m in metrics.registry.collect() for s in m.samples
              if s.name == "regula_fleet_jobs_total"}
    for outcome in ("promoted", "rejected", "failed"):
        assert sample[(outcome, "regula_fleet_jobs_total")] == report["outcomes"].get(outcome, 0)
    assert report["outcomes"]["failed"] == 1 and report["jobs_per_hour"] > 0
    fleet["first"] = report


def test_a_job_over_its_budget_is_killed_and_leaves_no_bundle(fleet):
    """A job stuck past its budget (its export waits on a lock the test holds) is killed by the driver
    and reported; the half-written bundle an earlier attempt left is gone; nothing is registered and
    no incumbent changes. (Training over its budget inside the job: tests/test_retrain.py, same path.)"""
    store, models = fleet["store"], fleet["models"]
    name = "site-slow"
    site = parse_site(site_dict(name))
    sid = store.ensure_site(site, controller="auto")
    store.ensure_partitions(sid, {r["tick_time"] for r in fleet["rows"]})
    with store.engine.begin() as c:
        c.execute(insert(Transition), [{**r, "site_id": sid} for r in fleet["rows"]])
    half = site_model_dir(models, name) / "bundles" / "floor-1" / "20261215T020000000000-bcq"
    half.mkdir(parents=True)
    (half / "policy.pt.partial").write_bytes(b"\0" * 1024)
    before = _models(store)
    cfg = FleetConfig(retrain=fast(), job_budget_s=4, kill_grace_s=1, poll_s=0.5)
    with store.engine.connect() as lock:
        # The store ends a transaction idle for 60 s; this one waits on purpose for as long as the
        # fleet job takes (longer on a loaded machine), so it lifts that limit for itself.
        lock.execute(text("SET LOCAL idle_in_transaction_session_timeout = 0"))
        lock.execute(text("LOCK TABLE transitions IN ACCESS EXCLUSIVE MODE"))  # until this transaction ends
        t0 = time.monotonic()
        report = retrain_fleet(store, {name: site}, models, cfg, names=[name], night=NIGHT)
        took = time.monotonic() - t0
        lock.rollback()
    (row,) = report["jobs"]
    assert row["outcome"] == "timeout" and "budget of 4 s" in row["failing_check"], row
    assert 5 <= row["wall_s"] < 20 and took < 60  # killed before the store's 20 s lock timeout
    assert not half.exists() and _leftovers(models, store, [name]) == []
    assert _models(store) == before  # nothing registered, nothing promoted


def test_a_rerun_the_same_night_promotes_nothing_twice(fleet, tmp_path):
    """The CLI, as the CronJob runs it: a second driver on the same cluster, the same night."""
    store = fleet["store"]
    first = fleet.get("first")
    if first is None:
        pytest.skip("needs the first fleet run")
    before = _models(store)
    gcs = ray.get_runtime_context().gcs_address
    env = {**os.environ, "REGULA_DATABASE_URL": fleet["url"], "REGULA_MODEL_DIR": str(fleet["models"]),
           "PYTHONPATH": str(REPO), "REGULA_FLEET_SITE_DIR": str(fleet["site_dir"])}
    out = tmp_path / "rerun.json"
    prom = tmp_path / "fleet.prom"
    p = subprocess.run([sys.executable, "-m", "service.cli", "fleet", "retrain", "--address", gcs, "--night", NIGHT,
                        "--json", str(out), "--metrics-file", str(prom), "--steps", "40", "--algo", "bcq"],
                       env=env, capture_output=True, text=True, timeout=600, cwd=REPO, check=False)
    assert p.returncode == 1, p.stderr[-3000:]  # the corrupt site fails again (a rerun retries failures)
    report = json.loads(out.read_text())
    rows = {r["site"]: r for r in report["jobs"]}
    assert {n for n, r in rows.items() if r["outcome"] == "already_done"} == set(fleet["sites"]) - {CORRUPT}
    assert rows[CORRUPT]["outcome"] == "failed" and "18-feature state" in rows[CORRUPT]["failing_check"]
    assert report["jobs_submitted"] == 1 and report["address"] == gcs
    assert _models(store) == before  # no new candidate, no promotion changed
    assert 'regula_fleet_jobs_total{outcome="already_done"} 9.0' in prom.read_text()
    assert f"fleet retrain, night {NIGHT}" in p.stderr  # the table


def test_an_unreachable_cluster_fails_fast_naming_the_address(fleet):
    from service.learning.fleet import FleetError

    store = fleet["store"]
    before = _models(store)
    with socket.socket() as s:  # a port nothing listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    address = f"ray://127.0.0.1:{port}"
    t0 = time.monotonic()
    with pytest.raises(FleetError, match=f"Ray cluster unreachable at {address}"):
        connect(address)
    assert time.monotonic() - t0 < 5
    with pytest.raises(FleetError, match="not a Ray address"):
        connect("ray://")
    # The command: exit 2 with the address, before anything was submitted; every incumbent untouched.
    env = {**os.environ, "REGULA_DATABASE_URL": fleet["url"], "REGULA_MODEL_DIR": str(fleet["models"]),
           "PYTHONPATH": str(REPO), "REGULA_FLEET_SITE_DIR": str(fleet["site_dir"])}
    p = subprocess.run([sys.executable, "-m", "service.cli", "fleet", "retrain", "--address", address],
                       env=env, capture_output=True, text=True, timeout=600, cwd=REPO, check=False)
    assert p.returncode == 2 and f"Ray cluster unreachable at {address}" in p.stderr, p.stderr[-2000:]
    assert _models(store) == before


def test_the_night_runs_noon_to_noon_utc():
    assert night_of(datetime(2026, 12, 16, 2, 0)) == night_of(datetime(2026, 12, 16, 5, 0)) == "2026-12-15"
    assert night_of(datetime(2026, 12, 16, 13, 0)) == "2026-12-16"
    assert night_of(datetime(2026, 12, 16, 11, 59) + timedelta(minutes=1)) == "2026-12-16"


def test_the_single_site_nightly_job_needs_no_ray():
    """Ray is an optional extra: with it absent, the daemon and its nightly retrain import, and the
    fleet command says what to install."""
    code = ("import sys; sys.modules['ray'] = None\n"
            "import service.daemon, service.learning.retrain, service.cli\n"
            "from service.learning.fleet import FleetError, connect\n"
            "try:\n    connect('local')\nexcept FleetError as exc:\n    print(exc)\n")
    p = subprocess.run([sys.executable, "-c", code], env={**os.environ, "PYTHONPATH": str(REPO)}, cwd=REPO,
                       capture_output=True, text=True, timeout=600, check=False)
    assert p.returncode == 0, p.stderr[-2000:]
    assert "Ray is not installed: pip install 'regula[fleet]'" in p.stdout
