"""The console in headless Chromium (Debian's chromium, driven by Playwright): sign in with a
token, see the zones and a chart, create an override, see it in the tables, cancel it."""

from __future__ import annotations

import httpx
import pytest

from tests.conftest import require_executable, require_module
from tests.test_api_server import harness

CHROMIUM = require_executable("chromium", "chromium-browser", hint="Debian package 'chromium'", allow_module_level=True)
sync_api = require_module("playwright.sync_api", "pip install playwright; no browser download needed")

ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking", "--disable-dev-shm-usage",
        "--disable-extensions", "--no-first-run", "--disable-sync", "--metrics-recording-only", "--mute-audio"]


@pytest.fixture(scope="module")
def api(tmp_path_factory):
    with harness(tmp_path_factory.mktemp("console"), ticks=4) as h:
        yield h


@pytest.fixture(scope="module")
def browser():
    with sync_api.sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, headless=True, args=ARGS)
        try:
            yield b
        finally:
            b.close()


@pytest.fixture
def page(browser):
    ctx = browser.new_context()
    pg = ctx.new_page()
    pg.set_default_timeout(15_000)
    pg.errors = []  # type: ignore[attr-defined]
    pg.on("pageerror", lambda e: pg.errors.append(str(e)))
    pg.on("console", lambda m: m.type == "error" and not m.text.startswith("Failed to load resource")
          and pg.errors.append(m.text))
    try:
        yield pg
    finally:
        ctx.close()


def test_console_login_create_see_cancel(api, page):
    zid = "perim_top_1"
    page.goto(api.base + "/")
    assert page.url.endswith("/console/")
    # a wrong token is refused and nothing is shown
    page.fill("#token", "rgl_000000000000_wrong")
    page.click("#login")
    page.wait_for_selector("#login-error:has-text('not valid')")
    assert page.is_hidden("#main")

    page.fill("#token", api.tokens["operator"])
    page.click("#login")
    page.wait_for_selector("#zones tbody tr[data-zone]")
    assert page.locator("#zones tbody tr[data-zone]").count() == 15
    assert page.inner_text("#who") == "test-operator (operator)"
    assert page.inner_text("#site-mode") == "auto"
    assert "rules only" in page.inner_text("#site-models")
    assert page.evaluate("sessionStorage.getItem('regula.token')") == api.tokens["operator"]

    # zone view with a chart of temperature, setpoints and comfort
    page.click(f"#zones tbody tr[data-zone='{zid}']")
    # attached, not "visible": a flat line (a zone held at its setback by the rule) has a zero-height box
    page.wait_for_selector("#chart svg path[data-series='zone_air_temp_c']", state="attached")
    for series in ("heating_setpoint_c", "cooling_setpoint_c", "comfort_index"):
        assert page.locator(f"#chart svg path[data-series='{series}']").count() == 1
    assert page.input_value("#ov-zone") == zid

    # out of bounds: refused with the reason, nothing listed
    page.fill("#ov-temp", "40")
    page.fill("#ov-duration", "60")
    page.fill("#ov-reason", "too hot")
    page.click("#ov-submit")
    page.wait_for_selector("#ov-message.error")
    assert "override_rejected" in page.inner_text("#ov-message") and "bounds" in page.inner_text("#ov-message")
    assert page.locator("#overrides tbody tr").count() == 0

    # accepted: in the override table and in the zone table
    page.fill("#ov-temp", "22.5")
    page.fill("#ov-reason", "console test")
    page.click("#ov-submit")
    page.wait_for_selector("#ov-message.ok")
    assert "accepted" in page.inner_text("#ov-message")
    row = page.locator(f"#overrides tbody tr[data-zone='{zid}']")
    row.wait_for()
    oid = row.get_attribute("data-override")
    assert page.inner_text(f"#zones tbody tr[data-zone='{zid}'] td.override-cell").startswith(f"#{oid}")
    with httpx.Client(base_url=api.base, headers={"Authorization": f"Bearer {api.tokens['viewer']}"}) as c:
        ov = c.get(f"/api/v1/overrides/{oid}").json()
    assert ov["status"] == "active" and ov["zone_temp_setpoint_c"] == 22.5 and ov["reason"] == "console test"
    assert ov["created_by"] == "token:test-operator"

    # cancel it from the console
    row.locator("button.cancel").click()
    page.wait_for_selector(f"#overrides tbody tr[data-zone='{zid}']", state="detached")
    page.wait_for_selector("#ov-message.ok:has-text('cancelled')")
    assert page.inner_text(f"#zones tbody tr[data-zone='{zid}'] td.override-cell") == ""
    with httpx.Client(base_url=api.base, headers={"Authorization": f"Bearer {api.tokens['viewer']}"}) as c:
        assert c.get(f"/api/v1/overrides/{oid}").json()["status"] == "cancelled"
    assert page.errors == [], page.errors

    # log out: the token leaves session storage
    page.click("#logout")
    assert page.evaluate("sessionStorage.getItem('regula.token')") is None
    assert page.is_visible("#login-panel")


