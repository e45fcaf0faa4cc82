"""Transitions in the store -> an offline-RL dataset (``.npz``) with its feature/action spec.

Arrays: ``observations`` (N, STATE_DIM, raw units), ``actions`` (N, 3, in [-1, 1]),
``actions_raw`` (physical), ``rewards``, ``next_observations``, ``terminals`` (episode end:
|comfort| > 0.5 while occupied), ``timeouts`` (the zone's history breaks after this step),
``zone_ids``, ``tick_times`` (ISO strings), ``sources`` (who decided the action: policy, rbc,
override, native), and ``spec`` (JSON: features, units, normalization).
"""

from __future__ import annotations

import hashlib
import json
from datetime import datetime
from pathlib import Path

import numpy as np

from policies.features import ACTION_DIM, SPEC_NAME, STATE_DIM, FeatureSpec, SpecError
from service.store.db import Store


def export_dataset(store: Store, out: Path, *, site_id: int | None = None, since: datetime | None = None,
                   until: datetime | None = None, zone_ids: set[str] | None = None) -> dict:
    obs, act, act_raw, rew, nxt, term, tout, zones, times, sources = [], [], [], [], [], [], [], [], [], []
    prev_key = None
    for t in store.transitions(site_id=site_id, since=since, until=until):
        if zone_ids is not None and t.zone_id not in zone_ids:
            continue
        key = (t.site_id, t.zone_id)
        if len(t.state) != STATE_DIM or len(t.next_state) != STATE_DIM:
            raise SpecError(f"transition {t.zone_id} at {t.tick_time:%Y-%m-%d %H:%M} was logged with a "
                            f"{len(t.state)}-feature state (feature spec regula-state/1 when 18); this build's "
                            f"spec {SPEC_NAME!r} has {STATE_DIM}: export a window logged by this version "
                            "(--since) or regenerate the data")
        # A zone's chain breaks where the next transition does not start at this one's s'.
        if prev_key == key and times and tout:
            tout[-1] = not (last_next_time == t.tick_time)
        obs.append(t.state)
        act.append(t.action)
        act_raw.append(t.action_raw)
        rew.append(t.reward)
        nxt.append(t.next_state)
        term.append(t.done)
        tout.append(True)  # until the next one proves the chain goes on
        zones.append(t.zone_id)
        times.append(t.tick_time.isoformat())
        sources.append(t.source)
        prev_key, last_next_time = key, t.next_tick_time
    n = len(obs)
    spec = FeatureSpec().to_dict()
    arrays = dict(
        observations=np.asarray(obs, dtype=np.float32).reshape(n, STATE_DIM),
        actions=np.asarray(act, dtype=np.float32).reshape(n, ACTION_DIM),
        actions_raw=np.asarray(act_raw, dtype=np.float32).reshape(n, ACTION_DIM),
        rewards=np.asarray(rew, dtype=np.float32),
        next_observations=np.asarray(nxt, dtype=np.float32).reshape(n, STATE_DIM),
        terminals=np.asarray(term, dtype=bool),
        timeouts=np.asarray(tout, dtype=bool),
        zone_ids=np.asarray(zones, dtype=str),
        tick_times=np.asarray(times, dtype=str),
        sources=np.asarray(sources, dtype=str),
        spec=np.asarray(json.dumps(spec)),
    )
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    with open(out, "wb") as fh:
        np.savez_compressed(fh, **arrays)
    digest = hashlib.sha256(out.read_bytes()).hexdigest()
    return {"path": str(out), "transitions": n, "sha256": digest,
            "zones": len(set(zones)), "terminals": int(arrays["terminals"].sum())}
