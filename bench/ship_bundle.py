"""Build the policy bundle the package ships for the example site (issue #15 item 6), one command:

    python bench/ship_bundle.py --train rubicon_band --seed 0 --name medium-office-chicago-rubicon-band \\
        --steps 50000 --jobs 2 \\
        --variant 'rubicon_band=rubicon:{"band_weight_per_k": 1.0, "hparams": {"base_rule": "rbc_min_airflow"}}'

It runs the offline protocol's own jobs (``bench/control.py``: the native Chicago year and the four
commissioning weeks through the service's path, their merge, one training) with the same cache
(``--workdir``), so a bundle trained by a full ``bench/control.py`` run is reused, not retrained;
then copies the bundle to ``policies/bundles/NAME`` (verified by its manifest's SHA-256 list) and
writes ``SHIPPED.md`` beside it: the command, the commit, the seeds, the training data by source.
The site file names it ``[site] initial_policy = "shipped:NAME"``.

``--check --workdir FRESH_DIR``: rebuild (in a fresh cache, or it compares the cached copy) and compare with the shipped bundle (every file's SHA-256 but
the manifest and the curves' PNG, and the actions on the bundle's parity states) instead of copying;
prints JSON and exits 1 when they differ. Arguments other than these go to ``bench/control.py``
(``--steps``, ``--jobs``, ``--site-rule``, ...) and must be the ones the shipped bundle records.
"""

from __future__ import annotations

import argparse
import json
import shlex
import shutil
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench import control  # noqa: E402
from bench.provenance import code_version, git_commit  # noqa: E402

SHIPPED_DIR = ROOT / "policies" / "bundles"
# Files whose bytes are the trained state (the manifest also carries its creation time; TorchScript
# archives and the curves' PNG are not byte-reproducible: the actions are compared instead).
POLICY_FILES = ("weights.pt", "curves.csv")
CHECK_STATES = 4096  # training states the two bundles' actions are compared on


def build(variant: str, seed: int, control_argv: list[str]) -> tuple[dict, dict]:
    """(the training job's result, its settings): the protocol's jobs up to that one training."""
    args = control.parse_args([*control_argv, "--variants", variant, "--seeds", str(seed), "--periods", "summer"])
    versions = {"sim": code_version(exclude=("policies/rl",)), "full": code_version()}
    _, comfort_id = control._comfort(args.comfort)
    settings = control.job_settings(args)
    jobs = {j.name: j for j in control.build_jobs(args, settings, versions, comfort_id)}
    want, keep = f"train:{variant}:s{seed}", set()
    todo = [want]
    while todo:  # the training and everything it depends on
        n = todo.pop()
        keep.add(n)
        todo += jobs[n].deps
    sched = control.Scheduler([j for n, j in jobs.items() if n in keep], args.workdir, args.jobs, lambda s: None,
                              log=lambda s: print(s, file=sys.stderr, flush=True))
    sched.run()
    if want not in sched.done:
        raise SystemExit(f"{want} did not finish: {sched.failed}")
    merged = sched.done["data:train"]
    return sched.done[want], {"data": merged["path"], "settings": settings, "comfort_model": comfort_id, "steps": args.steps,
                              "site_rule": args.site_rule, "variant": list(args.variant_specs[variant]),
                              "data_seed": args.data_seed, "training_transitions": merged["transitions"],
                              "transitions_by_source": merged["transitions_by_source"],
                              "source_share": merged["source_share"]}


def compare(built: Path, shipped: Path, data: Path) -> dict:
    """Same trained weights, and the same actions and OOD scores on the first training states."""
    from policies.rl.bundle import load_bundle

    a, b = (json.loads((p / "manifest.json").read_text())["files"] for p in (built, shipped))
    files = {f: a.get(f) == b.get(f) for f in POLICY_FILES if f in a or f in b}
    with np.load(data, allow_pickle=False) as z:
        states = z["observations"][:CHECK_STATES].astype(np.float64)
    (act_a, sc_a), (act_b, sc_b) = (load_bundle(p).act(states) for p in (built, shipped))
    diff = {"max_abs_action_diff_unit": float(np.max(np.abs(act_a - act_b))),
            "max_abs_ood_score_diff": float(np.max(np.abs(sc_a - sc_b)))}
    return {"files_identical": files, "states": len(states), **diff,
            "same": all(files.values()) and not any(diff.values())}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--train", default="rubicon", help="the bench/control.py variant to train (its --variant NAME=... defines one)")
    ap.add_argument("--seed", type=int, default=0, help="training seed")
    ap.add_argument("--name", required=True, help="the directory under policies/bundles")
    ap.add_argument("--check", action="store_true", help="rebuild and compare with the shipped bundle; copy nothing")
    args, rest = ap.parse_known_args(argv)
    t0 = time.perf_counter()
    trained, info = build(args.train, args.seed, rest)
    src, dst = Path(trained["bundle"]), SHIPPED_DIR / args.name
    if args.check:
        out = {"built": str(src), "shipped": str(dst), **compare(src, dst, Path(info["data"])), "wall_s": round(time.perf_counter() - t0, 1)}
        print(json.dumps(out, indent=2))
        return 0 if out["same"] else 1
    from policies.rl.bundle import load_bundle

    load_bundle(src)  # verifies every file against the manifest before it is shipped
    shutil.rmtree(dst, ignore_errors=True)
    dst.mkdir(parents=True)
    for f in json.loads((src / "manifest.json").read_text())["files"]:
        shutil.copy2(src / f, dst / f)
    shutil.copy2(src / "manifest.json", dst / "manifest.json")
    load_bundle(dst)
    cmd = shlex.join(["python", "bench/ship_bundle.py", *(argv if argv is not None else sys.argv[1:])])
    record = {"command": cmd, "git": git_commit(), "code_version": code_version(), "training_seed": args.seed,
              **{k: v for k, v in info.items() if k != "data"}, "training": {k: trained.get(k) for k in ("steps", "steps_per_s", "wall_s", "ood_threshold")}}
    (dst / "SHIPPED.md").write_text(
        f"# {args.name}\n\nThe policy bundle `regula run` starts with on the example site "
        f"(`[site] initial_policy = \"shipped:{args.name}\"`). Rebuilt by:\n\n    {cmd}\n\n"
        f"and checked against this copy by the same command with `--check`. KPIs: README, "
        f"\"The shipped policy\" (from docs/bench/control-year.json).\n\n```json\n"
        f"{json.dumps(record, indent=2, default=str)}\n```\n")
    print(json.dumps({"shipped": str(dst), **record}, indent=2, default=str))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