def test_console_viewer_has_no_override_form_and_headers(api, page):
    r = httpx.get(f"{api.base}/console/")
    assert r.status_code == 200 and "default-src 'self'" in r.headers["content-security-policy"]
    page.goto(api.base + "/console/")
    page.fill("#token", api.tokens["viewer"])
    page.click("#login")
    page.wait_for_selector("#zones tbody tr[data-zone]")
    assert page.is_hidden("#override-panel")
    assert page.errors == [], page.errors


# ------------------------------------------------------------------------------------ is it paying?
@pytest.fixture(scope="module")
def paying_api(tmp_path_factory):
    from tests.test_insights import paying_harness

    with paying_harness(tmp_path_factory.mktemp("console-paying")) as h:
        yield h


def _sign_in(page, base: str, token: str) -> None:
    page.goto(base + "/console/")
    page.fill("#token", token)
    page.click("#login")
    page.wait_for_selector("#zones tbody tr[data-zone]")


def test_console_paying_panels_for_a_viewer_have_no_rollback(paying_api, page):
    _sign_in(page, paying_api.base, paying_api.tokens["viewer"])
    page.wait_for_selector("#timeline tbody tr[data-model]")
    promoted = paying_api.reports[1]["candidate"]["id"]
    row = page.locator(f"#timeline tbody tr[data-model='{promoted}']")
    assert row.get_attribute("data-status") == "promoted"
    assert page.locator("#timeline button.rollback").count() == 0
    assert page.locator("#daily tbody tr[data-day]").count() == 2
    assert page.errors == [], page.errors


