"""Online fine-tuning from live transitions (issue 7, item 5's last sentence): a promoted WISMAQ
policy runs the simulated office, its transitions land in a real store, and the fine-tune job
continues it on them (algorithm 5 on the log, in a child process) and passes the result through
the same gate as the nightly retrain. Also: warm-started training, the site-clock schedule of the
learning jobs, and the daemon's job wrapper (metrics, never raises)."""

from __future__ import annotations

import json
from datetime import datetime, time, timedelta

import numpy as np
import pytest
import torch
from sqlalchemy import select

from policies.comfort import IsoPmvComfort
from policies.rl.bundle import load_bundle
from service.sim.behaviour import BehaviourNoise
from service.learning.export import export_dataset
from service.learning.gate import GateConfig
from service.learning.registry import ALL_GROUPS, PolicyRegistry
from service.learning.retrain import FineTuneConfig, RetrainConfig, finetune_group, finetune_site, train_candidate
from service.sim.simulate import Controller, run_simulation
from service.store.db import Store
from service.store.models import AuditRecord, ModelRecord
from tests.conftest import short_site

# Small networks: the pipeline is under test here, learning quality in test_rl_* and bench/o2o.py.
TINY = {"hidden": [32, 32], "n_ensemble": 2, "batch_size": 64, "window": 20, "sma_lag": 19, "min_queue": 256}


def ft_config(**kw) -> FineTuneConfig:
    # The default gate (issue #15, item 8): whether a fine-tune is promoted depends on it alone.
    base = dict(holdout_days=0.5, updates_per_transition=0.05, min_transitions=200)
    return FineTuneConfig(**{**base, **kw})


@pytest.fixture(scope="module")
def live(tmp_path_factory, example_site):
    """A WISMAQ bundle pre-trained (by the retrain worker) on two RBC days, promoted, then serving
    the office for two more days with exploration noise: its transitions are in the store."""
    tmp = tmp_path_factory.mktemp("finetune")
    site = short_site(example_site, days=2)
    # The site's rule is algorithm 4 (rbc, the history's controller), named: the example site's
    # default is G36, which would also reset the AHUs' supply air under the policy.
    site = site.model_copy(update={"site": site.site.model_copy(update={"comfort_model": "iso",
                                                                        "fallback_controller": "rbc"})})
    hist = Store(f"sqlite:///{tmp / 'history.db'}")
    hist.upgrade()
    run_simulation(site, Controller.parse("rbc"), days=2, store=hist, run_name="history", comfort=IsoPmvComfort(),
                   behaviour=BehaviourNoise(seed=0, scale=1.0))
    export_dataset(hist, tmp / "history.npz", site_id=hist.site_id("history"))
    hist.close()
    wismaq = train_candidate(tmp / "history.npz", tmp / "wismaq-0",
                             RetrainConfig(algorithm="wismaq", steps=200, hparams=TINY, time_budget_s=600))
    store = Store(f"sqlite:///{tmp / 'live.db'}")
    store.upgrade()
    run_simulation(site, Controller.parse(f"policy:{wismaq}"), days=2, store=store, run_name="live",
                   start_month=1, start_day=3, comfort=IsoPmvComfort(), behaviour=BehaviourNoise(seed=1, scale=1.0))
    sid = store.site_id("live")
    yield {"site": site, "store": store, "site_id": sid, "wismaq": wismaq, "history": tmp / "history.npz", "tmp": tmp}
    store.close()


def _fresh_registry(live, bundle) -> tuple[PolicyRegistry, ModelRecord]:
    reg = PolicyRegistry(live["store"], live["site_id"])
    for group, rec in reg.promoted().items():  # leave nothing promoted from an earlier test
        with live["store"].sessions.begin() as s:
            s.get(ModelRecord, rec.id).status = "retired"
    rec = reg.register(bundle, actor="test")
    reg.promote(rec.id, actor="test")
    return reg, rec


