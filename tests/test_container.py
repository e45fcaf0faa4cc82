"""The image is built and run (issue 17 item 5): bench/container.py end to end, opt-in.

A build takes 4 min on 2 idle cores, 25 min under load (the suite has 15 min in all) and needs root, buildah and
mmdebstrap, so it runs only with REGULA_CONTAINER_BUILD=1 (REGULA_CONTAINER_ARGS adds options,
e.g. "--keep-base")."""

from __future__ import annotations

import json
import os
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def test_image_builds_runs_healthy_and_stops_cleanly(tmp_path):
    if os.environ.get("REGULA_CONTAINER_BUILD") != "1":
        pytest.skip("REGULA_CONTAINER_BUILD=1 not set: the image build takes 4 to 25 min on 2 cores (by load) and needs "
                    "root, buildah and mmdebstrap")
    out = tmp_path / "container.json"
    extra = shlex.split(os.environ.get("REGULA_CONTAINER_ARGS", ""))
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
