"""WISMAQ: offline-to-online fine-tuning by a Weighted Increased Simple Moving Average of Q
(dissertation ch. 5, eq. 5.1-5.4, algorithm 5; hyper-parameters from the public reference code,
HYDesmondLiu/WISMAQ: K = 10, xi = 7, psi = 0.5, SMA window 500, alpha 0.4 offline then 0 online,
5e4 offline steps, reduced buffer 5 % of the offline data).

Single file, CORL style. One agent class for both phases:

* offline: TD3+BC with K bootstrapped twin critics (eq. 5.1; the reference's parametrisation:
  lambda = 1 / mean|Q|, the BC term weighted by alpha = 0.4);
* online (:meth:`WISMAQ.go_online`): alpha -> 0, the ReLU-bounded SMA term weighted by xi is added
  to the actor loss (eq. 5.2-5.4), every batch holds the newest transition (combined experience
  replay, CER), transitions live in a bounded FIFO queue (:class:`QueueBuffer`, seeded with a 5 %
  sample of the offline data, the oldest transition leaves first).

The K x 2 critics are one :class:`EnsembleMLP` (2K members, one batched matmul per layer); head k
is members (2k, 2k+1) and gets its own bootstrap batch (the reference code's "different
combinations of the randomly sampled batches", algorithm 5) and, optionally, Bernoulli bootstrap
masks (``bootstrap_p < 1``, Osband et al. 2016) stored with each transition.

Sign note on eq. 5.2. The text reads it for positive Q ("when Q_SMA^t is larger than psi Q_SMA^{t-d},
this term is activated"); our rewards are costs (<= 0), so Q < 0. Literally, the denominator Q_SMA^t + Q_SMA^{t-d} is then negative and the active term pushes Q
*down*; dividing by |Q_SMA^t| + |Q_SMA^{t-d}| ("abs") fixes that sign but leaves the numerator
Q_SMA^t - psi Q_SMA^{t-d} < 0 unless Q rose by half, so the term almost never switches on. The
default ``sma_form="symmetric"`` uses the numerator (Q_SMA^t - Q_SMA^{t-d}) + (1 - psi)|Q_SMA^{t-d}|
over |Q_SMA^t| + |Q_SMA^{t-d}|: identical to eq. 5.2 when both SMAs are positive, and for any sign
active unless the SMA fell by more than (1 - psi) of its magnitude - the paper's intent (nearly
always on, pushing the Q SMA up against its past). Its value is capped at 1 (the dissertation's
L_WISMAQ in [0, 1]; reachable only after a large rise of a negative SMA or a sign change), the
gradient kept. ``sma_form="abs"`` and ``"paper"`` (literal) stay selectable; checkpoints with the old
``sma_denominator`` key load as that form.

Gradient of the SMA term: as in the reference code, the value of the term uses the SMA (a number
from past batches), its gradient flows through the current batch's mean Q (a straight-through
estimator: Q_SMA^t + (Qbar - stopgrad(Qbar))). So with alpha_online = 0 the active term's gradient
is parallel to the -lambda Qbar term's (same batch, same head): it scales the actor gradient by
1 + xi mean|Q| / den (about 1 + xi / 2 for a steady SMA). Adam normalizes a steady scale away; what
is left is a larger actor step while Adam's second moment catches up, i.e. just after the term
switches on - at the switch, since the SMA history carries over from the offline phase.

Bundles: :func:`save_wismaq_bundle` writes a normal policy bundle (TorchScript actor and OOD scorer
via :func:`policies.rl.bundle.save_bundle`) plus ``warmstart.pt`` (actor, critics, targets, both
optimizers, SMA history, config, normalization, the online buffer's contents) listed and
checksummed in the manifest, so an online fine-tune can continue from a bundle
(:func:`load_checkpoint`).
"""

from __future__ import annotations

import io
import math
from collections import deque
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any, Mapping

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from policies.rl.algorithm import ActorCritic, with_target
from policies.rl.common import MLP, NORM_EPS, EnsembleMLP, ReplayBuffer, make_adam, optimize

CHECKPOINT_FILE = "warmstart.pt"
CHECKPOINT_FORMAT = "regula-wismaq-warmstart/1"
SMA_FORMS = ("symmetric", "abs", "paper")


