"""Same seed -> identical weights after N steps on CPU; a different seed -> different weights."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from policies.features import STATE_DIM
from policies.rl.common import load_dataset
from policies.rl.train import build

torch.set_num_threads(1)


def _data() -> dict:
    rng = np.random.default_rng(0)
    n = 500
    obs = rng.normal(size=(n, STATE_DIM)).astype(np.float32)
    act = rng.uniform(-1, 1, size=(n, 3)).astype(np.float32)
    return dict(observations=obs, actions=act, rewards=rng.normal(size=n).astype(np.float32),
                next_observations=np.roll(obs, 1, 0), terminals=(rng.random(n) < 0.1).astype(np.float32))


def _weights(algo: str, seed: int, steps: int = 12) -> dict:
    hp = {"hidden": (16, 16)} if algo in ("td3bc", "rubicon") else {"vae_hidden": (16, 16)}
    if algo in ("bcq", "bcm"):
        hp["hidden"] = (16, 16)
    agent, buf, _ = build(algo, load_dataset(_data()), seed, hp)
    for _ in range(steps):
        agent.update(buf.sample(agent.cfg.batch_size))
    return {f"{k}.{n}": t.clone() for k, sd in agent.module_states().items() for n, t in sd.items()}


@pytest.mark.parametrize("algo", ["bcq", "bcm", "td3bc", "rubicon", "bc"])
def test_same_seed_same_weights(algo):
    a, b, c = _weights(algo, 7), _weights(algo, 7), _weights(algo, 8)
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), k
    assert any(not torch.equal(a[k], c[k]) for k in a)
