"""schemathesis against the served /openapi.json: no server error, every status code, content type,
header and body as documented (bounded examples, fixed seed, one worker)."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys

import httpx
import pytest

from tests.conftest import require_module
from tests.test_api_server import harness

require_module("schemathesis", "a test dependency: pip install -e '.[test]'")

CHECKS = ",".join([
    "not_a_server_error", "status_code_conformance", "content_type_conformance",
    "response_headers_conformance", "response_schema_conformance",
])


def _cli() -> list[str]:
    exe = shutil.which("schemathesis") or shutil.which("st")
    if exe:
        return [exe]
    return [sys.executable, "-c", "from schemathesis.cli import schemathesis; schemathesis()"]


@pytest.fixture(scope="module")
def api(tmp_path_factory):
    with harness(tmp_path_factory.mktemp("api-schema"), ticks=3) as h:
        yield h


def test_openapi_documents_every_operation_and_error_shape(api):
    doc = httpx.get(f"{api.base}/openapi.json", timeout=60).json()  # built once; slow on a loaded machine
    ops = [(p, m, o) for p, item in doc["paths"].items() for m, o in item.items() if p.startswith("/api/v1")]
    assert len(ops) >= 19
    for path, method, op in ops:
        codes = set(op["responses"])
        assert {"401", "403"} <= codes, (method, path)
        if "{" in path:
            assert "404" in codes, (method, path)
        if method in ("post", "put") and "requestBody" in op:
            assert {"400", "413", "422"} <= codes, (method, path)
        for code, resp in op["responses"].items():
            if code.startswith(("4", "5")):
                ref = resp["content"]["application/json"]["schema"]["$ref"]
                assert ref.endswith("/ErrorResponse"), (method, path, code)


@pytest.mark.parametrize("role,examples", [("admin", 10), ("operator", 4)])
def test_schemathesis_finds_no_server_error_or_schema_violation(api, tmp_path, role, examples):
    cmd = _cli() + [
        "run", f"{api.base}/openapi.json", "-H", f"Authorization: Bearer {api.tokens[role]}",
        "--checks", CHECKS, "--max-examples", str(examples), "--seed", "1", "--workers", "1", "--no-shrink",
        "--request-timeout", "20",
    ]
    env = {**os.environ, "SCHEMATHESIS_TELEMETRY": "false", "NO_COLOR": "1"}
    p = subprocess.run(cmd, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=420)
    out = p.stdout + p.stderr
    assert p.returncode == 0, out[-6000:]
    assert "passed" in out
