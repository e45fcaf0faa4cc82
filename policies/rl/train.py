"""Train one offline-RL algorithm on a dataset and write a policy bundle (policies.rl.bundle).

    train("td3bc", "export.npz", steps=100_000, seed=0, out_dir="bundles/td3bc-0")

Learning curves (mean of each metric over every ``log_every`` steps, plus each evaluation's dict)
go to ``curves.csv`` and ``curves.png`` in the bundle directory and are checksummed with it.

Residual mode (``residual_base="rbc_min_airflow"`` | ``"g36"`` | ``"rbc"``; policies.features):
the networks learn a bounded correction to that rule instead of the command. The targets are the
logged action minus the rule's action at the logged state (:func:`residual_dataset`; the rule's
actions come from the export, ``base_actions_raw_<rule>``, or for algorithm 4 from the state when
the export has none), in units of the bounds and clipped to them. RUBICON's reference policy
pi_rbc (eq. 4.4) is then the correction 0: the rule itself. The bundle records
``action_mode: residual`` and ``base_rule``.

RUBICON in residual mode against the dissertation (ch. 4, eq. 4.3-4.4, algorithm 3; table B.9):
eq. 4.4 picks, per mini-batch, the reference with the higher mean Q between pi_b(s) (the logged
action) and pi_rbc(s) (the rule's); with the base = pi_rbc = the site's fallback, pi_rbc(s) is the
correction 0 and pi_b(s) the logged correction, so eq. 4.3-4.4 are unchanged, written in the
correction space: the actor is pulled toward "do what the rule does" or "do what was logged",
whichever the critic rates higher, exactly as in the absolute space. Two differences, both of
scale, not of form: (1) the squared distance xi (pi(s) - pi_Qmax(s))^2 is measured in units of the
bounds (1.5 K, 1 K, 25 % of the airflow range) instead of the safe box's half-widths (about 5 K,
5.5 K, 50 %), so the same xi = 1 (table B.9) holds the policy 3-5x closer (per unit) to its
reference; (2) a logged action farther from the rule than the bound enters the critic clipped to
the bound (the bundle records the share, ``targets_clipped_share_in_file``). The critic sees the
policy input only, as in absolute mode; the rule's action is a function of the full state (it
reads the context), so Q(s, correction) is what it is for the rule the policy will run on.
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

from policies.features import (ACTION_MODE_ABSOLUTE, ACTION_MODE_RESIDUAL, RESIDUAL_BOUNDS, denormalize_actions,
                               normalize_actions, policy_inputs, residual_targets)
from policies.rl import bundle as bundle_mod
from policies.rl.algorithm import Algorithm
from policies.rl.common import (BASE_ACTIONS_PREFIX, NORM_EPS, Dataset, DatasetError, EvalFn, ReplayBuffer, VAEScore,
                                fit_vae, load_dataset, set_seed)
from policies.rl.registry import ALGORITHMS, algorithm  # noqa: F401 - ALGORITHMS stays importable from here

OOD_PERCENTILE = 99.0
OOD_CALIBRATION_PAIRS = 20_000
OOD_VAE_HIDDEN = (256, 256)  # the separate (s, a) VAE of TD3+BC / RUBICON bundles
OOD_VAE_MAX_STEPS = 20_000
OOD_WARM_VAE_MIN_STEPS = 500  # a warm-started VAE: a quarter of the policy's steps, at least this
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


def residual_dataset(ds: Dataset, base_rule: str) -> tuple[Dataset, dict]:
    """``ds`` with its actions replaced by the residual targets to ``base_rule`` (in [-1, 1]: the
    logged action minus the rule's at the logged state, over policies.features.RESIDUAL_BOUNDS,
    clipped); and what was done (recorded in the bundle)."""
    from policies.rbc import BASE_RULES, SITE_RULES, base_rule_config, rbc_actions

    if base_rule not in SITE_RULES:
        raise ValueError(f"unknown residual base rule {base_rule!r}; one of {list(SITE_RULES)}")
    if ds.full_observations is None:
        raise DatasetError("residual training needs a Regula export (full states with their context): the base "
                           "rule's action is computed from it")
    full = ds.full_observations.astype(np.float64)
    key = BASE_ACTIONS_PREFIX + base_rule
    if key in ds.extra:
        base, origin = np.asarray(ds.extra[key], dtype=np.float64), "export (the site's rule settings)"
    elif base_rule in BASE_RULES:
        base, origin = rbc_actions(full, base_rule_config(base_rule)), "the state (the rule's default settings)"
    else:
        raise DatasetError(f"the dataset has no {key!r}: {base_rule}'s actions need the site's history replayed - "
                           "export it with the site (service.learning.export.export_dataset(..., site=SITE); "
                           "`regula export` and `regula dataset generate` do with the site file)")
    missing = ~np.isfinite(base).all(axis=1)
    logged = denormalize_actions(ds.actions.astype(np.float64), full)
    targets, clipped = residual_targets(logged, np.where(missing[:, None], logged, base), full)
    targets[missing] = 0.0  # no rule action recorded (a zone the replay did not see): no correction learned
    out = Dataset(ds.observations, targets.astype(np.float32), ds.rewards, ds.next_observations, ds.terminals,
                  ds.timeouts, ds.spec, ds.sha256, ds.source, dict(ds.extra), ds.full_observations)
    info = {"base_rule": base_rule, "bounds": dict(RESIDUAL_BOUNDS), "base_actions_from": origin,
            "targets_clipped_share_in_file": round(float(clipped.mean()), 6) if len(clipped) else 0.0,
            "rows_without_base_action": int(missing.sum()),
            "mean_abs_target": [round(float(x), 6) for x in np.abs(targets).mean(0)] if len(targets) else []}
    return out, info


def build(algo: str, ds: Dataset, seed: int, overrides: Mapping[str, Any] | None = None,
          warm_start: "str | Path | None" = None, residual_base: str | None = None
          ) -> tuple[Algorithm, ReplayBuffer, torch.Generator]:
    """(algorithm instance, replay buffer, generator) - seeded, ready to ``update``.

    ``warm_start``: a bundle of the same algorithm written by :func:`train`; its networks and its
    normalization are loaded (the optimizers start fresh). ``residual_base``: ``ds`` holds residual
    targets to this rule (:func:`residual_dataset`); RUBICON's pi_rbc is then the correction 0."""
    cfg = make_config(algo, overrides)
    g = set_seed(seed)
    ck = load_weights(warm_start, algo, residual_base) if warm_start is not None else None
    norm = (ck["mean"].numpy(), ck["std"].numpy()) if ck is not None else None
    cls = algorithm(algo)
    # RUBICON: pi_rbc is the site's fallback rule, named in its config (base_rule) and bundle
    base_rule = getattr(cfg, "base_rule", None) if cls.needs_rbc else None
    recorded = None
    if cls.needs_rbc and residual_base is not None:
        if base_rule != residual_base:
            raise ValueError(f"{algo} regularizes toward base_rule {base_rule!r} but the policy is residual to "
                             f"{residual_base!r}: they must be the same rule")
    elif cls.needs_rbc and base_rule and BASE_ACTIONS_PREFIX + base_rule in ds.extra:
        from policies.rbc import BASE_RULES

        if base_rule not in BASE_RULES:  # g36: the export's replay of the rule (not a function of one state)
            recorded = np.asarray(ds.extra[BASE_ACTIONS_PREFIX + base_rule], dtype=np.float64)
    elif cls.needs_rbc and base_rule is not None and base_rule not in ("rbc", "rbc_min_airflow"):
        raise DatasetError(f"{algo} toward {base_rule!r} needs that rule's actions in the export "
                           f"({BASE_ACTIONS_PREFIX}{base_rule}); export with the site")
    computed = cls.needs_rbc and residual_base is None and recorded is None
    buf = ReplayBuffer(ds, g, with_rbc=(base_rule or True) if computed else False, norm=norm)
    if cls.needs_rbc and residual_base is not None:
        # eq. 4.4 in correction space: pi_rbc(s) = the base rule itself = correction 0
        buf.rbc = torch.zeros_like(buf.act)
    elif recorded is not None:
        full = ds.full_observations.astype(np.float64)
        ok = np.isfinite(recorded).all(axis=1)
        unit = normalize_actions(np.where(ok[:, None], recorded, denormalize_actions(ds.actions, full)), full)
        buf.rbc = torch.from_numpy(np.clip(unit, -1.0, 1.0).astype(np.float32))
    agent = cls(ds.obs_dim, ds.act_dim, cfg, g)
    if ck is not None:
        try:
            for name, module in agent.modules().items():
                module.load_state_dict(ck["modules"][name])
        except (KeyError, RuntimeError) as exc:  # another architecture (hidden sizes, dims)
            raise ValueError(f"cannot warm-start {algo} from {warm_start}: the networks differ ({exc})"[:600]) from None
    return agent, buf, g


