"""The daemon's own learning loop (issue #15, item 5): in accelerated mode a learning job holds the
simulated clock; the nightly slot runs a full retrain when one is due (weekly; the first on the
first night with enough data) and a fine-tune otherwise; a site that starts with no learned
policy runs its rule with commissioning exploration for ``explore_days``, stoppable by a mode,
never outside the guard."""

from __future__ import annotations

from datetime import datetime, timedelta

import pytest
from sqlalchemy import select

from policies.guard import SafetyGuard
from service.learning.retrain import RetrainConfig
from service.settings import Settings
from service.store.models import Decision
from tests.conftest import short_site


def _iso_site(example_site, days: int = 1):
    return short_site(example_site, days=days).model_copy(
        update={"site": example_site.site.model_copy(update={"comfort_model": "iso"})})


def _run_with_jobs(tmp_path, site, hold: bool) -> list[tuple[int, int]]:
    """40 accelerated ticks with a fine-tune due every half site-hour; (ticks done at the job's
    start, at its end) of each fine-tune that ran."""
    from service.daemon import Daemon

    d = Daemon(Settings(data_dir=tmp_path, accelerated=True, finetune_every_hours=0.5, explore_days=0,
                        accelerated_jobs_hold_clock=hold), site=site, max_ticks=40)
    seen: list[tuple[int, int]] = []
    real = d.fine_tune

    def observed(groups=None):
        at_start = d.ticks_done
        report = real(groups)  # the real job (skipped here: the rule serves, nothing to fine-tune)
        d._stop.wait(0.3)  # a job that takes a moment, so that ticks beside it would show
        seen.append((at_start, d.ticks_done))
        return report

    d.fine_tune = observed
    d.start()
    try:
        assert d.finished.wait(240)
    finally:
        d.stop()
    assert d.ticks_done == 40
    return seen


def test_accelerated_learning_jobs_hold_the_simulated_clock(tmp_path, example_site):
    site = _iso_site(example_site)
    held = _run_with_jobs(tmp_path / "held", site, hold=True)
    # Every fine-tune the site clock made due ran (none coalesced: no tick moved the clock past
    # the next one while a job ran): as many as SiteClockJobs gives over the same 40 tick times ...
    from service.daemon import SiteClockJobs

    jobs, t0 = SiteClockJobs(None, timedelta(hours=0.5)), datetime(2017, 1, 1)
    due = [k for i in range(40) for k in jobs.due(t0 + timedelta(minutes=9 * i))]
    assert len(held) == len(due) == 9, (held, due)
    # ... and no tick ran while a job did.
    assert all(start == end for start, end in held), held
    beside = _run_with_jobs(tmp_path / "beside", site, hold=False)
    assert any(end > start for start, end in beside), beside  # the old way: the ticks go on beside it


def test_nightly_slot_retrains_when_due_and_fine_tunes_otherwise(tmp_path, example_site):
    from service.daemon import Daemon

    d = Daemon(Settings(data_dir=tmp_path, explore_days=0), _iso_site(example_site))
    d.start(schedule=False)
    try:
        now = datetime(2017, 1, 2, 2, 0)
        d.last_tick_time = now
        assert d.full_retrain_due(now)  # none yet
        report = d.nightly_job()
        assert report["outcome"] == "skipped" and d.last_retrain is report  # an empty store: nothing to train
        assert d.last_full_retrain_at is None  # a skipped night does not count: the next night retrains
        d.last_full_retrain_at = now - timedelta(days=3)
        assert not d.full_retrain_due(now)
        report = d.nightly_job()
        assert d.last_finetune is report and d.last_retrain is not report
        assert "no promoted policy" in report["groups"][0]["reason"]
        assert d.full_retrain_due(now + timedelta(days=4))  # 7 days after the last one
    finally:
        d.stop()


