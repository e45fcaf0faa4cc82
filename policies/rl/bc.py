"""BC - behaviour cloning with BCQ's conditional VAE (the dissertation's BC baseline, table B.12).

Training is the VAE step of BCQ alone (L_recon + 0.5 L_KL); the deterministic policy is the
decoder at the prior's mean, pi(s) = D(s, z = 0). The OOD score is the VAE's negative ELBO.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
import torch.nn as nn

from policies.rl.algorithm import AgentState
from policies.rl.common import VAE, MeanLatentDecoder, VAEScore, make_adam, optimize


@dataclass(frozen=True)
class BCConfig:
    batch_size: int = 100  # table B.12 (BCQ/BC)
    vae_lr: float = 1e-3  # BCQ code's VAE learning rate (Adam default)
    vae_hidden: tuple[int, ...] = (750, 750)  # table B.12
    latent_mult: int = 2  # latent = 2 |A|
    latent_clip: float = 0.5  # table B.12
    kl_weight: float = 0.5  # BCQ code

    def to_dict(self) -> dict:
        return asdict(self)


class BC(AgentState):
    name = "bc"
    Config = BCConfig

    def __init__(self, state_dim: int, action_dim: int, cfg: BCConfig, generator: torch.Generator):
        self.cfg, self.g = cfg, generator
        self.vae = VAE(state_dim, action_dim, cfg.latent_mult * action_dim, cfg.vae_hidden, cfg.latent_clip)
        self.opt = make_adam(self.vae.parameters(), cfg.vae_lr)
        self.step = 0

    def modules(self) -> dict[str, nn.Module]:
        return {"vae": self.vae}

    def optimizers(self) -> dict[str, torch.optim.Optimizer]:
        return {"opt": self.opt}

    def update(self, batch: dict[str, torch.Tensor], noise: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
        s, a = batch["obs"], batch["act"]
        if noise is None:
            noise = torch.randn(s.shape[0], self.vae.latent_dim, generator=self.g)
        loss = self.vae.loss(s, a, noise, self.cfg.kl_weight)  # L_recon + lambda L_KL
        optimize(self.opt, loss)
        self.step += 1
        return {"vae_loss": loss.detach()}

    def export_policy(self, generator: torch.Generator | None = None) -> nn.Module:
        return MeanLatentDecoder(self.vae)  # deterministic: no draws to fix

    def export_scorer(self) -> nn.Module:
        return VAEScore(self.vae)
