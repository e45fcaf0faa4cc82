"""The "is it paying?" endpoints on SQLite and PostgreSQL: per-day aggregates computed in the
database checked against the raw rows of a real short run (two calendar days of the simulated
office at hourly ticks), the range limit, the learning timeline of real gated candidates
(rejected, promoted, rolled back) with paging, and a shadow run's comparison."""

from __future__ import annotations

from collections import Counter, defaultdict
from contextlib import contextmanager

import pytest

from policies.rbc import SUMMER_BAND_C, WINTER_BAND_C
from tests.conftest import short_site
from tests.test_api_server import harness, iso_site


def hourly_site(days: int = 2):
    """The example office with hourly ticks (4 EnergyPlus timesteps of 15 min each): two calendar
    days of real data in a few dozen ticks."""
    site = short_site(iso_site(days), days=days, timesteps_per_hour=4, ticks_timesteps=4)
    return site.model_copy(update={"site": site.site.model_copy(update={"tick_minutes": 60.0})})


def fast_gate(**kw):
    from policies.rl.fqe import FQEConfig
    from service.learning.gate import GateConfig

    return GateConfig(fqe=FQEConfig(steps=30, n_bootstrap=1, hidden=(16,), batch_size=64), **kw)


@contextmanager
def paying_harness(tmp, database_url: str | None = None, ticks: int = 34):
    """A served daemon after ``ticks`` hourly ticks (Sunday 1 January into Monday's occupied
    morning), with two gated candidates for floor-1 (one rejected by the FQE check, one promoted)
    and a shadow run of the rejected one over three more ticks."""
    from service.learning.retrain import RetrainConfig, retrain_group
    from service.learning.shadow import ShadowBoard
    from tests.test_api import make_bundle

    settings = {"database_url": database_url} if database_url else {}
    with harness(tmp, ticks=ticks, site=hourly_site(), settings=settings) as h:
        d = h.daemon
        reports = []
        # The constant-action bundle is far from the site's logged (G36) actions: the safety check's
        # divergence bound is relaxed for both, so the FQE margin alone decides.
        for name, gate in (("cand-rejected", fast_gate(fqe_margin=1e9, max_clamp_share=1.0, max_action_divergence=2.0)),
                           ("cand-promoted", fast_gate(fqe_margin=-1e9, max_clamp_share=1.0, max_action_divergence=2.0))):
            cfg = RetrainConfig(holdout_days=7, gate=gate)
            reports.append(retrain_group(d.store, d.site, d.site_id, d.registry, "floor-1", cfg, d.settings.model_dir,
                                         candidate=make_bundle(d.settings.model_dir / name)))
        assert [r["outcome"] for r in reports] == ["rejected", "promoted"], reports
        h.reports = reports
        ShadowBoard(d.store, d.site_id).start(reports[0]["candidate"]["id"], days=1, actor="test")
        for _ in range(3):
            assert h.tick(), d.last_error
        yield h


@pytest.fixture(scope="module", params=["sqlite", "postgresql"])
def paying(request, tmp_path_factory):
    url = request.getfixturevalue("pg_server_url") if request.param == "postgresql" else None
    if url:  # a clean schema in the session's own database
        from sqlalchemy import create_engine, text

        eng = create_engine(url, isolation_level="AUTOCOMMIT")
        with eng.connect() as c:
            c.execute(text("DROP SCHEMA public CASCADE"))
            c.execute(text("CREATE SCHEMA public"))
        eng.dispose()
    with paying_harness(tmp_path_factory.mktemp(f"paying-{request.param}"), url) as h:
        yield h


def _raw_days(h) -> dict[str, dict]:
    """The same figures from the raw rows, in Python (the reference for the SQL)."""
    from service.store.models import Decision, Observation, Tick

    d = h.daemon
    summer = d.site.site.summer_months
    out: dict[str, dict] = defaultdict(lambda: {"electricity_kwh": 0.0, "gas_kwh": 0.0, "ticks": 0, "occ": 0,
                                                "viol": 0, "tdis_kh": 0.0, "src": Counter()})
    with d.store.sessions() as s:
        for t in s.query(Tick).filter_by(site_id=d.site_id):
            r = out[t.tick_time.date().isoformat()]
            r["ticks"] += 1
            r["electricity_kwh"] += t.hvac_electricity_kwh or 0.0
            r["gas_kwh"] += t.hvac_gas_kwh or 0.0
        for o in s.query(Observation).filter_by(site_id=d.site_id):
            r = out[o.tick_time.date().isoformat()]
            if o.valid and (o.occupancy_people or 0) > 0 and o.zone_air_temp_c is not None:
                r["occ"] += 1
                r["viol"] += abs(o.comfort_index) > 0.5
                lo, hi = SUMMER_BAND_C if o.tick_time.month in summer else WINTER_BAND_C
                r["tdis_kh"] += (max(lo - o.zone_air_temp_c, 0) + max(o.zone_air_temp_c - hi, 0)) * 1.0  # 1-h ticks
        for x in s.query(Decision).filter_by(site_id=d.site_id):
            out[x.tick_time.date().isoformat()]["src"][x.source] += 1
    return dict(out)


