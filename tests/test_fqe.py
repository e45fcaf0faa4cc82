"""Fitted-Q evaluation: the gate fits every (policy, bootstrap run) Q at once (policies.rl.fqe.fqe_values);
each member must be the network a fit of that policy alone trains."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from policies.rl.algorithm import with_target
from policies.rl.common import MLP, NORM_EPS, make_adam, optimize, soft_update
from policies.rl.fqe import FQEConfig, fqe_value, fqe_values


def _one_at_a_time(data, policy, cfg: FQEConfig, seed: int) -> list[float]:
    """FQE of one policy, one bootstrap run after another, each its own MLP (the definition)."""
    obs, nxt = data["observations"], data["next_observations"]
    mean, std = obs.mean(0), obs.std(0) + NORM_EPS
    s_all, s2_all = torch.from_numpy((obs - mean) / std), torch.from_numpy((nxt - mean) / std)
    a_all, r_all = torch.from_numpy(data["actions"]), torch.from_numpy(data["rewards"])
    d_all = torch.from_numpy(data["terminals"].astype(np.float32))
    pi_s = torch.from_numpy(policy(obs).astype(np.float32))
    pi2 = torch.from_numpy(policy(nxt).astype(np.float32))
    n, values = len(obs), []
    for k in range(cfg.n_bootstrap):
        g = torch.Generator().manual_seed(seed * 1000 + k)
        torch.manual_seed(seed * 1000 + k)
        boot = torch.randint(0, n, (n,), generator=g)
        q, q_target = with_target(lambda: MLP(obs.shape[1] + 3, 1, cfg.hidden))
        opt = make_adam(q.parameters(), cfg.lr)
        for _ in range(cfg.steps):
            idx = boot[torch.randint(0, n, (min(cfg.batch_size, n),), generator=g)]
            with torch.no_grad():
                y = r_all[idx] + cfg.gamma * (1 - d_all[idx]) * q_target(torch.cat([s2_all[idx], pi2[idx]], 1)).squeeze(1)
            optimize(opt, F.mse_loss(q(torch.cat([s_all[idx], a_all[idx]], 1)).squeeze(1), y))
            soft_update(q_target, q, cfg.tau)
        with torch.no_grad():
            values.append(float(q(torch.cat([s_all, pi_s], 1)).mean()))
    return values


@pytest.fixture
def data():
    rng = np.random.default_rng(0)
    n, dim = 300, 23
    return {"observations": rng.normal(size=(n, dim)).astype(np.float32),
            "next_observations": rng.normal(size=(n, dim)).astype(np.float32),
            "actions": rng.uniform(-1, 1, (n, 3)).astype(np.float32), "rewards": rng.normal(size=n).astype(np.float32),
            "terminals": rng.uniform(size=n) < 0.05}


def test_the_batched_fit_trains_each_policy_and_run_as_alone(data):
    w = np.random.default_rng(1).normal(size=(23, 3))
    policies = {"a": lambda s: np.tanh(np.asarray(s) @ w), "b": lambda s: np.tanh(-0.5 * np.asarray(s) @ w)}
    cfg = FQEConfig(hidden=(32, 32), steps=40, batch_size=64, n_bootstrap=3)
    together = fqe_values(data, policies, cfg, seed=3)
    for name, pol in policies.items():
        alone = _one_at_a_time(data, pol, cfg, seed=3)
        assert together[name]["values"] == pytest.approx(alone, abs=1e-5)
        assert together[name]["mean"] == pytest.approx(np.mean(alone), abs=1e-5)
    # the two policies differ, and so do their estimates; fqe_value is the one-policy case
    assert abs(together["a"]["mean"] - together["b"]["mean"]) > 1e-3
    assert fqe_value(data, policies["b"], cfg, seed=3)["values"] == pytest.approx(together["b"]["values"], abs=1e-5)
