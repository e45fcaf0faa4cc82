"""Kubernetes manifests (deploy/k8s/) validated offline: core kinds against the Kubernetes OpenAPI
schemas of `kubernetes-validate` (strict: an unknown field is an error), KubeRay's resources
against the RayCluster CRD vendored in deploy/k8s/crds/ (with the API server's unknown-field
check), then what the fleet needs of them: probes, non-root, resources, the spool's volume, the
store's URL only as a Secret reference, and commands the CLI really has."""

from __future__ import annotations

import copy
import re
from pathlib import Path

import jsonschema
import kubernetes_validate
import pytest
import yaml
from typer.testing import CliRunner

from tests.conftest import REPO

K8S = REPO / "deploy" / "k8s"
CRD_FILES = sorted((K8S / "crds").glob("*.yaml"))
KUBERNETES_VERSION = "1.30.0"  # the oldest minor still supported by the big providers (CronJob timeZone is GA since 1.27)

def _manifests() -> list[tuple[str, dict]]:
    docs = []
    for path in sorted(K8S.glob("*.yaml")):
        for doc in yaml.safe_load_all(path.read_text()):
            if doc:
                docs.append((path.name, doc))
    return docs


MANIFESTS = _manifests()


def _crd_schemas() -> dict[tuple[str, str], dict]:
    out = {}
    for path in CRD_FILES:
        crd = yaml.safe_load(path.read_text())
        group, kind = crd["spec"]["group"], crd["spec"]["names"]["kind"]
        for version in crd["spec"]["versions"]:
            if version.get("served"):
                out[(f"{group}/{version['name']}", kind)] = version["schema"]["openAPIV3Schema"]
    return out


CRDS = _crd_schemas()


def _unknown_fields(obj, schema: dict, path: str = "") -> list[str]:
    """Fields the API server would reject under strict field validation (structural schemas:
    an object with `properties` and neither `additionalProperties` nor preserve-unknown-fields)."""
    if schema.get("x-kubernetes-preserve-unknown-fields"):
        return []
    errors = []
    if isinstance(obj, dict) and "properties" in schema:
        props = schema["properties"]
        for key, value in obj.items():
            if key in props:
                errors += _unknown_fields(value, props[key], f"{path}.{key}")
            elif "additionalProperties" not in schema:
                errors.append(f"{path}.{key}")
    elif isinstance(obj, dict) and isinstance(schema.get("additionalProperties"), dict):
        for key, value in obj.items():
            errors += _unknown_fields(value, schema["additionalProperties"], f"{path}.{key}")
    elif isinstance(obj, list) and "items" in schema:
        for i, value in enumerate(obj):
            errors += _unknown_fields(value, schema["items"], f"{path}[{i}]")
    return errors


def validate_custom_resource(doc: dict) -> None:
    schema = CRDS.get((doc["apiVersion"], doc["kind"]))
    if schema is None:
        raise AssertionError(f"no vendored CRD for {doc['apiVersion']} {doc['kind']}")
    jsonschema.Draft7Validator(schema).validate(doc)
    unknown = _unknown_fields(doc, schema)
    if unknown:
        raise AssertionError(f"unknown fields: {unknown}")
    # ObjectMeta is `type: object` in a CRD: check it as the API server does, through a core kind.
    kubernetes_validate.validate({"apiVersion": "v1", "kind": "ConfigMap", "metadata": doc["metadata"]},
                                 KUBERNETES_VERSION, strict=True)


def validate(doc: dict) -> None:
    if (doc["apiVersion"], doc["kind"]) in CRDS:
        validate_custom_resource(doc)
    else:
        kubernetes_validate.validate(doc, KUBERNETES_VERSION, strict=True)


def _by_kind(kind: str) -> list[dict]:
    return [doc for _, doc in MANIFESTS if doc["kind"] == kind]


