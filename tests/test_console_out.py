"""The daemon speaks: the start-up block (text) or the ``start`` event (JSON lines), ``REGULA_LOG_FORMAT``."""

from __future__ import annotations

import io
import json
import logging
import os
import re
import subprocess
import sys

import pytest

from service.console_out import JsonFormatter, configure_logging, event, mask_url, render_block, resolve_format
from tests.conftest import REPO
from tests.test_bacnet_loopback import free_tcp_port


class _Tty(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_format_choice():
    assert resolve_format("auto", _Tty()) == "text" and resolve_format(None, io.StringIO()) == "json"
    assert resolve_format("JSON", _Tty()) == "json" and resolve_format("text", io.StringIO()) == "text"
    with pytest.raises(ValueError, match="REGULA_LOG_FORMAT='xml': one of auto, text, json"):
        resolve_format("xml")


def test_json_lines_carry_event_fields():
    buf = io.StringIO()
    root = logging.getLogger()
    saved = (list(root.handlers), root.level)
    try:
        assert configure_logging("WARNING", "json", buf) == "json"
        event("override", "override on core_bot", zone="core_bot", until="2017-01-01T10:00:00")
        logging.getLogger("service.x").info("filtered by REGULA_LOG_LEVEL")
        logging.getLogger("service.x").warning("kept")
    finally:
        root.handlers[:], _ = saved[0], root.setLevel(saved[1])
    lines = [json.loads(x) for x in buf.getvalue().splitlines()]
    assert [x["event"] for x in lines] == ["override", "log"]
    assert lines[0]["zone"] == "core_bot" and lines[0]["level"] == "INFO" and lines[0]["logger"] == "regula.events"
    assert lines[1]["message"] == "kept" and lines[1]["ts"].endswith("+00:00")
    rec = logging.makeLogRecord({"msg": "x", "levelname": "ERROR", "event": "e", "fields": {"message": "no"}})
    assert json.loads(JsonFormatter().format(rec))["message"] == "x"  # fields never overwrite the record's keys


def test_store_password_masked():
    assert mask_url("postgresql+psycopg://regula:s3cret@db:5432/regula") == "postgresql+psycopg://regula:***@db:5432/regula"
    assert "s3cret" not in mask_url("not a url with s3cret@host")


@pytest.mark.timeout(300)
def test_daemon_start_event_and_block(tmp_path):
    port = free_tcp_port()
    env = {**os.environ, "REGULA_DATA_DIR": str(tmp_path), "REGULA_API_PORT": str(port), "REGULA_LOG_FORMAT": "json",
           "REGULA_RETRAIN_ENABLED": "false"}
    p = subprocess.run([sys.executable, "-m", "service.cli", "run", "--accelerated", "--max-ticks", "2",
                        "--exit-when-done"], cwd=REPO, env=env, capture_output=True, text=True, timeout=280)
    assert p.returncode == 0, p.stderr[-3000:]
    lines = [json.loads(x) for x in p.stderr.splitlines() if x.strip()]  # every line is JSON
    start = [x for x in lines if x["event"] == "start"]
    assert len(start) == 1, lines
    s = start[0]
    assert s["zones"] == 15 and s["adapter"].startswith("energyplus") and s["store_ready"] is True
    assert s["console"] == f"http://127.0.0.1:{port}/console" and s["api"].endswith("/api/v1")
    assert set(s["policies"]) == {"floor-1", "floor-2", "floor-3"}
    assert all(v.startswith("rules only (RBC): no policy promoted") for v in s["policies"].values())
    assert s["mode"].startswith("accelerated") and s["store"].startswith("sqlite:///")
    block = render_block(s)
    assert block.splitlines()[0] == f"Regula {s['version']}" and "(15 zones)" in block
    assert re.search(rf"^  console +http://127\.0\.0\.1:{port}/console$", block, re.M) and "policy floor-2" in block
