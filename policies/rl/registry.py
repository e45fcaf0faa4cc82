"""The algorithms by name: the one table training, the CLI and the retrain jobs choose from."""

from __future__ import annotations

from policies.rl.algorithm import Algorithm
from policies.rl.bc import BC
from policies.rl.bcm import BCM
from policies.rl.bcq import BCQ
from policies.rl.rubicon import RUBICON
from policies.rl.td3bc import TD3BC
from policies.rl.wismaq import WISMAQ

# wismaq: its offline phase (a plain ``update`` on shared batches) trains here like the others; the
# online phase is policies.rl.online / wismaq.train_wismaq.
ALGORITHMS: dict[str, type[Algorithm]] = {cls.name: cls for cls in (BCQ, BCM, TD3BC, RUBICON, BC, WISMAQ)}


def algorithm(name: str) -> type[Algorithm]:
    """The class registered as ``name`` (ValueError naming the choices otherwise)."""
    try:
        return ALGORITHMS[name]
    except KeyError:
        raise ValueError(f"unknown algorithm {name!r}; choose from {sorted(ALGORITHMS)}") from None