def test_promoted_wismaq_is_fine_tuned_online_on_its_live_transitions_and_gated(live, tmp_path):
    store, sid, site = live["store"], live["site_id"], live["site"]
    reg, parent = _fresh_registry(live, live["wismaq"])
    report = finetune_group(store, site, sid, reg, ALL_GROUPS, ft_config(), tmp_path)
    assert report["outcome"] in ("promoted", "rejected"), json.dumps(report, default=str)[:3000]
    assert report["kind"] == "finetune" and report["method"] == "online-from-log"
    assert report["parent"]["id"] == parent.id
    # trained on the policy's own days minus the held-out half day; the gate saw that half day
    train, hold = report["data"]["train"]["transitions"], report["data"]["holdout"]["transitions"]
    assert train > 1000 and hold > 500
    assert datetime.fromisoformat(report["data"]["since"]) >= datetime(2017, 1, 3)
    assert report["data"]["since_anchor"] == "first_decision"
    assert set(report["gate"]["checks"]) == {"safety", "fqe"}
    cand = load_bundle(report["candidate"]["path"])
    assert cand.manifest["hyperparameters"]["phase"] == "online"
    tr = cand.manifest["training"]
    assert tr["phase"] == "online-from-log" and tr["transitions"] == train
    assert tr["updates"] == round(0.05 * train) and tr["source_bundle"] == load_bundle(live["wismaq"]).manifest["version"]
    # the BC weight follows who decided the logged actions (the OOD check sent some zones to the RBC)
    assert 0.0 < tr["policy_decided_share"] < 1.0
    assert tr["bc_alpha"] == pytest.approx(0.4 * (1.0 - tr["policy_decided_share"]), rel=1e-3)
    # the weights moved, from the parent's
    s = torch.as_tensor(np.load(live["history"])["observations"][:64])
    assert not np.allclose(cand.act(s.numpy())[0], load_bundle(live["wismaq"]).act(s.numpy())[0])
    # the default gate alone decided, as recorded
    gate = report["gate"]
    assert gate["config"]["fqe_margin"] == GateConfig().fqe_margin and gate["config"]["max_clamp_share"] == 0.2
    assert (report["outcome"] == "promoted") == gate["passed"] == (not gate["failed_checks"])
    with store.sessions() as ses:
        rec = ses.get(ModelRecord, report["candidate"]["id"])
        assert rec.status == ("promoted" if gate["passed"] else "rejected")
        assert rec.metrics["parent_id"] == parent.id and rec.metrics["trained_until"] == report["data"]["holdout_start"]


def _bc(data, out, steps=300, **kw):
    from policies.rl.train import train

    # CORL's deterministic BC actor (fast); the warm start keeps it (the incumbent's hyper-parameters)
    return train("bc", data, steps=steps, seed=0, out_dir=out, progress=False, ood_vae_steps=100,
                 hparams={"policy": "mlp"}, **kw)


def _wasteful(data_path, out):
    """A BC of the history with every action replaced by 17 degC, a 1 degC band and the box wide open
    (cooling fights reheat): a policy really worse than what the building logged."""
    data = dict(np.load(data_path))
    extreme = np.tile(np.array([(17.0 - 22.5) / 7.5, -1.0, 1.0], np.float32), (len(data["rewards"]), 1))
    return _bc(dict(data, actions=extreme), out)