@dataclass(frozen=True)
class WISMAQConfig:
    actor_lr: float = 3e-4  # reference code
    critic_lr: float = 3e-4  # reference code
    batch_size: int = 256  # reference --batch_size
    gamma: float = 0.99  # reference --discount
    tau: float = 5e-3  # reference --tau
    policy_noise: float = 0.2  # reference --policy_noise (x max_action = 1)
    noise_clip: float = 0.5  # reference --noise_clip
    policy_freq: int = 2  # reference --policy_freq
    alpha: float = 0.4  # reference --alpha: BC weight offline
    alpha_online: float = 0.0  # reference --alpha_finetune: BC weight online
    xi: float = 7.0  # reference --xi: weight of L_WISMAQ (eq. 5.4)
    psi: float = 0.5  # reference self.psi: weight of the reference SMA (eq. 5.2)
    window: int = 500  # reference --window_size: w of eq. 5.3
    sma_lag: int = 499  # d of eq. 5.2 in policy updates; the reference uses SMA[-1] vs SMA[-w]: d = w - 1
    n_ensemble: int = 10  # reference --no_ensemble: K
    hidden: tuple[int, ...] = (256, 256)  # reference: 2 x 256 ReLU, actor and critic
    offline_steps: int = 50_000  # reference --max_timesteps_offline
    expl_noise: float = 0.1  # reference --expl_noise: online Gaussian exploration std
    reduced_scale: float = 0.05  # reference --reduced_scale: online queue = 5 % of the offline data
    min_queue: int = 2_048  # floor on the queue size (tiny offline sets); not in the reference
    bootstrap_p: float = 1.0  # mask probability per (transition, head); 1.0 = reference (batches only)
    cer: bool = True  # combined experience replay online
    sma_term: bool = True  # L_WISMAQ online (False + cer False + K = 1 -> TD3+BC-FT)
    sma_offline: bool = False  # the reference also applies the term offline ("ISMAQ"); the issue: online only
    sma_form: str = "symmetric"  # eq. 5.2 for costs: "symmetric" | "abs" | "paper" (literal); module doc

    def __post_init__(self):
        if self.n_ensemble < 1 or self.window < 1 or self.sma_lag < 1:
            raise ValueError("n_ensemble, window and sma_lag must be >= 1")
        if self.sma_form not in SMA_FORMS:
            raise ValueError(f"sma_form must be one of {SMA_FORMS}")
        if not 0.0 < self.bootstrap_p <= 1.0:
            raise ValueError("bootstrap_p must be in (0, 1]")

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "WISMAQConfig":
        """A config from a dict (lists -> tuples); the legacy ``sma_denominator`` key ("abs" | "paper",
        checkpoints before ``sma_form``) maps to ``sma_form``."""
        return cls(**upgrade_config_dict(d))


def upgrade_config_dict(d: Mapping[str, Any]) -> dict:
    """Legacy keys -> current ones (``sma_denominator`` -> ``sma_form``), lists -> tuples."""
    out = {k: (tuple(v) if isinstance(v, list) else v) for k, v in d.items()}
    if "sma_denominator" in out:
        legacy = out.pop("sma_denominator")
        out.setdefault("sma_form", legacy)
    return out


def td3bc_ft_config(**overrides) -> WISMAQConfig:
    """TD3+BC-FT of the dissertation: TD3+BC pre-trained, then TD3 online (alpha = 0), no SMA term,
    no CER, one twin critic."""
    return WISMAQConfig(**{"n_ensemble": 1, "sma_term": False, "cer": False, **overrides})


# ----------------------------------------------------------------------------------- eq. 5.2 / 5.3


def sma_term_value(sma_now: float, sma_ref: float, psi: float, form: str = "symmetric") -> float:
    """The value of L_WISMAQ (eq. 5.2) from the two SMAs, before the ReLU (``form``: module doc)."""
    if form == "paper":  # (Q_SMA^t - psi Q_SMA^{t-d}) / (Q_SMA^t + Q_SMA^{t-d})
        num, den = sma_now - psi * sma_ref, sma_now + sma_ref
    elif form == "abs":  # (Q_SMA^t - psi Q_SMA^{t-d}) / (|Q_SMA^t| + |Q_SMA^{t-d}|)
        num, den = sma_now - psi * sma_ref, abs(sma_now) + abs(sma_ref)
    elif form == "symmetric":  # ((Q_SMA^t - Q_SMA^{t-d}) + (1 - psi)|Q_SMA^{t-d}|) / (|Q_SMA^t| + |Q_SMA^{t-d}|)
        num, den = (sma_now - sma_ref) + (1.0 - psi) * abs(sma_ref), abs(sma_now) + abs(sma_ref)
    else:
        raise ValueError(f"sma_form must be one of {SMA_FORMS}")
    return num / _safe_den(den)


