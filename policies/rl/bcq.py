"""BCQ - Batch-Constrained deep Q-learning (Fujimoto et al. 2019), dissertation ch. 2, eq. 2.2.

Single file, top to bottom: hyper-parameters, networks, the update step, the exported policy.
Defaults: table A.2 (gamma 0.99, N = 100, tau 0.005, lambda 0.75, Phi 0.05) and table B.12
(critic lr 1e-3, actor lr 1e-4, critic/actor 400-300 ReLU, VAE 750-750, latent clip +-0.5);
latent size 2|A|, 10 sampled actions (target and selection) and VAE lr 1e-3 / KL weight 0.5 are
the author-provided implementation's values (appendix B.1), not in the tables.
"""

from __future__ import annotations

from contextlib import nullcontext
from dataclasses import asdict, dataclass

import torch
import torch.nn as nn
import torch.nn.functional as F

from policies.rl.algorithm import AgentState, with_target
from policies.rl.common import MLP, VAE, EnsembleMLP, VAEScore, make_adam, optimize, soft_update

# The no-grad target of eq. 2.2 runs B x n_samples rows through four networks; above this many rows
# it is evaluated in chunks of states (same values: every row is computed on its own).
TARGET_CHUNK_ROWS = 2048


@dataclass(frozen=True)
class BCQConfig:
    gamma: float = 0.99  # table A.2
    batch_size: int = 100  # table A.2 / B.12
    tau: float = 0.005  # table A.2
    lmbda: float = 0.75  # lambda, minimum weighting, table A.2
    phi: float = 0.05  # Phi, max perturbation, table A.2
    critic_lr: float = 1e-3  # table B.12
    actor_lr: float = 1e-4  # table B.12
    vae_lr: float = 1e-3  # BCQ code (Adam default)
    hidden: tuple[int, ...] = (400, 300)  # table B.12
    vae_hidden: tuple[int, ...] = (750, 750)  # table B.12
    latent_mult: int = 2  # latent = 2 |A|
    latent_clip: float = 0.5  # table B.12
    kl_weight: float = 0.5  # BCQ code
    n_samples: int = 10  # sampled actions at target computation
    n_select: int = 10  # sampled actions at action selection
    # Speed option (not in the dissertation; default "fp32"): "bf16-target" evaluates the no-grad
    # target of eq. 2.2 (n x B rows through decoder, perturbation net and both target critics,
    # ~2/3 of a step's FLOPs) under bfloat16 autocast (AMX / AVX512-BF16 matmuls on CPU, ~3
    # significant digits on y); "bf16" also autocasts the training forward/backward passes
    # (weights, optimizer state and losses stay float32).
    precision: str = "fp32"

    def __post_init__(self):
        if self.precision not in ("fp32", "bf16-target", "bf16"):
            raise ValueError(f"precision must be fp32, bf16-target or bf16, got {self.precision!r}")

    def to_dict(self) -> dict:
        return asdict(self)