def test_warm_started_fine_tune_of_a_wasteful_policy_is_really_better_and_promoted(live, tmp_path):
    """BCM / RUBICON / BC incumbents are fine-tuned by a warm start (their own weights.pt) on the
    last week: a wasteful incumbent, continued on what the building logged, passes the default
    gate against itself; promoted at the next tick boundary, recorded, reversible."""
    store, sid, site = live["store"], live["site_id"], live["site"]
    wasteful = _wasteful(live["history"], tmp_path / "wasteful")
    reg, parent = _fresh_registry(live, wasteful)
    report = finetune_group(store, site, sid, reg, ALL_GROUPS, ft_config(steps=600), tmp_path)
    assert report["outcome"] == "promoted", json.dumps(report, default=str)[:3000]
    assert report["method"] == "warm-start" and report["algorithm"] == "bc" and report["steps"] == 600
    assert report["data"]["since_anchor"] == "max_window"
    checks = report["gate"]["checks"]
    assert checks["fqe"]["candidate"]["mean"] > checks["fqe"]["incumbent"]["mean"]
    assert checks["safety"]["action_divergence"] < 0.5 and checks["safety"]["unsafe_share"] <= 0.2
    cand = load_bundle(report["candidate"]["path"])
    assert cand.manifest["training"]["warm_start"] == str(wasteful) and cand.manifest["training"]["steps"] == 600
    assert cand.manifest["normalization"] == load_bundle(wasteful).manifest["normalization"]
    # promoted at the next tick boundary, recorded, reversible
    assert str(reg.snapshot()("floor-1").path) == report["candidate"]["path"]
    with store.sessions() as ses:
        rec = ses.get(ModelRecord, report["candidate"]["id"])
        assert rec.metrics["parent_id"] == parent.id and rec.metrics["method"] == "warm-start"
        assert ses.scalars(select(AuditRecord).where(AuditRecord.action == "model.promote")
                           .order_by(AuditRecord.id.desc())).first().actor == "finetune"
    assert reg.rollback(None, actor="operator").id == parent.id
    assert str(reg.snapshot()("floor-1").path) == str(wasteful)


def test_fine_tune_worse_than_the_incumbent_is_rejected_and_the_incumbent_serves(live, tmp_path):
    """The same default gate rejects a fine-tune that made the incumbent really worse (a warm
    start whose VAE learning rate blows its decoder up), naming the failed checks."""
    from service.learning.export import export_dataset

    store, sid, site = live["store"], live["site_id"], live["site"]
    export_dataset(store, tmp_path / "live.npz", site_id=sid)
    good = _bc(tmp_path / "live.npz", tmp_path / "good", steps=600)  # imitates what the building logged
    reg, parent = _fresh_registry(live, good)
    report = finetune_group(store, site, sid, reg, ALL_GROUPS, ft_config(steps=300, hparams={"vae_lr": 5.0}),
                            tmp_path)
    assert report["outcome"] == "rejected", json.dumps(report, default=str)[:3000]
    assert {"safety", "fqe"} & set(report["gate"]["failed_checks"])
    assert reg.promoted()[ALL_GROUPS].id == parent.id
    with store.sessions() as ses:
        assert ses.get(ModelRecord, report["candidate"]["id"]).status == "rejected"


def test_crash_mid_fine_tune_leaves_the_incumbent_serving(live, tmp_path):
    store, sid, site = live["store"], live["site_id"], live["site"]
    reg, parent = _fresh_registry(live, live["wismaq"])
    report = finetune_group(store, site, sid, reg, ALL_GROUPS,
                            ft_config(updates_per_transition=50.0, max_updates=10**7, time_budget_s=2.0), tmp_path)
    assert report["outcome"] == "failed" and "time budget" in report["error"]
    assert not list((tmp_path / "bundles").rglob("*.pt"))  # the half-written bundle is removed
    assert reg.promoted()[ALL_GROUPS].id == parent.id
    assert str(reg.snapshot()("floor-2").path) == str(live["wismaq"])


