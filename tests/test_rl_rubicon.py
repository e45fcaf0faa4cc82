"""RUBICON's regularization target (eq. 4.4): one choice per mini-batch (the dissertation), or per state."""

from __future__ import annotations

import pytest
import torch

from policies.features import INPUT_DIM as STATE_DIM
from policies.rl.common import set_seed
from policies.rl.rubicon import RUBICON, RUBICONConfig

torch.set_num_threads(1)


def _agent_with_known_q(qmax_reduce: str, b: int):
    """A RUBICON whose critic member is replaced by Q(s, a) = -|a - G[s_0]|^2: in the first half of the
    states the rule's action is the better one (G = a_rbc), in the second half the buffer's."""
    g = set_seed(0)
    agent = RUBICON(STATE_DIM, 3, RUBICONConfig(hidden=(32, 32), qmax_reduce=qmax_reduce), g)
    s = torch.randn(b, STATE_DIM, generator=g)
    s[:, 0] = torch.arange(b, dtype=s.dtype)  # s_0 indexes the state
    a_b = torch.rand(b, 3, generator=g) * 2 - 1
    a_rbc = torch.rand(b, 3, generator=g) * 2 - 1
    rbc_half = torch.arange(b) < b // 2
    best = torch.where(rbc_half.unsqueeze(1), a_rbc, a_b)

    def member(x, k=0, detach=False):
        idx = x[:, 0].round().long()
        return -(x[:, STATE_DIM:] - best[idx]).pow(2).sum(1, keepdim=True)

    agent.critic.member = member
    return agent, {"obs": s, "act": a_b, "rbc": a_rbc}, best, rbc_half


def _eq_4_3_loss(agent, batch, target):
    """-lambda Q(s, pi(s)) + (pi(s) - target)^2 over the batch, lambda = alpha / mean|Q| (eq. 4.2-4.3)."""
    pi = agent.actor(batch["obs"])
    q = agent.critic.member(torch.cat([batch["obs"], pi], -1))
    return -agent.cfg.alpha / q.abs().mean() * q.mean() + (pi - target).pow(2).mean()


def test_state_reduce_regularizes_each_state_toward_its_better_reference():
    agent, batch, best, rbc_half = _agent_with_known_q("state", 64)
    loss, info = agent.actor_loss(batch)
    torch.testing.assert_close(loss, _eq_4_3_loss(agent, batch, best))
    assert float(info["rbc_chosen"]) == pytest.approx(rbc_half.float().mean().item())


def test_batch_reduce_is_eq_4_4_one_reference_for_the_whole_batch():
    agent, batch, best, _ = _agent_with_known_q("batch", 64)
    loss, info = agent.actor_loss(batch)
    q_b = agent.critic.member(torch.cat([batch["obs"], batch["act"]], -1)).mean()
    q_rbc = agent.critic.member(torch.cat([batch["obs"], batch["rbc"]], -1)).mean()
    target = batch["rbc"] if q_rbc > q_b else batch["act"]
    torch.testing.assert_close(loss, _eq_4_3_loss(agent, batch, target))
    assert float(info["rbc_chosen"]) in (0.0, 1.0)


def test_unknown_reduce_is_refused():
    with pytest.raises(ValueError, match="qmax_reduce"):
        RUBICONConfig(qmax_reduce="mean")
    with pytest.raises(ValueError, match="offline"):
        RUBICONConfig(qmax_reduce="state", online=True)
