"""The image is built and run (issue 17 item 5): bench/container.py end to end, opt-in.

A build takes 4 min on 2 idle cores (25 min at a load of 25) and needs root, buildah and mmdebstrap:
it runs under CI=true (``.ci/run`` installs both; missing, the test fails there as any missing
tool) or with REGULA_CONTAINER_BUILD=1, and skips elsewhere; REGULA_CONTAINER_BUILD=0 turns it off.
REGULA_CONTAINER_ARGS adds options (under CI the default is "--keep-base": the Debian base tarball is
reused while its package list is the same)."""

from __future__ import annotations

import json
import os
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

from tests.conftest import in_ci, require_executable

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.timeout(3600)
def test_image_builds_runs_healthy_and_stops_cleanly(tmp_path):
    wanted = os.environ.get("REGULA_CONTAINER_BUILD", "1" if in_ci() else "")
    if wanted != "1":
        pytest.skip("neither CI=true nor REGULA_CONTAINER_BUILD=1: the image build takes 4 to 25 min on 2 cores "
                    "(by load) and needs root, buildah and mmdebstrap")
    for tool in ("buildah", "mmdebstrap"):
        require_executable(tool, hint="apt-get install buildah mmdebstrap")
    out = tmp_path / "container.json"
    extra = shlex.split(os.environ.get("REGULA_CONTAINER_ARGS", "--keep-base" if in_ci() else ""))
    p = subprocess.run([sys.executable, str(ROOT / "bench" / "container.py"), "--json", str(out), *extra],
                       cwd=ROOT, capture_output=True, text=True, timeout=7200)
    rep = json.loads(out.read_text())
    assert p.returncode == 0 and rep["ok"], rep.get("error") or p.stderr[-3000:]
    cfg = rep["image"]["config"]
    assert cfg["User"] == "regula:regula"
    assert cfg["Healthcheck"]["Test"][0] in ("CMD", "CMD-SHELL")
    run = rep["run"]
    assert run["daemon_uid"] == run["uid_expected"] != 0
    assert run["healthy"] and run["ready"]
    assert run["ticks_advanced"] >= 5
    assert run["exit_code"] == 0 and run["relinquished"]
    assert run["container_removed"]