def _pod_specs() -> list[tuple[str, dict]]:
    out = []
    for _, doc in MANIFESTS:
        name = f"{doc['kind']}/{doc['metadata']['name']}"
        spec = doc.get("spec", {})
        if doc["kind"] in ("StatefulSet", "Deployment", "Job"):
            out.append((name, spec["template"]["spec"]))
        elif doc["kind"] == "CronJob":
            out.append((name, spec["jobTemplate"]["spec"]["template"]["spec"]))
        elif doc["kind"] == "RayCluster":
            out.append((f"{name}/head", spec["headGroupSpec"]["template"]["spec"]))
            for group in spec["workerGroupSpecs"]:
                out.append((f"{name}/{group['groupName']}", group["template"]["spec"]))
    return out


# ------------------------------------------------------------------------------------ schemas
def test_the_manifests_and_the_crd_are_there():
    kinds = {doc["kind"] for _, doc in MANIFESTS}
    assert {"Namespace", "ConfigMap", "PersistentVolumeClaim", "Service", "StatefulSet", "Job", "CronJob",
            "RayCluster"} <= kinds
    assert ("ray.io/v1", "RayCluster") in CRDS


@pytest.mark.parametrize("doc", [d for _, d in MANIFESTS], ids=[f"{f}:{d['kind']}/{d['metadata']['name']}"
                                                                for f, d in MANIFESTS])
def test_every_manifest_validates_against_its_schema(doc):
    validate(doc)


def test_the_validators_reject_what_the_api_server_would():
    sts = copy.deepcopy(_by_kind("StatefulSet")[0])
    sts["spec"]["template"]["spec"]["containers"][0]["livenesProbe"] = {"httpGet": {"path": "/healthz", "port": 8080}}
    with pytest.raises(kubernetes_validate.ValidationError):
        validate(sts)
    ray = copy.deepcopy(_by_kind("RayCluster")[0])
    ray["spec"]["workerGroupSpecs"][0]["maxReplica"] = 3  # typo of maxReplicas
    with pytest.raises(AssertionError, match="maxReplica"):
        validate(ray)
    ray = copy.deepcopy(_by_kind("RayCluster")[0])
    del ray["spec"]["workerGroupSpecs"][0]["groupName"]  # required
    with pytest.raises(jsonschema.ValidationError):
        validate(ray)
    ray = copy.deepcopy(_by_kind("RayCluster")[0])
    ray["spec"]["headGroupSpec"]["template"]["spec"]["containers"][0]["resources"]["limits"]["cpu"] = [2]
    with pytest.raises(jsonschema.ValidationError):
        validate(ray)


# ------------------------------------------------------------------------------- the daemon
def test_the_site_daemon_is_one_stateful_pod_with_its_probes_and_spool_volume():
    (sts,) = _by_kind("StatefulSet")
    spec = sts["spec"]
    assert spec["replicas"] == 1 and spec["podManagementPolicy"] == "OrderedReady"
    (container,) = spec["template"]["spec"]["containers"]
    assert container["args"] == ["run"]
    port = {p["name"]: p["containerPort"] for p in container["ports"]}["http"]
    env = {e["name"]: e.get("value") for e in container["env"]}
    config = _by_kind("ConfigMap")[0]["data"]
    assert int(config["REGULA_API_PORT"]) == port
    assert container["livenessProbe"]["httpGet"]["path"] == "/healthz"
    assert container["startupProbe"]["httpGet"]["path"] == "/healthz"
    assert container["readinessProbe"]["httpGet"]["path"] == "/readyz"
    for probe in ("livenessProbe", "readinessProbe", "startupProbe"):
        assert container[probe]["httpGet"]["port"] in ("http", port)
    # The spool lives in <data dir>/spool: the data dir is the pod's own claim.
    mounts = {m["name"]: m["mountPath"] for m in container["volumeMounts"]}
    (claim,) = spec["volumeClaimTemplates"]
    assert mounts[claim["metadata"]["name"]] == config["REGULA_DATA_DIR"]
    assert claim["spec"]["accessModes"] == ["ReadWriteOnce"]
    assert mounts["models"] == config["REGULA_MODEL_DIR"]
    assert env["REGULA_RETRAIN_ENABLED"] == "false"  # learning runs on Ray
    assert env["REGULA_SITE_FILE"].endswith(".toml")
    site_file = REPO / "sites" / Path(env["REGULA_SITE_FILE"]).name
    assert site_file.exists(), "the image copies sites/ to /opt/regula-sites"


