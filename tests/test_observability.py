"""Observability against the real thing: the daemon on the simulated office (accelerated time)
scraped by a real Prometheus (Debian's ``prometheus`` package) on loopback.

* ``promtool check metrics`` passes on the daemon's /metrics output;
* ``promtool test rules`` passes on deploy/prometheus/tests (and the rules load and evaluate in
  the real Prometheus without errors);
* every PromQL expression of both Grafana dashboards (panel targets and template-variable
  queries) returns data from that Prometheus, with $instance/$zone set to real values and
  $window/$__rate_interval/$__range/$__interval to concrete ranges.
"""

from __future__ import annotations

import json
import math
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest

from tests.conftest import EXAMPLE_SITE, REPO, require_executable

DEPLOY = REPO / "deploy"
ALERTS = DEPLOY / "prometheus" / "alerts.yml"
RULE_TESTS = sorted((DEPLOY / "prometheus" / "tests").glob("*.yml"))
DASHBOARDS = sorted((DEPLOY / "grafana" / "dashboards").glob("*.json"))
TICKS = 400  # a few seconds of accelerated ticks (more on a busy machine): several 1 s scrapes see them
SCRAPE_S = 1
WINDOW = "10s"  # stands in for $window / $__rate_interval: 10 scrapes

PROMTOOL = shutil.which("promtool")
PROMETHEUS = shutil.which("prometheus")
_HINT = "Debian package 'prometheus': apt-get install prometheus"
needs_promtool = pytest.mark.needs_tool("promtool", hint=_HINT)

# The metric families the issue asks for (all must be on /metrics from the first scrape).
EXPECTED_FAMILIES = {
    "regula_build_info", "regula_tick_duration_seconds", "regula_ticks_total",
    "regula_last_successful_tick_timestamp_seconds", "regula_tick_period_seconds", "regula_zones_controlled",
    "regula_zone_air_temperature_celsius", "regula_zone_heating_setpoint_celsius",
    "regula_zone_cooling_setpoint_celsius", "regula_zone_supply_airflow_cubic_meters_per_second",
    "regula_zone_supply_airflow_setpoint_cubic_meters_per_second",
    "regula_zone_safe_airflow_floor_cubic_meters_per_second", "regula_zone_comfort_index",
    "regula_zone_hvac_power_watts", "regula_zone_occupancy_people", "regula_zone_decisions_total",
    "regula_decisions_total", "regula_guard_clamps_total", "regula_fallbacks_total", "regula_bms_errors_total",
    "regula_bms_latency_seconds", "regula_store_write_duration_seconds", "regula_store_write_failures_total",
    "regula_transitions_written_total", "regula_active_overrides", "regula_control_mode", "regula_model_info",
    "regula_comfort_model_fallback_total", "regula_policy_load_failures_total", "regula_retrain_runs_total",
    "regula_retrain_duration_seconds", "regula_hvac_energy_joules_total", "regula_spool_bytes",
    "regula_spool_max_bytes", "regula_spool_pending_ticks", "regula_occupied_zone_ticks_total",
    "regula_comfort_violation_zone_ticks_total", "process_start_time_seconds",
    # The air handlers (issue 14): SAT setpoint and measured SAT per AHU, degraded, decisions by source.
    "regula_ahu_supply_air_temperature_setpoint_celsius", "regula_ahu_supply_air_temperature_celsius",
    "regula_ahu_degraded", "regula_ahu_decisions_total",
}


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait(pred, timeout: float, what: str, proc_logs=()):
    deadline = time.time() + timeout
    while time.time() < deadline:
        try:
            v = pred()
            if v:
                return v
        except (httpx.HTTPError, KeyError, IndexError, ValueError):
            pass
        time.sleep(0.25)
    tails = "\n".join(f"--- {p}:\n{Path(p).read_text()[-3000:]}" for p in proc_logs if Path(p).exists())
    pytest.fail(f"timed out waiting for {what}\n{tails}")