class Perturbation(nn.Module):
    """xi_phi(s, a, Phi): a + Phi * tanh(f(s, a)), clipped to [-1, 1]."""

    def __init__(self, state_dim: int, action_dim: int, hidden: tuple[int, ...], phi: float):
        super().__init__()
        self.net = MLP(state_dim + action_dim, action_dim, hidden, out_act="tanh")
        self.phi = phi

    def forward(self, s: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        return (a + self.phi * self.net(torch.cat([s, a], -1))).clamp(-1.0, 1.0)


class BCQ(AgentState):
    name = "bcq"
    Config = BCQConfig

    def __init__(self, state_dim: int, action_dim: int, cfg: BCQConfig, generator: torch.Generator):
        self.cfg, self.g = cfg, generator
        self.state_dim, self.action_dim = state_dim, action_dim
        latent = cfg.latent_mult * action_dim
        self.vae = VAE(state_dim, action_dim, latent, cfg.vae_hidden, cfg.latent_clip)
        self.actor, self.actor_target = with_target(lambda: Perturbation(state_dim, action_dim, cfg.hidden, cfg.phi))
        # Q_theta1, Q_theta2 fused
        self.critic, self.critic_target = with_target(lambda: EnsembleMLP(state_dim + action_dim, 1, cfg.hidden, n=2))
        self.vae_opt = make_adam(self.vae.parameters(), cfg.vae_lr)
        self.actor_opt = make_adam(self.actor.parameters(), cfg.actor_lr)
        self.critic_opt = make_adam(self.critic.parameters(), cfg.critic_lr)
        self.step = 0

    # -- networks as a dict (determinism tests, checkpoints)
    def modules(self) -> dict[str, nn.Module]:
        return {"vae": self.vae, "actor": self.actor, "actor_target": self.actor_target,
                "critic": self.critic, "critic_target": self.critic_target}

    def optimizers(self) -> dict[str, torch.optim.Optimizer]:
        return {"vae_opt": self.vae_opt, "actor_opt": self.actor_opt, "critic_opt": self.critic_opt}

    # -- noise drawn up front so a test can fix it
    def draw_noise(self, batch_size: int) -> dict[str, torch.Tensor]:
        lat = self.vae.latent_dim
        return {"eps": torch.randn(batch_size, lat, generator=self.g),  # VAE reparameterisation
                "z_next": self.vae.sample_z(batch_size * self.cfg.n_samples, self.g),  # a ~ G(s') for eq. 2.2
                "z_cur": self.vae.sample_z(batch_size, self.g)}  # a ~ G(s) for the actor step

    @torch.no_grad()
    def soft_clipped_q(self, critic: EnsembleMLP, s: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        """lambda * min_j Q_j + (1 - lambda) * max_j Q_j  (the bracket of eq. 2.2) -> (B, 1)."""
        q = critic(torch.cat([s, a], -1))  # (2, B, 1), one batched matmul per layer
        return self.cfg.lmbda * q.min(0).values + (1.0 - self.cfg.lmbda) * q.max(0).values

    # a disabled torch.autocast still costs its enter/exit on every call: fp32 skips it
    def _target_precision(self):
        return torch.autocast("cpu", dtype=torch.bfloat16) if self.cfg.precision != "fp32" else nullcontext()

    def _train_precision(self):
        return torch.autocast("cpu", dtype=torch.bfloat16) if self.cfg.precision == "bf16" else nullcontext()

    @torch.no_grad()
    def next_value(self, next_obs: torch.Tensor, z_next: torch.Tensor) -> torch.Tensor:
        """max_{a_i} [lambda min_j Q'_j(s', a~_i) + (1-lambda) max_j Q'_j(s', a~_i)], a~_i = xi'(s', G(s'))."""
        n = self.cfg.n_samples
        per = max(1, TARGET_CHUNK_ROWS // n)  # states per chunk
        if next_obs.shape[0] > per:
            # B n rows in chunks whose activations stay in cache (d3rlpy's BCQ defaults: 10,000 rows
            # of 2 x 256 floats per layer otherwise); row-wise, so the values are the same bits
            return torch.cat([self.next_value(next_obs[i:i + per], z_next[i * n:(i + per) * n])
                              for i in range(0, next_obs.shape[0], per)])
        with self._target_precision():
            s_rep = next_obs.repeat_interleave(n, 0)  # (B n, S)
            a = self.actor_target(s_rep, self.vae.decode(s_rep, z_next))  # perturbed VAE samples
            v = self.soft_clipped_q(self.critic_target, s_rep, a)  # (B n, 1)
        return v.to(next_obs.dtype).view(-1, n).max(1, keepdim=True).values  # (B, 1)

    @torch.no_grad()
    def compute_target(self, batch: dict[str, torch.Tensor], noise: dict[str, torch.Tensor]) -> torch.Tensor:
        # eq. 2.2: y = r + gamma * max_{a_i}[...]  (not_done = 1 - terminal masks the bootstrap)
        return batch["rew"] + batch["not_done"] * self.cfg.gamma * self.next_value(batch["next_obs"], noise["z_next"])

    def update(self, batch: dict[str, torch.Tensor], noise: dict[str, torch.Tensor] | None = None) -> dict[str, torch.Tensor]:
        cfg = self.cfg
        s, a = batch["obs"], batch["act"]
        if noise is None:
            noise = self.draw_noise(s.shape[0])
        # 1) generative model G_omega: L_VAE = L_recon + lambda_KL L_KL
        with self._train_precision():
            vae_loss = self.vae.loss(s, a, noise["eps"], cfg.kl_weight).float()
        optimize(self.vae_opt, vae_loss)
        # 2) critics: both regress on the target y of eq. 2.2 (eq. 2.3 for BCM)
        y = self.compute_target(batch, noise)
        with self._train_precision():
            q = self.critic(torch.cat([s, a], -1)).float()  # (2, B, 1)
        critic_loss = F.mse_loss(q, y.unsqueeze(0).expand_as(q), reduction="none").mean(dim=(1, 2)).sum()
        optimize(self.critic_opt, critic_loss)
        # 3) perturbation model: phi <- argmax_phi sum Q_theta1(s, a + xi_phi(s, a, Phi)), a ~ G(s)
        with self._train_precision():
            with torch.no_grad():
                sampled = self.vae.decode(s, noise["z_cur"])
            perturbed = self.actor(s, sampled)
            actor_loss = -self.critic.member(torch.cat([s, perturbed], -1), 0, detach=True).float().mean()
        optimize(self.actor_opt, actor_loss)
        # 4) target networks: theta' <- tau theta + (1 - tau) theta'
        soft_update(self.critic_target, self.critic, cfg.tau)
        soft_update(self.actor_target, self.actor, cfg.tau)
        self.step += 1
        return {"critic_loss": critic_loss.detach(), "actor_loss": actor_loss.detach(),
                "vae_loss": vae_loss.detach(), "q_mean": q.detach().mean(), "target_mean": y.mean()}

    # -- deployment
    def export_policy(self, generator: torch.Generator | None = None) -> nn.Module:
        """Deterministic BCQ action selection: n_select fixed latent draws (stored in the module)."""
        z = self.vae.sample_z(self.cfg.n_select, generator if generator is not None else self.g)
        return BCQSelect(self.vae.decoder, self.actor, self.critic.export_member(0), z)

    def export_scorer(self) -> nn.Module:
        return VAEScore(self.vae)


class BCQSelect(nn.Module):
    """argmax_i Q_1(s, xi(s, D(s, z_i))) over fixed latent samples z_i (scriptable, deterministic)."""

    def __init__(self, decoder: nn.Module, actor: Perturbation, q1: nn.Module, z: torch.Tensor):
        super().__init__()
        self.decoder, self.actor_net, self.q1 = decoder, actor.net, q1
        self.phi = float(actor.phi)
        self.register_buffer("z", z.clone())

    def forward(self, s: torch.Tensor) -> torch.Tensor:
        b = s.shape[0]
        n = self.z.shape[0]
        s_rep = s.repeat_interleave(n, 0)
        z = self.z.repeat(b, 1)
        a = self.decoder(torch.cat([s_rep, z], -1))
        a = (a + self.phi * self.actor_net(torch.cat([s_rep, a], -1))).clamp(-1.0, 1.0)
        q = self.q1(torch.cat([s_rep, a], -1)).view(b, n)
        best = q.argmax(1)
        return a.view(b, n, -1)[torch.arange(b), best]
