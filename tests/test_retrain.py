"""Nightly retrain: the gate rejects a worse candidate naming the failed check, promotes a better
one at a tick boundary, rolls it back on command; a crashed retrain leaves the incumbent serving;
shadow decisions never reach the adapter.

The gate runs with its default settings (issue #15, item 8): the history is two days of the
site's better rule (rbc_min_airflow, with operator noise) on a site whose own rule is algorithm 4
(rbc, set as its fallback); the better candidate imitates that history (less energy than rbc at
no more discomfort), the worse one is wasteful and cold. The same gate promotes the one and
rejects the other."""

from __future__ import annotations

import json

import numpy as np
import pytest
from sqlalchemy import select

from policies.comfort import IsoPmvComfort
from service.sim.behaviour import BehaviourNoise
from service.learning.export import export_dataset
from service.learning.gate import GateConfig
from service.learning.registry import ALL_GROUPS, PolicyRegistry
from service.learning.retrain import RetrainConfig, retrain_group, simulated_replay
from service.learning.shadow import ShadowBoard, shadow_report
from service.sim.simulate import Controller, run_simulation
from service.store.db import Store
from service.store.models import AuditRecord, ModelRecord, ShadowDecision
from tests.conftest import short_site

RUN = "history"


@pytest.fixture(scope="module")
def history(tmp_path_factory, example_site):
    """Two days of a noisy rbc_min_airflow history in a real store, and two bundles trained from it."""
    from policies.rl.train import train

    tmp = tmp_path_factory.mktemp("retrain")
    site = short_site(example_site, days=2)
    # The site's own rule is algorithm 4 (rbc), named here: the example site's default is G36.
    site = site.model_copy(update={"site": site.site.model_copy(update={"name": RUN, "comfort_model": "iso",
                                                                        "fallback_controller": "rbc"})})
    store = Store(f"sqlite:///{tmp / 'h.db'}")
    store.upgrade()
    run_simulation(site, Controller.parse("rbc_min_airflow"), days=2, store=store, run_name=RUN,
                   comfort=IsoPmvComfort(), behaviour=BehaviourNoise(seed=0, scale=1.0))
    sid = store.site_id(RUN)
    export_dataset(store, tmp / "all.npz", site_id=sid)
    data = dict(np.load(tmp / "all.npz"))
    mlp = {"policy": "mlp"}  # CORL's deterministic BC actor: a faithful imitation in seconds
    good = train("bc", data, steps=1500, seed=0, out_dir=tmp / "good", progress=False, ood_vae_steps=300, hparams=mlp)
    # Wasteful and cold: 17 degC with a 1 degC band (cooling fights reheat) and the box wide open.
    extreme = dict(data, actions=np.tile(np.array([(17.0 - 22.5) / 7.5, -1.0, 1.0], np.float32), (len(data["rewards"]), 1)))
    bad = train("bc", extreme, steps=300, seed=0, out_dir=tmp / "bad", progress=False, ood_vae_steps=300, hparams=mlp)
    yield {"site": site, "store": store, "site_id": sid, "good": good, "bad": bad, "tmp": tmp}
    store.close()


def test_worse_candidate_is_rejected_with_the_failed_check_named(history):
    store, sid, site = history["store"], history["site_id"], history["site"]
    reg = PolicyRegistry(store, sid)
    cfg = RetrainConfig(holdout_days=1)  # the default gate
    assert cfg.gate == GateConfig()
    report = retrain_group(store, site, sid, reg, ALL_GROUPS, cfg, history["tmp"], candidate=history["bad"],
                           simulate=simulated_replay(site, IsoPmvComfort()))
    assert report["outcome"] == "rejected"
    failed = report["gate"]["failed_checks"]
    assert "safety" in failed and "simulation" in failed
    assert report["gate"]["checks"]["safety"]["action_divergence"] > 0.5
    sim = report["gate"]["checks"]["simulation"]
    assert sim["kpis"]["candidate"]["energy_kwh"] > sim["kpis"]["rbc"]["energy_kwh"]  # it wastes energy
    with store.sessions() as s:
        rec = s.get(ModelRecord, report["candidate"]["id"])
        assert rec.status == "rejected"
        assert s.scalars(select(AuditRecord).where(AuditRecord.action == "model.reject")).first() is not None
    assert reg.promoted() == {}  # the RBC keeps serving
    json.dumps(report, default=str)  # the report is JSON
    # where the job's time went, in the report and the registry row (bench/deployment.py sums them)
    timings = report["timings_s"]
    assert {"export", "gate_load", "gate_safety", "gate_fqe", "gate_simulation"} <= set(timings)
    assert all(v >= 0 for v in timings.values()) and timings["gate_simulation"] > 0
    assert sim["kpis"]["candidate"]["wall_s"] > 0 and sim["kpis"]["rbc"]["days"] == 1
    with store.sessions() as s:
        assert s.get(ModelRecord, report["candidate"]["id"]).metrics["timings_s"]["gate_fqe"] == timings["gate_fqe"]


