"""`regula dataset generate`: a logged-BMS-like history through the real loop, store and export."""

from __future__ import annotations

import json

import numpy as np
from typer.testing import CliRunner

from policies.features import STATE_INDEX, denormalize_actions
from service.cli import app

runner = CliRunner()


def generate(tmp_path, controller, noise, seed=1, days="0.5"):
    out = tmp_path / f"{controller}-{seed}.npz"
    res = runner.invoke(app, ["dataset", "generate", "--days", days, "--controller", controller, "--noise", str(noise),
                              "--seed", str(seed), "--comfort", "iso", "--out", str(out)])
    assert res.exit_code == 0, res.output
    return out, np.load(out), json.loads(out.with_suffix(".json").read_text())


def test_native_history_has_operator_episodes_and_stays_safe(tmp_path, example_site):
    out, d, meta = generate(tmp_path, "native", 5.0)
    n = len(d["rewards"])
    assert n == 79 * 15 and meta["dataset"]["transitions"] == n
    sources = meta["kpis"]["decisions_by_source"]
    assert sources.get("override", 0) > 0 and sources.get("native", 0) > 0
    raw = denormalize_actions(d["actions"], d["observations"])
    assert np.allclose(raw, d["actions_raw"], atol=1e-2)
    floors = d["observations"][:, STATE_INDEX["safe_airflow_floor_cfm"]]
    assert np.all(d["actions_raw"][:, 2] >= floors - 1e-3)  # the guard held in the data too
    assert len(np.unique(np.round(d["actions_raw"], 1), axis=0)) > 20  # variability, not one schedule
    assert meta["kpis"]["safe_airflow_violations"] == 0


def test_same_seed_same_dataset_and_zero_noise_is_the_schedule(tmp_path):
    _, a, _ = generate(tmp_path / "a", "native", 5.0, seed=3, days="0.25")
    _, b, _ = generate(tmp_path / "b", "native", 5.0, seed=3, days="0.25")
    assert np.array_equal(a["actions"], b["actions"]) and np.array_equal(a["observations"], b["observations"])
    _, c, meta = generate(tmp_path / "c", "native", 0.0, seed=3, days="0.25")
    assert set(meta["kpis"]["decisions_by_source"]) == {"native"}


def test_unknown_controller_is_refused(tmp_path):
    res = runner.invoke(app, ["dataset", "generate", "--controller", "chaos", "--out", str(tmp_path / "x.npz")])
    assert res.exit_code == 2 and "unknown controller" in res.output
