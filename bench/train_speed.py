"""Training throughput: Regula's TD3+BC and BCQ (policies.rl) vs d3rlpy 2.8.1's TD3PlusBC and BCQ, and
Regula's own BCM / RUBICON / BC, on one CPU thread; with the matrix-multiply floor of each step.

One seeded synthetic dataset of 100k transitions (STATE_DIM-column states of which the networks see
the INPUT_DIM policy inputs - d3rlpy is given the same INPUT_DIM columns -, 3-D actions in [-1, 1],
episodes of 1,000 steps), the same network sizes and mini-batch for both implementations:

  td3bc           batch 256, actor/critic 256-256, actor every 2nd step (table B.9 = d3rlpy defaults)
  bcq             batch 100, actor/critic 400-300, VAE 750-750, 10 sampled actions (tables A.2 / B.12)
  bcq_d3rlpy_def  d3rlpy's BCQ defaults: batch 100, all nets 256-256, 100 sampled actions
  td3bc_bf16, bcq_bf16t, bcq_bf16   our opt-in bfloat16 options vs d3rlpy's fp32 (run by default only
                  on a CPU with AVX512-BF16 or AMX: elsewhere bfloat16 matmuls are emulated)
Regula only (no d3rlpy counterpart): bcm (BCQ + Munchausen target, table A.2), rubicon (TD3+BC with
the base rule, table B.9), bc (BCQ's VAE alone, table B.12).

Timing. The machine is shared, so each case alternates the two implementations in --rounds rounds
(A B, then B A, ...) of at least --min-seconds each, and reports every round's steps/s by wall clock
and by the thread's own CPU time (time.thread_time: what the step cost this thread, less sensitive to
other processes than the wall clock), the median ratio and its min-max over rounds.

Floor. The floating-point work of a step is counted (torch.utils.flop_counter, forward and backward)
for both implementations, and every matrix multiply and optimizer kernel one of our steps issues
(mm/addmm/bmm/baddbmm, fused Adam, the targets' Polyak lerp: FLOOR_OP_NAMES) is recorded (shape,
strides) and replayed alone on random operands in each round. ``floor_cpu_steps_per_s`` is the rate
at which those ops alone run on this machine at that moment; ``ceiling_ratio`` = that floor over
d3rlpy's measured rate: the ratio no implementation of the same networks, batch and optimizer could
exceed by trimming everything else (activations, losses, sampling, Python); ``floor_share`` = the
fraction of our step spent in the floor ops.

Usage:  python bench/train_speed.py --json docs/bench/train_speed.json [--rounds 5] [--min-seconds 8]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time
import warnings
from pathlib import Path
from statistics import median

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import torch  # noqa: E402
from torch.utils._python_dispatch import TorchDispatchMode  # noqa: E402
from torch.utils.flop_counter import FlopCounterMode  # noqa: E402

from policies.features import INPUT_INDEX, STATE_DIM  # noqa: E402

N_TRANSITIONS = 100_000
EPISODE = 1_000
ACT_DIM = 3
DATA_SEED = 0
ALGO_SEED = 0
VS_D3RLPY = ("td3bc", "td3bc_bf16", "bcq", "bcq_bf16t", "bcq_bf16", "bcq_d3rlpy_def")
BF16_CASES = ("td3bc_bf16", "bcq_bf16t", "bcq_bf16")
REGULA_ONLY = ("bcm", "rubicon", "bc")
# the offline protocol's training plan (issue 15, item 7): seeds x steps for the shipped algorithms
# and the baselines, on two cores
PLAN_SEEDS, PLAN_STEPS, PLAN_CORES = 3, 50_000, 2
PLAN_ALGOS = ("bcm", "rubicon", "td3bc", "bcq", "bc")


def synthetic(seed: int = DATA_SEED) -> dict[str, np.ndarray]:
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


def cpu_has_bf16() -> bool:
    """AVX512-BF16 or AMX-BF16 in /proc/cpuinfo (where bfloat16 matmuls run natively)."""
    try:
        flags = Path("/proc/cpuinfo").read_text()
    except OSError:
        return False
    return "avx512_bf16" in flags or "amx_bf16" in flags


def cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor()


def git_commit() -> str:
    try:
        sha = subprocess.run(["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True, text=True,
                             check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=ROOT,
                               capture_output=True, text=True, check=False).stdout.strip()
        return sha + ("-dirty" if dirty else "")
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


# ----------------------------------------------------------------------------------- runners
# A runner is (name, step) where step() does one update on a fresh mini-batch (sampling included).


def ours(case: str, data: dict):
    from policies.rl.bc import BC, BCConfig
    from policies.rl.bcm import BCM, BCMConfig
    from policies.rl.bcq import BCQ, BCQConfig
    from policies.rl.common import ReplayBuffer, load_dataset, set_seed
    from policies.rl.rubicon import RUBICON, RUBICONConfig
    from policies.rl.td3bc import TD3BC, TD3BCConfig

    cls, cfg = {
        "td3bc": (TD3BC, TD3BCConfig()),
        "td3bc_bf16": (TD3BC, TD3BCConfig(precision="bf16")),
        "bcq": (BCQ, BCQConfig()),
        "bcq_bf16t": (BCQ, BCQConfig(precision="bf16-target")),
        "bcq_bf16": (BCQ, BCQConfig(precision="bf16")),
        "bcq_d3rlpy_def": (BCQ, BCQConfig(hidden=(256, 256), vae_hidden=(256, 256), n_samples=100, actor_lr=1e-3)),
        "bcm": (BCM, BCMConfig()),
        "rubicon": (RUBICON, RUBICONConfig()),
        "bc": (BC, BCConfig()),
    }[case]
    g = set_seed(ALGO_SEED, deterministic=False)
    buf = ReplayBuffer(load_dataset(data), g, with_rbc=cls.needs_rbc)
    algo = cls(buf.obs.shape[1], ACT_DIM, cfg, g)
    bs = cfg.batch_size

    def step():
        return algo.update(buf.sample(bs))

    return step


def d3(case: str, data: dict):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        import d3rlpy
        from d3rlpy.models.encoders import VectorEncoderFactory

    d3rlpy.seed(ALGO_SEED)
    ds = d3rlpy.dataset.MDPDataset(np.ascontiguousarray(data["observations"][:, INPUT_INDEX]), data["actions"],
                                   data["rewards"], data["terminals"], data["timeouts"])
    if case.startswith("td3bc"):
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
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        algo.build_with_dataset(ds)

    def step():
        return algo.update(ds.sample_transition_batch(bs))

    return step


# ----------------------------------------------------------------------------------- measuring


def timed(step, min_seconds: float, min_steps: int) -> dict:
    """Run ``step`` for at least min_seconds and min_steps; steps/s by wall clock and thread CPU time."""
    n = 0
    t0, c0 = time.perf_counter(), time.thread_time()
    while True:
        step()
        n += 1
        if n >= min_steps and time.perf_counter() - t0 >= min_seconds:
            break
    wall, cpu = time.perf_counter() - t0, time.thread_time() - c0
    return {"steps": n, "wall_steps_per_s": n / wall, "cpu_steps_per_s": n / cpu}


def flops_per_step(step, n: int = 2) -> float:
    with FlopCounterMode(display=False) as fc:
        for _ in range(n):
            step()
    return fc.get_total_flops() / n


# The work no implementation of the same networks, batch and optimizer can skip: the matrix multiplies
# (forward and backward) and the optimizer's parameter updates (Adam, and the targets' Polyak average).
_FLOOR_OPS = {torch.ops.aten.mm.default, torch.ops.aten.addmm.default, torch.ops.aten.bmm.default,
              torch.ops.aten.baddbmm.default, torch.ops.aten._fused_adam_.default,
              torch.ops.aten._foreach_lerp_.Scalar}
FLOOR_OP_NAMES = sorted(str(op).split(".")[1] for op in _FLOOR_OPS)


def _spec(a):
    if isinstance(a, torch.Tensor):
        return ("T", tuple(a.shape), tuple(a.stride()), a.dtype)
    if isinstance(a, (list, tuple)) and a and all(isinstance(x, torch.Tensor) for x in a):
        return ("L", [_spec(x) for x in a])
    return ("V", a)


def _real(spec):
    kind = spec[0]
    if kind == "T":
        return _strided_like(*spec[1:])
    if kind == "L":
        return [_real(x) for x in spec[1]]
    return spec[1]


class _FloorRecorder(TorchDispatchMode):
    """Records every floor op (op, operand shapes and strides, other arguments) of a step."""

    def __init__(self):
        super().__init__()
        self.calls: list = []

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        if func in _FLOOR_OPS:
            self.calls.append((func, [_spec(a) for a in args], {k: _spec(v) for k, v in kwargs.items()}))
        return func(*args, **kwargs)


def _strided_like(shape: tuple, stride: tuple, dtype: torch.dtype) -> torch.Tensor:
    """Random data in [0, 1) laid out as the recorded operand (transposed and broadcast views included)."""
    size = 1 + sum((n - 1) * st for n, st in zip(shape, stride)) if all(shape) else 0
    return torch.rand(size, dtype=torch.float32).to(dtype).as_strided(shape, stride)


def record_floor(step, n: int = 2):
    rec = _FloorRecorder()
    with rec:
        for _ in range(n):
            step()
    calls = [(func, [_real(a) for a in args], {k: _real(v) for k, v in kwargs.items()})
             for func, args, kwargs in rec.calls]
    return calls, n


def floor_replay(calls_n, min_seconds: float) -> float:
    """Steps/s at which a step's floor ops alone run (recorded, replayed on random operands)."""
    calls, per = calls_n
    reps = 0
    t0 = time.perf_counter()
    c0 = time.thread_time()
    while True:
        for func, args, kwargs in calls:
            func(*args, **kwargs)
        reps += 1
        if time.perf_counter() - t0 >= min_seconds:
            break
    return reps * per / (time.thread_time() - c0)