def test_better_candidate_is_promoted_at_a_tick_boundary_and_rolled_back(history):
    store, sid, site = history["store"], history["site_id"], history["site"]
    reg = PolicyRegistry(store, sid)
    bad = reg.register(history["bad"], actor="test")
    reg.promote(bad.id, actor="test")  # a poor incumbent, put there by hand
    before_tick = reg.snapshot()  # the loop takes this at the start of a tick
    cfg = RetrainConfig(holdout_days=1)  # the default gate, as for the worse candidate
    report = retrain_group(store, site, sid, reg, ALL_GROUPS, cfg, history["tmp"], candidate=history["good"],
                           simulate=simulated_replay(site, IsoPmvComfort()))
    assert report["outcome"] == "promoted", json.dumps(report["gate"]["checks"], default=str)[:3000]
    checks = report["gate"]["checks"]
    assert checks["fqe"]["candidate"]["mean"] > checks["fqe"]["incumbent"]["mean"]
    assert checks["simulation"]["passed"] and checks["safety"]["passed"]
    sim = checks["simulation"]["kpis"]
    assert sim["candidate"]["energy_kwh"] < sim["rbc"]["energy_kwh"]  # really better than the site's rule
    # It passed on a replay it controlled, with no action the guard had to pull back as unsafe.
    assert checks["simulation"]["decision_share"] >= GateConfig().min_decision_share
    assert checks["safety"]["unsafe_share"] == 0.0
    # The tick in progress keeps the policy it started with; the next tick has the new one.
    assert before_tick("floor-1").path == history["bad"]
    assert reg.snapshot()("floor-1").path == history["good"]
    prev = reg.rollback(None, actor="operator")
    assert prev.id == bad.id and reg.snapshot()("floor-1").path == history["bad"]
    with store.sessions() as s:
        actions = [a.action for a in s.scalars(select(AuditRecord).order_by(AuditRecord.id))]
    assert actions[-2:] == ["model.promote", "model.rollback"]
    reg.rollback(None, actor="test")  # leave the RBC serving for the other tests


def test_crash_mid_retrain_leaves_the_incumbent_serving(history):
    store, sid, site = history["store"], history["site_id"], history["site"]
    reg = PolicyRegistry(store, sid)
    rec = reg.register(history["good"], actor="test")
    reg.promote(rec.id, actor="test")
    cfg = RetrainConfig(algorithm="bcm", steps=100_000, time_budget_s=3.0, holdout_days=1, min_transitions=10)
    report = retrain_group(store, site, sid, reg, ALL_GROUPS, cfg, history["tmp"])
    assert report["outcome"] == "failed" and "time budget" in report["error"]
    assert reg.promoted()[ALL_GROUPS].id == rec.id
    assert reg.snapshot()("floor-2").path == history["good"]
    reg.rollback(None, actor="test")


class Recording:
    def __init__(self, inner):
        self.inner, self.commands = inner, []

    def read_zones(self):
        return self.inner.read_zones()

    def write_setpoints(self, commands):
        self.commands.extend(commands)
        return self.inner.write_setpoints(commands)

    def relinquish(self, zone_ids=None):
        return self.inner.relinquish(zone_ids)

    def close(self):
        self.inner.close()