def _stop(p: subprocess.Popen | None) -> None:
    if p is None or p.poll() is not None:
        return
    p.send_signal(signal.SIGTERM)
    try:
        p.wait(timeout=30)
    except subprocess.TimeoutExpired:
        p.kill()
        p.wait(timeout=10)


class Stack:
    def __init__(self, tmp: Path):
        self.tmp = tmp
        self.api_port, self.prom_port = free_port(), free_port()
        self.api = f"http://127.0.0.1:{self.api_port}"
        self.prom = f"http://127.0.0.1:{self.prom_port}"
        self.instance = f"127.0.0.1:{self.api_port}"
        self.daemon_log, self.prom_log = tmp / "daemon.log", tmp / "prometheus.log"
        self.daemon = self.prometheus = None
        self.t0 = self.t1 = 0.0

    def start(self) -> None:
        site = self.tmp / "site.toml"
        # ISO comfort keeps this from training the GBDT (as in test_daemon).
        site.write_text(EXAMPLE_SITE.read_text().replace("[site]\n", '[site]\ncomfort_model = "iso"\n', 1))
        env = {**os.environ, "REGULA_DATA_DIR": str(self.tmp / "data"), "REGULA_SITE_FILE": str(site),
               "REGULA_API_PORT": str(self.api_port), "REGULA_API_HOST": "127.0.0.1", "REGULA_LOG_LEVEL": "WARNING",
               # The first night's retrain is skipped (too little data: regula_retrain_runs_total has a
               # sample); the second night's would train, and in accelerated time a job holds the clock
               # (minutes of training before the next tick). Here it runs beside the ticks, briefly.
               "REGULA_ACCELERATED_JOBS_HOLD_CLOCK": "false", "REGULA_RETRAIN_STEPS": "50"}
        env.pop("REGULA_DATABASE_URL", None)
        cfg = self.tmp / "prometheus.yml"
        cfg.write_text(json.dumps({  # JSON is YAML
            "global": {"scrape_interval": f"{SCRAPE_S}s", "scrape_timeout": f"{SCRAPE_S}s",
                       "evaluation_interval": f"{SCRAPE_S}s"},
            "rule_files": [str(ALERTS)],
            "scrape_configs": [{"job_name": "regula", "static_configs": [{"targets": [self.instance]}]}],
        }))
        self.prometheus = subprocess.Popen(
            [PROMETHEUS, f"--config.file={cfg}", f"--storage.tsdb.path={self.tmp / 'tsdb'}",
             f"--web.listen-address=127.0.0.1:{self.prom_port}", "--log.level=warn"],
            stdout=self.prom_log.open("w"), stderr=subprocess.STDOUT)
        # No --exit-when-done: after the last tick the daemon keeps serving /metrics until we stop it.
        self.daemon = subprocess.Popen(
            [sys.executable, "-m", "service.cli", "run", "--accelerated", "--max-ticks", str(TICKS)],
            cwd=REPO, env=env, stdout=self.daemon_log.open("w"), stderr=subprocess.STDOUT)
        logs = (self.daemon_log, self.prom_log)
        _wait(lambda: httpx.get(f"{self.prom}/-/ready", timeout=1).status_code == 200, 60, "Prometheus ready", logs)
        self.t0 = time.time()
        _wait(lambda: self.daemon.poll() is None and httpx.get(f"{self.api}/readyz", timeout=2)
              .json()["checks"]["ticks"]["done"] >= TICKS, 240, f"{TICKS} ticks", logs)  # start-up included
        # Prometheus has scraped the final counts, then a few more scrapes for rate windows.
        _wait(lambda: any(float(r["value"][1]) >= TICKS for r in self.instant(
            f'regula_ticks_total{{outcome="ok", instance="{self.instance}"}}')), 30, "the last scrape", logs)
        time.sleep(3 * SCRAPE_S)
        self.t1 = time.time()

    def stop(self) -> None:
        _stop(self.daemon)
        _stop(self.prometheus)

    def query(self, path: str, **params) -> dict:
        r = httpx.get(f"{self.prom}{path}", params=params, timeout=10)
        body = r.json()
        assert body.get("status") == "success", f"{path} {params}: {r.status_code} {body}"
        return body["data"]

    def instant(self, expr: str, at: float | None = None) -> list:
        params = {"query": expr}
        if at is not None:
            params["time"] = at
        return self.query("/api/v1/query", **params)["result"]

    def range(self, expr: str) -> list:
        return self.query("/api/v1/query_range", query=expr, start=self.t0, end=self.t1, step=f"{SCRAPE_S}s")["result"]