def _spread(xs: list[float]) -> dict:
    return {"median": round(median(xs), 3), "min": round(min(xs), 3), "max": round(max(xs), 3)}


def run_case(case: str, data: dict, args) -> dict:
    mine = ours(case, data)
    theirs = d3(case, data) if case in VS_D3RLPY else None
    for _ in range(args.warmup):
        mine()
        if theirs is not None:
            theirs()
    out: dict = {"flops_per_step": {"regula": flops_per_step(mine)}}
    if theirs is not None:
        out["flops_per_step"]["d3rlpy"] = flops_per_step(theirs)
    floor = record_floor(mine)
    out["floor_calls_per_step"] = len(floor[0]) // floor[1]
    rounds = []
    for r in range(args.rounds):
        order = [("regula", mine), ("d3rlpy", theirs)] if r % 2 == 0 else [("d3rlpy", theirs), ("regula", mine)]
        row: dict = {}
        for who, step in order:
            if step is not None:
                row[who] = timed(step, args.min_seconds, args.min_steps)
        row["floor_cpu_steps_per_s"] = floor_replay(floor, min(2.0, args.min_seconds))
        rounds.append(row)
        msg = f"{case} round {r + 1}: regula {row['regula']['wall_steps_per_s']:.1f} steps/s"
        if theirs is not None:
            msg += (f", d3rlpy {row['d3rlpy']['wall_steps_per_s']:.1f}, wall x"
                    f"{row['regula']['wall_steps_per_s'] / row['d3rlpy']['wall_steps_per_s']:.2f}, cpu x"
                    f"{row['regula']['cpu_steps_per_s'] / row['d3rlpy']['cpu_steps_per_s']:.2f}")
        print(msg + f" (load {os.getloadavg()[0]:.1f})", file=sys.stderr, flush=True)
    out["rounds"] = [{k: ({kk: round(vv, 2) for kk, vv in v.items()} if isinstance(v, dict) else round(v, 2))
                      for k, v in row.items()} for row in rounds]
    for clock in ("wall", "cpu"):
        out[f"regula_{clock}_steps_per_s"] = _spread([row["regula"][f"{clock}_steps_per_s"] for row in rounds])
    out["floor_cpu_steps_per_s"] = _spread([row["floor_cpu_steps_per_s"] for row in rounds])
    out["floor_share"] = _spread([row["regula"]["cpu_steps_per_s"] / row["floor_cpu_steps_per_s"]
                                 for row in rounds])
    if theirs is not None:
        for clock in ("wall", "cpu"):
            out[f"d3rlpy_{clock}_steps_per_s"] = _spread([row["d3rlpy"][f"{clock}_steps_per_s"] for row in rounds])
            out[f"ratio_{clock}"] = _spread([row["regula"][f"{clock}_steps_per_s"] / row["d3rlpy"][f"{clock}_steps_per_s"]
                                             for row in rounds])
        out["ceiling_ratio"] = _spread([row["floor_cpu_steps_per_s"] / row["d3rlpy"]["cpu_steps_per_s"]
                                        for row in rounds])
        out["flops_d3rlpy_over_regula"] = round(out["flops_per_step"]["d3rlpy"] / out["flops_per_step"]["regula"], 3)
    out["flops_per_step"] = {k: round(v) for k, v in out["flops_per_step"].items()}
    return out


