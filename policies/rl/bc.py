"""BC - behaviour cloning with BCQ's conditional VAE (the dissertation's BC baseline, table B.12).

Training is the VAE step of BCQ alone (L_recon + 0.5 L_KL); the deterministic policy is the
decoder at the prior's mean, pi(s) = D(s, z = 0). The OOD score is the VAE's negative ELBO.

``policy="mlp"``: a deterministic MLP pi(s) fitted by mean squared error to the logged actions
(the plain BC of CORL / TD3+BC's paper); the OOD scorer is then a separate (s, a) VAE.
D(s, z = 0) is not the conditional mean or mode of the data's actions: the encoder sees a, so
whatever of a the state does not explain is carried by z, and z = 0 decodes a blend.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
import torch.nn as nn

import torch.nn.functional as F

from policies.rl.algorithm import AgentState
from policies.rl.common import MLP, VAE, MeanLatentDecoder, VAEScore, make_adam, optimize


@dataclass(frozen=True)
class BCConfig:
    batch_size: int = 100  # table B.12 (BCQ/BC)
    vae_lr: float = 1e-3  # BCQ code's VAE learning rate (Adam default)
    vae_hidden: tuple[int, ...] = (750, 750)  # table B.12
    latent_mult: int = 2  # latent = 2 |A|
    latent_clip: float = 0.5  # table B.12
    kl_weight: float = 0.5  # BCQ code
    policy: str = "vae"  # "vae": D(s, z=0) of BCQ's VAE (table B.12); "mlp": deterministic MLP, MSE
    mlp_hidden: tuple[int, ...] = (256, 256)  # policy="mlp": CORL's BC actor
    # policy="mlp": "mse" fits the conditional mean of the logged actions, "l1" their conditional
    # median. A rule's history with symmetric noise that the guard truncates where the rule sits
    # (the VAV minimum at the safe floor: 51 % of the logged residuals of a noisy rbc_min_airflow
    # history are exactly 0, the rest one-sided) has its median, not its mean, at the rule's action.
    mlp_loss: str = "mse"

    def to_dict(self) -> dict:
        return asdict(self)


class BC(AgentState):
    name = "bc"
    Config = BCConfig
    # The OOD threshold is calibrated on the policy's own actions at held-out states
    # (policies.rl.train): an imitation's actions are in the data's support by construction.
    ood_calibration = "policy"

    def __init__(self, state_dim: int, action_dim: int, cfg: BCConfig, generator: torch.Generator):
        if cfg.policy not in ("vae", "mlp"):
            raise ValueError(f"BC policy must be 'vae' or 'mlp', got {cfg.policy!r}")
        if cfg.mlp_loss not in ("mse", "l1"):
            raise ValueError(f"BC mlp_loss must be 'mse' or 'l1', got {cfg.mlp_loss!r}")
        self.cfg, self.g = cfg, generator
        self.step = 0
        if cfg.policy == "mlp":
            self.actor = MLP(state_dim, action_dim, cfg.mlp_hidden, out_act="tanh")
            self.opt = make_adam(self.actor.parameters(), cfg.vae_lr)
            return
        self.vae = VAE(state_dim, action_dim, cfg.latent_mult * action_dim, cfg.vae_hidden, cfg.latent_clip)
        self.opt = make_adam(self.vae.parameters(), cfg.vae_lr)

    def modules(self) -> dict[str, nn.Module]:
        return {"actor": self.actor} if self.cfg.policy == "mlp" else {"vae": self.vae}

    def optimizers(self) -> dict[str, torch.optim.Optimizer]:
        return {"opt": self.opt}

    def update(self, batch: dict[str, torch.Tensor], noise: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
        s, a = batch["obs"], batch["act"]
        if self.cfg.policy == "mlp":
            pred = self.actor(s)
            loss = F.mse_loss(pred, a) if self.cfg.mlp_loss == "mse" else F.l1_loss(pred, a)
            optimize(self.opt, loss)
            self.step += 1
            return {"bc_loss": loss.detach()}
        if noise is None:
            noise = torch.randn(s.shape[0], self.vae.latent_dim, generator=self.g)
        loss = self.vae.loss(s, a, noise, self.cfg.kl_weight)  # L_recon + lambda L_KL
        optimize(self.opt, loss)
        self.step += 1
        return {"vae_loss": loss.detach()}

    def export_policy(self, generator: torch.Generator | None = None) -> nn.Module:
        # deterministic either way: no draws to fix
        return self.actor if self.cfg.policy == "mlp" else MeanLatentDecoder(self.vae)

    def export_scorer(self) -> nn.Module | None:
        return None if self.cfg.policy == "mlp" else VAEScore(self.vae)
