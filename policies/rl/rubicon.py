"""RUBICON - rule-based-control-regularized TD3+BC (dissertation ch. 4, eq. 4.3-4.4, algorithm 3).

Critic exactly as TD3+BC. Actor (every ``policy_freq`` steps):

    pi = argmax_pi E_s [ lambda Q(s, pi(s)) - xi (pi(s) - pi_Qmax(s))^2 ]                 (4.3)
    pi_Qmax(s) = argmax over {pi_b, pi_rbc} of the mini-batch means
                 Qbar(s, pi_b(s)), Qbar(s, pi_rbc(s))                                       (4.4)

pi_b(s) is the buffer action, pi_rbc(s) the site's base rule (``base_rule``, a named rule of
policies.rbc.BASE_RULES: algorithm 4 with the site's airflow rule; precomputed on the raw states by
the replay buffer, clipped to [-1, 1]); Qbar is Q_theta1 averaged over the batch.
Offline (table B.9): alpha 2.5, xi = 1. Online (``online=True``): alpha 1, the regularization
target is pi_rbc and xi = 0 if Qbar(s, pi_b) >= Qbar(s, pi_rbc) else 1 (plain TD3 step or
RBC-regularized). ``rbc_chosen`` (1 when pi_rbc was the target) is logged per actor step.

``qmax_reduce = "state"`` (a variant, not the dissertation's; default ``"batch"``, eq. 4.4 as
written) takes the argmax of eq. 4.4 per state, Q_theta1(s, pi_b(s)) against Q_theta1(s, pi_rbc(s)),
instead of once per mini-batch. Why: a building's history mixes controllers (its own schedules,
operators, commissioning weeks of the rule) whose actions differ in the same kind of state; with
one target per batch the actor's squared error pulls it to the mean of those modes, e.g. a cooling
setpoint between the native 24 degC and the rule's 23.3 degC, and a VAV minimum between the native
minimum and the safe floor (issue #15: October on unseen weather, warm tdis 14 K.h/zone against
the rule's 0.1, at +5 % energy). ``rbc_chosen`` is then the share of states whose target was pi_rbc.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from policies.rl.td3bc import TD3BC, TD3BCConfig


@dataclass(frozen=True)
class RUBICONConfig(TD3BCConfig):
    alpha: float = 2.5  # table B.9: RUBICON offline alpha (online: 1)
    xi: float = 1.0  # table B.9: RUBICON offline xi
    online: bool = False  # table B.9's online variant (alpha forced to online_alpha)
    online_alpha: float = 1.0  # table B.9: RUBICON online alpha
    # pi_rbc of eq. 4.4: the rule the site falls back to (policies.rbc.BASE_RULES), recorded in the
    # bundle's hyper-parameters. The dissertation's pi_rbc is algorithm 4; the site's fallback here
    # keeps the VAV minimum at the safe floor.
    base_rule: str = "rbc_min_airflow"
    # eq. 4.4's argmax over mini-batch means ("batch", the dissertation) or per state ("state", see
    # the module docstring); offline only (refused with online=True)
    qmax_reduce: str = "batch"

    def __post_init__(self):
        super().__post_init__()
        if self.qmax_reduce not in ("batch", "state"):
            raise ValueError(f"qmax_reduce must be batch or state, got {self.qmax_reduce!r}")
        if self.online and self.qmax_reduce != "batch":
            raise ValueError("qmax_reduce='state' is an offline variant: the online step keeps eq. 4.4's batch switch")


class RUBICON(TD3BC):
    name = "rubicon"
    Config = RUBICONConfig
    needs_rbc = True  # eq. 4.4 needs pi_rbc(s) in every batch
    actor_keys = ("actor_loss", "bc_lambda", "rbc_chosen", "q_buffer", "q_rbc")

    def actor_loss(self, batch: dict[str, torch.Tensor]):
        c = self.cfg
        s, a_b, a_rbc = batch["obs"], batch["act"], batch["rbc"]
        with torch.no_grad():  # eq. 4.4: mean Q_theta1 over the mini-batch for both reference policies
            q_ref = self.critic.member(torch.cat([torch.cat([s, a_b], -1), torch.cat([s, a_rbc], -1)], 0), 0)
            q_ref = q_ref.float().view(2, -1)
            q_b, q_rbc = q_ref.mean(1)
            rbc_better = q_rbc > q_b  # 0-d bool tensor, no host sync
        pi = self.actor(s)
        q = self.critic.member(torch.cat([s, pi], -1), 0, detach=True).float()
        alpha = c.online_alpha if c.online else c.alpha
        lmbda = alpha / q.abs().mean().detach()  # eq. 4.2
        if c.online:
            target = a_rbc
            xi = rbc_better.to(q.dtype)  # 0 if Qbar(pi_b) >= Qbar(pi_rbc) else 1
        else:
            if c.qmax_reduce == "state":
                rbc_better = (q_ref[1] > q_ref[0]).unsqueeze(1)  # (B, 1): pi_Qmax per state
            target = torch.where(rbc_better, a_rbc, a_b)  # pi_Qmax(s), eq. 4.4
            xi = torch.as_tensor(c.xi, dtype=q.dtype)
        loss = -lmbda * q.mean() + xi * (pi.float() - target).pow(2).mean()  # eq. 4.3 (negated)
        return loss, {"bc_lambda": lmbda.detach(), "rbc_chosen": rbc_better.to(torch.float32).mean(),
                      "q_buffer": q_b, "q_rbc": q_rbc}
