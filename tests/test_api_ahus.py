"""AHU points and AHU overrides over the operator API, end to end: a real uvicorn server in front of
a real daemon on the simulated office (its three air handlers), stepped tick by tick."""

from __future__ import annotations

import httpx
import pytest

from tests.test_api_server import harness, iso_site

ROLES = (None, "viewer", "operator", "admin")
RANK = {None: -1, "viewer": 0, "operator": 1, "admin": 2}


@pytest.fixture(scope="module")
def api(tmp_path_factory):
    # The site's rule is algorithm 4 here (the example site's default, G36, resets the supply air
    # itself): the AHUs follow their own schedule (12.8 degC) until an operator overrides one.
    site = iso_site(2)
    site = site.model_copy(update={"site": site.site.model_copy(update={"fallback_controller": "rbc"})})
    with harness(tmp_path_factory.mktemp("api-ahus"), ticks=2, site=site) as h:
        yield h


def ahu(h, ahu_id: str) -> dict:
    with h.client("viewer") as c:
        r = c.get(f"/api/v1/ahus/{ahu_id}")
    assert r.status_code == 200, r.text
    return r.json()


def audit(h, action: str) -> list[dict]:
    with h.client("admin") as c:
        return c.get("/api/v1/audit", params={"action": action}).json()["items"]


def test_roles_and_reads(api):
    cases = [("GET", "/api/v1/ahus", None, "viewer"), ("GET", "/api/v1/ahus/vav_2", None, "viewer"),
             ("GET", "/api/v1/ahus/vav_2/overrides", None, "viewer"),
             ("POST", "/api/v1/ahus/vav_2/overrides", {"sat_setpoint_c": 100.0, "duration_minutes": 9,
                                                       "reason": "role check"}, "operator"),
             ("POST", "/api/v1/ahus/vav_2/overrides/999999/cancel", None, "operator")]
    for role in ROLES:
        with api.client(role) as c:
            for method, path, body, need in cases:
                r = c.request(method, path, json=body)
                if role is None:
                    assert r.status_code == 401, (method, path)
                elif RANK[role] < RANK[need]:
                    assert r.status_code == 403 and r.json()["error"]["details"] == {"required": need, "role": role}
                else:
                    assert r.status_code in (200, 404, 422), (role, method, path, r.text)
    with api.client("viewer") as c:
        ahus = c.get("/api/v1/ahus").json()
        assert [a["ahu_id"] for a in ahus] == ["vav_1", "vav_2", "vav_3"]
        a = ahus[0]
        assert a["zones"][0] == "core_bot" and len(a["zones"]) == 5
        assert a["bounds"] == {"sat_min_c": 12.8, "sat_max_c": 35.0, "dew_point_safe_min_c": 12.8,
                               "max_sat_step_c_per_tick": 3.0}
        assert a["observation"]["valid"] and a["observation"]["sat_setpoint_c"] == pytest.approx(12.8)
        assert a["observation"]["tick_time"] == c.get("/api/v1/sites").json()[0]["last_tick"]["tick_time"]
        # The daemon's fallback rule (rbc) leaves the SAT to the AHU's own schedule.
        assert a["decision"]["source"] == "native" and a["decision"]["controller"] == "rbc"
        assert a["override"] is None
        assert c.get("/api/v1/ahus/nope").status_code == 404
        assert c.get("/api/v1/ahus/nope/overrides").status_code == 404


def test_out_of_bounds_or_malformed_overrides_are_refused_and_change_nothing(api):
    before = (audit(api, "ahu_override.create"), ahu(api, "vav_1")["override"])
    with api.client("operator") as c:
        for value, field_bound in ((12.0, "min"), (12.79, "min"), (35.5, "max")):
            r = c.post("/api/v1/ahus/vav_1/overrides", json={"sat_setpoint_c": value, "duration_minutes": 30,
                                                              "reason": "too cold / too warm"})
            assert r.status_code == 422, r.text
            err = r.json()["error"]
            assert err["code"] == "override_rejected"
            (d,) = err["details"]
            assert d["field"] == "sat_setpoint_c" and d["reason"] == "sat_bounds" and d["value"] == value
            assert d["allowed"] == {"min": 12.8, "max": 35.0}
        r = c.post("/api/v1/ahus/vav_1/overrides", json={"sat_setpoint_c": 16.0, "reason": "no expiry"})
        assert r.status_code == 422 and r.json()["error"]["code"] == "validation_error"
        r = c.post("/api/v1/ahus/vav_1/overrides", json={"sat_setpoint_c": "16", "duration_minutes": 30,
                                                          "reason": "a string"})
        assert r.status_code == 422 and any(d["field"] == "body.sat_setpoint_c" for d in r.json()["error"]["details"])
        r = c.post("/api/v1/ahus/vav_1/overrides", json={"sat_setpoint_c": 16.0, "duration_minutes": 10_000,
                                                          "reason": "too long"})
        assert r.status_code == 422 and r.json()["error"]["details"][0]["field"] == "body.duration_minutes"
        r = c.post("/api/v1/ahus/vav_9/overrides", json={"sat_setpoint_c": 16.0, "duration_minutes": 30,
                                                          "reason": "unknown AHU"})
        assert r.status_code == 404
        assert c.get("/api/v1/ahus/vav_1/overrides").json()["items"] == []
    assert (audit(api, "ahu_override.create"), ahu(api, "vav_1")["override"]) == before


