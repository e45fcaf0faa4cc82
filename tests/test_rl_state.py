"""Every registered algorithm: the protocol, and a state_dict saved mid-training that resumes exactly.

Save after a few updates (through torch.save, as a checkpoint would be), load into a fresh agent
built with another seed, and the next updates give bit-identical parameters, optimizer moments and
metrics to the agent that was never interrupted.
"""

from __future__ import annotations

import io

import numpy as np
import pytest
import torch

from policies.features import STATE_DIM
from policies.rl.algorithm import Algorithm
from policies.rl.common import ReplayBuffer, load_dataset
from policies.rl.registry import ALGORITHMS, algorithm
from policies.rl.train import build

torch.set_num_threads(1)

SMALL = {"bcq": {"hidden": (16, 16), "vae_hidden": (16, 16)}, "bcm": {"hidden": (16, 16), "vae_hidden": (16, 16)},
         "td3bc": {"hidden": (16, 16)}, "rubicon": {"hidden": (16, 16)}, "bc": {"vae_hidden": (16, 16)},
         "wismaq": {"hidden": (16, 16), "n_ensemble": 2, "window": 3, "sma_lag": 2}}


def _data() -> dict:
    rng = np.random.default_rng(0)
    n = 400
    obs = rng.normal(size=(n, STATE_DIM)).astype(np.float32)
    act = rng.uniform(-1, 1, size=(n, 3)).astype(np.float32)
    return dict(observations=obs, actions=act, rewards=rng.normal(size=n).astype(np.float32),
                next_observations=np.roll(obs, 1, 0), terminals=(rng.random(n) < 0.1).astype(np.float32))


def _params(agent) -> dict[str, torch.Tensor]:
    return {f"{k}.{n}": t.detach().clone() for k, sd in agent.module_states().items() for n, t in sd.items()}


def _opt_moments(agent) -> dict[str, torch.Tensor]:
    out = {}
    for name, opt in agent.optimizers().items():
        for i, st in opt.state_dict()["state"].items():
            for k, v in st.items():
                out[f"{name}.{i}.{k}"] = torch.as_tensor(v).clone()
    return out


def _assert_same(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor]) -> None:
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), k


def test_registry_holds_every_algorithm_under_its_own_name():
    assert sorted(ALGORITHMS) == ["bc", "bcm", "bcq", "rubicon", "td3bc", "wismaq"]
    for name, cls in ALGORITHMS.items():
        assert cls.name == name and algorithm(name) is cls
    with pytest.raises(ValueError, match="unknown algorithm 'nope'"):
        algorithm("nope")
    assert [n for n, c in ALGORITHMS.items() if c.needs_rbc] == ["rubicon"]


@pytest.mark.parametrize("algo", sorted(ALGORITHMS))
def test_state_dict_round_trip_resumes_exactly(algo):
    ds = load_dataset(_data())
    agent, buf, _ = build(algo, ds, 3, SMALL[algo])
    assert isinstance(agent, Algorithm)
    bs = 32
    online = algo == "wismaq"
    for i in range(7):  # odd: the delayed actor step of TD3-style algorithms is due next-but-one
        if online and i == 4:
            agent.go_online()  # the SMA history and online flags are part of the state
        agent.update(buf.sample(bs))
    raw = io.BytesIO()
    torch.save(agent.state_dict(), raw)
    state = torch.load(io.BytesIO(raw.getvalue()), weights_only=False)

    fresh, _, _ = build(algo, ds, 99, SMALL[algo])
    assert any(not torch.equal(a, b) for a, b in zip(_params(agent).values(), _params(fresh).values()))
    fresh.load_state_dict(state)
    assert fresh.step == agent.step == 7
    _assert_same(_params(fresh), _params(agent))
    _assert_same(_opt_moments(fresh), _opt_moments(agent))

    # the same data for both from a buffer of its own (the agent's buffer shares the agent's generator);
    # the noise comes from each agent's generator, restored by load_state_dict
    data = ReplayBuffer(ds, torch.Generator().manual_seed(5), with_rbc=agent.needs_rbc)
    batches = [data.sample(bs) for _ in range(3)]
    for b in batches:
        m_a, m_f = agent.update(b), fresh.update(b)
        assert m_a.keys() == m_f.keys()
        for k in m_a:
            assert torch.equal(m_a[k], m_f[k]) or (torch.isnan(m_a[k]).all() and torch.isnan(m_f[k]).all()), k
    _assert_same(_params(fresh), _params(agent))
    _assert_same(_opt_moments(fresh), _opt_moments(agent))
    assert fresh.step == agent.step == 10


def test_load_state_dict_refuses_another_algorithms_state():
    ds = load_dataset(_data())
    td3, _, _ = build("td3bc", ds, 0, SMALL["td3bc"])
    bcq, _, _ = build("bcq", ds, 0, SMALL["bcq"])
    before = _params(bcq)
    with pytest.raises(ValueError, match="state modules"):
        bcq.load_state_dict(td3.state_dict())
    _assert_same(_params(bcq), before)  # nothing half-loaded
