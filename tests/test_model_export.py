"""Standard export: ``regula train`` bundles carry a checked ONNX actor; ``regula model export`` writes ONNX or
TorchScript with named inputs/outputs and units, matching the bundle's forward pass; tampered, foreign or
state-less bundles are refused and nothing is written."""

from __future__ import annotations

import json
import shutil
import warnings

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from policies.features import ACTION_FEATURES, STATE_DIM, STATE_FEATURES, STATE_INDEX, FeatureSpec, denormalize_actions
from policies.rl.bundle import ONNX_FILE, PARITY_FILE, load_bundle
from policies.rl.onnx_export import PARITY_TOL, ExportError, export_actor
from service.cli import app
from tests.conftest import require_module

torch.set_num_threads(1)
ort = require_module("onnxruntime", "a declared dependency: pip install -e .")
onnx = require_module("onnx", "a declared dependency: pip install -e .")
N = 3000


def _states(n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    obs = (rng.normal(size=(n, STATE_DIM)) * 3 + 20).astype(np.float32)
    obs[:, STATE_INDEX["supply_airflow_max_cfm"]] = rng.uniform(150, 2500, n)
    # the zone's safe box (context): site-file bounds, the guard's deadband bounds, the ventilation floor
    obs[:, STATE_INDEX["setpoint_min_c"]] = rng.uniform(14.0, 17.0, n)
    obs[:, STATE_INDEX["setpoint_max_c"]] = rng.uniform(27.0, 30.0, n)
    obs[:, STATE_INDEX["deadband_min_c"]] = 1.0
    obs[:, STATE_INDEX["deadband_max_c"]] = rng.uniform(8.0, 12.0, n)
    obs[:, STATE_INDEX["safe_airflow_floor_cfm"]] = obs[:, STATE_INDEX["supply_airflow_max_cfm"]] * rng.uniform(0.1, 0.4, n)
    return obs


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """A RUBICON bundle (deterministic actor) written by ``regula train`` from a Regula export (with its feature spec)."""
    base = tmp_path_factory.mktemp("export")
    obs = _states(N, 0)
    act = np.random.default_rng(1).uniform(-1, 1, (N, 3)).astype(np.float32)
    np.savez(base / "export.npz", observations=obs, actions=act, rewards=-(act ** 2).sum(1), next_observations=obs,
             terminals=np.zeros(N, bool), spec=np.array(json.dumps(FeatureSpec().to_dict())))
    r = CliRunner().invoke(app, ["train", "--algo", "rubicon", "--data", str(base / "export.npz"), "--steps", "40",
                                 "--seed", "0", "--out", str(base / "rubicon"), "--hp", "hidden=(32,32)",
                                 "--ood-vae-steps", "20", "--quiet"])
    assert r.exit_code == 0, r.output
    return base


def _export(*args: str):
    return CliRunner().invoke(app, ["model", "export", *args])


def _copy(src, dst):
    shutil.copytree(src, dst)
    return dst


def test_train_bundle_includes_checked_onnx(trained):
    b = load_bundle(trained / "rubicon")
    m = b.manifest
    assert m["onnx"]["exported"] is True and m["onnx"]["ok"] is True
    assert {ONNX_FILE, PARITY_FILE} <= set(m["files"]) and len(m["files"][ONNX_FILE]) == 64
    assert m["onnx"]["n_states"] == N and m["onnx"]["states"].startswith("recorded")
    assert m["onnx"]["max_abs_diff_actions_unit"] <= PARITY_TOL
    # the recorded states are the training data's
    kept = np.load(trained / "rubicon" / PARITY_FILE)
    assert kept.shape == (N, STATE_DIM) and np.array_equal(kept, _states(N, 0))


@pytest.mark.parametrize("fmt", ["onnx", "torchscript"])
def test_export_matches_bundle_forward_pass(trained, tmp_path, fmt):
    out = tmp_path / f"actor.{fmt}"
    r = _export("--format", fmt, str(trained / "rubicon"), "--out", str(out))
    assert r.exit_code == 0, r.output
    report = json.loads(r.stdout)
    assert report["ok"] is True and report["n_states"] == N and report["max_abs_diff_actions_unit"] <= PARITY_TOL

    # independently of the exporter's own check: fresh states, run the written file, compare with the bundle
    b = load_bundle(trained / "rubicon")
    s = _states(2000, 7)
    ref, _ = b.act(s)
    ref_phys = denormalize_actions(ref, s)
    if fmt == "onnx":
        model = onnx.load(str(out))
        assert [i.name for i in model.graph.input] == [n for n, _ in STATE_FEATURES]
        units = {vi.name: vi.doc_string for vi in (*model.graph.input, *model.graph.output)}
        assert units["zone_air_temp_c"] == "unit: degC" and units["supply_airflow_max_cfm"] == "unit: cfm"
        assert units["action_zone_temp_setpoint_c"] == "unit: degC"
        assert units["action_supply_airflow_setpoint_cfm"] == "unit: cfm"
        meta = {p.key: p.value for p in model.metadata_props}
        assert meta["regula.bundle_version"] == b.version and meta["regula.algorithm"] == "rubicon"
        assert json.loads(meta["regula.inputs"])[0] == {"name": "zone_air_temp_c", "unit": "degC", "role": "policy input"}
        sess = ort.InferenceSession(str(out), providers=["CPUExecutionProvider"])
        got = dict(zip([o.name for o in sess.get_outputs()],
                       sess.run(None, {n: s[:, i] for i, (n, _) in enumerate(STATE_FEATURES)})))
    else:
        files = {"regula_export.json": ""}
        with warnings.catch_warnings():  # TorchScript is deprecated in torch 2.13, still the portable format
            warnings.simplefilter("ignore", DeprecationWarning)
            m = torch.jit.load(str(out), _extra_files=files)
        meta = json.loads(files["regula_export.json"])
        assert meta["regula.bundle_version"] == b.version
        with torch.inference_mode():
            got = {k: v.numpy() for k, v in m(torch.from_numpy(s)).items()}
    assert np.abs(got["actions_unit"] - ref).max() <= PARITY_TOL
    for i, (name, _) in enumerate(ACTION_FEATURES):
        np.testing.assert_allclose(got[f"action_{name}"], ref_phys[:, i], rtol=1e-5, atol=1e-4)


def test_tampered_bundle_is_refused_and_nothing_written(trained, tmp_path):
    for victim in ("actor.pt", ONNX_FILE, PARITY_FILE):
        p = _copy(trained / "rubicon", tmp_path / f"t-{victim}")
        raw = bytearray((p / victim).read_bytes())
        raw[len(raw) // 2] ^= 0xFF
        (p / victim).write_bytes(bytes(raw))
        out = tmp_path / f"{victim}.onnx"
        r = _export(str(p), "--out", str(out))
        assert r.exit_code == 2 and "SHA-256" in r.output and victim in r.output, r.output
        assert not out.exists() and not list(tmp_path.glob("*.partial"))


def test_foreign_bundle_is_refused(trained, tmp_path):
    p = _copy(trained / "rubicon", tmp_path / "foreign")
    man = json.loads((p / "manifest.json").read_text())
    man["format"] = "someone-elses-bundle/3"
    (p / "manifest.json").write_text(json.dumps(man))
    r = _export(str(p), "--out", str(tmp_path / "x.onnx"))
    assert r.exit_code == 2 and "bundle format" in r.output and not (tmp_path / "x.onnx").exists()
    q = _copy(trained / "rubicon", tmp_path / "spec")
    man = json.loads((q / "manifest.json").read_text())
    man["spec"]["state_features"][0]["unit"] = "degF"
    (q / "manifest.json").write_text(json.dumps(man))
    r = _export(str(q), "--out", str(tmp_path / "y.onnx"))
    assert r.exit_code == 2 and "spec" in r.output and not (tmp_path / "y.onnx").exists()


def test_bundle_without_recorded_states_needs_a_dataset(trained, tmp_path):
    p = _copy(trained / "rubicon", tmp_path / "old")  # as bundles before the standard export were
    man = json.loads((p / "manifest.json").read_text())
    for name in (PARITY_FILE, ONNX_FILE):
        del man["files"][name]
        (p / name).unlink()
    (p / "manifest.json").write_text(json.dumps(man))
    r = _export(str(p), "--out", str(tmp_path / "x.onnx"))
    assert r.exit_code == 2 and "--states" in r.output and not (tmp_path / "x.onnx").exists()
    r = _export(str(p), "--out", str(tmp_path / "x.onnx"), "--states", str(trained / "export.npz"))
    assert r.exit_code == 0, r.output
    assert json.loads(r.stdout)["states"].startswith("observations of") and (tmp_path / "x.onnx").is_file()


def test_disagreeing_export_is_refused(trained, tmp_path):
    b = load_bundle(trained / "rubicon")
    s = _states(500, 3)
    a, _ = b.act(s)
    a[17, 1] += 3 * PARITY_TOL  # what a wrong export would give on one state
    for fmt in ("onnx", "torchscript"):
        with pytest.raises(ExportError, match="disagrees"):
            export_actor(b.actor_module, s, a, tmp_path / f"bad.{fmt}", fmt=fmt)
        assert not (tmp_path / f"bad.{fmt}").exists()