@pytest.mark.parametrize("name,pod", _pod_specs(), ids=[n for n, _ in _pod_specs()])
def test_every_pod_runs_non_root_with_resources(name, pod):
    assert pod["securityContext"]["runAsNonRoot"] is True
    assert pod["securityContext"]["runAsUser"] != 0
    assert pod.get("automountServiceAccountToken") is False
    for c in pod["containers"]:
        assert c["resources"]["requests"]["cpu"] and c["resources"]["requests"]["memory"]
        assert c["resources"]["limits"]["memory"]
        assert c["securityContext"]["allowPrivilegeEscalation"] is False
        assert c["securityContext"]["capabilities"]["drop"] == ["ALL"]


def test_the_store_url_comes_only_from_a_secret_reference():
    assert not _by_kind("Secret"), "no Secret (and so no secret value) belongs in the repo"
    for path in K8S.glob("*.yaml"):
        assert not re.search(r"postgres(ql)?(\+\w+)?://", path.read_text()), path
    for name, pod in _pod_specs():
        for c in pod["containers"]:
            for e in c.get("env", []):
                if e["name"] == "REGULA_DATABASE_URL":
                    ref = e["valueFrom"]["secretKeyRef"]
                    assert (ref["name"], ref["key"]) == ("regula-postgres", "database-url"), name
                    assert "value" not in e
    uses_store = {n for n, pod in _pod_specs() for c in pod["containers"]
                  if any(e["name"] == "REGULA_DATABASE_URL" for e in c.get("env", []))}
    assert {"StatefulSet/regula-site-medium-office-chicago", "Job/regula-db-upgrade",
            "CronJob/regula-db-maintain", "CronJob/regula-fleet-retrain", "RayCluster/regula-fleet/train"} <= uses_store


# ------------------------------------------------------------------------ fleet learning on Ray
def test_the_fleet_retrain_cronjob_submits_to_the_ray_cluster():
    (ray,) = _by_kind("RayCluster")
    cron = next(c for c in _by_kind("CronJob") if c["metadata"]["name"] == "regula-fleet-retrain")
    assert cron["spec"]["concurrencyPolicy"] == "Forbid"
    (container,) = cron["spec"]["jobTemplate"]["spec"]["template"]["spec"]["containers"]
    args = container["args"]
    assert args[:2] == ["fleet", "retrain"]
    address = args[args.index("--address") + 1]
    # KubeRay names the head's Service <cluster>-head-svc; 10001 is the Ray client port.
    name, ns = ray["metadata"]["name"], ray["metadata"]["namespace"]
    assert address == f"ray://{name}-head-svc.{ns}.svc:10001"
    head_ports = {p["containerPort"] for p in ray["spec"]["headGroupSpec"]["template"]["spec"]["containers"][0]["ports"]}
    assert 10001 in head_ports
    # The submitting pod and the workers run the same image (the Ray client needs matching versions).
    worker_image = ray["spec"]["workerGroupSpecs"][0]["template"]["spec"]["containers"][0]["image"]
    assert container["image"] == worker_image


def _commands() -> list[tuple[str, list[str]]]:
    out = []
    for name, pod in _pod_specs():
        for c in pod["containers"]:
            if "args" in c:  # the subcommand: the words before the first option
                words = []
                for arg in c["args"]:
                    if arg.startswith("-"):
                        break
                    words.append(arg)
                out.append((name, words))
    return out


@pytest.mark.parametrize("name,command", _commands(), ids=[n for n, _ in _commands()])
def test_every_manifest_command_is_a_real_cli_command(name, command):
    from service.cli import app

    result = CliRunner().invoke(app, [*command, "--help"])
    assert result.exit_code == 0, result.output
