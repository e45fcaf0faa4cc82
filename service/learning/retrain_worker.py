"""The training half of a retrain or a fine-tune, run in its own process
(``python -m service.learning.retrain_worker``) so a tick is never delayed by it and a crash or an overrun
cannot touch the daemon.

    --algo A --data D --steps N --out O [--warm-start BUNDLE]    offline training (nightly)
    --fine-tune BUNDLE --data D --out O [--updates-per-transition U] [--max-updates M]
                                                                  WISMAQ online phase on logged transitions
"""

from __future__ import annotations

import argparse
import json
import sys


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--algo", default=None)
    ap.add_argument("--data", required=True)
    ap.add_argument("--steps", type=int, default=None)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", required=True)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--hp", default="{}", help="JSON hyper-parameter overrides")
    ap.add_argument("--warm-start", default=None, help="continue from this bundle's networks (same algorithm)")
    ap.add_argument("--ood-warm-start", default=None,
                    help="continue this bundle's OOD VAE (same algorithm); the policy trains from scratch")
    ap.add_argument("--fine-tune", default=None, help="a WISMAQ bundle to fine-tune on the logged transitions")
    ap.add_argument("--updates-per-transition", type=float, default=1.0)
    ap.add_argument("--max-updates", type=int, default=None)
    ap.add_argument("--continuing", action="store_true", help="no episode ends (not_done = 1)")
    ap.add_argument("--residual-base", default=None,
                    help="learn a bounded correction to this rule (the site's fallback) instead of the command")
    ap.add_argument("--alpha-online-only", action="store_true",
                    help="the paper's alpha_online whatever decided the logged actions (see fine_tune_from_log)")
    args = ap.parse_args(argv)
    if args.fine_tune is None and (args.algo is None or args.steps is None):
        ap.error("--algo and --steps are required unless --fine-tune is given")
    import torch

    torch.set_num_threads(args.threads)
    hp = json.loads(args.hp)
    if args.fine_tune is not None:
        from policies.rl.online import fine_tune_from_log

        path = fine_tune_from_log(args.fine_tune, args.data, args.out, seed=args.seed,
                                  updates_per_transition=args.updates_per_transition, max_updates=args.max_updates,
                                  continuing=args.continuing, overrides=hp or None,
                                  alpha_by_behaviour=not args.alpha_online_only)
    elif args.algo == "wismaq" and args.residual_base is not None:
        ap.error("wismaq has no residual mode")
    elif args.algo == "wismaq":  # the offline phase, with the warm-start checkpoint fine-tuning needs
        from policies.rl.wismaq import train_wismaq

        kw = {"warm_start": args.warm_start} if args.warm_start is not None else {}
        path = train_wismaq(args.data, args.steps, args.seed, args.out, hp, **kw)
    else:
        from policies.rl.train import train

        path = train(args.algo, args.data, steps=args.steps, seed=args.seed, out_dir=args.out, hparams=hp,
                     progress=False, warm_start=args.warm_start, residual_base=args.residual_base,
                     ood_warm_start=args.ood_warm_start)
    print(json.dumps({"bundle": str(path)}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
