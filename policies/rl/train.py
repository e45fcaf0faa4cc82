"""Train one offline-RL algorithm on a dataset and write a policy bundle (policies.rl.bundle).

    train("td3bc", "export.npz", steps=100_000, seed=0, out_dir="bundles/td3bc-0")

Learning curves (mean of each metric over every ``log_every`` steps, plus each evaluation's dict)
go to ``curves.csv`` and ``curves.png`` in the bundle directory and are checksummed with it.
"""

from __future__ import annotations

import csv
import math
import time
from dataclasses import fields
from pathlib import Path
from typing import Any, Callable, Mapping

import numpy as np
import torch

from policies.features import policy_inputs
from policies.rl import bundle as bundle_mod
from policies.rl.algorithm import Algorithm
from policies.rl.common import NORM_EPS, Dataset, EvalFn, ReplayBuffer, VAEScore, fit_vae, load_dataset, set_seed
from policies.rl.registry import ALGORITHMS, algorithm  # noqa: F401 - ALGORITHMS stays importable from here

OOD_PERCENTILE = 99.0
OOD_CALIBRATION_PAIRS = 20_000
WEIGHTS_FILE = "weights.pt"  # every network of the agent (targets, VAE), for a warm start
WEIGHTS_FORMAT = "regula-weights/1"


def make_config(algo: str, overrides: Mapping[str, Any] | None = None):
    """The algorithm's frozen config with ``overrides`` (unknown keys raise ValueError)."""
    cls = algorithm(algo).Config
    names = {f.name: f for f in fields(cls)}
    kw: dict[str, Any] = {}
    for k, v in (overrides or {}).items():
        if k not in names:
            raise ValueError(f"{algo} has no hyper-parameter {k!r}; known: {sorted(names)}")
        kw[k] = tuple(v) if isinstance(v, list) else v
    return cls(**kw)


def build(algo: str, ds: Dataset, seed: int, overrides: Mapping[str, Any] | None = None,
          warm_start: "str | Path | None" = None) -> tuple[Algorithm, ReplayBuffer, torch.Generator]:
    """(algorithm instance, replay buffer, generator) - seeded, ready to ``update``.

    ``warm_start``: a bundle of the same algorithm written by :func:`train`; its networks and its
    normalization are loaded (the optimizers start fresh)."""
    cfg = make_config(algo, overrides)
    g = set_seed(seed)
    ck = load_weights(warm_start, algo) if warm_start is not None else None
    norm = (ck["mean"].numpy(), ck["std"].numpy()) if ck is not None else None
    cls = algorithm(algo)
    # RUBICON: pi_rbc is the site's fallback rule, named in its config (base_rule) and bundle
    base_rule = getattr(cfg, "base_rule", None) if cls.needs_rbc else None
    buf = ReplayBuffer(ds, g, with_rbc=(base_rule or True) if cls.needs_rbc else False, norm=norm)
    agent = cls(ds.obs_dim, ds.act_dim, cfg, g)
    if ck is not None:
        try:
            for name, module in agent.modules().items():
                module.load_state_dict(ck["modules"][name])
        except (KeyError, RuntimeError) as exc:  # another architecture (hidden sizes, dims)
            raise ValueError(f"cannot warm-start {algo} from {warm_start}: the networks differ ({exc})"[:600]) from None
    return agent, buf, g


def load_weights(bundle_dir: "str | Path", algo: str) -> dict:
    """The verified ``weights.pt`` of a bundle (checksummed in its manifest) for a warm start."""
    import io

    from policies.rl.bundle import load_bundle

    b = load_bundle(bundle_dir)  # verifies every checksum, weights.pt included
    if WEIGHTS_FILE not in b.manifest["files"]:
        raise ValueError(f"bundle {bundle_dir} has no {WEIGHTS_FILE}: it cannot be warm-started from")
    if b.manifest["algorithm"] != algo:
        raise ValueError(f"cannot warm-start {algo} from a {b.manifest['algorithm']} bundle")
    ck = torch.load(io.BytesIO((Path(bundle_dir) / WEIGHTS_FILE).read_bytes()), map_location="cpu", weights_only=True)
    if ck.get("format") != WEIGHTS_FORMAT:
        raise ValueError(f"{WEIGHTS_FILE} of {bundle_dir} has format {ck.get('format')!r}, not {WEIGHTS_FORMAT!r}")
    return ck


