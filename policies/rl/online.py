"""Online fine-tuning on the simulated office (dissertation ch. 5, algorithm 5's outer loop).

    res = fine_tune_online("bundles/wismaq-0", env, days=30, seed=0, algo="wismaq", ticks_per_day=160,
                           start_month=7, start_day=10, out_dir="bundles/wismaq-0-ft")

The learner does not build its environment: ``env`` (:class:`Environment`) runs the building with
the learning policy (actor + Gaussian exploration noise) and hands over the transitions
(s_t, a_t, r_t, s_t+1) each tick formed. On the simulated office that is the service's own control
loop (guard, rate limits, RBC fallback for zones the policy does not decide):
``service.sim.finetune`` (which also offers ``fine_tune_online`` with a site). The transitions are
normalized with the bundle's statistics, pushed into the bounded online queue, and each tick is
followed by ``updates_per_tick`` gradient updates. The online period is simulated in chunks of
``eval_every_days`` days; after each chunk the deterministic actor (no noise) is evaluated on a
fixed held-out period (same calendar day(s) each time, so the curve is comparable) and the KPIs
(energy, discomfort, reward) are recorded. The first evaluation (day 0) is the pre-trained policy.

``algo``: "wismaq" (alpha -> 0, SMA term, CER), "td3bc_ft" (alpha -> 0, no SMA term, no CER), or
pass any :class:`Learner` (e.g. the d3rlpy peer in ``bench/o2o.py``).

Exploring actions are not gated by the bundle's OOD threshold (``ood_gate=False``): with it on,
every novel action would fall back to the RBC and no online data of the learner would be gathered.
The guard still clamps every command.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from datetime import date, timedelta
from pathlib import Path
from typing import Any, Callable, Mapping, Protocol

import numpy as np
import torch
import torch.nn as nn

from policies.features import policy_inputs
from policies.rl.wismaq import QueueBuffer, WISMAQ, load_checkpoint, save_wismaq_bundle

SIM_YEAR = 2017
KPI_FIELDS = ("energy_kwh", "tdis_kh_per_zone", "comfort_violation_pct", "mean_reward", "fallback_share")


class Learner(Protocol):
    name: str
    queue: QueueBuffer

    def act(self, s_norm: torch.Tensor, explore: bool) -> np.ndarray: ...  # (N, 3) in [-1, 1]

    def train_step(self) -> dict[str, float]: ...


class WismaqLearner:
    """A :class:`WISMAQ` agent (either variant) with its online queue and exploration noise."""

    def __init__(self, agent: WISMAQ, queue: QueueBuffer, name: str = "wismaq", expl_noise: float | None = None,
                 seed: int = 0):
        self.agent, self.queue, self.name = agent, queue, name
        self.expl_noise = agent.cfg.expl_noise if expl_noise is None else expl_noise
        self.noise_gen = torch.Generator().manual_seed(seed + 7)
        if not agent.online:
            agent.go_online()

    def act(self, s_norm: torch.Tensor, explore: bool) -> np.ndarray:
        with torch.no_grad():
            a = self.agent.actor(s_norm)
            if explore and self.expl_noise > 0:  # a ~ pi_phi(s) + eps, eps ~ N(0, sigma)  (alg. 5)
                a = a + self.expl_noise * torch.randn(a.shape, generator=self.noise_gen)
        return a.clamp(-1, 1).double().numpy()

    def train_step(self) -> dict[str, float]:
        c = self.agent.cfg
        b = self.queue.sample(c.batch_size, c.n_ensemble, cer=c.cer)  # per-head bootstrap batches (+ CER)
        ab = self.queue.sample(c.batch_size, 1, cer=c.cer)
        ab = {k: v[0] for k, v in ab.items() if k != "idx"}
        out = self.agent.update({k: v for k, v in b.items() if k != "idx"}, actor_batch=ab)
        return {k: float(v) for k, v in out.items()}


class LearningPolicy:
    """What the ControlLoop calls: RAW states -> (actions in [-1, 1], OOD scores)."""

    def __init__(self, learner: Learner, mean: np.ndarray, std: np.ndarray, *, explore: bool,
                 scorer: Callable[[np.ndarray, np.ndarray], np.ndarray] | None = None, ood_threshold: float = math.inf,
                 version: str = "online"):
        self.learner, self.explore = learner, explore
        self.mean = torch.as_tensor(np.asarray(mean, np.float32))
        self.std = torch.as_tensor(np.asarray(std, np.float32))
        self.algorithm = learner.name
        self.version = version
        self.ood_threshold = ood_threshold
        self.scorer = scorer

    def act(self, states_raw: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        x = policy_inputs(states_raw)  # the networks' input columns (policies.features)
        s = (torch.as_tensor(x, dtype=torch.float32) - self.mean) / self.std
        a = self.learner.act(s, self.explore)
        score = self.scorer(x, a) if self.scorer is not None else np.zeros(len(a))
        return a, score


def _date(month: int, day: int, offset_days: int) -> date:
    return date(SIM_YEAR, month, day) + timedelta(days=offset_days)


class Environment(Protocol):
    """Runs ``days`` of closed-loop control of a building from ``start`` with ``policy`` deciding
    every zone group (``None``: the rule-based controller), calls ``on_tick(report, transitions)``
    after every tick with the transitions the tick formed (dicts with ``state``, ``action``,
    ``reward``, ``next_state``, ``done``), and returns the period's KPIs (:data:`KPI_FIELDS`).
    The simulated office's is ``service.sim.finetune.SiteEnvironment``."""

    def __call__(self, policy: Any, *, start: date, days: int, seed: int,
                 on_tick: Callable[[Any, list[dict]], None] | None = None) -> dict: ...