def _safe_den(den: float) -> float:
    return den if abs(den) > 1e-8 else math.copysign(1e-8, den if den != 0 else 1.0)


def wismaq_term(q_bar: torch.Tensor, sma_now: float, sma_ref: float, psi: float,
                form: str = "symmetric") -> torch.Tensor:
    """L_WISMAQ = ReLU(num / den)   (eq. 5.2; num, den per ``form``, see :func:`sma_term_value`)

    Value from the SMAs; gradient through ``q_bar`` (this batch's mean Q, straight-through: Q_SMA^t
    is replaced by Q_SMA^t + (Qbar - stopgrad(Qbar)), so d/dQbar = 1 / den while active). "symmetric"
    caps the value at 1 (the gradient stays 1 / den)."""
    if form not in SMA_FORMS:
        raise ValueError(f"sma_form must be one of {SMA_FORMS}")
    v = sma_term_value(sma_now, sma_ref, psi, form)
    if form == "paper":
        den = _safe_den(sma_now + sma_ref)
    else:
        den = _safe_den(abs(sma_now) + abs(sma_ref))
    if not v > 0.0:  # ReLU off: no value, no gradient
        return (q_bar - q_bar.detach()) * 0.0
    if form == "symmetric":
        v = min(v, 1.0)
    return (q_bar - q_bar.detach()) / den + v


class SMATracker:
    """The history of batch-mean Q values (one per policy update) and its two SMAs (eq. 5.3)."""

    def __init__(self, window: int, lag: int):
        self.window, self.lag = window, lag
        self.hist: deque[float] = deque(maxlen=window + lag)

    def push(self, q_mean: float) -> None:
        self.hist.append(float(q_mean))

    @property
    def ready(self) -> bool:
        return len(self.hist) == self.window + self.lag

    def smas(self) -> tuple[float, float]:
        """(Q_SMA^t, Q_SMA^{t-d}): the mean of the last w values and of the w values d updates earlier."""
        h = np.fromiter(self.hist, dtype=np.float64)
        return float(h[-self.window:].mean()), float(h[: self.window].mean())


# ----------------------------------------------------------------------------------- queue buffer


