"""Policy bundle round trip, tamper/spec/truncation checks, and Regula dataset spec checks."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from policies.features import STATE_DIM, FeatureSpec
from policies.rl.bundle import BundleError, load_bundle
from policies.rl.common import DatasetError, load_dataset
from policies.rl.train import train

torch.set_num_threads(1)
ROOT = Path(__file__).resolve().parents[1]


def data(n: int = 600, seed: int = 0) -> dict:
    rng = np.random.default_rng(seed)
    obs = (rng.normal(size=(n, STATE_DIM)) * 3 + 20).astype(np.float32)
    act = rng.uniform(-1, 1, size=(n, 3)).astype(np.float32)
    return dict(observations=obs, actions=act, rewards=-(act ** 2).sum(1), next_observations=obs + 0.1,
                terminals=np.zeros(n, np.float32), timeouts=np.zeros(n, np.float32))


@pytest.fixture(scope="module")
def bundles(tmp_path_factory) -> dict[str, Path]:
    out = {}
    base = tmp_path_factory.mktemp("bundles")
    for algo, hp in (("td3bc", {"hidden": (32, 32)}), ("bcq", {"hidden": (32, 32), "vae_hidden": (32, 32)})):
        out[algo] = train(algo, data(), steps=30, seed=0, out_dir=base / algo, hparams=hp, progress=False,
                          ood_vae_steps=20, eval_fn=lambda act: {"mean_action": float(act(data()["observations"][:8]).mean())},
                          eval_every=15)
    return out


def _copy(src: Path, dst: Path) -> Path:
    dst.mkdir()
    for f in src.iterdir():
        (dst / f.name).write_bytes(f.read_bytes())
    return dst


@pytest.mark.parametrize("algo", ["td3bc", "bcq"])
def test_round_trip_in_fresh_process_gives_identical_actions(bundles, algo, tmp_path):
    path = bundles[algo]
    states = data(seed=5)["observations"][:16].astype(np.float64)
    b = load_bundle(path)
    a, score = b.act(states)
    assert a.shape == (16, 3) and a.dtype == np.float64 and score.shape == (16,)
    assert np.all(np.abs(a) <= 1) and np.isfinite(score).all()
    a2, s2 = b.act(states)
    np.testing.assert_array_equal(a, a2)  # deterministic
    np.save(tmp_path / "s.npy", states)
    code = (
        "import sys, json, numpy as np, torch; torch.set_num_threads(1)\n"
        "from policies.rl.bundle import load_bundle\n"
        f"b = load_bundle({str(path)!r}); a, s = b.act(np.load({str(tmp_path / 's.npy')!r}))\n"
        f"np.save({str(tmp_path / 'a.npy')!r}, a); np.save({str(tmp_path / 'sc.npy')!r}, s)\n"
        "bad = [m for m in sys.modules if m.startswith('policies.rl.') and m != 'policies.rl.bundle']\n"
        "print(json.dumps({'training_modules': bad, 'algorithm': b.algorithm, 'thr': b.ood_threshold}))\n"
    )
    env = {**os.environ, "PYTHONPATH": str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, cwd=ROOT, timeout=60)
    assert r.returncode == 0, r.stderr
    info = json.loads(r.stdout.strip().splitlines()[-1])
    assert info["training_modules"] == []  # loaded without importing the training code
    assert info["algorithm"] == algo and info["thr"] == b.ood_threshold
    np.testing.assert_array_equal(np.load(tmp_path / "a.npy"), a)
    np.testing.assert_array_equal(np.load(tmp_path / "sc.npy"), score)


def test_manifest_contents(bundles):
    m = json.loads((bundles["td3bc"] / "manifest.json").read_text())
    assert m["algorithm"] == "td3bc" and m["version"].startswith("td3bc-")
    assert m["spec"] == json.loads(json.dumps(FeatureSpec().to_dict()))
    assert m["hyperparameters"]["alpha"] == 2.5 and m["hyperparameters"]["policy_freq"] == 2
    assert len(m["data"]["sha256"]) == 64 and m["torch_version"] == torch.__version__
    assert set(m["files"]) >= {"actor.pt", "ood.pt", "curves.csv", "curves.png"}
    assert m["onnx"]["exported"] is True and m["onnx"]["ok"] is True  # onnx/onnxruntime are declared dependencies
    assert {"actor.onnx", "parity_states.npy"} <= set(m["files"]) and m["onnx"]["max_abs_diff_actions_unit"] <= 1e-5
    assert np.isfinite(m["ood"]["threshold"]) and m["ood"]["percentile"] == 99.0
    assert "final_eval" in m["training"] and "critic_loss" in m["training"]["final_metrics"]
    header = (bundles["td3bc"] / "curves.csv").read_text().splitlines()[0].split(",")
    assert {"step", "critic_loss", "q_mean", "actor_loss", "eval_mean_action"} <= set(header)


def test_tampered_weights_are_refused(bundles, tmp_path):
    p = _copy(bundles["td3bc"], tmp_path / "t")
    raw = bytearray((p / "actor.pt").read_bytes())
    raw[len(raw) // 2] ^= 0xFF
    (p / "actor.pt").write_bytes(bytes(raw))
    with pytest.raises(BundleError, match="actor.pt"):
        load_bundle(p)


def test_truncated_and_missing_files_are_refused(bundles, tmp_path):
    p = _copy(bundles["bcq"], tmp_path / "t")
    (p / "ood.pt").write_bytes((p / "ood.pt").read_bytes()[:100])
    with pytest.raises(BundleError, match="ood.pt"):
        load_bundle(p)
    q = _copy(bundles["bcq"], tmp_path / "m")
    (q / "actor.pt").unlink()
    with pytest.raises(BundleError, match="missing"):
        load_bundle(q)
    r = _copy(bundles["bcq"], tmp_path / "j")
    (r / "manifest.json").write_text((r / "manifest.json").read_text()[:200])
    with pytest.raises(BundleError, match="truncated|JSON"):
        load_bundle(r)


def test_mismatched_spec_is_refused(bundles, tmp_path):
    p = _copy(bundles["td3bc"], tmp_path / "s")
    m = json.loads((p / "manifest.json").read_text())
    m["spec"]["state_features"][0]["name"] = "zone_air_temp_f"
    (p / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(BundleError, match="spec"):
        load_bundle(p)


def test_regula_export_spec_checked(tmp_path):
    d = data()
    good = tmp_path / "good.npz"
    np.savez(good, **d, spec=np.array(json.dumps(FeatureSpec().to_dict())))
    ds = load_dataset(good)
    assert ds.spec is not None and len(ds.sha256) == 64
    spec = FeatureSpec().to_dict()
    spec["state_features"] = spec["state_features"][::-1]
    bad = tmp_path / "bad.npz"
    np.savez(bad, **d, spec=np.array(json.dumps(spec)))
    with pytest.raises(DatasetError, match="STATE_NAMES"):
        load_dataset(bad)
    with pytest.raises(DatasetError, match="lacks"):
        load_dataset({k: v for k, v in d.items() if k != "rewards"})