def test_site_daily_is_aggregated_per_day_as_the_raw_rows_say(paying):
    raw = _raw_days(paying)
    assert sorted(raw) == ["2017-01-01", "2017-01-02"]
    with paying.client("viewer") as c:
        r = c.get("/api/v1/site/daily")
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["until"] == "2017-01-02" and body["since"] == "2016-12-20" and body["max_range_days"] == 366
    assert [x["day"] for x in body["days"]] == ["2017-01-01", "2017-01-02"]
    for x in body["days"]:
        ref = raw[x["day"]]
        assert x["ticks"] == ref["ticks"]
        assert x["electricity_kwh"] == pytest.approx(ref["electricity_kwh"], rel=1e-9)
        assert x["gas_kwh"] == pytest.approx(ref["gas_kwh"], rel=1e-9, abs=1e-9)
        assert x["occupied_zone_ticks"] == ref["occ"]
        assert x["comfort_violation_share"] == (pytest.approx(ref["viol"] / ref["occ"]) if ref["occ"] else None)
        assert x["tdis_kh"] == pytest.approx(ref["tdis_kh"], abs=1e-9)
        assert x["tdis_kh_per_zone"] == pytest.approx(ref["tdis_kh"] / 15, abs=1e-9)
        assert x["decisions_by_source"] == dict(ref["src"])
    sunday, monday = body["days"]
    assert sunday["occupied_zone_ticks"] == 0 and monday["occupied_zone_ticks"] > 0  # Monday morning is occupied
    assert monday["tdis_kh"] > 0 and sum(monday["decisions_by_source"].values()) == monday["ticks"] * 15
    assert body["total"]["electricity_kwh"] == pytest.approx(sum(v["electricity_kwh"] for v in raw.values()))
    assert body["total"]["decisions_by_source"] == dict(sum((v["src"] for v in raw.values()), Counter()))


def test_site_daily_range_is_chosen_and_bounded(paying):
    with paying.client("viewer") as c:
        one = c.get("/api/v1/site/daily", params={"since": "2017-01-02", "until": "2017-01-02"}).json()
        assert [x["day"] for x in one["days"]] == ["2017-01-02"]
        empty = c.get("/api/v1/site/daily", params={"since": "2016-06-01", "until": "2016-06-30"}).json()
        assert empty["days"] == [] and empty["total"]["electricity_kwh"] == 0.0
        ok = c.get("/api/v1/site/daily", params={"since": "2016-01-03", "until": "2017-01-02"})  # 366 days: allowed
        assert ok.status_code == 200 and len(ok.json()["days"]) == 2
        before = c.get("/api/v1/site/daily").json()
        for params, field, words in [
            ({"since": "2016-01-02", "until": "2017-01-02"}, "query.since", "at most 366 days"),  # 367 days
            ({"since": "2017-01-03", "until": "2017-01-02"}, "query.since", "not be after"),
            ({"since": "2017-1-2"}, "query.since", "YYYY-MM-DD"),
            ({"until": "20170102"}, "query.until", "YYYY-MM-DD"),
            ({"since": "2017-02-30"}, "query.since", "not a valid date"),
        ]:
            r = c.get("/api/v1/site/daily", params=params)
            assert r.status_code == 422, (params, r.text)
            err = r.json()["error"]
            assert err["code"] == "validation_error" and err["details"][0]["field"] == field, err
            assert words in (err["message"] + err["details"][0]["message"]), err
        assert c.get("/api/v1/site/daily").json() == before  # refused requests changed nothing
    with paying.client() as c:
        assert c.get("/api/v1/site/daily").status_code == 401
    doc = paying.app.openapi()["paths"]["/api/v1/site/daily"]["get"]
    assert doc["x-regula-max-range-days"] == 366 and "366 days" in doc["description"]


