"""Offline-to-online benchmark (issue 7 item 6; dissertation ch. 5, section 5.5).

    python bench/o2o.py --json out/o2o.json --quick          # a few minutes on a fresh clone
    python bench/o2o.py --json out/o2o.json                  # the full setting (CPU: many hours)

1. Data: the RBC on the simulated office (Chicago, behaviour variability), the ``regula dataset
   generate --controller rbc`` code path (run_simulation into a replay store, export_dataset);
   full: a year from Jan 1, quick: 3 days from Jul 1 (``--dataset-start``). Cached under ``--work``.
2. Offline pre-training on it: WISMAQ (TD3+BC with K bootstrapped critics, alpha = 0.4),
   TD3+BC (one twin critic, alpha = 0.4) for TD3+BC-FT, and the peer (d3rlpy 2.8.1 AWAC, trained
   with ``update()`` on our own samples).
3. Online fine-tuning, each from its pre-trained weights, on the same simulated period (from Jul 10,
   a Monday): WISMAQ (alpha -> 0, SMA term, CER, bounded queue), TD3+BC-FT (alpha -> 0, nothing
   else), AWAC (d3rlpy ``update()`` on the same kind of bounded queue, stochastic policy for
   exploration); evaluated after every ``--eval-every`` days on a fixed held-out day (the same
   Jul 10 each time, deterministic policy, no exploration) next to the RBC on that day.
4. R.3 (no collapse at the switch): the first online evaluation vs the pre-trained one; "kept" =
   reward no worse than ``--collapse-tol`` (relative) and discomfort not above the pre-trained's by
   more than the same share.

WISMAQ's SMA term (eq. 5.2, ``--sma-form``, default "symmetric": see policies/rl/wismaq.py's sign
note) is counted exactly: every curve row carries the share of the online policy updates since the
previous evaluation with the SMA history full (``sma_ready_share``) and with L_WISMAQ > 0
(``sma_active_share``), and the method's ``sma`` block has the totals.

Output: ``--json`` (curves per method: energy kWh, discomfort Kh/zone, comfort violation %, mean
reward per evaluation; R.3 verdicts; SMA-term activity; the mean of the last 5 evaluations; settings,
timings) and ``<json stem>.png`` (learning curves).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import shlex
import sys
import time
import warnings
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.datasets import cache_key, simulated_dataset
from bench.provenance import code_version, git_commit

SITE_FILE = ROOT / "sites" / "medium-office-chicago.toml"
METHODS = ("wismaq", "td3bc_ft", "awac")


def _progress():
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        TextColumn,
        TimeElapsedColumn,
        TimeRemainingColumn,
    )

    return Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TextColumn("{task.fields[info]}"),
                    TimeElapsedColumn(), TimeRemainingColumn(), transient=False)


def load_bench_site():
    from adapters.factory import with_adapter_options
    from service.site import load_site

    # prime_vav_minimum: without it EnergyPlus keeps the model's 0.3 VAV minimum as a floor (bench/control.py)
    return with_adapter_options(load_site(SITE_FILE), prime_vav_minimum=True)


def comfort_model():
    return comfort_with_identity()[0]


def comfort_with_identity():
    """(the comfort model, its identity: what the JSON records and the caches are keyed by)."""
    from bench.provenance import comfort

    return comfort("gbdt")


# ---------------------------------------------------------------------------- 1. data

def rbc_dataset(site, days: float, seed: int, work: Path, comfort, prog=None, start=(1, 1), *,
                versions: dict | None = None) -> tuple[Path, dict]:
    """The RBC run with behaviour variability -> export .npz (cached by its settings, the code version
    and the comfort model: ``versions``)."""
    from service.sim.behaviour import BehaviourNoise
    from service.sim.simulate import ticks_per_day

    spec = {"controller": "rbc", "days": days, "noise": 1.0, "seed": seed, "start": list(start),
            "adapter": site.adapter.options, "reward": site.reward.model_dump(), "v": 1,
            **({"code": versions["sim"], "comfort": versions["comfort"]} if versions else {})}
    task = prog.add_task(f"RBC dataset, {days:g} d", total=int(days * ticks_per_day(site)), info="") if prog else None
    return simulated_dataset(site, "rbc", days=days, seed=seed, start=tuple(start),
                             behaviour=BehaviourNoise(seed=seed, profile="native", scale=1.0), spec=spec, prefix="rbc",
                             run_name=f"o2o dataset rbc seed={seed}", work=work, comfort=comfort,
                             kpi_keys=("energy_kwh", "tdis_kh_per_zone", "mean_reward"),
                             on_tick=(lambda r: prog.advance(task)) if prog else None)


def continuing(path: Path) -> dict:
    """The arrays with terminals off (a continuing task, as bench/control.py trains): with costs as
    rewards, a terminal would make ending an episode look valuable."""
    with np.load(path, allow_pickle=False) as z:
        d = {k: z[k] for k in z.files}
    d["terminals"] = np.zeros_like(d["terminals"])
    return d


# ---------------------------------------------------------------------------- 2. the d3rlpy peer

class D3Learner:
    """d3rlpy AWAC trained by ``update()`` on batches from our bounded queue (no gym env needed)."""

    name = "awac"

    def __init__(self, ds: dict, mean, std, hidden, batch_size: int, seed: int):
        import d3rlpy
        import torch
        from d3rlpy.dataset import MDPDataset
        from d3rlpy.models.encoders import VectorEncoderFactory

        d3rlpy.seed(seed)
        self.mean, self.std, self.bs = mean, std, batch_size
        obs = ((ds["observations"] - mean) / std).astype(np.float32)
        enc = VectorEncoderFactory(list(hidden))
        self.algo = d3rlpy.algos.AWACConfig(batch_size=batch_size, actor_encoder_factory=enc,
                                            critic_encoder_factory=enc).create(device="cpu:0")
        term = np.zeros(len(obs), np.float32)
        tout = np.zeros(len(obs), np.float32)
        tout[-1] = 1.0
        self.algo.build_with_dataset(MDPDataset(obs, ds["actions"].astype(np.float32),
                                                ds["rewards"].astype(np.float32).reshape(-1, 1), term, tout))
        self.queue = None
        self.g = torch.Generator().manual_seed(seed + 11)

    def _batch(self, b):
        from d3rlpy.dataset import TransitionMiniBatch

        n = b["obs"].shape[0]
        f = lambda x: np.ascontiguousarray(x.numpy().astype(np.float32))
        return TransitionMiniBatch(observations=f(b["obs"]), actions=f(b["act"]), rewards=f(b["rew"]),
                                   next_observations=f(b["next_obs"]), next_actions=f(b["act"]),
                                   terminals=f(1.0 - b["not_done"]), intervals=np.ones((n, 1), np.float32),
                                   transitions=[])

    def update_from(self, buf) -> dict:
        """One update on a sample of ``buf`` (a ReplayBuffer or QueueBuffer)."""
        if hasattr(buf, "capacity"):
            b = buf.sample(self.bs, 1)
            b = {k: v[0] for k, v in b.items() if k != "idx"}
        else:
            b = buf.sample(self.bs)
        return self.algo.update(self._batch(b))

    def train_step(self) -> dict:
        return self.update_from(self.queue)

    def act(self, s_norm, explore: bool) -> np.ndarray:
        x = s_norm.numpy().astype(np.float32)
        a = self.algo.sample_action(x) if explore else self.algo.predict(x)
        return np.clip(np.asarray(a, np.float64), -1, 1)


# ---------------------------------------------------------------------------- 3. runs

def r3_verdict(pre: dict, first: dict, tol: float) -> dict:
    """No collapse at the switch: the first online evaluation vs the pre-trained policy."""
    r0, r1 = pre["mean_reward"], first["mean_reward"]
    d0, d1 = pre["tdis_kh_per_zone"], first["tdis_kh_per_zone"]
    e0, e1 = pre["energy_kwh"], first["energy_kwh"]
    reward_drop = (r0 - r1) / max(abs(r0), 1e-9)
    kept = reward_drop <= tol and d1 <= d0 * (1 + tol) + 0.05
    return {"kept_pretrained_performance": bool(kept), "reward_pretrained": r0, "reward_first_online": r1,
            "reward_drop_rel": round(reward_drop, 4), "tdis_pretrained": d0, "tdis_first_online": d1,
            "energy_pretrained_kwh": e0, "energy_first_online_kwh": e1, "tolerance_rel": tol}


SUMMARY_KPIS = ("energy_kwh", "tdis_kh_per_zone", "mean_reward")


def summarize(r: dict, last: int = 5) -> dict:
    """Pre-trained, first online, final and the mean of the last ``last`` online evaluations."""
    online = r["curve"][1:]
    tail = online[-last:]
    out = {"pretrained": {k: r["pretrained"][k] for k in SUMMARY_KPIS},
           "first_online": {k: r["first_online"][k] for k in SUMMARY_KPIS} if r.get("first_online") else None,
           "final": {k: r["curve"][-1][k] for k in SUMMARY_KPIS},
           f"last{last}_mean": ({k: round(float(np.mean([row[k] for row in tail])), 5) for k in SUMMARY_KPIS}
                                if tail else None),
           f"last{last}_days": [row["day"] for row in tail],
           "kept_at_switch": r.get("r3", {}).get("kept_pretrained_performance")}
    if "sma" in r:
        out["sma_active_share"] = r["sma"]["active_share"]
        off = r["sma"].get("offline")
        if isinstance(off, dict):
            out["sma_offline_active_share"] = off["active_share"]
    return out


def sma_activity(curve: list[dict], snaps: dict[int, dict], tpd: int) -> dict:
    """WISMAQ's SMA-term counts (cumulative ``n_*`` metrics of the agent) -> per-row and total shares.

    Adds to each online curve row: ``sma_updates`` (online policy updates in the chunk before it),
    ``sma_ready_share`` and ``sma_active_share`` (of them, with the history full and with the term
    > 0), ``train_q_sma`` / ``train_q_sma_ref`` (the two SMAs at the chunk's last update)."""
    def counts(tick: int) -> tuple[float, float, float, float]:
        m = snaps.get(tick) or {}
        return tuple(float(m.get(f"n_{k}", 0.0)) for k in ("policy_updates_online", "sma_ready", "sma_on", "sma_term_sum"))

    prev = (0.0, 0.0, 0.0, 0.0)
    for row in curve[1:]:
        tick = int(round(row["day"] * tpd))
        cur = counts(tick) if tick in snaps else counts(max([t for t in snaps if t <= tick], default=0))
        n, ready, on = (cur[i] - prev[i] for i in range(3))
        row["sma_updates"] = int(n)
        row["sma_ready_share"] = round(ready / n, 4) if n else None
        row["sma_active_share"] = round(on / n, 4) if n else None
        m = snaps.get(tick) or {}
        for k in ("q_sma", "q_sma_ref"):
            v = m.get(k)
            row[f"train_{k}"] = v if v is None or math.isfinite(v) else None
        prev = cur
    n, ready, on, tsum = prev
    return {"policy_updates_online": int(n), "sma_ready": int(ready), "sma_on": int(on),
            "ready_share": round(ready / n, 4) if n else None, "active_share": round(on / n, 4) if n else None,
            "mean_term_when_on": round(tsum / on, 4) if on else None}


def plot(result: dict, png: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(15, 4))
    for name, res in result["methods"].items():
        days = [r["day"] for r in res["curve"]]
        for ax, key in zip(axes, ("mean_reward", "energy_kwh", "tdis_kh_per_zone")):
            ax.plot(days, [r[key] for r in res["curve"]], marker="o", label=name)
    rbc = result["rbc_eval"]
    n_eval = result["settings"].get("eval_days", 1)
    period = "the eval day" if n_eval == 1 else f"the {n_eval}-day eval period"
    for ax, key, title in zip(axes, ("mean_reward", "energy_kwh", "tdis_kh_per_zone"),
                              ("mean reward per zone-tick", f"energy over {period} [kWh]", f"discomfort over {period} [Kh/zone]")):
        ax.axhline(rbc[key], color="k", ls="--", label="RBC")
        ax.set_title(title)
        ax.set_xlabel("online day (0 = pre-trained)")
    axes[0].legend()
    st = result["settings"]
    q = result.get("online_queue", {}).get("rule", "")
    fig.suptitle(f"offline-to-online fine-tuning, {st['online_days']} simulated days; {st['offline_steps']} offline steps, "
                 f"nets {'-'.join(map(str, st['hidden']))}, WISMAQ K={st['ensemble']}, SMA form {st.get('sma_form', '?')}"
                 + (" (term on offline too)" if st.get("sma_offline") else "") + (f"; online queue: {q}" if q else ""))
    fig.tight_layout()
    fig.savefig(png, dpi=110)
    plt.close(fig)


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--json", type=Path, required=True)
    p.add_argument("--quick", action="store_true", help="3 days of data, 300 offline steps, 2 online days, 64-64 nets")
    p.add_argument("--offline-steps", type=int, default=None, help="default 50000 (quick: 300)")
    p.add_argument("--online-days", type=int, default=None, help="default 30 (quick: 2)")
    p.add_argument("--dataset-days", type=float, default=None, help="default 365 (quick: 3)")
    p.add_argument("--dataset-start", type=int, nargs=2, default=None, metavar=("MONTH", "DAY"),
                   help="first day of the RBC data; default Jan 1 (quick: Jul 1 - a short set must cover the "
                        "online season: a feature constant in the data, e.g. month, is normalized by std = 1e-3)")
    p.add_argument("--eval-every", type=int, default=1, help="days between evaluations")
    p.add_argument("--eval-days", type=int, default=1, help="length of the fixed evaluation period")
    p.add_argument("--updates-per-tick", type=int, default=None, help="default 15 (one per zone transition); quick: 4")
    p.add_argument("--hidden", type=int, nargs="+", default=None, help="default 256 256 (quick: 64 64)")
    p.add_argument("--ensemble", type=int, default=10, help="K bootstrapped critics of WISMAQ")
    p.add_argument("--window", type=int, default=None,
                   help="SMA window w of WISMAQ (d = w - 1); default 500 (quick: 50, so the term can switch on)")
    p.add_argument("--queue-days", type=float, default=None,
                   help="online queue of every method = this many days of transitions (ticks/day x zones), seeded "
                        "full with offline data; default: the reference's rule, 5 %% of the offline data. The "
                        "reference's 5 %% of a one-year buffer spans 18.25 days: use that with a short data set")
    p.add_argument("--sma-form", default="symmetric", choices=("symmetric", "abs", "paper"),
                   help="WISMAQ's eq. 5.2 for negative Q (policies/rl/wismaq.py sign note); online only")
    p.add_argument("--sma-offline", action="store_true",
                   help="WISMAQ: apply the SMA term in the offline phase too (sma_offline=True, the reference's "
                        "'ISMAQ'; --sma-form then also applies offline); part of the offline bundle's cache key")
    p.add_argument("--methods", nargs="+", default=list(METHODS), choices=METHODS)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--collapse-tol", type=float, default=0.10)
    p.add_argument("--work", type=Path, default=ROOT / "out" / "o2o")
    p.add_argument("--threads", type=int, default=1)
    a = p.parse_args(argv)
    q = a.quick
    a.offline_steps = a.offline_steps if a.offline_steps is not None else (300 if q else 50_000)
    a.online_days = a.online_days if a.online_days is not None else (2 if q else 30)
    a.dataset_days = a.dataset_days if a.dataset_days is not None else (3 if q else 365)
    a.updates_per_tick = a.updates_per_tick if a.updates_per_tick is not None else (4 if q else 15)
    a.dataset_start = tuple(a.dataset_start) if a.dataset_start else ((7, 1) if q else (1, 1))
    a.window = a.window if a.window is not None else (50 if q else 500)
    a.hidden = tuple(a.hidden) if a.hidden else ((64, 64) if q else (256, 256))
    return a


def main(argv=None) -> dict:
    import torch

    warnings.filterwarnings("ignore")
    args = parse_args(argv)
    torch.set_num_threads(args.threads)
    from policies.rl.common import ReplayBuffer, load_dataset, set_seed
    from policies.rl.online import OnlineStart, _date
    from policies.rl.wismaq import WISMAQConfig, seed_queue, train_wismaq
    from service.sim.finetune import fine_tune_online, run_period

    t_all = time.perf_counter()
    argv_list = sys.argv[1:] if argv is None else [str(a) for a in argv]
    site = load_bench_site()
    comfort, comfort_id = comfort_with_identity()
    # Caches (the dataset, the offline bundles) are keyed by the code that computes them and the comfort model.
    versions = {"sim": code_version(exclude=("policies/rl",)), "full": code_version(), "comfort": comfort_id}
    work = args.work
    work.mkdir(parents=True, exist_ok=True)
    from service.sim.simulate import ticks_per_day

    tpd = ticks_per_day(site)
    qcap = None if args.queue_days is None else int(round(args.queue_days * tpd * len(site.zones)))
    em, ed = 7, 10  # fine-tuning start and fixed evaluation day: Mon Jul 10 (no holiday)
    result: dict = {
        "benchmark": "bench/o2o.py",
        "argv": argv_list,
        "command": "python bench/o2o.py " + shlex.join(argv_list),
        "git": git_commit(),
        "code_version": {k: v for k, v in versions.items() if k != "comfort"},
        "comfort_model": comfort_id,
        "seeds": {"data_offline_online": args.seed, "rbc_eval_simulation": args.seed + 1000},
        "machine": {"cpu_count": os.cpu_count(), "load_average_at_start": list(os.getloadavg()),
                    "torch_threads": args.threads},
        "settings": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()}, "methods": {}}
    with _progress() as prog:
        data_path, data_meta = rbc_dataset(site, args.dataset_days, args.seed, work, comfort, prog,
                                            start=args.dataset_start, versions=versions)
        raw = continuing(data_path)
        ds = load_dataset(raw)
        result["dataset"] = {"path": str(data_path), "n_transitions": len(ds), "kpis": data_meta.get("kpis")}
        result["online_queue"] = ({"rule": "reference: 5 % of the offline data", "capacity": max(int(len(ds) * 0.05), 2048)}
                                  if qcap is None else {"rule": f"--queue-days {args.queue_days:g}, seeded full", "capacity": qcap})

        # RBC on the evaluation period (the reference line)
        t0 = time.perf_counter()
        rbc = run_period(site, None, start=_date(em, ed, 0), days=args.eval_days, seed=args.seed + 1000, comfort=comfort)
        result["rbc_eval"] = {k: rbc.get(k) for k in ("energy_kwh", "tdis_kh_per_zone", "comfort_violation_pct", "mean_reward")}
        result["rbc_eval"]["wall_s"] = round(time.perf_counter() - t0, 1)

        base = {"hidden": list(args.hidden), "offline_steps": args.offline_steps}
        for name in args.methods:
            t0 = time.perf_counter()
            task = prog.add_task(f"{name} offline", total=args.offline_steps, info="")

            def off_prog(step, row, task=task):
                prog.update(task, completed=step, info=f"critic={row.get('critic_loss', math.nan):.3g}")

            if name in ("wismaq", "td3bc_ft"):
                hp = dict(base, n_ensemble=args.ensemble, window=args.window, sma_lag=max(1, args.window - 1)) if name == "wismaq" else dict(base, n_ensemble=1,
                                                                                      sma_term=False, cer=False)
                if name == "wismaq" and args.sma_offline:  # only then in the key: old bundles keep theirs
                    hp.update(sma_offline=True, sma_form=args.sma_form)
                bdir = work / "bundles" / f"{name}-{cache_key({'hp': hp, 'data': str(data_path), 'seed': args.seed, 'code': versions['full'], 'comfort': comfort_id})}"
                off_sma = None
                from_cache = (bdir / "manifest.json").is_file()
                if not from_cache:
                    with _count_offline_sma() as off_sma:
                        train_wismaq(raw, args.offline_steps, args.seed, bdir, hp, progress=off_prog,
                                     ood_vae_steps=min(2000, max(200, args.offline_steps)))
                    off_sma = off_sma.summary()
                prog.update(task, completed=args.offline_steps)
                start = bdir if qcap is None else with_queue(bdir, raw, qcap, args.seed)
                off_s = time.perf_counter() - t0
            else:
                from_cache = False  # the d3rlpy peer is trained in every run
                g = set_seed(args.seed)
                buf = ReplayBuffer(ds, g)
                peer = D3Learner(raw, buf.mean, buf.std, args.hidden, 256, args.seed)
                for step in range(1, args.offline_steps + 1):
                    m = peer.update_from(buf)
                    if step % 50 == 0 or step == args.offline_steps:
                        prog.update(task, completed=step, info=f"critic={m.get('critic_loss', math.nan):.3g}")
                # the same bounded queue as WISMAQ's, seeded with 5 % of the offline data
                tmp = _tmp_agent(ds, args, WISMAQConfig)
                peer.queue = seed_queue(tmp, buf) if qcap is None else seed_queue(tmp, buf, qcap, fill=True)
                start = OnlineStart(peer, buf.mean, buf.std)
                off_s = time.perf_counter() - t0
            total = int(args.online_days * tpd)
            otask = prog.add_task(f"{name} online", total=total, info="")
            snaps: dict[int, dict] = {}  # tick -> the learner's last metrics (cumulative SMA counts in them)

            def on_prog(done, tot, info, otask=otask, snaps=snaps):
                snaps[done] = info
                if done % 4 == 0 or done == tot:
                    prog.update(otask, completed=done, info=" ".join(f"{k}={v:.3g}" for k, v in info.items()
                                                                      if k in ("critic_loss", "q_mean", "wismaq_term")))

            res = fine_tune_online(start, site, args.online_days, args.seed, algo=name, start_month=em, start_day=ed,
                                   eval_every_days=args.eval_every, eval_days=args.eval_days,
                                   updates_per_tick=args.updates_per_tick, comfort=comfort, progress=on_prog,
                                   overrides={"sma_form": args.sma_form} if name == "wismaq" else None,
                                   out_dir=(work / "bundles" / f"{name}{'-smaoff' if name == 'wismaq' and args.sma_offline else ''}-online-{args.seed}")
                                   if name != "awac" else None)
            if name == "wismaq":
                res["sma"] = sma_activity(res["curve"], snaps, tpd)
                res["sma"]["form"] = args.sma_form
                res["sma"]["sma_offline"] = bool(args.sma_offline)
                res["sma"]["offline"] = (off_sma if off_sma is not None else
                                         "offline bundle from the cache: not counted in this run")
            res["offline_wall_s"] = round(off_s, 1)
            # a cached offline bundle (same key: identical weights) took no time here; its own run timed it
            res["offline_bundle_from_cache"] = bool(from_cache)
            if res["first_online"] is not None:
                res["r3"] = r3_verdict(res["pretrained"], res["first_online"], args.collapse_tol)
            result["methods"][name] = res
            args.json.parent.mkdir(parents=True, exist_ok=True)
            args.json.write_text(json.dumps({**result, "partial": True}, indent=2, default=str) + "\n")  # so far
    result["wall_s"] = round(time.perf_counter() - t_all, 1)
    result["machine"]["load_average_at_end"] = list(os.getloadavg())
    result.pop("partial", None)
    result["summary"] = {n: summarize(r) for n, r in result["methods"].items()}
    args.json.parent.mkdir(parents=True, exist_ok=True)
    png = args.json.with_suffix(".png")
    plot(result, png)
    result["png"] = str(png)
    args.json.write_text(json.dumps(result, indent=2, default=str, allow_nan=True) + "\n")
    print(json.dumps({"summary": result["summary"], "rbc_eval": result["rbc_eval"], "json": str(args.json),
                      "png": str(png), "wall_s": result["wall_s"]}, indent=2, default=str))
    return result