@pytest.fixture(scope="module")
def stack(tmp_path_factory):
    require_executable("prometheus", hint=_HINT)
    require_executable("promtool", hint=_HINT)
    s = Stack(tmp_path_factory.mktemp("observability"))
    try:
        s.start()
        yield s
    finally:
        s.stop()


# ---------------------------------------------------------------------------------- rules
@needs_promtool
def test_alert_rules_pass_promtool_check_and_unit_tests():
    assert RULE_TESTS, "no promtool rule tests in deploy/prometheus/tests"
    r = subprocess.run([PROMTOOL, "check", "rules", str(ALERTS)], capture_output=True, text=True)
    assert r.returncode == 0, r.stdout + r.stderr
    r = subprocess.run([PROMTOOL, "test", "rules", *map(str, RULE_TESTS)], capture_output=True, text=True)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "SUCCESS" in r.stdout + r.stderr


@needs_promtool
def test_every_alert_has_a_unit_test_and_the_issue_list_is_covered():
    import yaml

    alerts = {rule["alert"] for g in yaml.safe_load(ALERTS.read_text())["groups"] for rule in g["rules"] if "alert" in rule}
    tested = set()
    for f in RULE_TESTS:
        for t in yaml.safe_load(f.read_text())["tests"]:
            for a in t.get("alert_rule_test", []):
                if a.get("exp_alerts"):
                    tested.add(a["alertname"])
    assert alerts - tested == set(), f"alerts without a firing unit test: {alerts - tested}"
    assert {"RegulaTickStalled", "RegulaFallbackShareHigh", "RegulaBmsErrors", "RegulaComfortViolationsSustained",
            "RegulaStoreWriteFailures", "RegulaPolicyLoadFailed", "RegulaComfortModelFallback",
            "RegulaSpoolFilling"} <= alerts