def transitions_to_arrays(trs: list[dict], mean: np.ndarray, std: np.ndarray):
    """Loop transitions -> normalized (obs, act, rew, next_obs, not_done) float32 arrays."""
    s = (policy_inputs(np.asarray([t["state"] for t in trs], np.float32)) - mean) / std
    s2 = (policy_inputs(np.asarray([t["next_state"] for t in trs], np.float32)) - mean) / std
    a = np.clip(np.asarray([t["action"] for t in trs], np.float32), -1, 1)
    r = np.asarray([t["reward"] for t in trs], np.float32)
    nd = 1.0 - np.asarray([float(t["done"]) for t in trs], np.float32)
    return s, a, r, s2, nd


@dataclass
class OnlineStart:
    """Where fine-tuning starts when it is not a bundle: a learner, its normalization, optional scorer."""

    learner: Learner
    mean: np.ndarray
    std: np.ndarray


class _DenormScorer(nn.Module):
    """A RAW-state TorchScript scorer (a bundle's ood.pt) seen as a normalized-state scorer."""

    def __init__(self, raw_scorer: torch.jit.ScriptModule, mean: np.ndarray, std: np.ndarray):
        super().__init__()
        self.raw = raw_scorer
        self.register_buffer("mean", torch.as_tensor(np.asarray(mean, np.float32)))
        self.register_buffer("std", torch.as_tensor(np.asarray(std, np.float32)))

    def forward(self, s: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        return self.raw(s * self.std + self.mean, a)


def fine_tune_online(bundle_or_agent: "str | Path | OnlineStart | Learner", env: Environment, days: int, seed: int,
                     algo: str = "wismaq", *, ticks_per_day: int, start_month: int = 7, start_day: int = 10,
                     eval_every_days: int = 1, eval_days: int = 1, eval_start: tuple[int, int] | None = None,
                     updates_per_tick: int | None = 8, overrides: Mapping[str, Any] | None = None,
                     ood_gate: bool = False, out_dir: str | Path | None = None, progress=None,
                     eval_pretrained: bool = True, continuing: bool = True,
                     pretrained_eval: dict | None = None) -> dict:
    """Fine-tune online for ``days`` days of ``env`` (``ticks_per_day`` ticks a day); return
    learning curves (+ a bundle when asked).

    ``updates_per_tick``: gradient updates after each tick (None: one per new transition, the
    reference's one update per environment step). ``eval_start`` (month, day): the fixed evaluation
    period (default: the fine-tuning start). ``progress(done_ticks, total_ticks, info)`` is called
    every tick. ``continuing``: not_done = 1 for every online transition (no episode ends; train
    the offline phase with terminals off too). ``pretrained_eval``: a precomputed day-0 evaluation (skips re-running it).
    Returns {"algo", "curve": [{"day", <KPI_FIELDS>, "updates", "transitions", "wall_s"}...],
    "pretrained": {...}, "first_online": {...}, "bundle": path | None, "wall_s"}.
    """
    t0 = time.perf_counter()
    torch.manual_seed(seed)
    src_bundle = None
    if isinstance(bundle_or_agent, (str, Path)):
        ov = dict(overrides or {})
        if algo == "td3bc_ft":
            ov.update(sma_term=False, cer=False)
        agent, mean, std, queue = load_checkpoint(bundle_or_agent, ov or None)
        if queue is None:
            raise ValueError("the bundle's checkpoint holds no online queue; save it with save_wismaq_bundle(queue=...)")
        learner: Learner = WismaqLearner(agent, queue, name=algo, seed=seed)
        src_bundle = Path(bundle_or_agent)
    elif isinstance(bundle_or_agent, OnlineStart):
        learner, mean, std = bundle_or_agent.learner, bundle_or_agent.mean, bundle_or_agent.std
    else:
        raise TypeError("bundle_or_agent: a WISMAQ bundle path or an OnlineStart(learner, mean, std)")

    scorer_fn, thr = None, math.inf
    if ood_gate and src_bundle is not None:
        from policies.rl.bundle import load_bundle

        b = load_bundle(src_bundle)
        thr = b.ood_threshold

        def scorer_fn(states_raw, a, _b=b):
            with torch.inference_mode():
                return _b._ood(torch.as_tensor(np.asarray(states_raw, np.float32)),
                               torch.as_tensor(np.asarray(a, np.float32))).double().numpy()

    explore_pol = LearningPolicy(learner, mean, std, explore=True, scorer=scorer_fn, ood_threshold=thr,
                                 version=f"{algo}-online")
    eval_pol = LearningPolicy(learner, mean, std, explore=False, version=f"{algo}-eval")
    em, ed = eval_start if eval_start is not None else (start_month, start_day)
    total = int(days * ticks_per_day)
    done_ticks = 0
    n_updates = 0
    n_trans = 0
    last_metrics: dict[str, float] = {}

    def evaluate(day: int) -> dict:
        k = env(eval_pol, start=_date(em, ed, 0), days=eval_days, seed=seed + 1000)
        row = {"day": day, **{f: k.get(f) for f in KPI_FIELDS}, "updates": n_updates, "transitions": n_trans,
               "wall_s": round(time.perf_counter() - t0, 1)}
        # the last update's losses and SMAs, and WISMAQ's cumulative SMA-term counts (n_*)
        row.update({f"train_{k2}": (v if math.isfinite(v) else None) for k2, v in last_metrics.items()
                    if k2 in ("critic_loss", "q_mean", "wismaq_term", "q_sma", "q_sma_ref") or k2.startswith("n_")})
        return row

    curve: list[dict] = []
    if pretrained_eval is not None:
        curve.append({"day": 0, **{f: pretrained_eval.get(f) for f in KPI_FIELDS}, "updates": 0, "transitions": 0,
                      "wall_s": 0.0})
    elif eval_pretrained:
        curve.append(evaluate(0))

    def on_tick(report, trs: list[dict]) -> None:
        nonlocal done_ticks, n_updates, n_trans, last_metrics
        done_ticks += 1
        if trs:
            s_, a_, r_, s2_, nd_ = transitions_to_arrays(trs, mean, std)
            if continuing:  # terminals off, as the offline data (bench/o2o.py, bench/control.py)
                nd_ = np.ones_like(nd_)
            learner.queue.add_batch(s_, a_, r_, s2_, nd_)  # store t, drop the oldest
            n_trans += len(trs)
        if len(learner.queue) >= 1 and n_trans > 0:
            n = len(trs) if updates_per_tick is None else updates_per_tick
            for _ in range(n):
                last_metrics = learner.train_step()
            n_updates += n
        if progress is not None:
            progress(done_ticks, total, last_metrics)

    day = 0
    while day < days:
        chunk = min(eval_every_days, days - day)
        env(explore_pol, start=_date(start_month, start_day, day), days=chunk, seed=seed + day, on_tick=on_tick)
        day += chunk
        curve.append(evaluate(day))

    bundle_path = None
    if out_dir is not None and isinstance(learner, WismaqLearner) and src_bundle is not None:
        training = {"online_days": days, "seed": seed, "updates": n_updates, "transitions": n_trans,
                    "start": [start_month, start_day], "curve": curve,
                    "wall_s": round(time.perf_counter() - t0, 1), "torch_threads": torch.get_num_threads()}
        bundle_path = save_like(learner.agent, learner.queue, src_bundle, mean, std, out_dir, training)
    first = curve[1] if len(curve) > 1 else None
    return {"algo": algo, "curve": curve, "pretrained": curve[0] if curve else None, "first_online": first,
            "bundle": str(bundle_path) if bundle_path else None, "updates": n_updates, "transitions": n_trans,
            "wall_s": round(time.perf_counter() - t0, 1)}


def save_like(agent: WISMAQ, queue: QueueBuffer, src_bundle: str | Path, mean: np.ndarray, std: np.ndarray,
              out_dir: str | Path, training: dict) -> Path:
    """``agent`` as a servable bundle beside ``src_bundle``: the source's OOD scorer, threshold and
    data record, the agent's actor, and its warm-start checkpoint (optimizers, SMA history, queue)."""
    from policies.rl.bundle import PARITY_FILE, load_bundle

    b = load_bundle(src_bundle)
    man = b.manifest
    recorded = b.path / PARITY_FILE if PARITY_FILE in man["files"] else None  # verified by load_bundle
    return save_wismaq_bundle(out_dir, agent, mean, std, scorer=_DenormScorer(b._ood, mean, std),
                              ood_threshold=b.ood_threshold, ood_info=man["ood"], data=man["data"],
                              training={**training, "source_bundle": man["version"]}, queue=queue,
                              algorithm=man["algorithm"],
                              parity_states=np.load(recorded, allow_pickle=False) if recorded else None)


def fine_tune_from_log(bundle: str | Path, data: str | Path, out_dir: str | Path, *, seed: int = 0,
                       updates_per_transition: float = 1.0, max_updates: int | None = None,
                       continuing: bool = False, overrides: Mapping[str, Any] | None = None,
                       alpha_by_behaviour: bool = True, progress=None) -> Path:
    """Algorithm 5's online phase on transitions the building already logged (the daemon's store
    export, ``service.learning.export``), continuing from a WISMAQ bundle's warm-start checkpoint.

    The log is replayed in tick order, as the transitions arrived: each tick's transitions are
    pushed into the bounded queue (the oldest leave first) and followed by
    ``updates_per_transition`` x (transitions of the tick) gradient updates, every batch holding
    the newest transition (CER). Nothing here acts: the actions are the ones the serving policy
    wrote (with ``REGULA_EXPLORATION_NOISE``, pi(s) + eps). ``max_updates`` caps the total
    (the replay is then thinned evenly). ``continuing``: not_done = 1 for every transition (use
    it when the offline phase was trained with terminals off).

    ``alpha_by_behaviour`` (not in the dissertation; on by default here): algorithm 5 drops the BC
    weight to alpha_online because online the queue fills with the policy's *own* actions. On a
    building the OOD check and the operators often keep the policy from deciding, and the log is
    then mostly another controller's: TD3 with alpha = 0 on such data is offline RL without its
    constraint, and the actor runs to the corners of the action box (extrapolation error). So the
    BC weight is alpha_online + (alpha - alpha_online) x (share of logged actions the policy did
    not decide, ``sources`` of the export): the paper's schedule when the policy ran every zone,
    TD3+BC's when it ran none. Returns the new bundle's path.
    """
    from policies.rl.common import load_dataset

    t0 = time.perf_counter()
    torch.manual_seed(seed)
    agent, mean, std, queue = load_checkpoint(bundle, overrides)
    if queue is None:  # an offline bundle saved without its queue: start from an empty one
        queue = agent.make_queue(agent.cfg.min_queue)
    learner = WismaqLearner(agent, queue, name="wismaq", seed=seed)
    ds = load_dataset(data)
    with np.load(data, allow_pickle=False) as z:
        tick_times = z["tick_times"] if "tick_times" in z.files else np.zeros(len(ds), dtype=str)
        sources = z["sources"] if "sources" in z.files else np.full(len(ds), "policy")
    if len(ds) == 0:
        raise ValueError("no transitions to fine-tune on")
    own_share = float(np.mean(sources == "policy"))
    if alpha_by_behaviour:
        c = agent.cfg
        agent.alpha = c.alpha_online + (c.alpha - c.alpha_online) * (1.0 - own_share)
    if ds.obs_dim != agent.state_dim or ds.act_dim != agent.action_dim:
        raise ValueError(f"dataset is {ds.obs_dim}x{ds.act_dim}, the bundle's agent {agent.state_dim}x{agent.action_dim}")
    order = np.argsort(tick_times, kind="stable")  # the export is zone-major; replay in time order
    s = ((ds.observations[order] - mean) / std).astype(np.float32)
    s2 = ((ds.next_observations[order] - mean) / std).astype(np.float32)
    a, r = ds.actions[order], ds.rewards[order]
    nd = np.ones(len(ds), np.float32) if continuing else 1.0 - ds.terminals[order]
    _, starts = np.unique(tick_times[order], return_index=True)
    bounds = list(np.append(np.sort(starts), len(ds)))
    total = int(round(updates_per_transition * len(ds)))
    if max_updates is not None:
        total = min(total, int(max_updates))
    n_updates, owed, last_metrics = 0, 0.0, {}
    per_transition = total / len(ds)
    for i in range(len(bounds) - 1):
        lo, hi = bounds[i], bounds[i + 1]
        learner.queue.add_batch(s[lo:hi], a[lo:hi], r[lo:hi], s2[lo:hi], nd[lo:hi])  # store t, drop the oldest
        owed += per_transition * (hi - lo)
        while owed >= 1.0:
            last_metrics = learner.train_step()
            n_updates += 1
            owed -= 1.0
        if progress is not None:
            progress(hi, len(ds), last_metrics)
    while n_updates < total:  # what float rounding of the per-tick share left owed
        last_metrics = learner.train_step()
        n_updates += 1
    training = {"phase": "online-from-log", "seed": seed, "updates": n_updates, "transitions": len(ds),
                "ticks": len(bounds) - 1, "updates_per_transition": per_transition, "continuing": continuing,
                "policy_decided_share": round(own_share, 4), "bc_alpha": agent.alpha,
                "data": {"sha256": ds.sha256, "source": ds.source},
                "final_metrics": {k: v for k, v in last_metrics.items() if math.isfinite(v)},
                "wall_s": round(time.perf_counter() - t0, 2), "torch_threads": torch.get_num_threads()}
    return save_like(learner.agent, learner.queue, bundle, mean, std, out_dir, training)
