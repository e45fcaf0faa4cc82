"""BCM - Batch-Constrained Munchausen deep Q-learning (dissertation ch. 2, eq. 2.3; appendix A.1).

BCQ with the clipped Munchausen log-policy bonus added to the critic target:

    y_BCM = r + alpha_m * clip(tau_m * ln pi(a_t | s_t), l_0, 0) + gamma * max_{a_i}[...]     (2.3)
          = y_BCQ + alpha_m * clip(tau_m * ln pi(a_t | s_t), l_0, 0)

ln pi(a_t|s_t) for a continuous action space (the dissertation defines pi = softmax(Q / tau_m)
over actions, which only exists for a finite set):
  * the candidate set at s_t is C(s_t) = {a~_1 .. a~_n} U {a_t}: the n perturbed VAE samples
    a~_i = xi_phi'(s_t, D(s_t, z_i)) (the same generator + target perturbation net as eq. 2.2's
    max, z_i ~ clip(N(0, 1), -0.5, 0.5)) plus the buffer action a_t itself;
  * Q is the target critics' soft-clipped double-Q, lambda min_j Q'_j + (1 - lambda) max_j Q'_j
    ("the target Q after soft clipping in double Q-learning");
  * ln pi(a_t|s_t) = Q(s_t, a_t) / tau_m - logsumexp_{c in C(s_t)} Q(s_t, c) / tau_m  (<= 0).
Including a_t keeps pi(a_t|s_t) > 0, so the log is finite before the clip at l_0.

Defaults (table A.2): alpha_m 0.9, tau_m 0.03, l_0 = -1; everything else as BCQ.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from policies.rl.bcq import BCQ, BCQConfig


@dataclass(frozen=True)
class BCMConfig(BCQConfig):
    alpha_m: float = 0.9  # Munchausen scaling term, table A.2
    tau_m: float = 0.03  # entropy temperature, table A.2
    l0: float = -1.0  # clip value min., table A.2


class BCM(BCQ):
    name = "bcm"
    Config = BCMConfig

    def draw_noise(self, batch_size: int) -> dict[str, torch.Tensor]:
        noise = super().draw_noise(batch_size)
        noise["z_mun"] = self.vae.sample_z(batch_size * self.cfg.n_samples, self.g)  # candidates at s_t
        return noise

    @torch.no_grad()
    def log_pi(self, obs: torch.Tensor, act: torch.Tensor, z_mun: torch.Tensor) -> torch.Tensor:
        """ln pi(a_t|s_t), pi = softmax(Q / tau_m) over C(s_t) = perturbed VAE samples U {a_t} -> (B, 1)."""
        n, tau_m = self.cfg.n_samples, self.cfg.tau_m
        b = obs.shape[0]
        with self._target_precision():
            s_rep = obs.repeat_interleave(n, 0)
            cand = self.actor_target(s_rep, self.vae.decode(s_rep, z_mun))  # (B n, A)
            q_cand = self.soft_clipped_q(self.critic_target, s_rep, cand).to(obs.dtype).view(b, n)
            q_buf = self.soft_clipped_q(self.critic_target, obs, act).to(obs.dtype)  # (B, 1)
        logits = torch.cat([q_cand, q_buf], 1) / tau_m  # (B, n + 1)
        return q_buf / tau_m - torch.logsumexp(logits, 1, keepdim=True)

    @torch.no_grad()
    def munchausen_term(self, batch: dict[str, torch.Tensor], noise: dict[str, torch.Tensor]) -> torch.Tensor:
        """alpha_m * clip(tau_m * ln pi(a_t|s_t), l_0, 0)  (the red term of eq. 2.3) -> (B, 1)."""
        cfg = self.cfg
        lp = self.log_pi(batch["obs"], batch["act"], noise["z_mun"])
        return cfg.alpha_m * (cfg.tau_m * lp).clamp(cfg.l0, 0.0)

    @torch.no_grad()
    def compute_target(self, batch: dict[str, torch.Tensor], noise: dict[str, torch.Tensor]) -> torch.Tensor:
        # eq. 2.3 = eq. 2.2 + Munchausen term; computed as y_BCQ + m so the difference is exactly m
        # (up to the one float addition).
        return super().compute_target(batch, noise) + self.munchausen_term(batch, noise)