@needs_promtool
def test_prometheus_config_is_valid():
    r = subprocess.run([PROMTOOL, "check", "config", str(DEPLOY / "prometheus" / "prometheus.yml")],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stdout + r.stderr


# ---------------------------------------------------------------------------------- live
@pytest.mark.slow
def test_metrics_output_passes_promtool_check_metrics(stack):
    text = httpx.get(f"{stack.api}/metrics", timeout=10).text
    r = subprocess.run([PROMTOOL, "check", "metrics"], input=text, capture_output=True, text=True)
    assert r.returncode == 0, r.stdout + r.stderr
    families = set(re.findall(r"^# TYPE (\S+) ", text, flags=re.M))
    # Info metrics are exposed as <name>_info gauges.
    assert EXPECTED_FAMILIES - families == set(), f"missing metric families: {EXPECTED_FAMILIES - families}"
    regula = {f for f in families if not f.startswith("process_")}
    assert all(f.startswith("regula_") for f in regula), regula
    counters = set(re.findall(r"^# TYPE (\S+) counter", text, flags=re.M))
    assert all(c.endswith("_total") for c in counters), counters
    assert not [f for f in families if re.search(r"cfm|kwh|_ms\b|minutes", f)], "metrics must use base units"


@pytest.mark.slow
def test_prometheus_scraped_the_ticks_and_rules_evaluate_cleanly(stack):
    up = stack.instant(f'up{{job="regula", instance="{stack.instance}"}}')
    assert up and up[0]["value"][1] == "1"
    moved = stack.instant(f'increase(regula_ticks_total{{outcome="ok", instance="{stack.instance}"}}[5m])')
    assert moved and float(moved[0]["value"][1]) > 0, "Prometheus never saw the tick counter move"
    groups = stack.query("/api/v1/rules")["groups"]
    rules = [r for g in groups for r in g["rules"]]
    assert len(rules) >= 8
    bad = [(r["name"], r.get("lastError")) for r in rules if r.get("health") != "ok"]
    assert not bad, bad
    firing = [a["labels"]["alertname"] for a in stack.query("/api/v1/alerts")["alerts"] if a["state"] == "firing"]
    assert "RegulaTickStalled" not in firing and "RegulaDown" not in firing, firing


def _dashboard_exprs(path: Path):
    """(panel title, expr, instant) for every target, and the template-variable queries."""
    d = json.loads(path.read_text())
    out = []

    def walk(panels):
        for p in panels:
            if p.get("type") == "row":
                walk(p.get("panels", []))
                continue
            for t in p.get("targets", []):
                if t.get("expr"):
                    out.append((p["title"], t["expr"], bool(t.get("instant")) and not t.get("range")))

    walk(d["panels"])
    variables = [v for v in d.get("templating", {}).get("list", []) if v.get("type") == "query"]
    return out, variables


def _substitute(expr: str, values: dict[str, str]) -> str:
    for k in sorted(values, key=len, reverse=True):
        expr = expr.replace("${" + k + "}", values[k]).replace("$" + k, values[k])
    assert "$" not in expr, f"unsubstituted variable in {expr}"
    return expr


def _finite(result: list) -> bool:
    for series in result:
        samples = series.get("values") or ([series["value"]] if "value" in series else [])
        if any(math.isfinite(float(v)) for _, v in samples):
            return True
    return False


@pytest.mark.slow
def test_every_dashboard_query_returns_data(stack):
    zones = stack.query("/api/v1/label/zone/values",
                        **{"match[]": f'regula_zone_air_temperature_celsius{{instance="{stack.instance}"}}'})
    assert len(zones) == 15, zones
    values = {"instance": stack.instance, "zone": sorted(zones)[0], "window": WINDOW, "__rate_interval": WINDOW,
              "__interval": f"{SCRAPE_S}s", "__range": f"{int(math.ceil(stack.t1 - stack.t0)) + 5}s",
              "datasource": "Prometheus"}
    assert len(DASHBOARDS) == 2, DASHBOARDS
    failures, checked = [], 0
    for path in DASHBOARDS:
        targets, variables = _dashboard_exprs(path)
        assert targets, path
        for v in variables:  # label_values(<selector>, <label>)
            q = v["query"]["query"] if isinstance(v["query"], dict) else v["query"]
            m = re.fullmatch(r"label_values\((.+),\s*(\w+)\)", q.strip())
            assert m, f"{path.name}: variable {v['name']}: unsupported query {q}"
            sel = _substitute(m.group(1), values)
            got = stack.query(f"/api/v1/label/{m.group(2)}/values", **{"match[]": sel})
            checked += 1
            if not got:
                failures.append(f"{path.name}: variable {v['name']}: {q} -> no values")
        for title, expr, instant in targets:
            q = _substitute(expr, values)
            checked += 1
            try:
                result = stack.instant(q, at=stack.t1) if instant else stack.range(q)
            except AssertionError as exc:
                failures.append(f"{path.name}: {title}: {q}: {exc}")
                continue
            if not result:
                failures.append(f"{path.name}: {title}: {q} -> no series")
            elif not _finite(result):
                failures.append(f"{path.name}: {title}: {q} -> only NaN/Inf")
    assert not failures, "\n".join(failures)
    assert checked >= 40
