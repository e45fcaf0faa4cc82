"""CI fails loudly: a test whose tool is missing skips on a workstation but fails under CI=true, and
.ci/run runs README's test command, installs Debian packages without starting services and ends no
process by name."""

from __future__ import annotations

import os
import re
import subprocess
import sys

import pytest

from tests.conftest import REPO

MISSING = "regula-no-such-tool-7f3a"
PROBE = f'''
import pytest
from tests.conftest import missing_tool, require_executable, require_module

@pytest.mark.needs_tool("{MISSING}", hint="a marker")
def test_marker():
    pass

def test_executable():
    require_executable("{MISSING}", hint="a call")

def test_module():
    require_module("regula_no_such_module_7f3a", allow_module_level=False)

def test_capability():
    missing_tool("a tool without the feature the test needs")

def test_present():
    assert require_executable("sh", hint="always there")
'''


def _run_probe(tmp_path, ci: str | None) -> subprocess.CompletedProcess:
    (tmp_path / "test_probe.py").write_text(PROBE)
    env = {k: v for k, v in os.environ.items() if k != "CI"} | {"PYTHONPATH": str(REPO)}
    if ci is not None:
        env["CI"] = ci
    return subprocess.run(
        [sys.executable, "-m", "pytest", "-q", "-p", "tests.conftest", "-p", "no:cacheprovider", "-rA",
         str(tmp_path / "test_probe.py")],
        cwd=tmp_path, env=env, capture_output=True, text=True, timeout=120)


def test_missing_tools_skip_outside_ci(tmp_path):
    r = _run_probe(tmp_path, ci=None)
    assert r.returncode == 0, r.stdout + r.stderr
    assert re.search(r"\b1 passed, 4 skipped\b", r.stdout), r.stdout
    assert MISSING in r.stdout and "regula_no_such_module_7f3a" in r.stdout


@pytest.mark.parametrize("ci", ["true", "1"])
def test_missing_tools_fail_under_ci(tmp_path, ci):
    r = _run_probe(tmp_path, ci=ci)
    assert r.returncode == 1, r.stdout + r.stderr
    assert re.search(r"\b3 failed, 1 passed, 1 error\b", r.stdout), r.stdout  # the marker fails in setup
    assert "CI=true and a required tool is missing" in r.stdout and MISSING in r.stdout


def test_module_level_guard_fails_collection_under_ci(tmp_path):
    (tmp_path / "test_mod.py").write_text(
        "from tests.conftest import require_executable\n"
        f"require_executable('{MISSING}', hint='module level', allow_module_level=True)\n"
        "def test_never():\n    pass\n")
    env = {k: v for k, v in os.environ.items() if k != "CI"} | {"PYTHONPATH": str(REPO)}
    cmd = [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", str(tmp_path / "test_mod.py")]
    here = subprocess.run(cmd, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=120)
    assert here.returncode in (0, 5) and "1 skipped" in here.stdout, here.stdout  # 5: nothing ran
    ci = subprocess.run(cmd, cwd=tmp_path, env=env | {"CI": "true"}, capture_output=True, text=True, timeout=120)
    assert ci.returncode != 0 and "1 error" in ci.stdout and MISSING in ci.stdout, ci.stdout


def test_ci_script_runs_readme_command_and_ends_nothing_by_name():
    script = (REPO / ".ci" / "run").read_text()
    readme = (REPO / "README.md").read_text()
    command = "python -m pytest -q -n 2 --dist loadfile tests"
    assert command + "\n" in readme
    lines = [ln.strip() for ln in script.splitlines() if ln.strip() and not ln.strip().startswith("#")]
    assert lines[-1] == command and "export CI=true" in lines
    assert not re.search(r"\b(pkill|killall)\b", "\n".join(lines))
    assert "policy-rc.d" in script and "exit 101" in script
    assert "warning:" not in script  # a package that cannot be installed is an error, not a warning
    assert subprocess.run(["bash", "-n", str(REPO / ".ci" / "run")]).returncode == 0


def test_no_script_ends_processes_by_name():
    offenders = []
    for base in ("bench", "scripts", "deploy", ".ci"):
        for path in (REPO / base).rglob("*"):
            if path.is_file() and path.suffix in {"", ".sh", ".py"}:
                text = path.read_text(errors="replace")
                if re.search(r"\b(pkill|killall)\b", text):
                    offenders.append(str(path.relative_to(REPO)))
    assert not offenders
