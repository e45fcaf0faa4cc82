"""Deployment files: the compose stack validates (Debian's ``docker-compose`` parses and checks
it without a Docker engine), secrets come from the git-ignored env file, the Grafana provisioning
matches the compose mounts, and the Dockerfile's final stage is small, non-root and health-checked."""

from __future__ import annotations

import json
import re
import shutil
import subprocess
from pathlib import Path

import pytest
import yaml

from tests.conftest import REPO

DEPLOY = REPO / "deploy"
COMPOSE = DEPLOY / "docker-compose.yml"
ENV_EXAMPLE = DEPLOY / ".env.example"
DOCKERFILE = REPO / "Dockerfile"
DOCKER_COMPOSE = shutil.which("docker-compose")
needs_compose = pytest.mark.needs_tool("docker-compose", hint="Debian package 'docker-compose'")


def _compose_config(env_file: Path) -> subprocess.CompletedProcess:
    # --env-file: never touch a developer's real deploy/.env
    return subprocess.run([DOCKER_COMPOSE, "--env-file", str(env_file), "-f", str(COMPOSE), "config"],
                          cwd=REPO, capture_output=True, text=True, timeout=60)


@pytest.fixture
def compose_config(tmp_path) -> dict:
    env = tmp_path / ".env"
    shutil.copy(ENV_EXAMPLE, env)
    r = _compose_config(env)
    assert r.returncode == 0, r.stdout + r.stderr
    return yaml.safe_load(r.stdout)


# ---------------------------------------------------------------------------------- compose
@needs_compose
def test_compose_config_validates_with_the_example_env(compose_config):
    services = compose_config["services"]
    assert set(services) == {"db", "migrate", "regula", "prometheus", "grafana"}
    for name in ("db", "regula", "prometheus", "grafana"):
        hc = services[name].get("healthcheck")
        assert hc and hc.get("test") and not hc.get("disable"), f"{name} has no health check"


@needs_compose
def test_regula_upgrades_the_database_before_it_runs(compose_config):
    s = compose_config["services"]
    assert s["migrate"]["command"] == ["db", "upgrade"]
    assert s["migrate"]["depends_on"]["db"]["condition"] == "service_healthy"
    assert s["regula"]["command"] == ["run"]
    assert s["regula"]["depends_on"]["migrate"]["condition"] == "service_completed_successfully"
    assert s["regula"]["image"] == s["migrate"]["image"]
    url = s["regula"]["environment"]["REGULA_DATABASE_URL"]
    assert url.startswith("postgresql+psycopg://") and "@db:5432/" in url


@needs_compose
def test_volumes_and_provisioning_are_wired(compose_config):
    s = compose_config["services"]

    def targets(svc):
        out = {}
        for v in s[svc].get("volumes", []):
            src, dst = (v.split(":")[0], v.split(":")[1]) if isinstance(v, str) else (v.get("source"), v["target"])
            out[dst] = src
        return out

    assert targets("db")["/var/lib/postgresql/data"] == "db-data"
    reg = targets("regula")
    assert reg["/var/lib/regula"] == "regula-data" and reg["/var/lib/regula/models"] == "regula-models"
    env = s["regula"]["environment"]
    assert env["REGULA_MODEL_DIR"] == "/var/lib/regula/models" and env["REGULA_API_HOST"] == "0.0.0.0"
    prom = targets("prometheus")
    assert Path(prom["/etc/prometheus"]).resolve() == (DEPLOY / "prometheus").resolve()
    graf = targets("grafana")
    assert Path(graf["/etc/grafana/provisioning"]).resolve() == (DEPLOY / "grafana" / "provisioning").resolve()
    assert Path(graf["/etc/grafana/dashboards"]).resolve() == (DEPLOY / "grafana" / "dashboards").resolve()
    assert {"db-data", "regula-data", "regula-models", "prometheus-data", "grafana-data"} <= set(compose_config["volumes"])
    # Prometheus scrapes the compose service name on the port Regula listens on.
    scrape = yaml.safe_load((DEPLOY / "prometheus" / "prometheus.yml").read_text())
    job = next(j for j in scrape["scrape_configs"] if j["job_name"] == "regula")
    assert job["static_configs"][0]["targets"] == [f"regula:{env['REGULA_API_PORT']}"]