class QueueBuffer:
    """Bounded FIFO replay (normalized states): ``add`` overwrites the oldest transition once full.

    ``sample(B, K, cer)`` -> per-head batches (K, B, .); with ``cer`` the last row of every head's
    batch is the newest transition. Each transition carries a K-vector of bootstrap masks.
    """

    def __init__(self, capacity: int, state_dim: int, action_dim: int, n_heads: int, generator: torch.Generator,
                 bootstrap_p: float = 1.0):
        self.capacity, self.g, self.p, self.k = int(capacity), generator, bootstrap_p, n_heads
        self.obs = torch.zeros(self.capacity, state_dim)
        self.next_obs = torch.zeros(self.capacity, state_dim)
        self.act = torch.zeros(self.capacity, action_dim)
        self.rew = torch.zeros(self.capacity, 1)
        self.not_done = torch.zeros(self.capacity, 1)
        self.mask = torch.ones(self.capacity, n_heads)
        self.ptr = 0  # next slot to write = the oldest transition once full
        self.size = 0
        self.added = 0

    def __len__(self) -> int:
        return self.size

    @property
    def newest(self) -> int:
        return (self.ptr - 1) % self.capacity

    def add_batch(self, obs, act, rew, next_obs, not_done) -> None:
        obs, act = torch.as_tensor(obs, dtype=torch.float32), torch.as_tensor(act, dtype=torch.float32)
        rew = torch.as_tensor(rew, dtype=torch.float32).reshape(-1, 1)
        next_obs = torch.as_tensor(next_obs, dtype=torch.float32)
        not_done = torch.as_tensor(not_done, dtype=torch.float32).reshape(-1, 1)
        n = obs.shape[0]
        if n > self.capacity:  # only the newest capacity rows can stay
            obs, act, rew, next_obs, not_done = (x[-self.capacity:] for x in (obs, act, rew, next_obs, not_done))
            n = self.capacity
        idx = (self.ptr + torch.arange(n)) % self.capacity
        self.obs[idx], self.act[idx], self.rew[idx] = obs, act.clamp(-1, 1), rew
        self.next_obs[idx], self.not_done[idx] = next_obs, not_done
        if self.p < 1.0:
            self.mask[idx] = (torch.rand(n, self.k, generator=self.g) < self.p).float()
        self.ptr = int((self.ptr + n) % self.capacity)
        self.size = min(self.size + n, self.capacity)
        self.added += n

    def sample(self, batch_size: int, n_heads: int = 1, cer: bool = False) -> dict[str, torch.Tensor]:
        idx = torch.randint(self.size, (n_heads, batch_size), generator=self.g)
        if cer:
            idx[:, -1] = self.newest  # CER: t in B (algorithm 5)
        b = {"obs": self.obs[idx], "act": self.act[idx], "rew": self.rew[idx], "next_obs": self.next_obs[idx],
             "not_done": self.not_done[idx]}
        heads = torch.arange(n_heads).unsqueeze(1).expand_as(idx) % self.k
        m = self.mask[idx, heads].unsqueeze(-1)
        if cer:
            m[:, -1] = 1.0  # the newest transition always counts
        b["mask"] = m
        b["idx"] = idx
        return b

    def state_dict(self) -> dict:
        return {k: getattr(self, k) for k in ("obs", "next_obs", "act", "rew", "not_done", "mask")} | {
            "ptr": self.ptr, "size": self.size, "added": self.added, "capacity": self.capacity}

    def load_state_dict(self, d: Mapping[str, Any]) -> None:
        for k in ("obs", "next_obs", "act", "rew", "not_done", "mask"):
            setattr(self, k, d[k].clone())
        self.ptr, self.size, self.added, self.capacity = int(d["ptr"]), int(d["size"]), int(d["added"]), int(d["capacity"])


# ----------------------------------------------------------------------------------- agent


