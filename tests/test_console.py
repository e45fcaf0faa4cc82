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
    page.wait_for_selector("#chart svg path[data-series='zone_air_temp_c']")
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