def plan_hours(res: dict) -> dict:
    """Wall hours of the training plan at the measured per-thread rates (cpu clock), PLAN_CORES in parallel."""
    rate = {}
    for a in PLAN_ALGOS:
        c = res["cases"].get(a)
        if c is not None:
            rate[a] = c["regula_cpu_steps_per_s"]["median"]
    if len(rate) < len(PLAN_ALGOS):
        return {"note": f"needs cases {list(PLAN_ALGOS)}"}
    core_s = {a: PLAN_SEEDS * PLAN_STEPS / r for a, r in rate.items()}
    return {"seeds": PLAN_SEEDS, "steps": PLAN_STEPS, "cores": PLAN_CORES, "algorithms": list(PLAN_ALGOS),
            "core_hours": {a: round(s / 3600, 2) for a, s in core_s.items()},
            "wall_hours_on_cores": round(sum(core_s.values()) / 3600 / PLAN_CORES, 2)}


def plot(res: dict, png: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cases = list(res["cases"])
    fig, axes = plt.subplots(1, 2, figsize=(11, 3.8), gridspec_kw={"width_ratios": [max(1, len(cases)), 2]})
    ax = axes[0]
    x = np.arange(len(cases))
    ours_v = [res["cases"][c]["regula_cpu_steps_per_s"]["median"] for c in cases]
    d3_v = [res["cases"][c].get("d3rlpy_cpu_steps_per_s", {}).get("median", 0.0) for c in cases]
    floor_v = [res["cases"][c]["floor_cpu_steps_per_s"]["median"] for c in cases]
    ax.bar(x - 0.27, d3_v, 0.27, label="d3rlpy 2.8.1", color="tab:orange")
    ax.bar(x, ours_v, 0.27, label="Regula (policies.rl)", color="tab:blue")
    ax.bar(x + 0.27, floor_v, 0.27, label="floor: matmuls + optimizer alone", color="tab:gray", alpha=0.6)
    for i, c in enumerate(cases):
        r = res["cases"][c].get("ratio_cpu")
        if r:
            ax.text(i, ours_v[i], f"x{r['median']:.2f}\n[{r['min']:.2f}-{r['max']:.2f}]", ha="center",
                    va="bottom", fontsize=7)
    ax.set_yscale("log")
    ax.set_xticks(x, cases, fontsize=8, rotation=15)
    ax.set_ylabel("update steps / s of thread CPU time")
    ax.set_title(f"1 thread, median of {res['args']['rounds']} interleaved rounds", fontsize=9)
    ax.legend(fontsize=7)
    ax = axes[1]
    vs = [c for c in cases if "ratio_cpu" in res["cases"][c]]
    xv = np.arange(len(vs))
    ax.bar(xv - 0.2, [res["cases"][c]["ratio_cpu"]["median"] for c in vs], 0.4, label="Regula / d3rlpy")
    ax.bar(xv + 0.2, [res["cases"][c]["ceiling_ratio"]["median"] for c in vs], 0.4, color="tab:gray", alpha=0.6,
           label="floor / d3rlpy (ceiling)")
    ax.axhline(2.0, color="k", ls="--", lw=0.8)
    ax.set_xticks(xv, vs, fontsize=8, rotation=15)
    ax.set_ylabel("speed ratio")
    ax.legend(fontsize=7)
    ax.set_title(f"load avg {res['load_avg_start'][0]:.1f} -> {res['load_avg_end'][0]:.1f}", fontsize=9)
    fig.tight_layout()
    fig.savefig(png, dpi=120)
    plt.close(fig)


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--json", nargs="?", const="-", default=None, help="write JSON to FILE (or stdout)")
    ap.add_argument("--min-seconds", type=float, default=8.0, help="each timed block lasts at least this")
    ap.add_argument("--min-steps", type=int, default=10)
    ap.add_argument("--warmup", type=int, default=10)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--rounds", type=int, default=5, help="interleaved rounds per case (A B, B A, ...)")
    ap.add_argument("--cases", default=None,
                    help="comma list (default: td3bc,bcq,bcq_d3rlpy_def, the bf16 cases on a bf16 CPU, "
                         "and bcm,rubicon,bc)")
    ap.add_argument("--png", default=None, help="figure (default: next to the JSON file, or bench/train_speed.png)")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    bf16 = cpu_has_bf16()
    skipped = {}
    if args.cases is None:
        cases = ["td3bc", "bcq", "bcq_d3rlpy_def"] + (list(BF16_CASES) if bf16 else []) + list(REGULA_ONLY)
        if not bf16:
            skipped = {c: "this CPU has neither AVX512-BF16 nor AMX: bfloat16 matmuls are emulated, the option "
                          "is for CPUs that have them" for c in BF16_CASES}
    else:
        cases = [c for c in args.cases.split(",") if c]
    unknown = [c for c in cases if c not in VS_D3RLPY + REGULA_ONLY]
    if unknown:
        ap.error(f"unknown cases {unknown}; known: {list(VS_D3RLPY + REGULA_ONLY)}")
    data = synthetic(DATA_SEED)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        import d3rlpy
    res: dict = {"args": vars(args), "git_commit": git_commit(), "seeds": {"data": DATA_SEED, "algorithms": ALGO_SEED},
                 "comfort_model": None, "floor_ops": FLOOR_OP_NAMES, "transitions": N_TRANSITIONS, "state_dim": STATE_DIM,
                 "input_dim": len(INPUT_INDEX), "act_dim": ACT_DIM, "torch": torch.__version__,
                 "d3rlpy": d3rlpy.__version__, "cpu": cpu_model(), "cpu_bf16": bf16, "cpu_count": os.cpu_count(),
                 "load_avg_start": [round(x, 2) for x in os.getloadavg()], "skipped_cases": skipped, "cases": {}}
    for case in cases:
        res["cases"][case] = run_case(case, data, args)
    res["load_avg_end"] = [round(x, 2) for x in os.getloadavg()]
    res["plan"] = plan_hours(res)
    text = json.dumps(res, indent=2)
    if args.json not in (None, "-"):
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(text + "\n")
    print(text)
    png = args.png or (str(Path(args.json).with_suffix(".png")) if args.json not in (None, "-")
                       else str(Path(__file__).with_name("train_speed.png")))
    plot(res, png)
    return res


if __name__ == "__main__":
    main()
