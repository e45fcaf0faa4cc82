"""``regula train`` sub-app: trains a bundle from a Regula export; bad overrides exit 2."""

from __future__ import annotations

import json

import numpy as np
import torch
from typer.testing import CliRunner

from policies.features import STATE_DIM, FeatureSpec
from policies.rl.bundle import load_bundle
from service.cli.train import app

torch.set_num_threads(1)


def _export(path) -> None:
    rng = np.random.default_rng(0)
    n = 400
    obs = (rng.normal(size=(n, STATE_DIM)) * 3 + 20).astype(np.float32)
    act = rng.uniform(-1, 1, (n, 3)).astype(np.float32)
    np.savez(path, observations=obs, actions=act, rewards=-(act ** 2).sum(1), next_observations=obs,
             terminals=np.zeros(n, bool), spec=np.array(json.dumps(FeatureSpec().to_dict())))


def test_cli_train_writes_loadable_bundle(tmp_path):
    data = tmp_path / "export.npz"
    _export(data)
    r = CliRunner().invoke(app, ["train", "--algo", "bc", "--data", str(data), "--steps", "20", "--seed", "1",
                                 "--out", str(tmp_path / "b"), "--batch-size", "32", "--hp", "vae_hidden=(16,16)",
                                 "--quiet"])
    assert r.exit_code == 0, r.output
    b = load_bundle(tmp_path / "b")
    assert b.algorithm == "bc" and b.manifest["hyperparameters"]["batch_size"] == 32
    assert b.manifest["data"]["has_spec"] is True


def test_cli_rejects_unknown_hparam(tmp_path):
    data = tmp_path / "export.npz"
    _export(data)
    r = CliRunner().invoke(app, ["train", "--algo", "td3bc", "--data", str(data), "--steps", "2",
                                 "--out", str(tmp_path / "b"), "--hp", "nope=1", "--quiet"])
    assert r.exit_code == 2 and "nope" in r.output


def test_bf16_precision_option_runs():
    from policies.rl.bcq import BCQ, BCQConfig
    from policies.rl.common import set_seed

    g = set_seed(0)
    algo = BCQ(STATE_DIM, 3, BCQConfig(hidden=(16, 16), vae_hidden=(16, 16), precision="bf16"), g)
    b = {"obs": torch.randn(8, STATE_DIM), "act": torch.rand(8, 3) * 2 - 1, "rew": torch.randn(8, 1),
         "next_obs": torch.randn(8, STATE_DIM), "not_done": torch.ones(8, 1)}
    m = algo.update(b)
    assert all(torch.isfinite(v) for v in m.values())
    assert all(p.dtype == torch.float32 for p in algo.critic.parameters())