def load_weights(bundle_dir: "str | Path", algo: str, residual_base: str | None = None) -> dict:
    """The verified ``weights.pt`` of a bundle (checksummed in its manifest) for a warm start."""
    import io

    from policies.rl.bundle import load_bundle

    b = load_bundle(bundle_dir)  # verifies every checksum, weights.pt included
    if WEIGHTS_FILE not in b.manifest["files"]:
        raise ValueError(f"bundle {bundle_dir} has no {WEIGHTS_FILE}: it cannot be warm-started from")
    if b.manifest["algorithm"] != algo:
        raise ValueError(f"cannot warm-start {algo} from a {b.manifest['algorithm']} bundle")
    want = ACTION_MODE_RESIDUAL if residual_base is not None else ACTION_MODE_ABSOLUTE
    if b.action_mode != want or (residual_base is not None and b.base_rule != residual_base):
        have = b.action_mode + (f" to {b.base_rule}" if b.base_rule else "")
        raise ValueError(f"cannot warm-start a policy in {want} mode{f' to {residual_base}' if residual_base else ''} from "
                         f"bundle {bundle_dir} ({have}): its outputs mean something else")
    ck = torch.load(io.BytesIO((Path(bundle_dir) / WEIGHTS_FILE).read_bytes()), map_location="cpu", weights_only=True)
    if ck.get("format") != WEIGHTS_FORMAT:
        raise ValueError(f"{WEIGHTS_FILE} of {bundle_dir} has format {ck.get('format')!r}, not {WEIGHTS_FORMAT!r}")
    return ck


