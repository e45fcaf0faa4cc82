"""The training half of a retrain, run in its own process (``python -m service.retrain_worker``)
so a tick is never delayed by it and a crash or an overrun cannot touch the daemon."""

from __future__ import annotations

import argparse
import json
import sys


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--algo", required=True)
    ap.add_argument("--data", required=True)
    ap.add_argument("--steps", type=int, required=True)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", required=True)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--hp", default="{}", help="JSON hyper-parameter overrides")
    args = ap.parse_args(argv)
    import torch

    torch.set_num_threads(args.threads)
    from policies.rl.train import train

    path = train(args.algo, args.data, steps=args.steps, seed=args.seed, out_dir=args.out,
                 hparams=json.loads(args.hp), progress=False)
    print(json.dumps({"bundle": str(path)}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
