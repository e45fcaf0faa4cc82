"""Training throughput: Regula's TD3+BC and BCQ (policies.rl) vs d3rlpy 2.8.1's TD3PlusBC and BCQ.

One seeded synthetic dataset of 100k transitions (STATE_DIM observations, 3-D actions in [-1, 1],
episodes of 1,000 steps), the same network sizes and mini-batch for both implementations:

  td3bc           batch 256, actor/critic 256-256, actor every 2nd step (table B.9 = d3rlpy defaults)
  td3bc_bf16      td3bc with our opt-in TD3BCConfig(precision="bf16") vs d3rlpy's fp32 td3bc
  bcq             batch 100, actor/critic 400-300, VAE 750-750, 10 sampled actions (tables A.2 / B.12)
  bcq_bf16t       bcq with our opt-in BCQConfig(precision="bf16-target") vs d3rlpy's fp32 bcq
  bcq_bf16        bcq with our opt-in BCQConfig(precision="bf16") (bf16 autocast throughout)
  bcq_d3rlpy_def  d3rlpy's BCQ defaults: batch 100, all nets 256-256, 100 sampled actions

steps/s = timed update steps (sampling included) / wall time, after a warm-up; best of --repeats.
Usage:  python bench/train_speed.py --json [FILE] [--steps N] [--threads 2] [--png FILE]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
import warnings
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import torch  # noqa: E402

from policies.features import STATE_DIM  # noqa: E402

N_TRANSITIONS = 100_000
EPISODE = 1_000
ACT_DIM = 3


def synthetic(seed: int = 0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    n_ep = N_TRANSITIONS // EPISODE
    obs_all = np.cumsum(rng.normal(0, 0.1, size=(n_ep, EPISODE + 1, STATE_DIM)), axis=1).astype(np.float32)
    obs = obs_all[:, :-1].reshape(-1, STATE_DIM)
    nobs = obs_all[:, 1:].reshape(-1, STATE_DIM)
    act = np.tanh(rng.normal(size=(N_TRANSITIONS, ACT_DIM))).astype(np.float32)
    rew = (-(act ** 2).sum(1) + 0.1 * obs[:, 0]).astype(np.float32)
    term = np.zeros(N_TRANSITIONS, np.float32)
    timeouts = np.zeros(N_TRANSITIONS, np.float32)
    timeouts[EPISODE - 1 :: EPISODE] = 1.0
    return {"observations": obs, "actions": act, "rewards": rew, "next_observations": nobs,
            "terminals": term, "timeouts": timeouts}


def ours(case: str, data: dict, steps: int, warmup: int) -> float:
    from policies.rl.bcq import BCQ, BCQConfig
    from policies.rl.common import ReplayBuffer, load_dataset, set_seed
    from policies.rl.td3bc import TD3BC, TD3BCConfig

    if case == "td3bc":
        cls, cfg = TD3BC, TD3BCConfig()
    elif case == "td3bc_bf16":
        cls, cfg = TD3BC, TD3BCConfig(precision="bf16")
    elif case == "bcq":
        cls, cfg = BCQ, BCQConfig()
    elif case == "bcq_bf16t":
        cls, cfg = BCQ, BCQConfig(precision="bf16-target")
    elif case == "bcq_bf16":
        cls, cfg = BCQ, BCQConfig(precision="bf16")
    else:
        cls, cfg = BCQ, BCQConfig(hidden=(256, 256), vae_hidden=(256, 256), n_samples=100, actor_lr=1e-3)
    g = set_seed(0, deterministic=False)
    buf = ReplayBuffer(load_dataset(data), g)
    algo = cls(STATE_DIM, ACT_DIM, cfg, g)
    for _ in range(warmup):
        algo.update(buf.sample(cfg.batch_size))
    t = time.perf_counter()
    for _ in range(steps):
        m = algo.update(buf.sample(cfg.batch_size))
    float(m["critic_loss"])
    return steps / (time.perf_counter() - t)


def d3(case: str, data: dict, steps: int, warmup: int) -> float:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        import d3rlpy
        from d3rlpy.models.encoders import VectorEncoderFactory

    d3rlpy.seed(0)
    ds = d3rlpy.dataset.MDPDataset(data["observations"], data["actions"], data["rewards"],
                                   data["terminals"], data["timeouts"])
    if case in ("td3bc", "td3bc_bf16"):
        enc = VectorEncoderFactory([256, 256])
        cfg = d3rlpy.algos.TD3PlusBCConfig(batch_size=256, actor_encoder_factory=enc, critic_encoder_factory=enc,
                                           alpha=2.5, update_actor_interval=2)
        bs = 256
    elif case in ("bcq", "bcq_bf16t", "bcq_bf16"):
        enc = VectorEncoderFactory([400, 300])
        cfg = d3rlpy.algos.BCQConfig(batch_size=100, actor_encoder_factory=enc, critic_encoder_factory=enc,
                                     imitator_encoder_factory=VectorEncoderFactory([750, 750]),
                                     n_action_samples=10, actor_learning_rate=1e-4, critic_learning_rate=1e-3,
                                     lam=0.75, action_flexibility=0.05)
        bs = 100
    else:
        cfg = d3rlpy.algos.BCQConfig()  # defaults: batch 100, 256-256, 100 samples
        bs = 100
    algo = cfg.create(device="cpu:0")
    algo.build_with_dataset(ds)
    for _ in range(warmup):
        algo.update(ds.sample_transition_batch(bs))
    t = time.perf_counter()
    for _ in range(steps):
        algo.update(ds.sample_transition_batch(bs))
    return steps / (time.perf_counter() - t)


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--json", nargs="?", const="-", default=None, help="write JSON to FILE (or stdout)")
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--warmup", type=int, default=20)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--cases", default="td3bc,td3bc_bf16,bcq,bcq_bf16t,bcq_bf16,bcq_d3rlpy_def")
    ap.add_argument("--png", default=None, help="bar chart (default: next to the JSON file, or bench/train_speed.png)")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    data = synthetic(0)
    cases = [c for c in args.cases.split(",") if c]
    res: dict = {"threads": args.threads, "steps": args.steps, "transitions": N_TRANSITIONS,
                 "obs_dim": STATE_DIM, "act_dim": ACT_DIM, "torch": torch.__version__,
                 "cpu_count": os.cpu_count(), "load_avg_start": list(os.getloadavg()), "cases": {}}
    for case in cases:
        o = d = 0.0
        for _ in range(args.repeats):  # interleaved, best of: the machine is shared
            o = max(o, ours(case, data, args.steps, args.warmup))
            d = max(d, d3(case, data, args.steps, args.warmup))
        res["cases"][case] = {"ours_steps_per_s": round(o, 1), "d3rlpy_steps_per_s": round(d, 1),
                              "ratio": round(o / d, 2)}
        print(f"{case}: ours {o:.1f} steps/s, d3rlpy {d:.1f} steps/s, x{o / d:.2f}", file=sys.stderr)
    res["load_avg_end"] = list(os.getloadavg())
    text = json.dumps(res, indent=2)
    if args.json in (None, "-"):
        print(text)
    else:
        Path(args.json).write_text(text + "\n")
        print(text)
    png = args.png or (str(Path(args.json).with_suffix(".png")) if args.json not in (None, "-")
                       else str(Path(__file__).with_name("train_speed.png")))
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.5))
    x = np.arange(len(cases))
    ax.bar(x - 0.2, [res["cases"][c]["ours_steps_per_s"] for c in cases], 0.4, label="Regula (policies.rl)")
    ax.bar(x + 0.2, [res["cases"][c]["d3rlpy_steps_per_s"] for c in cases], 0.4, label="d3rlpy 2.8.1")
    for i, c in enumerate(cases):
        ax.text(i - 0.2, res["cases"][c]["ours_steps_per_s"], f"x{res['cases'][c]['ratio']}", ha="center",
                va="bottom", fontsize=8)
    ax.set_xticks(x, cases)
    ax.set_ylabel("update steps / s")
    ax.set_title(f"Offline-RL training speed, CPU, {args.threads} threads, 100k transitions")
    ax.legend()
    fig.tight_layout()
    fig.savefig(png, dpi=120)
    plt.close(fig)
    return res


if __name__ == "__main__":
    main()