def test_console_paying_panels_range_and_admin_rollback(paying_api, page):
    requests: list[str] = []
    page.on("request", lambda r: "/api/v1/site/daily" in r.url and requests.append(r.url))
    _sign_in(page, paying_api.base, paying_api.tokens["admin"])

    # Site panel: one row per day with the store's aggregates, charts and totals.
    page.wait_for_selector("#daily tbody tr[data-day]")
    with paying_api.client("viewer") as c:
        daily = c.get("/api/v1/site/daily").json()
    days = page.locator("#daily tbody tr[data-day]")
    assert [days.nth(i).get_attribute("data-day") for i in range(days.count())] == ["2017-01-01", "2017-01-02"]
    monday = daily["days"][1]
    cells = page.locator("#daily tbody tr[data-day='2017-01-02'] td").all_inner_texts()
    assert cells[2] == f"{monday['electricity_kwh']:.1f}" and cells[3] == f"{monday['gas_kwh']:.1f}"
    assert cells[4] == f"{100 * monday['comfort_violation_share']:.1f} %" and cells[5] == f"{monday['tdis_kh']:.2f}"
    assert cells[6] == ", ".join(f"{k} {v}" for k, v in monday["decisions_by_source"].items())
    assert page.locator("#energy-chart svg rect[data-series='electricity']").count() == 2
    assert page.locator("#energy-chart svg rect[data-series='gas']").count() == 2
    assert page.locator("#comfort-chart svg rect[data-series='violations']").count() == 2
    assert page.locator("#comfort-chart svg path[data-series='tdis']").count() == 1
    assert page.locator("#sources-chart svg rect[data-series='rbc']").count() == 2
    total_kwh = daily["total"]["electricity_kwh"]
    assert page.inner_text("#site-total [data-total='electricity']") == f"{total_kwh:.0f} kWh electricity"
    assert page.input_value("#range-since") == daily["since"] and page.input_value("#range-until") == "2017-01-02"

    # The range control changes the query, and the panel follows it.
    page.fill("#range-since", "2017-01-02")
    page.fill("#range-until", "2017-01-02")
    page.click("#range-apply")
    page.wait_for_selector("#daily tbody tr[data-day='2017-01-01']", state="detached")  # (CSP: no eval)
    assert requests[-1].endswith("/api/v1/site/daily?since=2017-01-02&until=2017-01-02"), requests
    assert page.locator("#daily tbody tr[data-day]").get_attribute("data-day") == "2017-01-02"
    assert page.locator("#energy-chart svg rect[data-series='electricity']").count() == 1
    # A range over the limit is refused with the limit named; the last good view stays.
    page.fill("#range-since", "2015-01-01")
    page.click("#range-apply")
    page.wait_for_selector("#range-message.error")
    assert "at most 366 days" in page.inner_text("#range-message") and "query.since" in page.inner_text("#range-message")
    assert "2015-01-01" in requests[-1]
    assert page.locator("#daily tbody tr[data-day]").count() == 1

    # The learning timeline: the gate's checks with their figures, outcomes, history.
    rejected, promoted = (r["candidate"]["id"] for r in paying_api.reports)
    page.wait_for_selector(f"#timeline tbody tr[data-model='{rejected}']")
    rj = page.locator(f"#timeline tbody tr[data-model='{rejected}']")
    assert rj.get_attribute("data-status") == "rejected"
    fqe = rj.locator("span.check[data-check='fqe']")
    assert "fail" in fqe.get_attribute("class") and "candidate.mean" in fqe.inner_text()
    cand_mean = paying_api.reports[0]["gate"]["checks"]["fqe"]["candidate"]["mean"]
    assert f"candidate.mean = {cand_mean}" in fqe.get_attribute("title")
    assert "pass" in rj.locator("span.check[data-check='safety']").get_attribute("class")
    assert rj.locator("button.rollback").count() == 0  # nothing to roll back on a rejected candidate
    # The shadow run's comparison.
    page.wait_for_selector("#shadow tbody tr[data-run]")
    assert page.is_visible("#shadow-panel")
    with paying_api.client("viewer") as c:
        run = c.get("/api/v1/shadow-runs").json()["items"][0]
    shadow_cells = page.locator("#shadow tbody tr[data-run] td").all_inner_texts()
    assert shadow_cells[4] == f"{run['decisions']} ({run['compared_with_live']} compared)"
    assert shadow_cells[5] == f"{run['mean_abs_difference']['zone_temp_setpoint_c']:.2f}"

    # Roll back from the console (admin): two clicks, then the RBC serves floor-1 again.
    pr = page.locator(f"#timeline tbody tr[data-model='{promoted}']")
    assert pr.get_attribute("data-status") == "promoted"
    pr.locator("button.rollback").click()
    assert "Confirm" in pr.locator("button.rollback").inner_text()
    pr.locator("button.rollback").click()
    page.wait_for_selector("#learning-message.ok:has-text('Rolled back')")
    page.wait_for_selector(f"#timeline tbody tr[data-model='{promoted}'][data-status='registered']")
    assert "rolled_back" in page.inner_text(f"#timeline tbody tr[data-model='{promoted}'] td.history")
    assert page.locator("#timeline button.rollback").count() == 0
    with paying_api.client("viewer") as c:
        assert "floor-1" not in c.get("/api/v1/models").json()["promoted"]
    assert page.errors == [], page.errors