def test_an_incumbent_with_nothing_to_continue_from_is_skipped(live, tmp_path):
    """A bundle without weights.pt (e.g. written before warm starts existed) nor a WISMAQ checkpoint."""
    import shutil

    store, sid, site = live["store"], live["site_id"], live["site"]
    bc = _bc(live["history"], tmp_path / "bc", steps=50)
    bare = tmp_path / "bare"
    shutil.copytree(bc, bare)
    manifest = json.loads((bare / "manifest.json").read_text())
    manifest["files"].pop("weights.pt")
    (bare / "weights.pt").unlink()
    (bare / "manifest.json").write_text(json.dumps(manifest))
    reg = PolicyRegistry(store, sid)
    for rec in reg.promoted().values():
        with store.sessions.begin() as s:
            s.get(ModelRecord, rec.id).status = "retired"
    rec = reg.register(bare, actor="test")
    reg.promote(rec.id, actor="test")
    report = finetune_site(store, site, sid, reg, ft_config(), tmp_path)
    assert report["outcome"] == "skipped"
    assert "cannot be fine-tuned" in report["groups"][0]["reason"]


def test_warm_start_continues_from_the_incumbents_networks(live, tmp_path):
    from policies.rl.train import train

    data = live["history"]
    a = train("td3bc", data, steps=300, seed=0, out_dir=tmp_path / "a", progress=False, ood_vae_steps=50)
    warm = train("td3bc", data, steps=2, seed=1, out_dir=tmp_path / "warm", progress=False, ood_vae_steps=50,
                 warm_start=a)
    cold = train("td3bc", data, steps=2, seed=1, out_dir=tmp_path / "cold", progress=False, ood_vae_steps=50)
    s = np.load(data)["observations"][:256]
    ref = load_bundle(a).act(s)[0]
    d_warm = np.abs(load_bundle(warm).act(s)[0] - ref).mean()
    d_cold = np.abs(load_bundle(cold).act(s)[0] - ref).mean()
    assert d_warm < 0.2 * d_cold, (d_warm, d_cold)
    assert load_bundle(warm).manifest["training"]["warm_start"] == str(a)
    # the incumbent's normalization is kept (its networks' input scale)
    assert load_bundle(warm).manifest["normalization"] == load_bundle(a).manifest["normalization"]
    with pytest.raises(ValueError, match="cannot warm-start bcm from a td3bc bundle"):
        train("bcm", data, steps=1, seed=0, out_dir=tmp_path / "x", progress=False, warm_start=a)
    with pytest.raises(ValueError, match="networks differ"):
        train("td3bc", data, steps=1, seed=0, out_dir=tmp_path / "y", progress=False, warm_start=a,
              hparams={"hidden": [16, 16]})


def test_a_warm_start_continues_the_incumbents_ood_vae_and_a_full_retrain_can_too(live, tmp_path):
    """TD3+BC / RUBICON bundles keep their separate OOD VAE's weights (weights.pt); a warm start,
    and a from-scratch policy with ``ood_warm_start`` (the weekly full retrain), continue it for a
    quarter of the policy's steps (at least OOD_WARM_VAE_MIN_STEPS) instead of fitting a new one."""
    import io

    import torch

    from policies.rl.train import OOD_WARM_VAE_MIN_STEPS, WEIGHTS_FILE, train

    def vae_of(bundle):
        ck = torch.load(io.BytesIO((bundle / WEIGHTS_FILE).read_bytes()), weights_only=True)
        return ck["ood_vae"]

    data = live["history"]
    a = train("td3bc", data, steps=50, seed=0, out_dir=tmp_path / "a", progress=False, ood_vae_steps=300)
    warm = train("td3bc", data, steps=2, seed=1, out_dir=tmp_path / "w", progress=False, ood_vae_steps=1, warm_start=a)
    full = train("td3bc", data, steps=2, seed=1, out_dir=tmp_path / "f", progress=False, ood_vae_steps=1,
                 ood_warm_start=a)
    cold = train("td3bc", data, steps=2, seed=1, out_dir=tmp_path / "c", progress=False, ood_vae_steps=1)
    ref = vae_of(a)

    def dist(b):
        return max(float((vae_of(b)[k] - ref[k]).abs().max()) for k in ref)

    assert dist(warm) < 0.01 and dist(full) < 0.01 < dist(cold), (dist(warm), dist(full), dist(cold))
    assert load_bundle(full).manifest["ood"]["vae_warm_start"] and not load_bundle(cold).manifest["ood"]["vae_warm_start"]
    assert load_bundle(full).manifest["training"]["ood_warm_start"] == str(a)
    # ... the policy itself from scratch: its actor is not the incumbent's
    s = np.load(data)["observations"][:256]
    assert np.abs(load_bundle(full).act(s)[0] - load_bundle(a).act(s)[0]).mean() > \
        5 * np.abs(load_bundle(warm).act(s)[0] - load_bundle(a).act(s)[0]).mean()
    # a bundle that cannot seed it (another algorithm: a full retrain after the operator changed it)
    # leaves the VAE to be fitted from scratch, not the retrain failed
    other = train("rubicon", data, steps=2, seed=1, out_dir=tmp_path / "o", progress=False, ood_vae_steps=1,
                  ood_warm_start=a)
    assert not load_bundle(other).manifest["ood"]["vae_warm_start"]
    assert "ood_warm_start" not in load_bundle(other).manifest["training"]
    # the default: a quarter of the policy's steps, at least the minimum
    short = train("td3bc", data, steps=8, seed=1, out_dir=tmp_path / "s", progress=False, warm_start=a)
    assert load_bundle(short).manifest["ood"]["vae_steps"] == OOD_WARM_VAE_MIN_STEPS