def test_hold_out_is_one_day_while_the_history_is_short():
    cfg = RetrainConfig()  # 7 days held out, except under 14 days of history: 1
    assert cfg.holdout_for(2.0) == 1.0 and cfg.holdout_for(13.9) == 1.0
    assert cfg.holdout_for(14.0) == 7.0 and cfg.holdout_for(300.0) == 7.0
    assert RetrainConfig(short_history_days=0).holdout_for(2.0) == 7.0


def _decisions(store) -> list[Decision]:
    with store.sessions() as s:
        return list(s.scalars(select(Decision).order_by(Decision.tick_time, Decision.zone_id)))


def test_a_new_site_explores_for_its_commissioning_period_only_where_the_mode_allows(tmp_path, example_site):
    from service.control.modes import ModeStore
    from service.daemon import Daemon

    site = _iso_site(example_site)
    # 0.05 day = 72 min = 8 ticks of 9 min from the first tick
    d = Daemon(Settings(data_dir=tmp_path, explore_days=0.05, retrain_enabled=False), site)
    d.start(schedule=False)
    try:
        ModeStore(d.store, d.site_id).set("floor-2", "rbc", actor="operator")  # the operator stops it there
        for _ in range(12):
            assert d.tick_once()
        rows = _decisions(d.store)
    finally:
        d.stop()
    times = sorted({r.tick_time for r in rows})
    assert len(times) == 12
    until = times[0] + timedelta(days=0.05)
    floor = {z.id: z.group for z in site.zones}
    during = [r for r in rows if r.tick_time < until]
    after = [r for r in rows if r.tick_time >= until]
    assert {r.source for r in during if floor[r.zone_id] != "floor-2"} == {"explore"}
    assert {r.source for r in during if floor[r.zone_id] == "floor-2"} == {"rbc"}
    assert after and {r.source for r in after} == {"rbc"}
    # the excitation moved the rule's actions (the rule alone proposes one airflow per zone state) ...
    explored = [r for r in during if r.source == "explore"]
    assert len({round(r.proposed_temp_setpoint_c, 2) for r in explored}) > 5
    # ... and every written command passed the guard
    guard = SafetyGuard({z.id: z for z in site.zones}, site.guard, site.site.deadband_c)
    zones = {z.id: z for z in site.zones}
    for r in rows:
        if r.written:
            z = zones[r.zone_id]
            assert z.safe_airflow_floor_cfm - 1e-6 <= r.airflow_setpoint_cfm <= z.supply_airflow_max_cfm + 1e-6
            assert z.setpoint_min_c - 1e-6 <= r.temp_setpoint_c <= z.setpoint_max_c + 1e-6
            assert guard.config.min_deadband_c - 1e-6 <= r.deadband_c <= guard.config.max_deadband_c + 1e-6


def test_a_site_that_starts_with_a_learned_policy_does_not_explore(tmp_path, example_site, tiny_bundle):
    from service.daemon import Daemon
    from service.learning.registry import PolicyRegistry
    from service.store.db import Store

    site = _iso_site(example_site)
    settings = Settings(data_dir=tmp_path, explore_days=14, retrain_enabled=False)
    store = Store(settings.database_url)
    store.upgrade()
    sid = store.ensure_site(site, controller="auto")
    reg = PolicyRegistry(store, sid)
    reg.promote(reg.register(tiny_bundle, actor="test").id, actor="test")
    store.close()
    d = Daemon(settings, site)
    d.start(schedule=False)
    try:
        assert d.excitation is None
        assert d.tick_once()
        assert "explore" not in {r.source for r in _decisions(d.store)}
    finally:
        d.stop()


@pytest.fixture(scope="module")
def tiny_bundle(tmp_path_factory, example_site):
    """A small BC bundle of one simulated RBC day (the pipeline, not its quality)."""
    from policies.comfort import IsoPmvComfort
    from policies.rl.train import train
    from service.learning.export import export_dataset
    from service.sim.simulate import Controller, run_simulation
    from service.store.db import Store

    tmp = tmp_path_factory.mktemp("tiny")
    store = Store(f"sqlite:///{tmp / 'h.db'}")
    store.upgrade()
    site = _iso_site(example_site)
    run_simulation(site, Controller.parse("rbc"), days=1, store=store, run_name="h", comfort=IsoPmvComfort())
    export_dataset(store, tmp / "h.npz", site_id=store.site_id("h"))
    store.close()
    return train("bc", tmp / "h.npz", steps=50, seed=0, out_dir=tmp / "bc", progress=False, ood_vae_steps=50)


