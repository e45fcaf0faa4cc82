"""Fitted-Q evaluation (FQE): the value of a fixed policy estimated from logged transitions alone.

    Q_k+1 = argmin_Q  E_(s,a,r,s')~D [ (Q(s,a) - r - gamma (1 - done) Q_k(s', pi(s')))^2 ]
    V(pi) = E_s~D [ Q(s, pi(s)) ]

Used by the retrain gate to compare a candidate with the incumbent on the most recent held-out
week. Each of ``n_bootstrap`` runs fits Q on a resample of the transitions (with replacement) with
its own seed; the spread of the estimates is reported beside their mean.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Mapping

import numpy as np
import torch
import torch.nn.functional as F

from policies.rl.algorithm import with_target
from policies.rl.common import MLP, NORM_EPS, make_adam, optimize, soft_update

PolicyFn = Callable[[np.ndarray], np.ndarray]  # raw states (N, S) -> actions in [-1, 1] (N, A)


@dataclass(frozen=True)
class FQEConfig:
    hidden: tuple[int, ...] = (128, 128)
    lr: float = 3e-4
    gamma: float = 0.99
    tau: float = 0.005
    steps: int = 2000
    batch_size: int = 256
    n_bootstrap: int = 3


def fqe_value(data: Mapping[str, np.ndarray], policy: PolicyFn, cfg: FQEConfig = FQEConfig(), seed: int = 0) -> dict:
    """{"mean", "std", "values"}: the policy's estimated value per bootstrap run."""
    obs = np.asarray(data["observations"], dtype=np.float32)
    nxt = np.asarray(data["next_observations"], dtype=np.float32)
    act = np.asarray(data["actions"], dtype=np.float32)
    rew = np.asarray(data["rewards"], dtype=np.float32)
    done = np.asarray(data["terminals"], dtype=np.float32)
    n = len(obs)
    if n == 0:
        raise ValueError("FQE needs at least one transition")
    pi_s = np.asarray(policy(obs), dtype=np.float32)
    pi_next = np.asarray(policy(nxt), dtype=np.float32)
    mean, std = obs.mean(0), obs.std(0) + NORM_EPS

    def t(x):
        return torch.from_numpy(np.ascontiguousarray(x))

    s_all, s2_all = t((obs - mean) / std), t((nxt - mean) / std)
    a_all, r_all, d_all = t(act), t(rew), t(done)
    pi_s_t, pi2_all = t(pi_s), t(pi_next)
    values = []
    for k in range(cfg.n_bootstrap):
        g = torch.Generator().manual_seed(seed * 1000 + k)
        torch.manual_seed(seed * 1000 + k)
        boot = torch.randint(0, n, (n,), generator=g)
        q, q_target = with_target(lambda: MLP(obs.shape[1] + act.shape[1], 1, cfg.hidden))
        opt = make_adam(q.parameters(), cfg.lr)
        for _ in range(cfg.steps):
            idx = boot[torch.randint(0, n, (min(cfg.batch_size, n),), generator=g)]
            s, a, r, d, s2, a2 = s_all[idx], a_all[idx], r_all[idx], d_all[idx], s2_all[idx], pi2_all[idx]
            with torch.no_grad():
                y = r + cfg.gamma * (1.0 - d) * q_target(torch.cat([s2, a2], 1)).squeeze(1)
            optimize(opt, F.mse_loss(q(torch.cat([s, a], 1)).squeeze(1), y))
            soft_update(q_target, q, cfg.tau)
        with torch.no_grad():
            values.append(float(q(torch.cat([s_all, pi_s_t], 1)).mean()))
    return {"mean": float(np.mean(values)), "std": float(np.std(values)), "values": values}