def test_site_clock_jobs_fall_due_once_per_crossing():
    from service.daemon import SiteClockJobs

    jobs = SiteClockJobs(time(2, 0), timedelta(hours=6))
    t = datetime(2017, 1, 1, 0, 0)
    assert jobs.due(t) == []  # the first tick sets the schedule
    fired = []
    for _ in range(int(2 * 24 * 60 / 9)):  # two days of 9-minute ticks
        t += timedelta(minutes=9)
        fired += [(k, t) for k in jobs.due(t)]
    retrains = [when for k, when in fired if k == "retrain"]
    assert [(w.day, w.hour) for w in retrains] == [(1, 2), (2, 2)]
    assert len([k for k, _ in fired if k == "finetune"]) == 8  # 06, 12, 18, 00 on each day (up to Jan 3 00:00)
    # a jump across several nights fires the retrain once, not once per missed night
    assert jobs.due(t + timedelta(days=5)) == ["retrain", "finetune"]


def test_daemon_learning_jobs_are_counted_and_never_raise(live, tmp_path, monkeypatch):
    from service.daemon import Daemon
    from service.settings import Settings

    d = Daemon(Settings(data_dir=tmp_path, database_url=live["store"].url), live["site"])
    d.site_id = live["site_id"]  # as resolve_site_id leaves it; the daemon is not started (no ticks)
    d.registry = PolicyRegistry(d.store, live["site_id"])
    for rec in d.registry.promoted().values():
        with d.store.sessions.begin() as s:
            s.get(ModelRecord, rec.id).status = "retired"
    report = d.fine_tune()
    assert report["outcome"] == "skipped" and d.last_finetune is report
    assert d.metrics.retrain_runs.labels("finetune", "skipped")._value.get() == 1

    def boom(*a, **k):
        raise RuntimeError("store went away")

    monkeypatch.setattr("service.learning.retrain.finetune_site", boom)
    report = d.fine_tune()
    assert report["outcome"] == "failed" and "store went away" in report["error"]
    assert d.metrics.retrain_runs.labels("finetune", "failed")._value.get() == 1
    d.store.close()


