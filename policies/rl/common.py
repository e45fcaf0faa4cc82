"""Shared pieces of the offline-RL algorithms (CORL / CleanRL style: written once, used by each file).

* :func:`set_seed`, :func:`make_adam`, :func:`soft_update` - seeding, fast Adam, Polyak averaging;
* :class:`MLP`, :class:`EnsembleMLP` (the twin critics fused into one batched matmul per layer),
  :class:`VAE` (BCQ's conditional VAE, also BC's model and the OOD scorer);
* :class:`Dataset` / :func:`load_dataset` (Regula's ``.npz`` export with its feature spec, or a
  D4RL/Minari-style dict/npz without one) and :class:`ReplayBuffer` (torch tensors, states
  normalized with mean/std from the data, indices sampled on-device with its own generator).

Nothing here calls ``.item()`` inside a training step; metrics stay tensors until logged.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import random
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from policies.features import (ACTION_DIM, ACTION_NAMES, INPUT_INDEX, SPEC_NAME, STATE_DIM, STATE_NAMES, SpecError,
                               check_spec_dict, spec_name)

NORM_EPS = 1e-3  # TD3+BC's state-normalization epsilon: s' = (s - mean) / (std + eps)
CONSTANT_FEATURE_EPS = 1e-6  # a column with a smaller std in the data is constant there
CONSTANT_FEATURE_STD = 1e6  # ... and normalized with this std (it then enters the networks as ~0)

EvalFn = Callable[[Callable[[np.ndarray], np.ndarray]], Mapping[str, float]]


# ----------------------------------------------------------------------------------- seeding


def set_seed(seed: int, deterministic: bool = True) -> torch.Generator:
    """Seed python, numpy and torch; return a torch generator for the algorithm's own sampling."""
    random.seed(seed)
    np.random.seed(seed % (2**32))
    torch.manual_seed(seed)
    if deterministic:
        torch.use_deterministic_algorithms(True, warn_only=True)
    g = torch.Generator(device="cpu")
    g.manual_seed(seed)
    return g


class FusedAdam(torch.optim.Adam):
    """``torch.optim.Adam(fused=True)`` with its per-step Python bookkeeping skipped.

    ``Adam.step`` regroups the parameters by device and dtype and re-reads every option on each
    call: measured on one CPU thread, longer than the fused kernel itself for a 142k-parameter
    critic. Once every parameter has its state, :meth:`step` issues the same two kernels that
    ``torch.optim.adam._fused_adam`` issues (step counters + 1, ``_fused_adam_``) on cached lists of
    the state tensors; same state layout, same ``state_dict``, same numbers (tests/test_rl_state.py).
    Anything the fast path does not cover (a parameter without a gradient or state, several groups,
    a tensor learning rate, amsgrad, gradient scaling) goes through ``Adam.step``.
    """

    def __init__(self, params, lr: float):
        super().__init__(params, lr=lr, fused=True)
        self._fast: tuple | None = None

    def _fast_lists(self) -> tuple | None:
        if len(self.param_groups) != 1:
            return None
        group = self.param_groups[0]
        if group["amsgrad"] or group["differentiable"] or group.get("decoupled_weight_decay", False) \
                or isinstance(group["lr"], torch.Tensor):
            return None
        params = [p for p in group["params"]]
        states = [self.state.get(p) for p in params]
        if any(not st for st in states) or any(p.device.type != "cpu" or p.dtype != torch.float32 for p in params):
            return None
        return (params, [st["exp_avg"] for st in states], [st["exp_avg_sq"] for st in states],
                [st["step"] for st in states])

    @torch.no_grad()
    def step(self, closure=None):
        if closure is None:
            if self._fast is None:
                self._fast = self._fast_lists()
            if self._fast is not None:
                params, exp_avgs, exp_avg_sqs, steps = self._fast
                grads = [p.grad for p in params]
                if all(g is not None and not g.is_sparse for g in grads):
                    g = self.param_groups[0]
                    beta1, beta2 = g["betas"]
                    torch._foreach_add_(steps, 1)
                    torch._fused_adam_(params, grads, exp_avgs, exp_avg_sqs, [], steps, amsgrad=False, lr=g["lr"],
                                       beta1=float(beta1), beta2=float(beta2), weight_decay=g["weight_decay"],
                                       eps=g["eps"], maximize=g["maximize"], grad_scale=None, found_inf=None)
                    return None
        out = super().step(closure)
        self._fast = None  # the state may just have been created
        return out

    def load_state_dict(self, state_dict) -> None:
        super().load_state_dict(state_dict)
        self._fast = None  # the state tensors were replaced

    def add_param_group(self, param_group) -> None:
        super().add_param_group(param_group)
        self._fast = None


