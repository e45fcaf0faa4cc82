"""The operator API end to end: a real uvicorn server in front of a real daemon on the simulated
office, stepped tick by tick on the simulated clock."""

from __future__ import annotations

import json
import threading
from datetime import datetime, timedelta

import numpy as np
import pytest
import torch
import torch.nn as nn

from tests.test_api_server import harness

ROLES = (None, "viewer", "operator", "admin")
RANK = {None: -1, "viewer": 0, "operator": 1, "admin": 2}


@pytest.fixture(scope="module")
def api(tmp_path_factory):
    with harness(tmp_path_factory.mktemp("api"), ticks=2) as h:
        yield h


def last_safe(h, zone_id):
    return h.daemon.loop.guard.last_safe[zone_id]


def decision(h, zone_id, tick_time=None):
    with h.client("viewer") as c:
        page = c.get("/api/v1/decisions", params={"zone_id": zone_id, "limit": 1}).json()
    return page["items"][0]


def observation(h, zone_id):
    with h.client("viewer") as c:
        return c.get(f"/api/v1/zones/{zone_id}").json()["observation"]


def site_clock(h) -> datetime:
    with h.client("viewer") as c:
        return datetime.fromisoformat(c.get("/api/v1/sites").json()[0]["clock"])


def make_bundle(out_dir, temp_unit: float = 0.0):
    """A tiny valid policy bundle (constant action, OOD score 0 < threshold 1) - no training needed."""
    from policies.features import INPUT_DIM
    from policies.rl.bundle import save_bundle

    class Const(nn.Module):
        def __init__(self, value: float):
            super().__init__()
            self.register_buffer("a", torch.tensor([[value, -0.5, 0.0]]))

        def forward(self, s: torch.Tensor) -> torch.Tensor:
            return self.a.expand(s.shape[0], 3) + s[:, :3] * 0.0

    class Zero(nn.Module):
        def forward(self, s: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
            return (a * 0.0).sum(dim=1)

    return save_bundle(out_dir, algorithm="bc", policy=Const(temp_unit), scorer=Zero(),
                       mean=np.zeros(INPUT_DIM), std=np.ones(INPUT_DIM), ood_threshold=1.0,
                       ood_info={"method": "test"}, hyperparameters={}, data={"sha256": "test"},
                       training={"steps": 0, "final_metrics": {"loss": 0.0}})


# ------------------------------------------------------------------------------------ security
def test_each_role_sees_exactly_what_it_may(api):
    zid = "perim_mid_3"
    cases = [
        ("GET", "/api/v1/me", None, "viewer"),
        ("GET", "/api/v1/sites", None, "viewer"),
        ("GET", f"/api/v1/sites/{api.daemon.site_id}", None, "viewer"),
        ("GET", "/api/v1/zones", None, "viewer"),
        ("GET", f"/api/v1/zones/{zid}", None, "viewer"),
        ("GET", f"/api/v1/zones/{zid}/history", None, "viewer"),
        ("GET", "/api/v1/decisions", None, "viewer"),
        ("GET", "/api/v1/overrides", None, "viewer"),
        ("GET", "/api/v1/overrides/999999", None, "viewer"),
        ("GET", "/api/v1/modes", None, "viewer"),
        ("GET", "/api/v1/models", None, "viewer"),
        ("GET", "/api/v1/models/999999", None, "viewer"),
        ("POST", "/api/v1/overrides", {"zone_id": zid, "zone_temp_setpoint_c": 22.0, "reason": "matrix",
                                       "duration_minutes": 5}, "operator"),
        ("POST", "/api/v1/overrides/999999/cancel", None, "operator"),
        ("PUT", "/api/v1/modes/site", {"mode": "auto"}, "admin"),
        ("POST", "/api/v1/models", {"path": "does-not-exist"}, "admin"),
        ("POST", "/api/v1/models/999999/promote", {}, "admin"),
        ("POST", "/api/v1/models/rollback", {"zone_group": "floor-3"}, "admin"),
        ("GET", "/api/v1/audit", None, "admin"),
    ]
    seen = {}
    for role in ROLES:
        with api.client(role) as c:
            for method, path, body, need in cases:
                r = c.request(method, path, json=body)
                seen[(role, method, path)] = r.status_code
                if role is None:
                    assert r.status_code == 401, (role, method, path, r.text)
                elif RANK[role] < RANK[need]:
                    assert r.status_code == 403, (role, method, path, r.text)
                    assert r.json()["error"]["details"] == {"required": need, "role": role}
                else:
                    assert r.status_code not in (401, 403), (role, method, path, r.text)
                    assert r.status_code < 500
    assert seen[("viewer", "GET", "/api/v1/zones")] == 200
    assert seen[("admin", "GET", "/api/v1/audit")] == 200
    with api.client("viewer") as c:
        assert c.get("/api/v1/me").json() == {"name": "test-viewer", "role": "viewer"}


# ------------------------------------------------------------------------------------ reads
def test_zone_reads(api):
    with api.client("viewer") as c:
        zones = c.get("/api/v1/zones").json()
        assert len(zones) == 15
        z = next(z for z in zones if z["zone_id"] == "core_mid")
        assert z["group"] == "floor-2" and z["control_mode"] in ("auto", "rbc", "hold", "relinquish")
        assert z["observation"]["valid"] and z["observation"]["comfort_index"] is not None
        assert z["observation"]["power_estimate_w"] is not None
        assert z["decision"]["source"] in ("rbc", "policy", "override", "hold")
        assert isinstance(z["decision"]["clamps"], list)
        assert z["bounds"]["safe_airflow_floor_cfm"] > 0
        site = c.get("/api/v1/sites").json()[0]
        assert site["clock_kind"] == "simulated" and site["zones"] == 15 and site["last_tick"]["zones_ok"] == 15
        assert c.get("/api/v1/zones/nope").status_code == 404
        assert c.get("/api/v1/sites/424242").status_code == 404

        h = c.get("/api/v1/zones/core_mid/history").json()
        assert len(h["items"]) == api.daemon.ticks_done and h["next_cursor"] is None
        p1 = c.get("/api/v1/zones/core_mid/history", params={"limit": 1}).json()
        assert len(p1["items"]) == 1 and p1["next_cursor"] == p1["items"][0]["tick_time"]
        p2 = c.get("/api/v1/zones/core_mid/history", params={"limit": 1, "after": p1["next_cursor"]}).json()
        assert p2["items"][0]["tick_time"] > p1["items"][0]["tick_time"]
        assert c.get("/api/v1/zones/core_mid/history", params={"limit": 5000}).status_code == 422
        r = c.get("/api/v1/zones/core_mid/history", params={"since": "2026-02-01T00:00:00", "until": "2026-01-01T00:00:00"})
        assert r.status_code == 422

        d = c.get("/api/v1/decisions", params={"limit": 3}).json()
        assert len(d["items"]) == 3 and d["next_cursor"] == d["items"][-1]["id"]
        d2 = c.get("/api/v1/decisions", params={"limit": 3, "cursor": d["next_cursor"]}).json()
        assert max(x["id"] for x in d2["items"]) < min(x["id"] for x in d["items"])


# ------------------------------------------------------------------------------------ overrides
def test_out_of_bounds_override_is_refused_with_the_reason(api):
    zid = "core_top"
    zone = api.daemon.site.zone(zid)
    floor = zone.safe_airflow_floor_cfm
    base = {"zone_id": zid, "reason": "test", "duration_minutes": 30}
    with api.client("operator") as c:
        before = c.get("/api/v1/overrides", params={"zone_id": zid}).json()["items"]
        cases = [
            ({"zone_temp_setpoint_c": 40.0}, "setpoint_bounds", "zone_temp_setpoint_c"),
            ({"zone_temp_setpoint_c": 15.0}, "setpoint_bounds", "zone_temp_setpoint_c"),
            # within the bounds by itself, but not with this deadband
            ({"zone_temp_setpoint_c": 26.5, "deadband_c": 4.0}, "setpoint_bounds", "zone_temp_setpoint_c"),
            ({"deadband_c": 0.6}, "deadband_bounds", "deadband_c"),
            ({"supply_airflow_setpoint_cfm": floor - 1}, "safe_airflow_floor", "supply_airflow_setpoint_cfm"),
            ({"supply_airflow_setpoint_cfm": 0.0}, "safe_airflow_floor", "supply_airflow_setpoint_cfm"),
            ({"supply_airflow_setpoint_cfm": zone.supply_airflow_max_cfm + 1}, "airflow_max", "supply_airflow_setpoint_cfm"),
        ]
        for extra, reason, field in cases:
            r = c.post("/api/v1/overrides", json={**base, **extra})
            assert r.status_code == 422, (extra, r.text)
            err = r.json()["error"]
            assert err["code"] == "override_rejected"
            assert any(d["reason"] == reason and d["field"] == field for d in err["details"]), err
            assert err["message"]
        # expiry: longer than the configured maximum, in the past, both or neither given
        for extra in ({"duration_minutes": 24 * 60 + 1}, {"duration_minutes": None, "expires_at": "2000-01-01T00:00:00"},
                      {"expires_at": "2030-01-01T00:00:00"}, {"duration_minutes": None}):
            r = c.post("/api/v1/overrides", json={**base, "zone_temp_setpoint_c": 22.0, **extra})
            assert r.status_code == 422, (extra, r.text)
        r = c.post("/api/v1/overrides", json={**base, "zone_id": "no_such_zone", "zone_temp_setpoint_c": 22.0})
        assert r.status_code == 404
        after = c.get("/api/v1/overrides", params={"zone_id": zid}).json()["items"]
    assert after == before  # nothing accepted, nothing clamped


def test_override_is_written_at_the_next_tick_and_removed_at_expiry(api):
    zid = "perim_bot_1"
    last = last_safe(api, zid)
    zone = api.daemon.site.zone(zid)
    temp = round(min(last.zone_temp_setpoint_c + 1.0, 25.0), 2)
    flow = round(min(max(last.supply_airflow_setpoint_cfm + 100, zone.safe_airflow_floor_cfm + 1),
                     zone.supply_airflow_max_cfm), 1)
    t0 = site_clock(api)
    with api.client("operator") as c:
        r = c.post("/api/v1/overrides", json={"zone_id": zid, "zone_temp_setpoint_c": temp, "deadband_c": 2.0,
                                              "supply_airflow_setpoint_cfm": flow, "reason": "meeting room event",
                                              "duration_minutes": 20})
        assert r.status_code == 201, r.text
        ov = r.json()
    assert ov["status"] == "active" and ov["applied"] is None and ov["created_by"] == "token:test-operator"
    assert datetime.fromisoformat(ov["expires_at"]) == t0 + timedelta(minutes=20)

    assert api.tick()  # t0 + 9 min: the override decides
    d = decision(api, zid)
    assert d["source"] == "override" and d["written"]
    assert d["proposed_temp_setpoint_c"] == pytest.approx(temp) and d["temp_setpoint_c"] == pytest.approx(temp)
    assert d["deadband_c"] == pytest.approx(2.0) and d["airflow_setpoint_cfm"] == pytest.approx(flow)
    with api.client("viewer") as c:
        z = c.get(f"/api/v1/zones/{zid}").json()
    assert z["override"]["id"] == ov["id"]

    assert api.tick()  # t0 + 18 min: the building now runs on the override's setpoints
    o = observation(api, zid)
    assert o["heating_setpoint_c"] == pytest.approx(temp - 1.0, abs=0.05)
    assert o["cooling_setpoint_c"] == pytest.approx(temp + 1.0, abs=0.05)
    assert decision(api, zid)["source"] == "override"

    assert api.tick()  # t0 + 27 min: expired on the simulated clock
    d = decision(api, zid)
    assert d["source"] != "override"
    with api.client("viewer") as c:
        assert c.get(f"/api/v1/zones/{zid}").json()["override"] is None
        assert c.get(f"/api/v1/overrides/{ov['id']}").json()["status"] == "expired"
        assert ov["id"] not in [x["id"] for x in c.get("/api/v1/overrides", params={"status": "active"}).json()["items"]]
    with api.client("operator") as c:
        r = c.post(f"/api/v1/overrides/{ov['id']}/cancel")
        assert r.status_code == 409 and r.json()["error"]["code"] == "conflict"


def test_second_override_supersedes_the_first_and_cancel(api):
    zid = "perim_bot_2"
    last = last_safe(api, zid)
    t1, t2 = round(last.zone_temp_setpoint_c + 0.5, 2), round(last.zone_temp_setpoint_c - 0.5, 2)
    with api.client("operator") as c:
        a = c.post("/api/v1/overrides", json={"zone_id": zid, "zone_temp_setpoint_c": t1, "reason": "first",
                                              "duration_minutes": 120}).json()
        b = c.post("/api/v1/overrides", json={"zone_id": zid, "zone_temp_setpoint_c": t2, "reason": "second",
                                              "duration_minutes": 60}).json()
        assert b["superseded"] == [a["id"]]
        assert c.get(f"/api/v1/overrides/{a['id']}").json()["status"] == "cancelled"
        active = c.get("/api/v1/overrides", params={"zone_id": zid, "status": "active"}).json()["items"]
        assert [x["id"] for x in active] == [b["id"]]
    assert api.tick()
    d = decision(api, zid)
    assert d["source"] == "override" and d["proposed_temp_setpoint_c"] == pytest.approx(t2)

    with api.client("viewer") as c:
        assert c.post(f"/api/v1/overrides/{b['id']}/cancel").status_code == 403
    with api.client("operator") as c:
        r = c.post(f"/api/v1/overrides/{b['id']}/cancel")
        assert r.status_code == 200 and r.json()["status"] == "cancelled"
        assert c.post(f"/api/v1/overrides/{b['id']}/cancel").status_code == 409
        assert c.post("/api/v1/overrides/987654/cancel").status_code == 404
    assert api.tick()
    assert decision(api, zid)["source"] != "override"
    with api.client("admin") as c:
        sup = c.get("/api/v1/audit", params={"action": "override.supersede", "target": f"override:{a['id']}"}).json()
        assert len(sup["items"]) == 1
        rec = sup["items"][0]
        assert rec["before"]["status"] == "active" and rec["after"]["status"] == "cancelled"
        assert rec["after"]["superseded_by"] == b["id"] and rec["actor"] == "token:test-operator"


def test_apply_now_writes_through_the_guard_at_once(api):
    zid = "perim_mid_1"
    last = last_safe(api, zid)
    temp = round(last.zone_temp_setpoint_c + 1.5, 2)
    with api.client("operator") as c:
        r = c.post("/api/v1/overrides", json={"zone_id": zid, "zone_temp_setpoint_c": temp, "deadband_c": 2.0,
                                              "reason": "now", "duration_minutes": 60, "apply_now": True})
        assert r.status_code == 201, r.text
        applied = r.json()["applied"]
    assert applied["written"] and applied["error"] is None
    assert applied["command"]["zone_temp_setpoint_c"] == pytest.approx(temp)
    cmd = last_safe(api, zid)
    assert api.daemon.loop.guard.is_safe(cmd) and cmd.zone_temp_setpoint_c == pytest.approx(temp)
    assert api.tick()  # the reading of this very tick already shows what was written
    o = observation(api, zid)
    assert o["heating_setpoint_c"] == pytest.approx(temp - 1.0, abs=0.05)
    # a big jump is paced by the guard's per-tick rate limit, never written unguarded
    step = api.daemon.site.guard.max_temp_step_c_per_tick
    far = round(min(last_safe(api, zid).zone_temp_setpoint_c - step - 1.5, 25.0), 2)
    far = max(far, 17.0)
    with api.client("operator") as c:
        r = c.post("/api/v1/overrides", json={"zone_id": zid, "zone_temp_setpoint_c": far, "deadband_c": 2.0,
                                              "reason": "far", "duration_minutes": 60, "apply_now": True}).json()
    if abs(far - temp) > step:
        assert "temp_rate_limit" in r["applied"]["clamps"]
    assert api.daemon.loop.guard.is_safe(last_safe(api, zid))
    with api.client("operator") as c:
        c.post(f"/api/v1/overrides/{r['id']}/cancel")


def test_apply_now_refused_in_hold(api):
    with api.client("admin") as c:
        assert c.put("/api/v1/modes/floor-3", json={"mode": "hold"}).status_code == 200
    try:
        with api.client("operator") as c:
            r = c.post("/api/v1/overrides", json={"zone_id": "core_top", "zone_temp_setpoint_c": 22.0, "reason": "x",
                                                  "duration_minutes": 10, "apply_now": True})
            assert r.status_code == 409 and r.json()["error"]["details"] == {"control_mode": "hold"}
    finally:
        with api.client("admin") as c:
            c.put("/api/v1/modes/floor-3", json={"mode": "auto"})


# ------------------------------------------------------------------------------------ modes
def test_modes_get_set_persist(api):
    with api.client("operator") as c:
        assert c.put("/api/v1/modes/floor-2", json={"mode": "rbc"}).status_code == 403
    with api.client("admin") as c:
        r = c.put("/api/v1/modes/floor-2", json={"mode": "relinquish"})
        assert r.status_code == 200 and r.json()["in_force"] == "relinquish"
        assert c.put("/api/v1/modes/floor-2", json={"mode": "sleep"}).status_code == 422
        assert c.put("/api/v1/modes/floor-9", json={"mode": "rbc"}).status_code == 404
        modes = c.get("/api/v1/modes").json()
        assert {s["scope"]: s["in_force"] for s in modes["scopes"]}["floor-2"] == "relinquish"
    assert api.tick()
    assert decision(api, "core_mid")["source"] == "relinquish"
    assert decision(api, "core_bot")["source"] != "relinquish"
    # survives a restart: a new process reads the same store
    from service.control.modes import ModeStore
    from service.store.db import Store

    other = Store(api.daemon.settings.database_url)
    try:
        assert ModeStore(other, api.daemon.site_id).current()["floor-2"] == "relinquish"
    finally:
        other.close()
    with api.client("admin") as c:
        assert c.put("/api/v1/modes/floor-2", json={"mode": "auto"}).status_code == 200
    assert api.tick()
    assert decision(api, "core_mid")["source"] in ("rbc", "policy")


# ------------------------------------------------------------------------------------ registry
def test_promotion_swaps_the_model_at_a_tick_boundary_and_rollback(api):
    model_dir = api.daemon.settings.model_dir
    good = make_bundle(model_dir / "bundles" / "const-a")
    with api.client("admin") as c:
        assert c.post("/api/v1/models", json={"path": "/etc"}).status_code == 422  # outside the model dir
        assert c.post("/api/v1/models", json={"path": "bundles/missing"}).json()["error"]["code"] == "verification_failed"
        r = c.post("/api/v1/models", json={"path": str(good)})
        assert r.status_code == 201, r.text
        model = r.json()
        assert model["status"] == "registered" and isinstance(model["metrics"], dict)
        listed = c.get("/api/v1/models").json()
        assert model["id"] in [m["id"] for m in listed["items"]] and listed["promoted"] == {}

    # promote *during* a tick (after its snapshot, at the write): that tick is all RBC, the next all policy
    adapter = api.daemon.loop.adapter
    real_write = adapter.write_setpoints
    promoted = threading.Event()

    def write_and_promote(commands):
        if not promoted.is_set():
            with api.client("admin") as c:
                r = c.post(f"/api/v1/models/{model['id']}/promote", json={})
                assert r.status_code == 200, r.text
            promoted.set()
        return real_write(commands)

    adapter.write_setpoints = write_and_promote
    try:
        assert api.tick()
    finally:
        adapter.write_setpoints = real_write
    assert promoted.is_set()
    tick_time = api.daemon.store.last_tick(api.daemon.site_id).tick_time
    srcs = {d.source for d in api.daemon.store.decisions_at(api.daemon.site_id, tick_time)}
    assert "policy" not in srcs
    assert api.tick()
    tick_time = api.daemon.store.last_tick(api.daemon.site_id).tick_time
    ds = api.daemon.store.decisions_at(api.daemon.site_id, tick_time)
    assert {d.source for d in ds} == {"policy"}
    assert {d.policy_version for d in ds} == {f"bc:{model['version']}"}
    with api.client("viewer") as c:
        assert c.get("/api/v1/models").json()["promoted"] == {"*": model["id"]}

    # a tampered bundle fails verification and is refused
    bad = make_bundle(model_dir / "bundles" / "const-b", temp_unit=0.5)
    with api.client("admin") as c:
        m2 = c.post("/api/v1/models", json={"path": str(bad)}).json()
        manifest = json.loads((bad / "manifest.json").read_text())
        manifest["ood"]["threshold"] = 2.0
        (bad / "manifest.json").write_text(json.dumps(manifest))
        r = c.post(f"/api/v1/models/{m2['id']}/promote", json={})
        assert r.status_code == 422 and r.json()["error"]["code"] == "verification_failed"
        assert c.post("/api/v1/models/424242/promote", json={}).status_code == 404
        assert c.post(f"/api/v1/models/{m2['id']}/promote", json={"zone_group": "floor-77"}).status_code == 404
        r = c.post("/api/v1/models/rollback", json={})
        assert r.status_code == 200 and r.json()["rolled_back"] == model["id"] and r.json()["now_promoted"] is None
        assert c.post("/api/v1/models/rollback", json={}).status_code == 409
    assert api.tick()
    tick_time = api.daemon.store.last_tick(api.daemon.site_id).tick_time
    assert "policy" not in {d.source for d in api.daemon.store.decisions_at(api.daemon.site_id, tick_time)}


# ------------------------------------------------------------------------------------ audit
def test_every_mutation_is_in_the_audit_log(api):
    with api.client("viewer") as c:
        assert c.get("/api/v1/audit").status_code == 403
    with api.client("admin") as c:
        items, cursor = [], None
        while True:
            page = c.get("/api/v1/audit", params={"limit": 50, **({"cursor": cursor} if cursor else {})}).json()
            items += page["items"]
            cursor = page["next_cursor"]
            if cursor is None:
                break
    actions = {i["action"] for i in items}
    assert {"token.create", "override.create", "override.supersede", "override.cancel", "override.apply",
            "mode.set", "model.register", "model.promote", "model.rollback"} <= actions
    for i in items:
        assert i["actor"] and i["at"] and i["target"]
        if i["action"].startswith(("override", "mode", "model")):
            assert i["actor"].startswith("token:test-")
    creates = [i for i in items if i["action"] == "override.create"]
    assert all(i["before"] is None and i["after"]["zone_id"] for i in creates)
    modes = [i for i in items if i["action"] == "mode.set"]
    assert all("mode" in i["before"] and "mode" in i["after"] for i in modes)
    # each accepted override has its create record
    with api.client("viewer") as c:
        ids = {o["id"] for o in c.get("/api/v1/overrides", params={"limit": 2000}).json()["items"]}
    assert ids == {int(i["target"].split(":")[1]) for i in creates}
