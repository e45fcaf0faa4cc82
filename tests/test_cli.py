"""The command line: clear errors for bad input; export of the replay store."""

from __future__ import annotations

import json

import numpy as np
from typer.testing import CliRunner

from policies.features import STATE_NAMES
from service.cli import app
from tests.conftest import EXAMPLE_SITE

runner = CliRunner()


def test_malformed_site_file_is_a_clear_error(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text(EXAMPLE_SITE.read_text().replace("height_m = 2.743", "height_m = -1", 1))
    res = runner.invoke(app, ["simulate", "--site", str(bad), "--days", "1", "--no-store"])
    assert res.exit_code == 2
    assert "bad.toml" in res.output and "zones.0.height_m" in res.output and "allowed: gt 0" in res.output


def test_unknown_controller(tmp_path):
    res = runner.invoke(app, ["simulate", "--controller", "magic", "--no-store"])
    assert res.exit_code == 2 and "unknown controller" in res.output


def test_simulate_then_export(tmp_path, monkeypatch):
    monkeypatch.setenv("REGULA_DATA_DIR", str(tmp_path))
    res = runner.invoke(app, ["simulate", "--days", "0.25", "--controller", "native", "--comfort", "iso",
                              "--run-name", "hist", "--json", str(tmp_path / "k.json")])
    assert res.exit_code == 0, res.output
    kpi = json.loads((tmp_path / "k.json").read_text())
    for key in ("energy_kwh", "energy_estimate_kwh", "comfort_violation_pct", "tdis_kh_per_zone", "mean_abs_pmv",
                "safe_airflow_violations", "ticks", "zones", "degraded_zone_ticks"):
        assert key in kpi
    assert kpi["ticks"] == 40 and kpi["zones"] == 15 and kpi["safe_airflow_violations"] == 0
    assert kpi["energy_kwh"] > 0

    res = runner.invoke(app, ["export", "--out", str(tmp_path / "d.npz"), "--run-name", "hist"])
    assert res.exit_code == 0, res.output
    info = json.loads(res.stdout[res.stdout.index("{"):])
    assert info["transitions"] == 39 * 15
    d = np.load(tmp_path / "d.npz")
    assert d["observations"].shape == (585, len(STATE_NAMES))
    assert d["actions"].shape == (585, 3) and np.all(np.abs(d["actions"]) <= 1.0 + 1e-6)
    spec = json.loads(str(d["spec"]))
    assert [f["name"] for f in spec["state_features"]] == list(STATE_NAMES)
    # Within one zone the chain is continuous: s' of one step is s of the next.
    z = d["zone_ids"] == d["zone_ids"][0]
    assert np.allclose(d["next_observations"][z][:-1], d["observations"][z][1:])
    assert d["timeouts"][z].sum() == 1 and d["timeouts"][z][-1]