def test_after_a_stop_no_learning_job_starts_another_training_child(tmp_path):
    """A shutdown kills the running training child; a retrain of several groups must not go on to
    start the next group's child (it would outlive the daemon)."""
    from service.learning.retrain import RetrainError, allow_training, stop_training, train_candidate

    stop_training()
    try:
        with pytest.raises(RetrainError, match="shutting down"):
            train_candidate(tmp_path / "none.npz", tmp_path / "out", RetrainConfig(algorithm="bc", steps=1))
    finally:
        allow_training()
    with pytest.raises(RetrainError, match="training failed"):  # it starts again (and fails: no data file)
        train_candidate(tmp_path / "none.npz", tmp_path / "out", RetrainConfig(algorithm="bc", steps=1))


def test_a_shutdown_stops_a_running_training_child_and_says_so(tmp_path):
    """The training child runs in a session of its own (a terminal's Ctrl-C reaches the daemon
    only); stop_training kills it and the job reports the shutdown, not the child's traceback."""
    import os
    import threading
    import time

    from service.learning import retrain
    from service.learning.retrain import RetrainError, allow_training, stop_training

    errors: list = []

    def run():
        try:
            retrain._run_worker([], tmp_path / "out", 60, 512)  # the child: the sleeping script below
        except RetrainError as exc:
            errors.append(str(exc))

    real = retrain.sys.executable
    script = tmp_path / "sleep.py"
    script.write_text("import time\ntime.sleep(30)\n")
    orig_popen = retrain.subprocess.Popen

    def popen(cmd, **kw):  # the daemon's own arguments (session, memory limit, pipes), another program
        return orig_popen([real, str(script)], **kw)

    retrain.subprocess.Popen = popen
    try:
        t = threading.Thread(target=run)
        t.start()
        for _ in range(100):
            with retrain._children_lock:
                kids = list(retrain._children)
            if kids:
                break
            time.sleep(0.05)
        assert kids and os.getsid(kids[0].pid) == kids[0].pid != os.getsid(0)  # its own session
        assert stop_training() == 1
        t.join(timeout=10)
    finally:
        retrain.subprocess.Popen = orig_popen
        allow_training()
    assert errors == ["training stopped: the daemon is shutting down (the incumbent keeps serving)"]


def test_a_restart_replaying_the_stored_ticks_runs_no_learning_job_on_them(tmp_path, example_site):
    # The stored run ran its jobs at those site times already; a replayed tick starts none (it
    # would train on ticks stored after it, and hold the replay). After the replay: as before.
    from service.daemon import Daemon

    site = _iso_site(example_site)

    def run(max_ticks: int):
        d = Daemon(Settings(data_dir=tmp_path, accelerated=True, finetune_every_hours=0.5, explore_days=0),
                   site=site, max_ticks=max_ticks)
        ran: list[datetime] = []
        real = d.fine_tune
        d.fine_tune = lambda groups=None: (ran.append(d.last_tick_time), real(groups))[1]
        d.start()
        try:
            assert d.finished.wait(240)
        finally:
            d.stop()
        return d, ran

    first, ran_first = run(20)  # 00:00 ... 02:51
    second, ran_second = run(30)  # the 20 stored ticks replayed, then 10 more
    assert first.replayed_until is None and second.replayed_until == first.last_tick_time
    t0 = datetime(2017, 1, 1)
    assert ran_first == [t0 + timedelta(minutes=m) for m in (36, 72, 108, 144)]  # due every half site-hour
    assert ran_second == [t0 + timedelta(minutes=m) for m in (180, 216, 252)]  # none at or before 02:51
