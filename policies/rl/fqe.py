"""Fitted-Q evaluation (FQE): the value of a fixed policy estimated from logged transitions alone.

    Q_k+1 = argmin_Q  E_(s,a,r,s')~D [ (Q(s,a) - r - gamma (1 - done) Q_k(s', pi(s')))^2 ]
    V(pi) = E_s~D [ Q(s, pi(s)) ]

Used by the retrain gate to compare a candidate with the incumbent on the most recent held-out
week. Each of ``n_bootstrap`` runs fits Q on a resample of the transitions (with replacement) with
its own seed; the spread of the estimates is reported beside their mean.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass
from typing import Callable, Mapping

import numpy as np
import torch

from policies.rl.common import MLP, NORM_EPS, EnsembleMLP, make_adam, optimize, soft_update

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
    return fqe_values(data, {"policy": policy}, cfg, seed)["policy"]


def fqe_values(data: Mapping[str, np.ndarray], policies: Mapping[str, PolicyFn], cfg: FQEConfig = FQEConfig(),
               seed: int = 0) -> dict[str, dict]:
    """:func:`fqe_value` of several policies on the same data, every (policy, bootstrap run) Q
    fitted at once as one member of an :class:`EnsembleMLP` (one batched GEMM per layer instead of
    a small one per network: the gate's candidate and incumbent, 3 runs each, in about the time of
    one run). Each member is the network the one-at-a-time fit would train: the same initial
    weights (seeded by its run), the same resample and minibatches (run ``k``'s generator, shared by
    the policies as before), its own loss and Adam state (element-wise), so the estimates match it
    to float rounding."""
    obs = np.asarray(data["observations"], dtype=np.float32)
    nxt = np.asarray(data["next_observations"], dtype=np.float32)
    act = np.asarray(data["actions"], dtype=np.float32)
    rew = np.asarray(data["rewards"], dtype=np.float32)
    done = np.asarray(data["terminals"], dtype=np.float32)
    n = len(obs)
    if n == 0:
        raise ValueError("FQE needs at least one transition")
    names = list(policies)
    n_pol, runs = len(names), cfg.n_bootstrap
    members = n_pol * runs  # member p * runs + k: policy p, bootstrap run k
    pi_s = np.stack([np.asarray(policies[k](obs), dtype=np.float32) for k in names])
    pi_next = np.stack([np.asarray(policies[k](nxt), dtype=np.float32) for k in names])
    mean, std = obs.mean(0), obs.std(0) + NORM_EPS

    def t(x):
        return torch.from_numpy(np.ascontiguousarray(x))

    s_all, s2_all = t((obs - mean) / std), t((nxt - mean) / std)
    a_all, r_all, d_all = t(act), t(rew), t(done)
    pi_s_t, pi2_flat = t(pi_s), t(pi_next).reshape(n_pol * n, -1)
    in_dim = obs.shape[1] + act.shape[1]
    q = EnsembleMLP(in_dim, 1, cfg.hidden, n=members)
    gens, boots = [], []
    with torch.no_grad():
        for k in range(runs):
            torch.manual_seed(seed * 1000 + k)  # run k's initial weights, as the one-network fit drew them
            lins = [m for m in MLP(in_dim, 1, cfg.hidden).net if isinstance(m, torch.nn.Linear)]
            for p in range(n_pol):
                for w, b, lin in zip(q.weights, q.biases, lins):
                    w[p * runs + k].copy_(lin.weight.t())
                    b[p * runs + k, 0].copy_(lin.bias)
            g = torch.Generator().manual_seed(seed * 1000 + k)
            gens.append(g)
            boots.append(torch.randint(0, n, (n,), generator=g))
    q_target = copy.deepcopy(q)
    for prm in q_target.parameters():
        prm.requires_grad_(False)
    opt = make_adam(q.parameters(), cfg.lr)
    bs = min(cfg.batch_size, n)
    offset = (torch.arange(n_pol) * n).repeat_interleave(runs).unsqueeze(1)  # member -> its policy's rows
    for _ in range(cfg.steps):
        idx = torch.stack([boots[k][torch.randint(0, n, (bs,), generator=gens[k])] for k in range(runs)])
        idx = idx.repeat(n_pol, 1)  # (members, bs): member p * runs + k draws run k's minibatch
        s, a, r, d, s2 = s_all[idx], a_all[idx], r_all[idx], d_all[idx], s2_all[idx]
        a2 = pi2_flat[idx + offset]
        with torch.no_grad():
            y = r + cfg.gamma * (1.0 - d) * q_target(torch.cat([s2, a2], -1)).squeeze(-1)
        # the members' mean losses summed: each member's gradient is that of its own loss
        loss = (q(torch.cat([s, a], -1)).squeeze(-1) - y).pow(2).mean(1).sum()
        optimize(opt, loss)
        soft_update(q_target, q, cfg.tau)
    out = {}
    with torch.no_grad():
        for p, name in enumerate(names):
            x = torch.cat([s_all, pi_s_t[p]], 1)
            vals = [float(q.member(x, p * runs + k).mean()) for k in range(runs)]
            out[name] = {"mean": float(np.mean(vals)), "std": float(np.std(vals)), "values": vals}
    return out