def make_adam(params, lr: float) -> torch.optim.Optimizer:
    """Adam with the fused (single kernel) implementation (:class:`FusedAdam`), else foreach."""
    params = list(params)
    try:
        return FusedAdam(params, lr=lr)
    except (RuntimeError, TypeError, ValueError):  # pragma: no cover - older torch
        return torch.optim.Adam(params, lr=lr, foreach=True)


@torch.no_grad()
def soft_update(target: nn.Module, source: nn.Module, tau: float) -> None:
    """theta' <- tau * theta + (1 - tau) * theta'  (one foreach kernel for all tensors)."""
    torch._foreach_lerp_(list(target.parameters()), list(source.parameters()), tau)


# ----------------------------------------------------------------------------------- networks


class MLP(nn.Module):
    """Linear-ReLU stack; ``out_act`` in {"none", "tanh"}."""

    def __init__(self, in_dim: int, out_dim: int, hidden: tuple[int, ...], out_act: str = "none"):
        super().__init__()
        layers: list[nn.Module] = []
        d = in_dim
        for h in hidden:
            layers += [nn.Linear(d, h), nn.ReLU(inplace=True)]  # in place: Linear's backward needs no output
            d = h
        layers.append(nn.Linear(d, out_dim))
        if out_act == "tanh":
            layers.append(nn.Tanh())
        self.net = nn.Sequential(*layers)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x)


class EnsembleMLP(nn.Module):
    """``n`` independent MLPs evaluated with one ``baddbmm`` per layer (stacked weights).

    Weights are (n, in, out), biases (n, 1, out), initialised like ``nn.Linear``. ``forward``
    takes (B, in) (shared input) or (n, B, in) and returns (n, B, out).
    """

    def __init__(self, in_dim: int, out_dim: int, hidden: tuple[int, ...], n: int = 2):
        super().__init__()
        dims = (in_dim, *hidden, out_dim)
        self.n = n
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        for a, b in zip(dims[:-1], dims[1:]):
            bound = 1.0 / math.sqrt(a)
            self.weights.append(nn.Parameter(torch.empty(n, a, b).uniform_(-bound, bound)))
            self.biases.append(nn.Parameter(torch.empty(n, 1, b).uniform_(-bound, bound)))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        last = len(self.weights) - 1
        start = 0
        if x.dim() == 2:
            w, b = self.weights[0], self.biases[0]
            if torch.is_grad_enabled():
                # training: the shared input broadcast to the members (a stride-0 view, no copy), so
                # every activation is a contiguous (n, B, h) tensor and backward copies nothing
                x = x.expand(self.n, *x.shape)
            else:
                # no-grad (targets): one wide GEMM against the members' weights side by side,
                # (B, n*h) viewed as (n, B, h); the ReLU runs on the GEMM's own output
                n, d_in, h = w.shape
                x = torch.addmm(b.reshape(1, n * h), x, w.transpose(0, 1).reshape(d_in, n * h))
                x = (F.relu_(x) if last > 0 else x).view(-1, n, h).transpose(0, 1)
                start = 1
        for i in range(start, last + 1):
            x = torch.baddbmm(self.biases[i], x, self.weights[i])
            if i < last:
                x = F.relu_(x)  # in place on the GEMM's output (never on a view): no copy in backward
        return x

    def member(self, x: torch.Tensor, k: int = 0, detach: bool = False) -> torch.Tensor:
        """Member ``k`` alone on (B, in) -> (B, out); ``detach`` keeps autograd off its weights
        (the actor's Q1(s, pi(s)) then costs no weight gradients for the critic)."""
        last = len(self.weights) - 1
        for i, (w, b) in enumerate(zip(self.weights, self.biases)):
            wk, bk = w[k], b[k]
            if detach:
                wk, bk = wk.detach(), bk.detach()
            x = torch.addmm(bk, x, wk)
            if i < last:
                x = F.relu(x)
        return x

    def export_member(self, k: int = 0) -> MLP:
        """A plain :class:`MLP` copy of member ``k`` (for TorchScript bundles)."""
        hidden = tuple(w.shape[2] for w in self.weights[:-1])
        m = MLP(self.weights[0].shape[1], self.weights[-1].shape[2], hidden)
        lins = [l for l in m.net if isinstance(l, nn.Linear)]
        with torch.no_grad():
            for lin, w, b in zip(lins, self.weights, self.biases):
                lin.weight.copy_(w[k].t())
                lin.bias.copy_(b[k, 0])
        return m