def test_an_override_is_applied_through_the_guard_superseded_cancelled_and_expires(api):
    with api.client("operator") as c:
        r = c.post("/api/v1/ahus/vav_1/overrides", json={"sat_setpoint_c": 16.0, "duration_minutes": 60,
                                                          "reason": "warmer supply for the floor-1 tenants"})
        assert r.status_code == 201, r.text
        first = r.json()
        assert first["status"] == "active" and first["superseded"] == [] and first["created_by"] == "token:test-operator"
    assert ahu(api, "vav_1")["override"]["id"] == first["id"]
    (created,) = [a for a in audit(api, "ahu_override.create") if a["target"] == f"ahu_override:{first['id']}"]
    assert created["actor"] == "token:test-operator" and created["after"]["sat_setpoint_c"] == 16.0

    assert api.tick()  # the tick writes it: from the schedule's 12.8 by the guard's 3.0 degC a tick
    d = ahu(api, "vav_1")["decision"]
    assert (d["source"], d["written"], d["override_id"]) == ("override", True, first["id"])
    assert d["proposed_sat_setpoint_c"] == 16.0 and d["sat_setpoint_c"] == pytest.approx(15.8)
    assert d["clamps"] == ["sat_rate_limit"]
    assert api.tick()
    a = ahu(api, "vav_1")
    assert a["decision"]["sat_setpoint_c"] == 16.0
    assert a["observation"]["sat_setpoint_c"] == pytest.approx(15.8)  # in force over the last step
    assert ahu(api, "vav_2")["decision"]["source"] == "native"  # the others are untouched
    assert api.daemon.metrics.ahu_decisions.labels("override")._value.get() == 2
    text = httpx.get(f"{api.base}/metrics").text
    assert 'regula_ahu_supply_air_temperature_setpoint_celsius{ahu="vav_1"} 15.8' in text
    assert 'regula_ahu_degraded{ahu="vav_2"} 0.0' in text

    with api.client("operator") as c:  # a newer one supersedes it
        second = c.post("/api/v1/ahus/vav_1/overrides", json={"sat_setpoint_c": 17.0, "duration_minutes": 60,
                                                               "reason": "a bit warmer"}).json()
        assert second["superseded"] == [first["id"]]
        page = c.get("/api/v1/ahus/vav_1/overrides").json()["items"]
        assert [(o["id"], o["status"]) for o in page] == [(second["id"], "active"), (first["id"], "cancelled")]
        assert [o["id"] for o in c.get("/api/v1/ahus/vav_1/overrides", params={"status": "cancelled"})
                .json()["items"]] == [first["id"]]
    assert [a["target"] for a in audit(api, "ahu_override.supersede")] == [f"ahu_override:{first['id']}"]
    assert api.tick()
    assert ahu(api, "vav_1")["decision"]["sat_setpoint_c"] == 17.0

    with api.client("operator") as c:  # cancelled: the next tick hands the SAT back to the schedule
        r = c.post(f"/api/v1/ahus/vav_1/overrides/{second['id']}/cancel")
        assert r.status_code == 200 and r.json()["status"] == "cancelled"
        assert c.post(f"/api/v1/ahus/vav_1/overrides/{second['id']}/cancel").status_code == 409
        assert c.post(f"/api/v1/ahus/vav_2/overrides/{second['id']}/cancel").status_code == 404  # not vav_2's
    assert [a["actor"] for a in audit(api, "ahu_override.cancel")] == ["token:test-operator"]
    assert api.tick()
    d = ahu(api, "vav_1")["decision"]
    assert d["source"] == "native" and not d["written"]
    assert api.tick()
    assert ahu(api, "vav_1")["observation"]["sat_setpoint_c"] == pytest.approx(12.8)

    with api.client("operator") as c:  # an override that runs out on the site clock
        short = c.post("/api/v1/ahus/vav_3/overrides", json={"sat_setpoint_c": 14.0, "duration_minutes": 10,
                                                              "reason": "ten minutes"}).json()
    assert api.tick()
    assert ahu(api, "vav_3")["decision"]["source"] == "override"
    assert api.tick()  # 18 simulated minutes later: expired, control returns
    a = ahu(api, "vav_3")
    assert a["decision"]["source"] == "native" and a["override"] is None
    with api.client("viewer") as c:
        page = c.get("/api/v1/ahus/vav_3/overrides", params={"status": "expired"}).json()["items"]
        assert [o["id"] for o in page] == [short["id"]]