class WISMAQ(ActorCritic):
    name = "wismaq"
    Config = WISMAQConfig
    actor_keys: tuple[str, ...] = ("actor_loss", "bc_lambda", "wismaq_term", "q_sma", "q_sma_ref")

    def __init__(self, state_dim: int, action_dim: int, cfg: WISMAQConfig, generator: torch.Generator):
        self.cfg, self.g = cfg, generator
        self.state_dim, self.action_dim = state_dim, action_dim
        k2 = 2 * cfg.n_ensemble
        self.actor, self.actor_target = with_target(lambda: MLP(state_dim, action_dim, cfg.hidden, out_act="tanh"))
        # {Q_{i,theta1}, Q_{i,theta2}}_{i=1..K} as 2K members: head i = members (2i, 2i+1)
        self.critic, self.critic_target = with_target(lambda: EnsembleMLP(state_dim + action_dim, 1, cfg.hidden, n=k2))
        self.actor_opt = make_adam(self.actor.parameters(), cfg.actor_lr)
        self.critic_opt = make_adam(self.critic.parameters(), cfg.critic_lr)
        self.step = 0
        self.online = False
        self.alpha = cfg.alpha
        self.sma = SMATracker(cfg.window, cfg.sma_lag)
        # online policy updates; of them, those with the SMA history full (w + d) and with L_WISMAQ > 0
        self.sma_stats = {"policy_updates_online": 0, "sma_ready": 0, "sma_on": 0, "sma_term_sum": 0.0}
        self._reset_actor_metrics()

    # -- phases
    def go_online(self) -> None:
        """Algorithm 5's start: alpha -> alpha_online; the SMA term (if enabled) and CER switch on."""
        self.online = True
        self.alpha = self.cfg.alpha_online

    @property
    def sma_active(self) -> bool:
        return self.cfg.sma_term and (self.online or self.cfg.sma_offline)

    def counters(self) -> dict[str, Any]:
        return {**super().counters(), "online": self.online, "alpha": self.alpha, "sma_hist": list(self.sma.hist),
                "sma_stats": dict(self.sma_stats)}

    def load_counters(self, counters: Mapping[str, Any]) -> None:
        super().load_counters(counters)
        self.online, self.alpha = bool(counters["online"]), float(counters["alpha"])
        self.sma = SMATracker(self.cfg.window, self.cfg.sma_lag)
        for v in counters["sma_hist"]:
            self.sma.push(v)
        self.sma_stats.update(counters.get("sma_stats") or {})

    # -- one update, algorithm 5 top to bottom
    def _heads(self, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """(B, .) -> (K, B, .) shared batch, or (K, B, .) per-head bootstrap batches as given."""
        K = self.cfg.n_ensemble
        out = {}
        for key in ("obs", "act", "rew", "next_obs", "not_done"):
            x = batch[key]
            out[key] = x.unsqueeze(0).expand(K, *x.shape) if x.dim() == 2 else x
        m = batch.get("mask")
        out["mask"] = torch.ones_like(out["rew"]) if m is None else (m.unsqueeze(0).expand_as(out["rew"]) if m.dim() == 2 else m)
        return out

    def update(self, batch: dict[str, torch.Tensor], actor_batch: dict[str, torch.Tensor] | None = None,
               noise: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
        """``batch``: (B, .) tensors shared by the K heads, or (K, B, .) per-head (bootstrap) batches
        with an optional ``mask`` (K, B, 1). ``actor_batch`` (B, .): the policy update's own sample
        (default: head 0's batch)."""
        c, K = self.cfg, self.cfg.n_ensemble
        hb = self._heads(batch)
        s, a, r, s2, nd, m = hb["obs"], hb["act"], hb["rew"], hb["next_obs"], hb["not_done"], hb["mask"]
        B = s.shape[1]
        if noise is None:
            noise = torch.randn(a.shape, generator=self.g)
        self.step += 1
        with torch.no_grad():
            # a~ <- pi_phi'(s') + eps, eps ~ clip(N(0, sigma~), -c, c)                          (alg. 5)
            eps = (noise * c.policy_noise).clamp(-c.noise_clip, c.noise_clip)
            next_a = (self.actor_target(s2.reshape(K * B, -1)).reshape(K, B, -1) + eps).clamp(-1.0, 1.0)
            # y_i <- r + gamma min_{j=1,2} Q_{theta'_{i,j}}(s', a~), each head i on its own batch   (alg. 5)
            x2 = torch.cat([s2, next_a], -1).repeat_interleave(2, dim=0)  # (2K, B, .)
            q_next = self.critic_target(x2).view(K, 2, B, 1).min(1).values
            y = r + nd * c.gamma * q_next  # (K, B, 1)
        # theta_{i,j} <- argmin N^-1 sum m (y - Q_{theta_{i,j}}(s, a))^2  (bootstrap masks m)     (alg. 5)
        x = torch.cat([s, a], -1).repeat_interleave(2, dim=0)
        q = self.critic(x).view(K, 2, B, 1)
        w = m.unsqueeze(1)  # (K, 1, B, 1)
        se = (q - y.unsqueeze(1)).pow(2) * w
        critic_loss = (se.sum(dim=(2, 3)) / w.sum(dim=(2, 3)).clamp_min(1.0)).sum()
        optimize(self.critic_opt, critic_loss)

        if self.step % c.policy_freq == 0:  # delayed policy update
            ab = actor_batch if actor_batch is not None else {k: v[0] for k, v in hb.items()}
            loss, info = self.actor_loss(ab)
            # then theta'_{i,j} <- tau theta_{i,j} + (1 - tau) theta'_{i,j};  phi' <- tau phi + (1 - tau) phi'
            self.actor_step(loss, info, c.tau)
            if self.online:
                self._count_sma(info["wismaq_term"])
        out = {"critic_loss": critic_loss.detach() / K, "q_mean": q.detach().mean(), **self._last_actor}
        if self.online:  # cumulative counts (exact share of online updates with the term active)
            out.update({f"n_{k}": torch.tensor(float(v)) for k, v in self.sma_stats.items()})
        return out

    def _count_sma(self, term: torch.Tensor) -> None:
        st = self.sma_stats
        st["policy_updates_online"] += 1
        t = float(term)
        if math.isfinite(t):
            st["sma_ready"] += 1
            if t > 0.0:
                st["sma_on"] += 1
                st["sma_term_sum"] += t

    def actor_loss(self, batch: dict[str, torch.Tensor], head: int | None = None):
        """Eq. 5.4 (negated, minimised): -lambda Qbar + alpha (pi(s) - a)^2 - xi L_WISMAQ."""
        c = self.cfg
        s, a = batch["obs"], batch["act"]
        pi = self.actor(s)
        # bootstrapped ensemble-Q: one head drawn at random per policy update (section 5.4.3)
        k = int(torch.randint(c.n_ensemble, (1,), generator=self.g)) if head is None else head
        sa = torch.cat([s, pi], -1)
        q = 0.5 * (self.critic.member(sa, 2 * k, detach=True) + self.critic.member(sa, 2 * k + 1, detach=True))
        lmbda = 1.0 / q.abs().mean().detach().clamp_min(1e-8)  # eq. 5.1 lambda (reference: 1 / mean|Q|)
        q_bar = q.mean()
        loss = -lmbda * q_bar + self.alpha * F.mse_loss(pi, a)  # eq. 5.1
        info = {"bc_lambda": lmbda.detach()}
        nan = torch.tensor(float("nan"))
        info.update(wismaq_term=nan, q_sma=nan, q_sma_ref=nan)
        if c.sma_term:
            self.sma.push(float(q_bar.detach()))  # Qbar_{B_i} of this batch (eq. 5.3's terms)
            if self.sma_active and self.sma.ready:
                sma_now, sma_ref = self.sma.smas()  # eq. 5.3 at t and t - d
                term = wismaq_term(q_bar, sma_now, sma_ref, c.psi, c.sma_form)  # eq. 5.2
                loss = loss - c.xi * term  # eq. 5.4: + xi L_WISMAQ inside the argmax
                info.update(wismaq_term=term.detach(), q_sma=torch.tensor(sma_now), q_sma_ref=torch.tensor(sma_ref))
        return loss, info

    # -- acting / export
    def export_policy(self, generator: torch.Generator | None = None) -> nn.Module:
        return self.actor  # deterministic: no draws to fix

    def export_scorer(self) -> nn.Module | None:
        return None  # train.py / save_wismaq_bundle fit a separate (s, a) VAE

    def make_queue(self, capacity: int) -> QueueBuffer:
        return QueueBuffer(capacity, self.state_dim, self.action_dim, self.cfg.n_ensemble, self.g, self.cfg.bootstrap_p)

    # -- warm-start checkpoint
    def checkpoint(self) -> dict:
        """:meth:`state_dict` in the warm-start file's flat layout (``CHECKPOINT_FORMAT``)."""
        st = self.state_dict()
        c = st["counters"]
        return {"format": CHECKPOINT_FORMAT, "config": self.cfg.to_dict(), "state_dim": self.state_dim,
                "action_dim": self.action_dim, "modules": st["modules"],
                "actor_opt": st["optimizers"]["actor_opt"], "critic_opt": st["optimizers"]["critic_opt"],
                **{k: c[k] for k in ("step", "online", "alpha", "sma_hist", "sma_stats")}, "generator": st["generator"]}

    @classmethod
    def from_checkpoint(cls, ck: Mapping[str, Any], overrides: Mapping[str, Any] | None = None) -> "WISMAQ":
        if ck.get("format") != CHECKPOINT_FORMAT:
            raise ValueError(f"not a WISMAQ warm-start checkpoint (format {ck.get('format')!r})")
        cfg = WISMAQConfig.from_dict(ck["config"])  # accepts the legacy sma_denominator key
        if overrides:
            cfg = replace(cfg, **upgrade_config_dict(overrides))
        agent = cls(int(ck["state_dim"]), int(ck["action_dim"]), cfg, torch.Generator().manual_seed(0))
        agent.load_state_dict({
            "modules": ck["modules"], "optimizers": {"actor_opt": ck["actor_opt"], "critic_opt": ck["critic_opt"]},
            "counters": {"step": ck["step"], "online": ck["online"], "alpha": ck["alpha"], "sma_hist": ck["sma_hist"],
                         "sma_stats": ck.get("sma_stats")},
            "generator": ck["generator"]})
        return agent


def pretrain_offline(agent: WISMAQ, buf: ReplayBuffer, steps: int | None = None, progress=None,
                     log_every: int = 500) -> list[dict[str, float]]:
    """The offline phase: ``steps`` (default cfg.offline_steps) TD3+BC updates, each head on its own
    bootstrap batch from the offline data. Returns logged metric rows."""
    c = agent.cfg
    steps = c.offline_steps if steps is None else int(steps)
    K, B = c.n_ensemble, c.batch_size
    rows, pending = [], []
    for step in range(1, steps + 1):
        b = buf.sample(K * B)
        batch = {k: v.view(K, B, -1) for k, v in b.items() if k in ("obs", "act", "rew", "next_obs", "not_done")}
        ab = buf.sample(B)
        pending.append(agent.update(batch, actor_batch=ab))
        if step % log_every == 0 or step == steps:
            row = {"step": float(step)}
            for key in pending[0]:
                v = torch.stack([p[key] for p in pending]).float()
                row[key] = float(v.nanmean()) if torch.isfinite(v).any() else math.nan
            rows.append(row)
            pending.clear()
            if progress is not None:
                progress(step, row)
    return rows


def seed_queue(agent: WISMAQ, buf: ReplayBuffer, capacity: int | None = None, fill: bool = False) -> QueueBuffer:
    """The online queue: capacity = max(reduced_scale x N, min_queue) and filled with a random
    ``reduced_scale`` sample of the offline data (the reference's ``downsample``). ``fill``: seed
    min(capacity, N) distinct offline transitions instead (a given ``capacity`` starts full, as the
    reference's queue does)."""
    c = agent.cfg
    n_seed = max(1, int(buf.n * c.reduced_scale))
    cap = capacity if capacity is not None else max(n_seed, c.min_queue)
    q = agent.make_queue(cap)
    if fill:
        idx = torch.randperm(buf.n, generator=agent.g)[:min(cap, buf.n)]
        q.add_batch(buf.obs[idx], buf.act[idx], buf.rew[idx], buf.next_obs[idx], buf.not_done[idx])
        return q
    idx = torch.randint(buf.n, (min(n_seed, cap),), generator=agent.g)
    q.add_batch(buf.obs[idx], buf.act[idx], buf.rew[idx], buf.next_obs[idx], buf.not_done[idx])
    return q


# ----------------------------------------------------------------------------------- bundles


def save_wismaq_bundle(out_dir: str | Path, agent: WISMAQ, mean: np.ndarray, std: np.ndarray, *,
                       scorer: nn.Module, ood_threshold: float, ood_info: dict, data: dict, training: dict,
                       queue: QueueBuffer | None = None, extra_files: tuple[str, ...] = (),
                       algorithm: str = "wismaq", parity_states: np.ndarray | None = None) -> Path:
    """A normal policy bundle plus ``warmstart.pt`` (checksummed in the manifest)."""
    from policies.rl import bundle as bundle_mod

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    ck = agent.checkpoint()
    ck["normalization"] = {"mean": torch.as_tensor(np.asarray(mean, np.float32)),
                           "std": torch.as_tensor(np.asarray(std, np.float32))}
    ck["queue"] = queue.state_dict() if queue is not None else None
    torch.save(ck, out / CHECKPOINT_FILE)
    return bundle_mod.save_bundle(
        out, algorithm=algorithm, policy=agent.export_policy(), scorer=scorer, mean=mean, std=std,
        ood_threshold=ood_threshold, ood_info=ood_info,
        hyperparameters={**agent.cfg.to_dict(), "norm_eps": NORM_EPS, "phase": "online" if agent.online else "offline"},
        data=data, training=training, extra_files=(CHECKPOINT_FILE, *extra_files), parity_states=parity_states)


def load_checkpoint(path: str | Path, overrides: Mapping[str, Any] | None = None
                    ) -> tuple[WISMAQ, np.ndarray, np.ndarray, QueueBuffer | None]:
    """(agent, mean, std, queue or None) from a bundle directory (verified) or a ``warmstart.pt``."""
    p = Path(path)
    if p.is_dir():
        from policies.rl.bundle import load_bundle

        b = load_bundle(p)  # checks every checksum, warmstart.pt included
        if CHECKPOINT_FILE not in b.manifest["files"]:
            raise ValueError(f"bundle {p} has no {CHECKPOINT_FILE} (not a WISMAQ bundle)")
        p = p / CHECKPOINT_FILE
    ck = torch.load(io.BytesIO(p.read_bytes()), map_location="cpu", weights_only=False)
    agent = WISMAQ.from_checkpoint(ck, overrides)
    norm = ck["normalization"]
    queue = None
    if ck.get("queue") is not None:
        queue = agent.make_queue(int(ck["queue"]["capacity"]))
        queue.load_state_dict(ck["queue"])
    return agent, norm["mean"].numpy(), norm["std"].numpy(), queue


def fit_scorer(buf: ReplayBuffer, steps: int, seed: int, percentile: float = 99.0) -> tuple[nn.Module, float, dict]:
    """The (s, a) VAE OOD scorer of TD3+BC-style bundles (as policies.rl.train does)."""
    from policies.rl.common import VAEScore, fit_vae

    g = torch.Generator().manual_seed(seed + 2)
    perm = torch.randperm(buf.n, generator=g)
    n_hold = max(1, min(20_000, buf.n // 10))
    calib, fit_idx = perm[:n_hold], perm[n_hold:]
    vae = fit_vae(buf, steps, batch_size=256, hidden=(256, 256), generator=g, indices=fit_idx)
    scorer = VAEScore(vae)
    with torch.no_grad():
        scores = scorer(buf.obs[calib], buf.act[calib]).double().numpy()
    thr = float(np.percentile(scores, percentile))
    info = {"method": "vae_negative_elbo", "model": f"separate (s, a) VAE 256-256, {steps} steps",
            "calibration": f"{percentile:g}th percentile on {len(calib)} held-out (s, a) pairs", "percentile": percentile}
    return scorer, thr, info


def train_wismaq(dataset, steps: int | None, seed: int, out_dir: str | Path, hparams: Mapping[str, Any] | None = None,
                 *, ood_vae_steps: int | None = None, progress=None, queue_capacity: int | None = None,
                 warm_start: str | Path | None = None) -> Path:
    """Offline phase on ``dataset`` (a Regula export / dict / Dataset) and a WISMAQ bundle with its
    warm-start checkpoint (online queue seeded, see :func:`seed_queue`). ``warm_start``: a WISMAQ
    bundle whose agent (networks, optimizers, its normalization) continues, offline again (the
    nightly retrain with ``warm_start``); ``hparams`` then override its config."""
    import time

    from policies.rl.common import load_dataset, set_seed

    t0 = time.perf_counter()
    ds = load_dataset(dataset)
    g = set_seed(seed)
    if warm_start is not None:
        agent, mean, std, _ = load_checkpoint(warm_start, hparams or None)
        agent.g = g
        agent.online, agent.alpha = False, agent.cfg.alpha  # offline again: TD3+BC with its BC weight
        cfg = agent.cfg
        buf = ReplayBuffer(ds, g, norm=(mean, std))
    else:
        cfg = WISMAQConfig.from_dict(hparams or {})
        buf = ReplayBuffer(ds, g)
        agent = WISMAQ(ds.obs_dim, ds.act_dim, cfg, g)
    steps = cfg.offline_steps if steps is None else int(steps)
    rows = pretrain_offline(agent, buf, steps, progress=progress, log_every=max(1, min(500, steps // 20 or 1)))
    queue = seed_queue(agent, buf, queue_capacity)
    n_vae = ood_vae_steps if ood_vae_steps is not None else min(20_000, max(1_000, steps))
    scorer, thr, ood_info = fit_scorer(buf, n_vae, seed)
    training = {"phase": "offline", "steps": steps, "seed": seed, "batch_size": cfg.batch_size,
                "warm_start": str(warm_start) if warm_start is not None else None,
                "final_metrics": {k: v for k, v in (rows[-1] if rows else {}).items() if k != "step"},
                "wall_s": round(time.perf_counter() - t0, 2), "torch_threads": torch.get_num_threads()}
    data_info = {"sha256": ds.sha256, "source": ds.source, "n_transitions": len(ds), "has_spec": ds.spec is not None}
    return save_wismaq_bundle(out_dir, agent, buf.mean, buf.std, scorer=scorer, ood_threshold=thr, ood_info=ood_info,
                              data=data_info, training=training, queue=queue, parity_states=ds.full_observations)