@needs_compose
def test_secrets_come_from_the_env_file(tmp_path):
    text = COMPOSE.read_text()
    example = dict(line.split("=", 1) for line in ENV_EXAMPLE.read_text().splitlines()
                   if line.strip() and not line.startswith("#"))
    for key in ("POSTGRES_PASSWORD", "GRAFANA_ADMIN_PASSWORD"):
        assert key in example and example[key] not in text, f"{key} must not be in the compose file"
        assert "${" + key + ":?" in text, f"{key} must be required (${{{key}:?...}})"
    empty = tmp_path / "empty.env"
    empty.write_text("")
    r = _compose_config(empty)
    assert r.returncode != 0 and "POSTGRES_" in r.stdout + r.stderr, "compose must refuse to run without the secrets"
    # deploy/.env is git-ignored (git check-ignore only reads)
    if shutil.which("git") and (REPO / ".git").exists():
        r = subprocess.run(["git", "check-ignore", "-q", "deploy/.env"], cwd=REPO)
        assert r.returncode == 0, "deploy/.env must be git-ignored"


# ---------------------------------------------------------------------------------- grafana
def test_grafana_provisioning_files():
    ds = yaml.safe_load((DEPLOY / "grafana/provisioning/datasources/prometheus.yml").read_text())
    (src,) = ds["datasources"]
    assert src["type"] == "prometheus" and src["url"] == "http://prometheus:9090" and src["isDefault"]
    prov = yaml.safe_load((DEPLOY / "grafana/provisioning/dashboards/regula.yml").read_text())
    (p,) = prov["providers"]
    assert p["type"] == "file" and p["options"]["path"] == "/etc/grafana/dashboards"


@pytest.mark.parametrize("name", ["site-overview.json", "zone-detail.json"])
def test_dashboards_have_units_descriptions_and_prometheus_targets(name):
    d = json.loads((DEPLOY / "grafana" / "dashboards" / name).read_text())
    assert d["uid"] and d["title"] and d["schemaVersion"] >= 36
    names = {v["name"] for v in d["templating"]["list"]}
    assert {"datasource", "instance"} <= names
    if name == "zone-detail.json":
        assert "zone" in names
    panels = [p for p in d["panels"] if p["type"] != "row"]
    assert len(panels) >= 6
    ids = [p["id"] for p in d["panels"]]
    assert len(ids) == len(set(ids))
    for p in panels:
        assert p.get("description"), f"{p['title']}: no description"
        assert p["fieldConfig"]["defaults"].get("unit"), f"{p['title']}: no unit"
        assert p["datasource"]["type"] == "prometheus"
        assert p["targets"] and all(t.get("expr") for t in p["targets"]), p["title"]
        gp = p["gridPos"]
        assert 0 <= gp["x"] and gp["x"] + gp["w"] <= 24


# ---------------------------------------------------------------------------------- Dockerfile
def _instructions(text: str) -> list[tuple[str, str]]:
    """(INSTRUCTION, arguments) with line continuations joined and comments dropped."""
    out, buf = [], ""
    for line in text.splitlines():
        s = line.strip()
        if not buf and (not s or s.startswith("#")):
            continue
        if buf and s.startswith("#"):
            continue
        if s.endswith("\\"):
            buf += s[:-1] + " "
            continue
        buf += s
        word, _, rest = buf.partition(" ")
        out.append((word.upper(), rest.strip()))
        buf = ""
    return out


def _stages(text: str) -> list[list[tuple[str, str]]]:
    stages: list[list[tuple[str, str]]] = []
    for ins in _instructions(text):
        if ins[0] == "FROM":
            stages.append([])
        if stages:
            stages[-1].append(ins)
    return stages


def test_dockerfile_final_stage_is_non_root_with_a_healthcheck():
    stages = _stages(DOCKERFILE.read_text())
    assert len(stages) >= 2, "multi-stage build expected"
    final = stages[-1]
    users = [args for ins, args in final if ins == "USER"]
    assert users, "the final stage sets no USER (runs as root)"
    user = users[-1].split(":")[0]
    assert user not in ("root", "0"), users
    hcs = [args for ins, args in final if ins == "HEALTHCHECK"]
    assert hcs and not hcs[-1].upper().startswith("NONE"), "the final stage has no HEALTHCHECK"
    assert "CMD" in hcs[-1] and "/healthz" in hcs[-1]
    # starts with `regula run`
    ep = json.loads(next(a for i, a in reversed(final) if i == "ENTRYPOINT"))
    cmd = json.loads(next(a for i, a in reversed(final) if i == "CMD"))
    assert ep + cmd == ["regula", "run"]
    # copies the built venv from an earlier stage; no compilers installed in the final stage
    assert any(i == "COPY" and a.startswith("--from=") for i, a in final)
    runs = " ".join(a for i, a in final if i == "RUN")
    assert not re.search(r"\b(gcc|g\+\+|build-essential|clang|make|python3-dev)\b", runs), runs
    # the user that runs it owns the data and models dirs (fresh named volumes stay writable)
    assert "/var/lib/regula/models" in runs and "-o regula" in runs
