"""WISMAQ (policies/rl/wismaq.py): learning, the SMA term of eq. 5.2-5.4, CER, the bounded queue,
bundles and the warm-start checkpoint. Small nets (32-32 / 64-64) keep the suite fast."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from policies.features import STATE_DIM, policy_inputs
from policies.rl.bundle import load_bundle
from policies.rl.common import ReplayBuffer, load_dataset, set_seed
from policies.rl.wismaq import (CHECKPOINT_FILE, QueueBuffer, SMATracker, WISMAQ, WISMAQConfig, load_checkpoint,
                                pretrain_offline, seed_queue, sma_term_value, train_wismaq, wismaq_term)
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
    s = (torch.from_numpy(policy_inputs(states)) - torch.from_numpy(buf.mean)) / torch.from_numpy(buf.std)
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
    assert any(math.isfinite(t) for t in terms)  # the term was computed (history >= w + d)
    st = agent.sma_stats  # exact counts of the online policy updates (policy_freq = 2)
    assert st["policy_updates_online"] == 150 and st["sma_ready"] == 150
    assert st["sma_on"] == sum(1 for t in terms[1::2] if t > 0)
    assert float(out["n_sma_on"]) == st["sma_on"] and float(out["n_policy_updates_online"]) == 150
    r_on = 1 - ((_actions(agent, buf) - best) ** 2).sum(1)
    assert r_on.mean() > 0.7, r_on


@pytest.mark.parametrize("form", ["symmetric", "abs"])
def test_sma_term_exact_on_a_fixed_batch(form):
    cfg = WISMAQConfig(hidden=(32, 32), n_ensemble=2, window=3, sma_lag=2, xi=7.0, psi=0.5, sma_form=form)
    agent, buf = _agent(cfg, n=256)
    agent.go_online()
    batch = {k: v for k, v in buf.sample(64).items()}
    hist = [2.0, 4.0, 6.0, 5.0, 7.0]  # w + d = 5 values; the 6th is this batch's Qbar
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
    num = (sma_now - sma_ref) + 0.5 * abs(sma_ref) if form == "symmetric" else sma_now - 0.5 * sma_ref
    expected_term = min(1.0, max(0.0, num / (abs(sma_now) + abs(sma_ref))))  # eq. 5.2 (module doc's sign note)
    assert expected_term > 0  # positive SMAs here: both forms are eq. 5.2 and active
    assert float(info["wismaq_term"]) == pytest.approx(expected_term, rel=1e-6)
    lmbda = 1.0 / q.abs().mean()
    expected = -lmbda * q.mean() + 0.0 * F.mse_loss(pi, a) - 7.0 * expected_term  # eq. 5.4, alpha = 0 online
    assert float(loss.detach()) == pytest.approx(float(expected.detach()), rel=1e-5)
    # positive SMAs: identical to the paper's literal eq. 5.2; bounded in [0, 1]; off below psi * ref
    qb = torch.tensor(1.0, requires_grad=True)
    t = wismaq_term(qb, 3.0, 2.0, 0.5)
    assert float(t.detach()) == pytest.approx(float(wismaq_term(qb, 3.0, 2.0, 0.5, "paper").detach())) == pytest.approx(2.0 / 5.0)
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


PAIRS_POS = [(3.0, 2.0), (2.0, 3.0), (10.0, 1.0), (1.0, 1.0), (0.6, 1.0), (0.4, 1.0), (50.0, 49.0), (1e-3, 1e-3)]


@pytest.mark.parametrize("psi", [0.5, 0.3, 0.9])
def test_symmetric_form_is_eq_5_2_for_positive_smas(psi):
    for now, ref in PAIRS_POS:
        qa = torch.tensor(0.7, requires_grad=True)
        qb = torch.tensor(0.7, requires_grad=True)
        ta, tb = wismaq_term(qa, now, ref, psi, "symmetric"), wismaq_term(qb, now, ref, psi, "paper")
        assert ta.item() == pytest.approx(tb.item(), abs=1e-7)
        assert ta.item() == pytest.approx(max(0.0, (now - psi * ref) / (now + ref)), abs=1e-7)  # literal eq. 5.2
        ta.backward()
        tb.backward()
        assert float(qa.grad) == pytest.approx(float(qb.grad), abs=1e-7)


def test_symmetric_form_with_costs_active_unless_a_large_drop():
    psi = 0.5
    # equal negative SMAs (Q steady): active, the same value as eq. 5.2 for equal positive SMAs
    for v in (-0.3, -5.0, -40.0):
        assert sma_term_value(v, v, psi) == pytest.approx((1 - psi) / 2)
        assert float(wismaq_term(torch.tensor(v), v, v, psi)) == pytest.approx(0.25)
    # the "abs" form is off there (numerator Q - psi Q < 0 for Q < 0) - why it never switched on
    assert float(wismaq_term(torch.tensor(-5.0), -5.0, -5.0, psi, "abs")) == 0.0
    # rising SMA: active; a fall by less than (1 - psi) |ref|: still active; by more: off
    assert float(wismaq_term(torch.tensor(0.0), -8.0, -10.0, psi)) > 0.25
    assert float(wismaq_term(torch.tensor(0.0), -14.9, -10.0, psi)) > 0.0
    assert float(wismaq_term(torch.tensor(0.0), -15.1, -10.0, psi)) == 0.0
    assert float(wismaq_term(torch.tensor(0.0), -30.0, -10.0, psi)) == 0.0
    qb = torch.tensor(-12.0, requires_grad=True)
    wismaq_term(qb, -30.0, -10.0, psi).backward()
    assert float(qb.grad) == 0.0  # off: no gradient either
    # bounded in [0, 1] for any signs and magnitudes, and the gradient never pushes Q down
    rng = np.random.default_rng(0)
    vals = np.concatenate([rng.normal(0, 1, (400, 2)), rng.normal(0, 50, (400, 2)), -np.abs(rng.normal(0, 30, (400, 2))),
                           [[-1e-3, -10.0], [10.0, -10.0], [-10.0, 10.0], [0.0, 0.0], [0.0, -1.0]]])
    for now, ref in vals:
        for form in ("symmetric", "abs"):
            qb = torch.tensor(float(now), requires_grad=True)
            t = wismaq_term(qb, float(now), float(ref), psi, form)
            assert 0.0 <= t.item() <= 1.0, (form, now, ref, t.item())
            t.backward()
            assert float(qb.grad) >= 0.0
    # the literal form on costs: active (for steady Q) but its gradient pushes Qbar down
    qb = torch.tensor(-5.0, requires_grad=True)
    t = wismaq_term(qb, -5.0, -5.0, psi, "paper")
    t.backward()
    assert t.item() == pytest.approx(0.25) and float(qb.grad) < 0


def test_sma_term_gradient_increases_q_with_costs():
    """With negative Q (costs), the SMA term alone moves the actor towards higher Qbar: its gradient is
    -xi / den x dQbar/dphi (exact), and a small step along it raises Qbar on the fixed batch."""
    cfg = WISMAQConfig(hidden=(32, 32), n_ensemble=2, window=3, sma_lag=2, xi=7.0, psi=0.5, alpha_online=0.0)
    agent, buf = _agent(cfg, n=256)
    agent.go_online()
    batch = dict(buf.sample(64))
    for v in [-20.0, -20.0, -21.0, -20.0, -19.0]:  # steady negative SMAs: term on
        agent.sma.push(v)
    params = list(agent.actor.parameters())

    def q_bar():
        s = batch["obs"]
        sa = torch.cat([s, agent.actor(s)], -1)
        return (0.5 * (agent.critic.member(sa, 0, detach=True) + agent.critic.member(sa, 1, detach=True))).mean()

    _, info = agent.actor_loss(batch, head=0)
    term = float(info["wismaq_term"])
    assert term > 0
    sma_now, sma_ref = float(info["q_sma"]), float(info["q_sma_ref"])
    assert sma_now < 0 and sma_ref < 0
    # the term's part of the loss, rebuilt: -xi * L_WISMAQ with the gradient through this batch's Qbar
    qb = q_bar()
    t = wismaq_term(qb, sma_now, sma_ref, cfg.psi, cfg.sma_form)
    assert t.item() == pytest.approx(term, rel=1e-6)
    g_term = torch.autograd.grad(-cfg.xi * t, params)
    g_q = torch.autograd.grad(q_bar(), params)
    den = abs(sma_now) + abs(sma_ref)
    for a, b in zip(g_term, g_q):
        torch.testing.assert_close(a, -cfg.xi / den * b, rtol=1e-5, atol=1e-7)
    dot = sum(float((a * b).sum()) for a, b in zip(g_term, g_q))
    assert dot < 0  # descending the loss term ascends Qbar
    before = q_bar().item()
    with torch.no_grad():
        for p, g in zip(params, g_term):
            p -= 1e-3 * g
    assert q_bar().item() > before


def test_legacy_sma_denominator_checkpoint_loads(tmp_path):
    agent, _ = _agent(WISMAQConfig(hidden=(16,), n_ensemble=1, window=3, sma_lag=2))
    assert agent.cfg.sma_form == "symmetric"  # the default
    for legacy in ("abs", "paper"):
        ck = agent.checkpoint()
        cfg = dict(ck["config"])
        cfg.pop("sma_form")
        cfg["sma_denominator"] = legacy
        ck["config"] = cfg
        ck.pop("sma_stats")  # older checkpoints have no counters either
        ag = WISMAQ.from_checkpoint(ck)
        assert ag.cfg.sma_form == legacy and ag.sma_stats["sma_on"] == 0
        assert WISMAQ.from_checkpoint(ck, {"sma_denominator": "abs"}).cfg.sma_form == "abs"
        assert WISMAQ.from_checkpoint(ck, {"sma_form": "symmetric"}).cfg.sma_form == "symmetric"
    assert WISMAQConfig.from_dict({"sma_denominator": "paper", "hidden": [8]}) == WISMAQConfig(sma_form="paper", hidden=(8,))
    with pytest.raises(ValueError):
        WISMAQConfig(sma_form="nope")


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
        a_ck = agent.actor((torch.as_tensor(policy_inputs(states), dtype=torch.float32) - torch.from_numpy(mean))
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


def test_seed_queue_fill_starts_full_with_distinct_offline_rows():
    agent, buf = _agent(WISMAQConfig(hidden=(16,), n_ensemble=2), n=3000)
    q = seed_queue(agent, buf)  # the reference's rule: 5 % of N, floor min_queue
    assert q.capacity == 2048 and len(q) == 150
    q = seed_queue(agent, buf, capacity=1000, fill=True)
    assert q.capacity == len(q) == 1000
    q = seed_queue(agent, buf, capacity=5000, fill=True)  # more room than data: all N, once each
    assert len(q) == buf.n == 3000
    assert torch.allclose(torch.sort(q.rew[:3000, 0]).values, torch.sort(buf.rew[:, 0]).values)