def _warm_vae_state(warm_start: "str | Path", algo: str, residual_base: str | None,
                    strict: bool = True) -> dict | None:
    """The separate OOD VAE's weights in the warm-start bundle's ``weights.pt`` (None when it has
    none: written before they were kept, or an algorithm whose scorer is its own VAE). Not
    ``strict``: None also for a bundle that cannot seed it (another algorithm or action mode: its
    VAE modelled other actions), and the VAE is fitted from scratch."""
    try:
        return load_weights(warm_start, algo, residual_base).get("ood_vae") or None
    except ValueError:
        if strict:
            raise
        return None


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
          sources: "tuple[str, ...] | list[str] | None" = None, residual_base: str | None = None,
          ood_warm_start: "str | Path | None" = None) -> Path:
    """Train ``algo`` for ``steps`` updates and save a bundle in ``out_dir``; return its path.

    ``eval_fn(act)`` - ``act(states_raw (N, STATE_DIM)) -> actions in [-1, 1]`` - is called every
    ``eval_every`` steps and at the end; its dict goes into the learning curve.
    ``ood_vae_steps`` (TD3+BC / RUBICON only): steps of the (s, a) VAE fitted for the OOD scorer
    (default min(max(steps, 2000), 20000)). ``warm_start``: continue from this bundle's networks
    (same algorithm and sizes; see :func:`build`). ``sources``: train only on the transitions these
    deciders logged (e.g. ``("native",)``: the building's own control, without operator episodes).
    ``residual_base``: learn a bounded correction to this rule (the site's fallback) instead of the
    command (module docstring); ``eval_fn``'s ``act`` then returns the corrections.
    ``ood_warm_start``: a bundle of the same algorithm whose separate OOD VAE (TD3+BC / RUBICON) the
    new one continues, the policy itself trained from scratch (a weekly full retrain); a
    ``warm_start`` continues its bundle's VAE anyway.
    """
    t0 = time.perf_counter()
    ds = load_dataset(dataset)
    n_all = len(ds)
    residual_info = None
    if residual_base is not None:
        ds, residual_info = residual_dataset(ds, residual_base)
        if "base_rule" in {f.name for f in fields(algorithm(algo).Config)}:
            hparams = {"base_rule": residual_base, **dict(hparams or {})}
    if sources:
        ds = ds.only_sources(tuple(sources))
    agent, buf, g = build(algo, ds, seed, hparams, warm_start, residual_base)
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
    t_ood = time.perf_counter()
    ood_vae_state = None  # the separate VAE's weights (TD3+BC / RUBICON), kept for a warm start
    vae_init = None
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
        # A warm start (or ood_warm_start) continues that bundle's VAE (it modelled the same
        # building's (s, a) pairs, some days fewer) for a quarter of the policy's steps: fitted
        # from scratch, 20k steps were ~40 % of a retrain's training child (docs/bench/deployment.md).
        if warm_start is not None:
            vae_init = _warm_vae_state(warm_start, algo, residual_base)
        elif ood_warm_start is not None:
            vae_init = _warm_vae_state(ood_warm_start, algo, residual_base, strict=False)
        if ood_vae_steps is not None:
            n_vae = ood_vae_steps
        elif vae_init is not None:
            n_vae = min(OOD_VAE_MAX_STEPS, max(OOD_WARM_VAE_MIN_STEPS, steps // 4))
        else:
            n_vae = min(OOD_VAE_MAX_STEPS, max(1_000, steps))
        vae = fit_vae(buf, n_vae, batch_size=256, hidden=OOD_VAE_HIDDEN, generator=ood_gen, indices=fit_idx,
                      init_state=vae_init)
        ood_vae_state = vae.state_dict()
        scorer = VAEScore(vae)
        ood_info = {"method": "vae_negative_elbo", "model": f"separate (s, a) VAE 256-256, {n_vae} steps"
                    + (" from the warm-start bundle's" if vae_init is not None else ""),
                    "score": score_desc, "calibration_set": "held-out 10% of the (s, a) pairs",
                    "vae_steps": n_vae, "vae_warm_start": vae_init is not None}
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
    ood_s = time.perf_counter() - t_ood

    # ---- learning curves
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    write_curves(rows, out / "curves.csv", out / "curves.png", title=f"{algo} seed {seed}")
    torch.save({"format": WEIGHTS_FORMAT, "algorithm": algo, "config": cfg.to_dict(), "modules": agent.module_states(),
                "mean": torch.from_numpy(buf.mean), "std": torch.from_numpy(buf.std),
                **({"ood_vae": ood_vae_state} if ood_vae_state is not None else {})}, out / WEIGHTS_FILE)
    final = {k: v for k, v in last_log.items() if k != "step"}
    training = {"steps": steps, "seed": seed, "batch_size": bs, "wall_s": round(time.perf_counter() - t0, 2),
                "steps_per_s": round(steps / max(train_wall, 1e-9), 2), "update_s": round(train_wall, 2),
                "ood_s": round(ood_s, 2), "final_metrics": final,
                "torch_threads": torch.get_num_threads()}
    if warm_start is not None:
        training["warm_start"] = str(warm_start)
    if ood_warm_start is not None and warm_start is None and vae_init is not None:
        training["ood_warm_start"] = str(ood_warm_start)
    if eval_fn is not None:
        evals = [r for r in rows if any(k.startswith("eval_") for k in r)]
        if evals:
            training["final_eval"] = {k: v for k, v in evals[-1].items() if k != "step"}
    data_info = {"sha256": ds.sha256, "source": ds.source, "n_transitions": len(ds),
                 "has_spec": ds.spec is not None}
    if sources:
        data_info.update(sources=list(sources), n_transitions_in_file=n_all)
    if residual_info is not None:
        residual_info["mean_abs_target"] = [round(float(x), 6) for x in buf.act.abs().mean(0).tolist()]
    return bundle_mod.save_bundle(
        out, algorithm=algo, policy=policy, scorer=scorer, mean=buf.mean, std=buf.std,
        ood_threshold=threshold, ood_info=ood_info, hyperparameters={**cfg.to_dict(), "norm_eps": NORM_EPS},
        data=data_info, training=training, extra_files=("curves.csv", "curves.png", WEIGHTS_FILE),
        state_dim=ds.obs_dim, action_dim=ds.act_dim, parity_states=ds.full_observations,
        action_mode=ACTION_MODE_RESIDUAL if residual_base is not None else ACTION_MODE_ABSOLUTE,
        base_rule=residual_base, residual_info=residual_info)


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