def _policy_fn(agent: Algorithm, buf: ReplayBuffer, eval_gen: torch.Generator) -> Callable[[np.ndarray], np.ndarray]:
    pol = agent.export_policy(eval_gen)  # any draws it fixes (BCQ's latents) come from a generator of its own
    mean, std = torch.from_numpy(buf.mean), torch.from_numpy(buf.std)

    def act(states_raw: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            s = (torch.as_tensor(policy_inputs(states_raw), dtype=torch.float32) - mean) / std
            return pol(s).clamp(-1, 1).double().numpy()

    return act


def _progress(enabled: bool):
    if not enabled:
        return None
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    return Progress(TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(),
                    TextColumn("{task.fields[info]}"), TimeRemainingColumn(), transient=False)


def train(algo: str, dataset: "str | Path | Mapping | Dataset", steps: int, seed: int, out_dir: str | Path,
          hparams: Mapping[str, Any] | None = None, eval_fn: EvalFn | None = None, *,
          eval_every: int = 5_000, log_every: int | None = None, progress: bool = True,
          ood_vae_steps: int | None = None, warm_start: "str | Path | None" = None,
          sources: "tuple[str, ...] | list[str] | None" = None) -> Path:
    """Train ``algo`` for ``steps`` updates and save a bundle in ``out_dir``; return its path.

    ``eval_fn(act)`` - ``act(states_raw (N, STATE_DIM)) -> actions in [-1, 1]`` - is called every
    ``eval_every`` steps and at the end; its dict goes into the learning curve.
    ``ood_vae_steps`` (TD3+BC / RUBICON only): steps of the (s, a) VAE fitted for the OOD scorer
    (default min(max(steps, 2000), 20000)). ``warm_start``: continue from this bundle's networks
    (same algorithm and sizes; see :func:`build`). ``sources``: train only on the transitions these
    deciders logged (e.g. ``("native",)``: the building's own control, without operator episodes).
    """
    t0 = time.perf_counter()
    ds = load_dataset(dataset)
    n_all = len(ds)
    if sources:
        ds = ds.only_sources(tuple(sources))
    agent, buf, g = build(algo, ds, seed, hparams, warm_start)
    cfg = agent.cfg
    bs = cfg.batch_size
    log_every = log_every or max(1, min(1000, steps // 100))
    eval_gen = torch.Generator().manual_seed(seed + 1)
    rows: list[dict[str, float]] = []
    pending: list[dict[str, torch.Tensor]] = []
    last_log: dict[str, float] = {}

    def flush(step: int) -> None:
        nonlocal last_log
        if not pending:
            return
        keys = pending[0].keys()
        stacked = {k: torch.stack([m[k] for m in pending]).float() for k in keys}
        row = {"step": float(step)}
        for k, v in stacked.items():
            row[k] = float(v.nanmean()) if torch.isfinite(v).any() else math.nan
        rows.append(row)
        last_log = row
        pending.clear()

    def evaluate(step: int) -> None:
        if eval_fn is None:
            return
        res = eval_fn(_policy_fn(agent, buf, eval_gen))
        rows.append({"step": float(step), **{f"eval_{k}": float(v) for k, v in dict(res).items()}})

    bar = _progress(progress)
    task = bar.add_task(f"{algo} seed {seed}", total=steps, info="") if bar else None
    if bar:
        bar.start()
    t_train = time.perf_counter()
    try:
        for step in range(1, steps + 1):
            pending.append(agent.update(buf.sample(bs)))
            if step % log_every == 0 or step == steps:
                flush(step)
                if bar:
                    info = " ".join(f"{k}={last_log[k]:.3g}" for k in ("critic_loss", "q_mean", "vae_loss")
                                    if k in last_log)
                    bar.update(task, completed=step, info=info)
            if eval_fn is not None and (step % eval_every == 0 or step == steps):
                evaluate(step)
    finally:
        if bar:
            bar.stop()
    train_wall = time.perf_counter() - t_train

    # ---- OOD scorer and its threshold
    ood_gen = torch.Generator().manual_seed(seed + 2)
    perm = torch.randperm(buf.n, generator=ood_gen)
    scorer = agent.export_scorer()
    score_desc = "||D(s, mu(s,a)) - a||^2 + 0.5 KL(q(z|s,a) || N(0,1)), evaluated at (s, a = pi(s))"
    if scorer is not None:
        calib = perm[:OOD_CALIBRATION_PAIRS]
        ood_info = {"method": "vae_negative_elbo", "model": "the algorithm's own conditional VAE (BCQ generator)",
                    "score": score_desc, "calibration_set": "training (s, a) pairs"}
    else:
        # TD3+BC / RUBICON have no generative model: fit a small (s, a) VAE on 90% of the data and
        # calibrate on the held-out 10% (a VAE's score on its own training pairs is optimistic).
        n_hold = max(1, min(OOD_CALIBRATION_PAIRS, buf.n // 10))
        calib, fit_idx = perm[:n_hold], perm[n_hold:]
        n_vae = ood_vae_steps if ood_vae_steps is not None else min(20_000, max(1_000, steps))
        vae = fit_vae(buf, n_vae, batch_size=256, hidden=(256, 256), generator=ood_gen, indices=fit_idx)
        scorer = VAEScore(vae)
        ood_info = {"method": "vae_negative_elbo", "model": f"separate (s, a) VAE 256-256, {n_vae} steps",
                    "score": score_desc, "calibration_set": "held-out 10% of the (s, a) pairs"}
    policy = agent.export_policy(ood_gen)
    with torch.no_grad():
        s, a = buf.obs[calib], buf.act[calib]
        data_scores = scorer(s, a).double().numpy()
        pol_scores = scorer(s, policy(s).clamp(-1, 1)).double().numpy()
    # "data": the percentile of the logged (s, a) pairs' scores - an RL policy's action outside the
    # data's support is flagged. "policy" (BC): the percentile of (s, pi(s)) on held-out familiar
    # states - an imitation's actions are in support by construction, and with a near-deterministic
    # controller the data pairs' scores are so tight that a faithful clone's small fit error alone
    # flags ~19 % of familiar states (measured on 28 native June days): the check then no longer
    # says "unfamiliar state" and the fallback takes over a fifth of the decisions.
    calibration = getattr(agent, "ood_calibration", "data")
    calib_scores = pol_scores if calibration == "policy" else data_scores
    threshold = float(np.percentile(calib_scores, OOD_PERCENTILE))
    ood_info.update({"calibration": f"{OOD_PERCENTILE:g}th percentile of the score on {len(calib)} "
                                    + ("(s, pi(s)) pairs of held-out states" if calibration == "policy"
                                       else "(s, a) pairs"),
                     "calibrated_on": calibration, "percentile": OOD_PERCENTILE,
                     "data_pairs_threshold": float(np.percentile(data_scores, OOD_PERCENTILE)),
                     "policy_ood_rate_on_calibration_states": float((pol_scores > threshold).mean())})

    # ---- learning curves
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    write_curves(rows, out / "curves.csv", out / "curves.png", title=f"{algo} seed {seed}")
    torch.save({"format": WEIGHTS_FORMAT, "algorithm": algo, "config": cfg.to_dict(), "modules": agent.module_states(),
                "mean": torch.from_numpy(buf.mean), "std": torch.from_numpy(buf.std)}, out / WEIGHTS_FILE)
    final = {k: v for k, v in last_log.items() if k != "step"}
    training = {"steps": steps, "seed": seed, "batch_size": bs, "wall_s": round(time.perf_counter() - t0, 2),
                "steps_per_s": round(steps / max(train_wall, 1e-9), 2), "final_metrics": final,
                "torch_threads": torch.get_num_threads()}
    if warm_start is not None:
        training["warm_start"] = str(warm_start)
    if eval_fn is not None:
        evals = [r for r in rows if any(k.startswith("eval_") for k in r)]
        if evals:
            training["final_eval"] = {k: v for k, v in evals[-1].items() if k != "step"}
    data_info = {"sha256": ds.sha256, "source": ds.source, "n_transitions": len(ds),
                 "has_spec": ds.spec is not None}
    if sources:
        data_info.update(sources=list(sources), n_transitions_in_file=n_all)
    return bundle_mod.save_bundle(
        out, algorithm=algo, policy=policy, scorer=scorer, mean=buf.mean, std=buf.std,
        ood_threshold=threshold, ood_info=ood_info, hyperparameters={**cfg.to_dict(), "norm_eps": NORM_EPS},
        data=data_info, training=training, extra_files=("curves.csv", "curves.png", WEIGHTS_FILE),
        state_dim=ds.obs_dim, action_dim=ds.act_dim, parity_states=ds.full_observations)


def write_curves(rows: list[dict[str, float]], csv_path: Path, png_path: Path, title: str = "") -> None:
    keys: list[str] = ["step"]
    for r in rows:
        for k in r:
            if k not in keys:
                keys.append(k)
    with open(csv_path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(keys)
        for r in rows:
            w.writerow(["" if (k not in r or not math.isfinite(r[k])) else repr(r[k]) for k in keys])
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    metrics = [k for k in keys if k != "step"]
    ncol = 3
    nrow = max(1, math.ceil(len(metrics) / ncol))
    fig, axes = plt.subplots(nrow, ncol, figsize=(4 * ncol, 2.6 * nrow), squeeze=False)
    for ax, k in zip(axes.flat, metrics):
        pts = [(r["step"], r[k]) for r in rows if k in r and math.isfinite(r[k])]
        if pts:
            x, y = zip(*pts)
            ax.plot(x, y, marker="o" if k.startswith("eval_") else None, ms=3)
        ax.set_title(k, fontsize=9)
        ax.set_xlabel("step", fontsize=8)
    for ax in list(axes.flat)[len(metrics):]:
        ax.axis("off")
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(png_path, dpi=90)
    plt.close(fig)
