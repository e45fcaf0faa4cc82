"""No cyclic garbage collection inside a control tick.

A 10,000-zone tick allocates some 10^5 container objects (row dicts, state lists) that live until
the next tick, so CPython's collector ran two or more full (generation 2) collections inside
every large tick, each traversing every live object of the process: 33 % of the tick's wall time
(tick_scale, 10,000 zones, RBC: 2.42 s -> 1.61 s on the loaded 2-core machine). Reference
counting frees almost everything a tick makes; the few cycles wait for the collector, which runs
again, at its usual thresholds, once the tick is over.
"""

from __future__ import annotations

import gc
from contextlib import contextmanager
from typing import Iterator


@contextmanager
def collector_paused() -> Iterator[None]:
    enabled = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if enabled:
            gc.enable()