class VAE(nn.Module):
    """BCQ's conditional VAE: E(s, a) -> (mu, std), D(s, z) -> a in [-1, 1] (tanh).

    Latent vectors sampled from the prior are clipped to ``latent_clip`` (table B.12: (-0.5, 0.5)).
    """

    def __init__(self, state_dim: int, action_dim: int, latent_dim: int, hidden: tuple[int, ...] = (750, 750),
                 latent_clip: float = 0.5):
        super().__init__()
        self.latent_dim = latent_dim
        self.latent_clip = latent_clip
        self.encoder = MLP(state_dim + action_dim, 2 * latent_dim, hidden)
        self.decoder = MLP(state_dim + latent_dim, action_dim, hidden, out_act="tanh")

    def encode(self, s: torch.Tensor, a: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        h = self.encoder(torch.cat([s, a], -1))
        mu, log_std = h.chunk(2, -1)
        return mu, log_std.clamp(-4.0, 15.0).exp()

    def decode(self, s: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        return self.decoder(torch.cat([s, z], -1))

    def sample_z(self, n: int, generator: torch.Generator | None = None) -> torch.Tensor:
        z = torch.randn(n, self.latent_dim, generator=generator)
        return z.clamp(-self.latent_clip, self.latent_clip)

    def loss(self, s: torch.Tensor, a: torch.Tensor, eps: torch.Tensor, kl_weight: float = 0.5) -> torch.Tensor:
        """L_VAE = L_recon + lambda_KL * L_KL (section 2.x; lambda_KL = 0.5 as in BCQ's code)."""
        mu, std = self.encode(s, a)
        z = mu + std * eps  # reparameterisation, eps ~ N(0, 1)
        recon = self.decode(s, z)
        recon_loss = F.mse_loss(recon, a)
        kl = -0.5 * (1.0 + torch.log(std.pow(2)) - mu.pow(2) - std.pow(2)).mean()
        return recon_loss + kl_weight * kl


class VAEScore(nn.Module):
    """Deterministic negative ELBO of (s, a): ||D(s, mu(s, a)) - a||^2 + 0.5 * KL(N(mu, std) || N(0, 1)).

    Summed over action / latent dimensions; scriptable (used inside the bundle's OOD scorer).
    """

    def __init__(self, vae: VAE):
        super().__init__()
        self.encoder = vae.encoder
        self.decoder = vae.decoder
        self.latent_dim = vae.latent_dim

    def forward(self, s: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        h = self.encoder(torch.cat([s, a], -1))
        mu = h[:, : self.latent_dim]
        log_std = h[:, self.latent_dim:].clamp(-4.0, 15.0)
        std = log_std.exp()
        recon = self.decoder(torch.cat([s, mu], -1))
        rec = (recon - a).pow(2).sum(-1)
        kl = -0.5 * (1.0 + 2.0 * log_std - mu.pow(2) - std.pow(2)).sum(-1)
        return rec + 0.5 * kl


# ----------------------------------------------------------------------------------- data

_KEYS = ("observations", "actions", "rewards", "next_observations", "terminals")
BASE_ACTIONS_PREFIX = "base_actions_raw_"  # + rule: that rule's physical action at each state (the export's)


class DatasetError(SpecError):
    """The dataset is malformed or was exported with a different feature spec."""


@dataclass
class Dataset:
    observations: np.ndarray  # (N, obs_dim) raw policy inputs (a Regula export: its INPUT_NAMES columns)
    actions: np.ndarray  # (N, act_dim) in [-1, 1]
    rewards: np.ndarray  # (N,)
    next_observations: np.ndarray  # (N, obs_dim) raw
    terminals: np.ndarray  # (N,) float 0/1
    timeouts: np.ndarray | None = None
    spec: dict | None = None  # FeatureSpec().to_dict() of a Regula export, None for D4RL-style
    sha256: str = ""
    source: str = "<memory>"
    extra: dict = field(default_factory=dict)
    # A Regula export's full states (N, STATE_DIM): policy input + context (setpoints in force, safe
    # box), for the base rule RUBICON regularizes toward. None for D4RL-style data.
    full_observations: np.ndarray | None = None

    def __len__(self) -> int:
        return int(self.observations.shape[0])

    def only_sources(self, sources: "tuple[str, ...] | list[str]") -> "Dataset":
        """The transitions whose action was decided by one of ``sources`` (the export's ``sources``:
        native, rbc, policy, override, ...)."""
        if "sources" not in self.extra:
            raise DatasetError("this dataset has no 'sources' array: it cannot be filtered by who decided")
        keep = np.isin(self.extra["sources"], list(sources))
        if not keep.any():
            have = sorted(set(self.extra["sources"].tolist()))
            raise DatasetError(f"no transition decided by {list(sources)} (the dataset has {have})")
        pick = lambda x: None if x is None else x[keep]  # noqa: E731
        n = len(self)
        extra = {k: (v[keep] if isinstance(v, np.ndarray) and v.ndim >= 1 and v.shape[0] == n else v)
                 for k, v in self.extra.items()}  # per-row arrays (sources, base-rule actions) follow the rows
        return Dataset(self.observations[keep], self.actions[keep], self.rewards[keep], self.next_observations[keep],
                       self.terminals[keep], pick(self.timeouts), self.spec, self.sha256, self.source,
                       extra, pick(self.full_observations))

    @property
    def obs_dim(self) -> int:
        return int(self.observations.shape[1])

    @property
    def act_dim(self) -> int:
        return int(self.actions.shape[1])

    @property
    def is_regula(self) -> bool:
        """True for a Regula export (its full states are kept beside the policy inputs)."""
        return self.full_observations is not None


def _hash_arrays(d: Mapping[str, Any]) -> str:
    h = hashlib.sha256()
    for k in sorted(d):
        v = np.ascontiguousarray(np.asarray(d[k]))
        h.update(k.encode())
        h.update(str(v.dtype).encode() + str(v.shape).encode())
        h.update(v.tobytes())
    return h.hexdigest()


def _parse_spec(raw: Any) -> dict:
    arr = np.asarray(raw)
    if arr.dtype == np.uint8:
        text = arr.tobytes().decode("utf-8")
    else:
        text = str(arr.reshape(-1)[0]) if arr.size == 1 else "".join(str(x) for x in arr.reshape(-1))
    try:
        spec = json.loads(text)
    except json.JSONDecodeError as e:
        raise DatasetError(f"dataset 'spec' is not valid JSON: {e}") from e
    if isinstance(spec, list) and len(spec) == 1 and isinstance(spec[0], (dict, str)):
        spec = spec[0] if isinstance(spec[0], dict) else json.loads(spec[0])
    if not isinstance(spec, dict):
        raise DatasetError("dataset 'spec' must be the JSON of FeatureSpec().to_dict()")
    return spec


def check_spec(spec: dict) -> None:
    """Refuse a dataset whose spec differs from this build's (the message names both specs)."""
    if not isinstance(spec, dict) or spec.get("name") != SPEC_NAME:
        raise DatasetError(f"dataset was built with feature spec {spec_name(spec)!r}; this build uses "
                           f"{SPEC_NAME!r} (policies.features). Regenerate or re-export it.")
    try:
        names = tuple(f["name"] for f in spec["state_features"])
    except (KeyError, TypeError) as e:
        raise DatasetError("dataset spec has no 'state_features' list of {name, unit}") from e
    if names != STATE_NAMES:
        missing = [n for n in STATE_NAMES if n not in names]
        extra = [n for n in names if n not in STATE_NAMES]
        raise DatasetError(
            "dataset state features do not match policies.features.STATE_NAMES "
            f"(dataset has {len(names)}, expected {len(STATE_NAMES)}; missing {missing}, unexpected {extra}"
            + ("; same names in a different order" if not missing and not extra else "") + ")"
        )
    act = spec.get("action_features")
    if act is not None and tuple(f["name"] for f in act) != ACTION_NAMES:
        raise DatasetError(f"dataset action features {[f['name'] for f in act]} != {list(ACTION_NAMES)}")
    try:
        check_spec_dict(spec, "dataset")
    except SpecError as e:
        raise DatasetError(str(e)) from None


def load_dataset(data: "str | os.PathLike | Mapping[str, Any] | Dataset") -> Dataset:
    """Load Regula's ``.npz`` export (with ``spec``, checked) or a D4RL/Minari-style dict/npz."""
    if isinstance(data, Dataset):
        return data
    source = "<memory>"
    if isinstance(data, (str, os.PathLike)):
        path = Path(data)
        if not path.exists():
            raise DatasetError(f"dataset file not found: {path}")
        sha = hashlib.sha256(path.read_bytes()).hexdigest()
        with np.load(path, allow_pickle=False) as z:
            d = {k: z[k] for k in z.files}
        source = str(path)
    else:
        d = dict(data)
        sha = _hash_arrays({k: v for k, v in d.items() if k != "spec"})
    missing = [k for k in _KEYS if k not in d]
    if missing:
        raise DatasetError(f"dataset lacks required arrays {missing} (has {sorted(d)})")
    spec = _parse_spec(d["spec"]) if "spec" in d and d["spec"] is not None else None
    if spec is not None:
        check_spec(spec)
    obs = np.asarray(d["observations"], dtype=np.float32)
    act = np.asarray(d["actions"], dtype=np.float32)
    rew = np.asarray(d["rewards"], dtype=np.float32).reshape(-1)
    nobs = np.asarray(d["next_observations"], dtype=np.float32)
    term = np.asarray(d["terminals"]).astype(np.float32).reshape(-1)
    n = obs.shape[0]
    if obs.ndim != 2 or act.ndim != 2 or nobs.shape != obs.shape or rew.shape[0] != n or term.shape[0] != n \
            or act.shape[0] != n:
        raise DatasetError(
            f"inconsistent shapes: observations {obs.shape}, actions {act.shape}, rewards {rew.shape}, "
            f"next_observations {nobs.shape}, terminals {term.shape}")
    if spec is not None and (obs.shape[1] != STATE_DIM or act.shape[1] != ACTION_DIM):
        raise DatasetError(f"Regula export must have {STATE_DIM} state and {ACTION_DIM} action columns, "
                           f"got {obs.shape[1]} and {act.shape[1]}")
    for name, arr in (("observations", obs), ("actions", act), ("rewards", rew), ("next_observations", nobs)):
        if not np.isfinite(arr).all():
            raise DatasetError(f"dataset '{name}' contains NaN/inf")
    if np.abs(act).max(initial=0.0) > 1.0 + 1e-4:
        raise DatasetError("dataset actions must already be in [-1, 1] (policies.features.normalize_actions)")
    to = np.asarray(d["timeouts"]).astype(np.float32).reshape(-1) if "timeouts" in d else None
    full = None
    if spec is not None or obs.shape[1] == STATE_DIM:
        # A Regula export (or a dict of full Regula states): the networks see the policy input only
        # (policies.features.INPUT_NAMES); the full states stay for the base rule.
        full, obs, nobs = obs, np.ascontiguousarray(obs[:, INPUT_INDEX]), np.ascontiguousarray(nobs[:, INPUT_INDEX])
    extra = {"sources": np.asarray(d["sources"]).astype(str)} if "sources" in d else {}
    for k in d:  # a Regula export's base-rule actions (service.learning.export), for residual training
        if k.startswith(BASE_ACTIONS_PREFIX):
            base = np.asarray(d[k], dtype=np.float64)
            if base.shape != (n, ACTION_DIM):
                raise DatasetError(f"dataset '{k}' has shape {base.shape}, expected {(n, ACTION_DIM)}")
            extra[k] = base
    return Dataset(obs, act, rew, nobs, term, to, spec, sha, source, extra=extra, full_observations=full)


class ReplayBuffer:
    """The whole dataset as torch tensors; states normalized with the data's mean/std (or ``norm``).

    ``not_done`` = 1 - terminals (timeouts only end an episode, they keep the bootstrap).
    ``rbc`` holds pi_rbc(s) in [-1, 1] (precomputed once) when asked for: ``with_rbc`` True (the
    site's rule, ``rbc_min_airflow``) or the name of a base rule in policies.rbc.BASE_RULES.
    """

    def __init__(self, ds: Dataset, generator: torch.Generator, with_rbc: "bool | str" = False, eps: float = NORM_EPS,
                 norm: tuple[np.ndarray, np.ndarray] | None = None):
        if norm is not None:  # a warm start keeps the incumbent's normalization (its networks' input scale)
            self.mean, self.std = (np.asarray(x, np.float32).reshape(-1) for x in norm)
            if self.mean.shape[0] != ds.obs_dim:
                raise DatasetError(f"normalization has {self.mean.shape[0]} features, the dataset {ds.obs_dim}")
        else:
            self.mean = ds.observations.mean(0).astype(np.float32)
            std = ds.observations.std(0)
            self.std = (std + eps).astype(np.float32)  # eps folded in: s_n = (s-mean)/std
            # A feature that never varied in the data carries no information; with std = eps a value
            # the data never had (e.g. month 7 after 28 June days) would enter the networks 1000x
            # amplified (measured: a June-trained clone then wrote 16 degC / 1 K deadband in July).
            # Such a column is switched off: s_n = (s - mean) / CONSTANT_FEATURE_STD ~ 0.
            self.std[std < CONSTANT_FEATURE_EPS] = CONSTANT_FEATURE_STD
        self.g = generator
        self.n = len(ds)
        mean_t, std_t = torch.from_numpy(self.mean), torch.from_numpy(self.std)
        cols = {"obs": (torch.from_numpy(ds.observations) - mean_t) / std_t,
                "act": torch.from_numpy(ds.actions).clamp(-1.0, 1.0),
                "rew": torch.from_numpy(ds.rewards).unsqueeze(-1),
                "next_obs": (torch.from_numpy(ds.next_observations) - mean_t) / std_t,
                "not_done": 1.0 - torch.from_numpy(ds.terminals).unsqueeze(-1)}
        if with_rbc:
            if ds.full_observations is None:
                raise DatasetError(f"RUBICON needs a Regula export (full {SPEC_NAME} states, {STATE_DIM} columns) to "
                                   f"run its base rule; this dataset has {ds.obs_dim} columns and no spec")
            from policies.rbc import base_rule_config, rbc_actions_normalized

            rule = "rbc_min_airflow" if with_rbc is True else str(with_rbc)
            rbc = rbc_actions_normalized(ds.full_observations.astype(np.float64), base_rule_config(rule))
            cols["rbc"] = torch.from_numpy(np.clip(rbc, -1.0, 1.0).astype(np.float32))
        self._pack(cols)

    def _pack(self, cols: dict[str, torch.Tensor]) -> None:
        # One (N, sum of widths) table, each array a column block of it: a mini-batch is one row
        # gather (not one per array) and its arrays are views of the gathered rows.
        self._table = torch.cat(list(cols.values()), 1)
        self._slices: dict[str, slice] = {}
        at = 0
        for k, v in cols.items():
            self._slices[k] = slice(at, at + v.shape[1])
            at += v.shape[1]
        self.obs, self.act, self.rew, self.next_obs, self.not_done = (self._table[:, self._slices[k]] for k in
                                                                      ("obs", "act", "rew", "next_obs", "not_done"))

    @property
    def rbc(self) -> torch.Tensor | None:
        return self._table[:, self._slices["rbc"]] if "rbc" in self._slices else None

    @rbc.setter
    def rbc(self, values: torch.Tensor | None) -> None:
        """pi_rbc(s) given after construction (RUBICON in residual mode: the zero correction; toward
        g36: the replayed actions): packed into the table, so every mini-batch carries it."""
        cols = {k: self._table[:, sl] for k, sl in self._slices.items() if k != "rbc"}
        if values is not None:
            cols["rbc"] = values.to(self._table.dtype)
        self._pack(cols)

    def sample(self, batch_size: int) -> dict[str, torch.Tensor]:
        idx = torch.randint(self.n, (batch_size,), generator=self.g)
        rows = self._table.index_select(0, idx)
        return {k: rows[:, sl] for k, sl in self._slices.items()}


class MeanLatentDecoder(nn.Module):
    """BC's deterministic action: D(s, z = 0), the VAE's decode at the prior's mean."""

    def __init__(self, vae: VAE):
        super().__init__()
        self.decoder = vae.decoder
        self.latent_dim = vae.latent_dim

    def forward(self, s: torch.Tensor) -> torch.Tensor:
        z = torch.zeros(s.shape[0], self.latent_dim, dtype=s.dtype, device=s.device)
        return self.decoder(torch.cat([s, z], -1))


def optimize(opt: torch.optim.Optimizer, loss: torch.Tensor) -> None:
    """One optimizer step on ``loss`` (gradients reset to None first)."""
    opt.zero_grad(set_to_none=True)
    loss.backward()
    opt.step()


def fit_vae(buf: ReplayBuffer, steps: int, batch_size: int = 256, hidden: tuple[int, ...] = (256, 256),
            lr: float = 1e-3, generator: torch.Generator | None = None,
            indices: torch.Tensor | None = None, init_state: Mapping[str, torch.Tensor] | None = None) -> VAE:
    """A small (s, a) VAE fitted on the data (``indices``: the rows to fit on, default all):
    the OOD scorer of TD3+BC / RUBICON bundles. ``init_state``: start from these weights (a warm
    start's, :func:`policies.rl.train.train`) instead of a fresh initialisation."""
    g = generator if generator is not None else buf.g
    act_dim = buf.act.shape[1]
    vae = VAE(buf.obs.shape[1], act_dim, 2 * act_dim, hidden)
    if init_state is not None:
        vae.load_state_dict(init_state)
    opt = make_adam(vae.parameters(), lr)
    pool = indices if indices is not None else torch.arange(buf.n)
    for _ in range(steps):
        idx = pool[torch.randint(pool.numel(), (batch_size,), generator=g)]
        eps = torch.randn(batch_size, 2 * act_dim, generator=g)
        optimize(opt, vae.loss(buf.obs[idx], buf.act[idx], eps))
    return vae.eval()