class _OfflineSMACount:
    """Exact counts of WISMAQ's offline policy updates: with the SMA history full (term finite) and
    with L_WISMAQ > 0 (the agent itself counts online updates only)."""

    def __init__(self):
        self.n = self.ready = self.on = 0
        self.term_sum = 0.0

    def add(self, term) -> None:
        self.n += 1
        t = float(term)
        if math.isfinite(t):
            self.ready += 1
            if t > 0.0:
                self.on += 1
                self.term_sum += t

    def summary(self) -> dict:
        n = self.n
        return {"policy_updates": n, "sma_ready": self.ready, "sma_on": self.on,
                "ready_share": round(self.ready / n, 4) if n else None,
                "active_share": round(self.on / n, 4) if n else None,
                "mean_term_when_on": round(self.term_sum / self.on, 4) if self.on else None}


@contextlib.contextmanager
def _count_offline_sma():
    """Wraps ``WISMAQ.actor_loss`` while an offline phase trains (counting only, the loss unchanged)."""
    from policies.rl.wismaq import WISMAQ

    cnt, orig = _OfflineSMACount(), WISMAQ.actor_loss

    def actor_loss(self, batch, head=None):
        loss, info = orig(self, batch, head)
        if not self.online:
            cnt.add(info["wismaq_term"])
        return loss, info

    WISMAQ.actor_loss = actor_loss
    try:
        yield cnt
    finally:
        WISMAQ.actor_loss = orig