def test_shadow_decisions_are_logged_and_never_reach_the_adapter(history, tmp_path):
    from adapters.factory import make_adapter
    from service.loop import ControlLoop

    site = history["site"]
    store = Store(f"sqlite:///{tmp_path / 'shadow.db'}")
    store.upgrade()
    sid = store.ensure_site(site, controller="auto")
    reg = PolicyRegistry(store, sid)
    cand = reg.register(history["bad"], actor="test")
    board = ShadowBoard(store, sid)
    adapter = Recording(make_adapter(short_site(site, days=1)))
    loop = ControlLoop(site, adapter, store, site_id=sid, comfort=IsoPmvComfort(), controller="auto",
                       policy_snapshot=reg.snapshot, shadow_snapshot=board.snapshot)
    try:
        loop.tick()
        board.start(cand.id, days=1, actor="test")  # from the site's clock: the last tick
        for _ in range(8):
            loop.tick()
    finally:
        adapter.close()
    with store.sessions() as s:
        rows = list(s.scalars(select(ShadowDecision)))
    assert len(rows) == 8 * 15
    shadow_values = {(r.zone_id, round(r.temp_setpoint_c, 3), round(r.airflow_setpoint_cfm, 1)) for r in rows}
    written = {(c.zone_id, round(c.zone_temp_setpoint_c, 3), round(c.supply_airflow_setpoint_cfm, 1))
               for c in adapter.commands}
    assert adapter.commands and not (shadow_values & written)
    assert all(r.live_source == "rbc" for r in rows)
    report = shadow_report(store, sid, cand.id)
    assert report["decisions"] == 120 and report["mean_abs_difference"]["supply_airflow_setpoint_cfm"] > 100
    store.close()


def test_warm_started_retrain_continues_from_the_incumbent(history):
    from policies.rl.bundle import load_bundle

    store, sid, site = history["store"], history["site_id"], history["site"]
    reg = PolicyRegistry(store, sid)
    rec = reg.register(history["good"], actor="test")
    reg.promote(rec.id, actor="test")
    # the default hold-out (7 days) on a 2-day history: the newest day only (RetrainConfig.holdout_for)
    cfg = RetrainConfig(algorithm="bc", steps=20, warm_start=True, min_transitions=10,
                        hparams={"batch_size": 64, "policy": "mlp"})
    report = retrain_group(store, site, sid, reg, ALL_GROUPS, cfg, history["tmp"])
    assert report["outcome"] in ("promoted", "rejected"), json.dumps(report, default=str)[:2000]
    assert report["holdout_days"] == 1.0 and report["data"]["train"]["transitions"] > 0
    assert report["warm_start"] == {"id": rec.id, "version": rec.version}
    cand = load_bundle(report["candidate"]["path"])
    assert cand.manifest["training"]["warm_start"] == str(history["good"])
    assert cand.manifest["normalization"] == load_bundle(history["good"]).manifest["normalization"]
    for _ in range(2 if report["outcome"] == "promoted" else 1):
        reg.rollback(None, actor="test")  # leave the RBC serving


def test_the_gates_simulations_run_without_a_drills_fault_injection(monkeypatch, example_site, tmp_path):
    # A soak's site injects faults; the gate's closed-loop runs of the held-out days must not (their
    # fault adapter logged faults of those days into the daemon's log, which the soak's audit read
    # as the daemon's own: 00:45 "timeouts" of ticks the daemon stored).
    import service.sim.simulate as simulate
    from adapters.factory import with_adapter_options
    from datetime import datetime

    drilled = with_adapter_options(example_site, fault_injection={"seed": 1, "read_timeout_prob": 0.5})
    # ... nor with the site's serving months: a January replay would let a June-September policy decide nothing
    drilled = drilled.model_copy(update={"site": drilled.site.model_copy(update={"policy_months": (6, 7, 8, 9)})})
    seen = []
    monkeypatch.setattr(simulate, "run_simulation", lambda site, ctl, **kw: seen.append(site) or {})
    out = simulated_replay(drilled, IsoPmvComfort())(tmp_path / "cand", None, datetime(2017, 1, 8), 1.0)
    assert set(out) == {"candidate", "rbc", "incumbent"} and len(seen) == 2
    assert all("fault_injection" not in s.adapter.options for s in seen)
    assert all(s.site.policy_months is None for s in seen) and drilled.site.policy_months == (6, 7, 8, 9)
    assert seen[0].adapter.options["model"] == example_site.adapter.options["model"]  # the rest kept
    assert "fault_injection" in drilled.adapter.options  # the daemon's own site is not changed