def test_learning_timeline_shows_gate_numbers_promotion_and_rollback(paying):
    rejected, promoted = (r["candidate"]["id"] for r in paying.reports)
    with paying.client("viewer") as c:
        items = c.get("/api/v1/learning/timeline").json()["items"]
    assert [x["id"] for x in items] == [promoted, rejected]
    p, rj = items
    assert p["kind"] == rj["kind"] == "retrain" and p["zone_group"] == "floor-1" and p["status"] == "promoted"
    assert p["gate"]["passed"] and set(p["gate"]["checks"]) == {"safety", "fqe"}
    assert [e["action"] for e in p["events"]] == ["promoted"] and p["promoted_at"] is not None
    assert rj["status"] == "rejected" and rj["gate"]["failed_checks"] == ["fqe"]
    fqe = rj["gate"]["checks"]["fqe"]
    gate = paying.reports[0]["gate"]["checks"]["fqe"]
    assert not fqe["passed"] and fqe["numbers"]["candidate.mean"] == pytest.approx(gate["candidate"]["mean"])
    assert fqe["numbers"]["margin"] == 1e9 and fqe["numbers"]["transitions"] == gate["transitions"]
    assert rj["gate"]["checks"]["safety"]["numbers"]["unsafe_share"] == gate_safety(paying, 0)["unsafe_share"]
    assert [e["action"] for e in rj["events"]] == ["rejected"]
    # GET /status names the policy the last tick served (floor-1: the promoted candidate).
    with paying.client("viewer") as c:
        pol = c.get("/api/v1/status").json()["start"]["policies"]
    assert pol["floor-1"] == f"bc {p['version']}" and pol["floor-2"].startswith("rules only (RBC): no policy")
    # Paged: one per page, the cursor leads to the older one.
    with paying.client("viewer") as c:
        page = c.get("/api/v1/learning/timeline", params={"limit": 1}).json()
        assert [x["id"] for x in page["items"]] == [promoted] and page["next_cursor"] == promoted
        page2 = c.get("/api/v1/learning/timeline", params={"limit": 1, "cursor": page["next_cursor"]}).json()
        assert [x["id"] for x in page2["items"]] == [rejected] and page2["next_cursor"] is None
        assert c.get("/api/v1/learning/timeline", params={"limit": 201}).status_code == 422


def gate_safety(h, k: int) -> dict:
    return h.reports[k]["gate"]["checks"]["safety"]


def test_shadow_run_compared_with_what_ran(paying):
    from service.store.models import ShadowDecision

    rejected = paying.reports[0]["candidate"]["id"]
    with paying.client("viewer") as c:
        runs = c.get("/api/v1/shadow-runs").json()["items"]
    assert len(runs) == 1
    run = runs[0]
    with paying.daemon.store.sessions() as s:
        rows = s.query(ShadowDecision).filter_by(model_id=rejected).all()
    assert run["model_id"] == rejected and run["decisions"] == len(rows) == 3 * 15
    both = [r for r in rows if r.live_temp_setpoint_c is not None and r.live_deadband_c is not None
            and r.live_airflow_setpoint_cfm is not None]
    assert run["compared_with_live"] == len(both) > 0
    ref = sum(abs(r.temp_setpoint_c - r.live_temp_setpoint_c) for r in both) / len(both)
    assert run["mean_abs_difference"]["zone_temp_setpoint_c"] == pytest.approx(ref)
    assert run["would_fall_back_share"] == pytest.approx(sum(r.would_fall_back for r in rows) / len(rows))
    assert run["live_sources"] == dict(Counter(r.live_source for r in rows))


def test_rollback_shows_in_the_timeline(paying):
    promoted = paying.reports[1]["candidate"]["id"]
    with paying.client("admin") as c:
        r = c.post("/api/v1/models/rollback", json={"zone_group": "floor-1"})
        assert r.status_code == 200, r.text
        items = c.get("/api/v1/learning/timeline").json()["items"]
    p = next(x for x in items if x["id"] == promoted)
    assert p["status"] == "registered" and [e["action"] for e in p["events"]] == ["promoted", "rolled_back"]
    assert p["rolled_back_at"] == p["events"][-1]["at"] and p["events"][-1]["actor"] == "token:test-admin"