def with_queue(bdir: Path, raw: dict, capacity: int, seed: int) -> Path:
    """A copy of an offline bundle whose warm-start queue holds ``capacity`` transitions, seeded full
    with offline data (cached next to it; the networks, normalization and scorer are the bundle's)."""
    import torch

    from policies.rl.bundle import load_bundle
    from policies.rl.common import ReplayBuffer, load_dataset
    from policies.rl.online import save_like
    from policies.rl.wismaq import load_checkpoint, seed_queue

    out = bdir.parent / f"{bdir.name}-q{capacity}"
    if (out / "manifest.json").is_file():
        return out
    agent, mean, std, _ = load_checkpoint(bdir)
    buf = ReplayBuffer(load_dataset(raw), torch.Generator().manual_seed(seed + 5), norm=(mean, std))
    queue = seed_queue(agent, buf, capacity, fill=True)
    save_like(agent, queue, bdir, mean, std, out, {**load_bundle(bdir).manifest["training"], "queue_capacity": capacity})
    return out


def _tmp_agent(ds, args, cfg_cls):
    """A 1-head agent object used only to size and seed the peer's queue (no training)."""
    import torch

    from policies.rl.wismaq import WISMAQ

    return WISMAQ(ds.obs_dim, ds.act_dim, cfg_cls(hidden=(8,), n_ensemble=1), torch.Generator().manual_seed(args.seed))


if __name__ == "__main__":
    main()