def test_accelerated_daemon_runs_the_learning_jobs_on_the_site_clock(tmp_path, example_site):
    """Accelerated time: fine-tunes fall due every half site-hour, run off the tick thread (here
    skipped: the RBC serves, nothing to fine-tune) and are counted; the ticks go on meanwhile."""
    from service.daemon import Daemon
    from service.settings import Settings

    site = short_site(example_site, days=1).model_copy(
        update={"site": example_site.site.model_copy(update={"comfort_model": "iso"})})
    d = Daemon(Settings(data_dir=tmp_path, accelerated=True, finetune_every_hours=0.5), site=site, max_ticks=40)
    d.start()
    try:
        assert d.finished.wait(120)
    finally:
        d.stop()
    assert d.ticks_done == 40
    assert d.scheduler.get_job("finetune") is None  # not on wall time in accelerated mode
    ran = d.metrics.retrain_runs.labels("finetune", "skipped")._value.get()
    assert ran >= 3, ran  # 40 ticks = 6 site hours: up to 11 due, a few coalesced while one ran
    assert d.last_finetune["outcome"] == "skipped"
    assert "no promoted policy" in d.last_finetune["groups"][0]["reason"]


def test_exploration_noise_perturbs_policy_actions_and_the_guard_still_holds(live):
    """REGULA_EXPLORATION_NOISE: a = pi(s) + eps for the policy's zones (algorithm 5's behaviour),
    seeded; every written command still passed the guard."""
    from adapters.factory import make_adapter
    from policies.guard import SafetyGuard
    from service.loop import ControlLoop

    site = short_site(live["site"], days=1)

    class NoOodFallback:  # the tiny bundle finds the night's states OOD; here every zone should be its
        def __init__(self, b):
            self.b, self.algorithm, self.version, self.ood_threshold = b, b.algorithm, b.version, float("inf")

        def act(self, states):
            return self.b.act(states)

    bundle = NoOodFallback(load_bundle(live["wismaq"]))

    def written(noise: float, seed: int = 0) -> list[tuple]:
        adapter = make_adapter(site)
        try:
            loop = ControlLoop(site, adapter, None, comfort=IsoPmvComfort(), controller="policy",
                               policies=lambda group: bundle, exploration_noise=noise, exploration_seed=seed)
            out = []
            for _ in range(6):
                r = loop.tick()
                out += [(o.zone_id, o.source, o.command) for o in r.outcomes if o.command is not None]
            return out
        finally:
            adapter.close()

    plain, noisy, again = written(0.0), written(0.3), written(0.3)
    assert noisy == again  # seeded
    policy_rows = [k for k, row in enumerate(plain) if row[1] == "policy"]
    assert policy_rows

    def values(c):
        return (c.zone_temp_setpoint_c, c.deadband_c, c.supply_airflow_setpoint_cfm)

    moved = [k for k in policy_rows if not np.allclose(values(plain[k][2]), values(noisy[k][2]))]
    assert len(moved) > 0.5 * len(policy_rows)
    guard = SafetyGuard({z.id: z for z in site.zones}, site.guard, site.site.deadband_c)
    assert all(guard.is_safe(cmd) for _, _, cmd in noisy)
    with pytest.raises(ValueError, match="exploration_noise"):
        ControlLoop(site, None, None, exploration_noise=2.0)


def test_nightly_wismaq_retrain_can_warm_start_from_the_incumbent(live, tmp_path):
    """The retrain worker's WISMAQ path with --warm-start: the incumbent's agent continues offline,
    with its normalization; the result is again fine-tunable (warm-start checkpoint inside)."""
    parent = load_bundle(live["wismaq"])
    out = train_candidate(live["history"], tmp_path / "warm", RetrainConfig(algorithm="wismaq", steps=20, hparams=TINY),
                          warm_start=live["wismaq"])
    b = load_bundle(out)
    assert b.manifest["training"]["warm_start"] == str(live["wismaq"])
    assert b.manifest["normalization"] == parent.manifest["normalization"]
    assert "warmstart.pt" in b.manifest["files"] and b.manifest["hyperparameters"]["phase"] == "offline"
    s = np.load(live["history"])["observations"][:256]
    assert np.abs(b.act(s)[0] - parent.act(s)[0]).mean() < 0.1  # 20 more steps from the parent, not from scratch
