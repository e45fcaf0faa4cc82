"""WISMAQ (policies/rl/wismaq.py): learning, the SMA term of eq. 5.2-5.4, CER, the bounded queue,
bundles and the warm-start checkpoint. Small nets (32-32 / 64-64) keep the suite fast."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from policies.features import STATE_DIM
from policies.rl.bundle import load_bundle
from policies.rl.common import ReplayBuffer, load_dataset, set_seed
from policies.rl.wismaq import (CHECKPOINT_FILE, QueueBuffer, SMATracker, WISMAQ, WISMAQConfig, load_checkpoint,
                                pretrain_offline, seed_queue, train_wismaq, wismaq_term)
from tests.test_rl_learning import PEAK, TEST_S0, bandit

torch.set_num_threads(1)


def _agent(cfg: WISMAQConfig, n: int = 2000, seed: int = 0):
    ds = load_dataset(bandit(n))
    g = set_seed(seed)
    buf = ReplayBuffer(ds, g)
    return WISMAQ(ds.obs_dim, ds.act_dim, cfg, g), buf


def _actions(agent, buf, s0=TEST_S0):
    states = np.zeros((len(s0), STATE_DIM), np.float32)
    states[:, 0] = s0
    s = (torch.from_numpy(states) - torch.from_numpy(buf.mean)) / torch.from_numpy(buf.std)
    with torch.no_grad():
        return agent.actor(s).numpy()


def test_wismaq_learns_bandit_offline_then_keeps_it_online():
    agent, buf = _agent(WISMAQConfig(hidden=(64, 64), n_ensemble=3, window=20, sma_lag=19))
    pretrain_offline(agent, buf, 1000)
    best = PEAK * np.sign(TEST_S0)[:, None] * np.ones((1, 3))
    r_off = 1 - ((_actions(agent, buf) - best) ** 2).sum(1)
    assert r_off.mean() > 0.7, r_off  # behaviour's mean reward is about -0.27
    # online: alpha -> 0, SMA term and CER on, fed from the queue (the bandit's data): no collapse
    q = seed_queue(agent, buf, capacity=2000)
    agent.go_online()
    assert agent.alpha == 0.0
    terms = []
    for _ in range(300):
        b = q.sample(agent.cfg.batch_size, agent.cfg.n_ensemble, cer=True)
        ab = {k: v[0] for k, v in q.sample(agent.cfg.batch_size, 1, cer=True).items() if k != "idx"}
        out = agent.update({k: v for k, v in b.items() if k != "idx"}, actor_batch=ab)
        terms.append(float(out["wismaq_term"]))
    assert any(math.isfinite(t) for t in terms)  # the term was active (history >= w + d)
    r_on = 1 - ((_actions(agent, buf) - best) ** 2).sum(1)
    assert r_on.mean() > 0.7, r_on


def test_sma_term_exact_on_a_fixed_batch():
    cfg = WISMAQConfig(hidden=(32, 32), n_ensemble=2, window=3, sma_lag=2, xi=7.0, psi=0.5)
    agent, buf = _agent(cfg, n=256)
    agent.go_online()
    batch = {k: v for k, v in buf.sample(64).items()}
    hist = [2.0, 4.0, 6.0, 1.0, 3.0]  # w + d = 5 values; the 6th is this batch's Qbar
    for v in hist:
        agent.sma.push(v)
    loss, info = agent.actor_loss(batch, head=1)
    s, a = batch["obs"], batch["act"]
    pi = agent.actor(s)
    sa = torch.cat([s, pi], -1)
    q = 0.5 * (agent.critic.member(sa, 2, detach=True) + agent.critic.member(sa, 3, detach=True))
    q_bar = float(q.mean().detach())
    full = hist + [q_bar]
    sma_now, sma_ref = np.mean(full[-3:]), np.mean(full[-5:-2])  # eq. 5.3 at t and t - d
    assert float(info["q_sma"]) == pytest.approx(sma_now, rel=1e-6)
    assert float(info["q_sma_ref"]) == pytest.approx(sma_ref, rel=1e-6)
    expected_term = max(0.0, (sma_now - 0.5 * sma_ref) / (abs(sma_now) + abs(sma_ref)))  # eq. 5.2
    assert float(info["wismaq_term"]) == pytest.approx(expected_term, rel=1e-6)
    lmbda = 1.0 / q.abs().mean()
    expected = -lmbda * q.mean() + 0.0 * F.mse_loss(pi, a) - 7.0 * expected_term  # eq. 5.4, alpha = 0 online
    assert float(loss) == pytest.approx(float(expected), rel=1e-5)
    # positive SMAs: identical to the paper's literal eq. 5.2; bounded in [0, 1]; off below psi * ref
    qb = torch.tensor(1.0, requires_grad=True)
    t = wismaq_term(qb, 3.0, 2.0, 0.5)
    assert float(t) == pytest.approx(float(wismaq_term(qb, 3.0, 2.0, 0.5, "paper"))) == pytest.approx(2.0 / 5.0)
    t.backward()
    assert float(qb.grad) == pytest.approx(1.0 / 5.0)  # straight-through: d/dQbar = 1 / (|sma| + |ref|)
    assert float(wismaq_term(torch.tensor(0.0), 0.9, 2.0, 0.5)) == 0.0
    for now, ref in ((-1.0, -3.0), (-5.0, 1.0), (10.0, -10.0), (1e-3, 5.0)):
        v = float(wismaq_term(torch.tensor(0.0), now, ref, 0.5))
        assert 0.0 <= v <= 1.0
    # gradient sign with costs (negative Q): the active term still pushes Qbar up
    qb = torch.tensor(-1.0, requires_grad=True)
    wismaq_term(qb, -1.0, -3.0, 0.5).backward()
    assert float(qb.grad) > 0


def test_sma_tracker_window_and_lag():
    tr = SMATracker(window=2, lag=3)
    for v in range(1, 5):
        tr.push(v)
    assert not tr.ready
    tr.push(5)
    assert tr.ready and tr.smas() == (4.5, 1.5)
    tr.push(6)
    assert tr.smas() == (5.5, 2.5)


def test_cer_puts_newest_transition_in_every_batch():
    g = torch.Generator().manual_seed(0)
    q = QueueBuffer(100, STATE_DIM, 3, n_heads=4, generator=g, bootstrap_p=0.5)
    for i in range(37):
        q.add_batch(torch.full((1, STATE_DIM), float(i)), torch.zeros(1, 3), [float(i)], torch.zeros(1, STATE_DIM), [1.0])
        b = q.sample(16, 4, cer=True)
        assert b["obs"].shape == (4, 16, STATE_DIM)
        assert (b["rew"][:, -1, 0] == float(i)).all()  # every head's batch holds the newest
        assert (b["mask"][:, -1] == 1).all()  # and it always counts
    assert (b["mask"] == 0).any()  # bootstrap masks at p = 0.5 drop some rows


def test_queue_buffer_is_bounded_fifo():
    g = torch.Generator().manual_seed(0)
    q = QueueBuffer(10, 2, 1, n_heads=1, generator=g)
    for i in range(25):
        q.add_batch(torch.full((1, 2), float(i)), torch.zeros(1, 1), [float(i)], torch.zeros(1, 2), [1.0])
        assert len(q) == min(i + 1, 10)
    assert sorted(q.rew[:, 0].tolist()) == [float(i) for i in range(15, 25)]  # the oldest left first
    q.add_batch(torch.arange(30.).view(15, 2), torch.zeros(15, 1), torch.arange(100., 115.), torch.zeros(15, 2),
                torch.ones(15))
    assert len(q) == 10 and sorted(q.rew[:, 0].tolist()) == [float(i) for i in range(105, 115)]
    assert float(q.rew[q.newest, 0]) == 114.0


def test_bundle_round_trip_and_warm_start_resumes_identical_weights(tmp_path):
    hp = {"hidden": [32, 32], "n_ensemble": 2, "window": 5, "sma_lag": 4, "batch_size": 64}
    path = train_wismaq(bandit(600), 40, 0, tmp_path / "b", hp, ood_vae_steps=50)
    b = load_bundle(path)  # verifies every checksum, the checkpoint's included
    assert b.algorithm == "wismaq" and CHECKPOINT_FILE in b.manifest["files"]
    states = np.random.default_rng(0).normal(size=(5, STATE_DIM))
    a_bundle, scores = b.act(states)
    agent, mean, std, queue = load_checkpoint(path)
    with torch.no_grad():
        a_ck = agent.actor((torch.as_tensor(states, dtype=torch.float32) - torch.from_numpy(mean))
                           / torch.from_numpy(std)).clamp(-1, 1).numpy()
    np.testing.assert_allclose(a_bundle, a_ck, atol=1e-6)
    assert np.isfinite(scores).all() and queue is not None and len(queue) > 0
    # resume: the same updates from the checkpoint twice give identical weights
    runs = []
    for _ in range(2):
        ag, _, _, q = load_checkpoint(path)
        assert ag.step == 40 and len(ag.sma.hist) == 9  # w + d of the 20 pushed
        ag.go_online()
        for _ in range(6):
            bt = q.sample(64, 2, cer=True)
            ag.update({k: v for k, v in bt.items() if k != "idx"})
        runs.append(ag.checkpoint())
    for k in ("actor", "critic", "critic_target", "actor_target"):
        for name, t in runs[0]["modules"][k].items():
            assert torch.equal(t, runs[1]["modules"][k][name]), (k, name)
    # the checkpoint restores optimizer state too
    ag, _, _, _ = load_checkpoint(path)
    assert ag.actor_opt.state_dict()["state"] and ag.critic_opt.state_dict()["state"]


def test_tampered_checkpoint_is_refused(tmp_path):
    from policies.rl.bundle import BundleError

    path = train_wismaq(bandit(300), 4, 0, tmp_path / "b", {"hidden": [16], "n_ensemble": 1, "batch_size": 32},
                        ood_vae_steps=10)
    with open(path / CHECKPOINT_FILE, "ab") as f:
        f.write(b"x")
    with pytest.raises(BundleError):
        load_checkpoint(path)
