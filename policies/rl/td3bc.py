"""TD3+BC (Fujimoto & Gu 2021), dissertation ch. 4, eq. 4.1-4.2; hyper-parameters table B.9.

Critic: TD3's clipped double-Q with target policy smoothing (algorithm 3, lines "a~ <- ...",
"y <- ..."). Actor (every ``policy_freq`` steps): maximise lambda Q_1(s, pi(s)) - (pi(s) - a)^2
with lambda = alpha / mean|Q| (eq. 4.1, 4.2). States are normalized by the replay buffer.
"""

from __future__ import annotations

from contextlib import nullcontext
from dataclasses import asdict, dataclass

import torch
import torch.nn as nn
import torch.nn.functional as F

from policies.rl.algorithm import ActorCritic, with_target
from policies.rl.common import MLP, EnsembleMLP, make_adam, optimize


@dataclass(frozen=True)
class TD3BCConfig:
    actor_lr: float = 3e-4  # table B.9
    critic_lr: float = 3e-4  # table B.9
    batch_size: int = 256  # table B.9
    gamma: float = 0.99  # table B.9
    tau: float = 5e-3  # table B.9
    policy_noise: float = 0.2  # table B.9
    noise_clip: float = 0.5  # table B.9: (-0.5, 0.5)
    policy_freq: int = 2  # table B.9
    alpha: float = 2.5  # table B.9, TD3+BC alpha
    hidden: tuple[int, ...] = (256, 256)  # table B.9: 2 x 256 ReLU, actor and critic
    # Speed option (not in the dissertation; default "fp32"): "bf16-target" runs the no-grad target
    # under bfloat16 autocast, "bf16" all forward/backward passes (weights, Adam state and losses
    # stay float32). See BCQConfig.precision.
    precision: str = "fp32"

    def __post_init__(self):
        if self.precision not in ("fp32", "bf16-target", "bf16"):
            raise ValueError(f"precision must be fp32, bf16-target or bf16, got {self.precision!r}")

    def to_dict(self) -> dict:
        return asdict(self)


class TD3BC(ActorCritic):
    name = "td3bc"
    Config = TD3BCConfig
    actor_keys: tuple[str, ...] = ("actor_loss", "bc_lambda")

    def __init__(self, state_dim: int, action_dim: int, cfg: TD3BCConfig, generator: torch.Generator):
        self.cfg, self.g = cfg, generator
        self.state_dim, self.action_dim = state_dim, action_dim
        self.actor, self.actor_target = with_target(lambda: MLP(state_dim, action_dim, cfg.hidden, out_act="tanh"))
        # Q_theta1, Q_theta2 fused
        self.critic, self.critic_target = with_target(lambda: EnsembleMLP(state_dim + action_dim, 1, cfg.hidden, n=2))
        self.actor_opt = make_adam(self.actor.parameters(), cfg.actor_lr)
        self.critic_opt = make_adam(self.critic.parameters(), cfg.critic_lr)
        self.step = 0
        self._reset_actor_metrics()  # the actor's metrics repeat between its delayed updates

    def _autocast(self, enabled: bool):
        # a disabled torch.autocast still costs its enter/exit on every call: fp32 skips it
        return torch.autocast("cpu", dtype=torch.bfloat16) if enabled else nullcontext()

    @torch.no_grad()
    def compute_target(self, batch: dict[str, torch.Tensor], noise: torch.Tensor) -> torch.Tensor:
        c = self.cfg
        # a~ <- pi_phi'(s') + eps, eps ~ clip(N(0, sigma~), -c, c)
        eps = (noise * c.policy_noise).clamp(-c.noise_clip, c.noise_clip)
        with self._autocast(c.precision != "fp32"):
            next_a = (self.actor_target(batch["next_obs"]).float() + eps).clamp(-1.0, 1.0)
            # y <- r + gamma min_j Q_theta'_j(s', a~)
            q_next = self.critic_target(torch.cat([batch["next_obs"], next_a], -1)).min(0).values.float()
        return batch["rew"] + batch["not_done"] * c.gamma * q_next

    def actor_loss(self, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        s, a = batch["obs"], batch["act"]
        pi = self.actor(s)
        q = self.critic.member(torch.cat([s, pi], -1), 0, detach=True).float()  # Q_theta1(s, pi(s))
        lmbda = self.cfg.alpha / q.abs().mean().detach()  # eq. 4.2
        loss = -lmbda * q.mean() + F.mse_loss(pi.float(), a)  # eq. 4.1 (negated: minimised)
        return loss, {"bc_lambda": lmbda.detach()}

    def update(self, batch: dict[str, torch.Tensor], noise: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
        c = self.cfg
        s, a = batch["obs"], batch["act"]
        if noise is None:
            noise = torch.randn(a.shape, generator=self.g)
        self.step += 1
        # critics: theta_j <- argmin N^-1 sum (y - Q_theta_j(s, a))^2, both in one batched pass
        y = self.compute_target(batch, noise)
        with self._autocast(c.precision == "bf16"):
            q = self.critic(torch.cat([s, a], -1)).float()  # (2, B, 1)
        critic_loss = F.mse_loss(q, y.unsqueeze(0).expand_as(q), reduction="none").mean(dim=(1, 2)).sum()
        optimize(self.critic_opt, critic_loss)
        # delayed policy update (every d steps) and target networks
        if self.step % c.policy_freq == 0:
            with self._autocast(c.precision == "bf16"):
                loss, info = self.actor_loss(batch)
            self.actor_step(loss.float(), info, c.tau)  # and the target networks
        return {"critic_loss": critic_loss.detach(), "q_mean": q.detach().mean(), **self._last_actor}

    def export_policy(self, generator: torch.Generator | None = None) -> nn.Module:
        return self.actor  # deterministic: no draws to fix

    def export_scorer(self) -> nn.Module | None:
        return None  # train.py fits a separate (s, a) VAE: see bundle notes
