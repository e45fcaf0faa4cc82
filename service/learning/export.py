"""Transitions in the store -> an offline-RL dataset (``.npz``) with its feature/action spec.

Arrays: ``observations`` (N, STATE_DIM, raw units), ``actions`` (N, 3, in [-1, 1]),
``actions_raw`` (physical), ``rewards``, ``next_observations``, ``terminals`` (episode end:
|comfort| > 0.5 while occupied), ``timeouts`` (the zone's history breaks after this step),
``zone_ids``, ``tick_times`` (ISO strings), ``sources`` (who decided the action: policy, rbc,
override, native), and ``spec`` (JSON: features, units, normalization).

With the site (``site=``) the export also holds, for every rule the site can fall back to,
``base_actions_raw_<rule>`` (N, 3, physical): that rule's action at each logged state - what a
residual policy is trained to correct (policies.features.residual_targets). ``rbc`` and
``rbc_min_airflow`` are functions of the state and its context (one step from the setpoints in
force: what the rule does at that logged state; in a history the rule decided, the same as the
residual decision's tracked base, policies.rbc.RuleTrack); ``g36`` (sites with AHUs) is its
controller replayed over the logged ticks in time order, all zones of the site together
(:meth:`service.control.g36.G36Rule.zone_actions`): its optimal-start slopes are learned from the
exported window only, so the first mornings of a window may start warm-up at another time than
the live controller did.
"""

from __future__ import annotations

import hashlib
import json
from datetime import datetime
from pathlib import Path

import numpy as np

from policies.features import ACTION_DIM, SPEC_NAME, STATE_DIM, STATE_INDEX, FeatureSpec, SpecError
from policies.rbc import rbc_actions
from service.site import SiteConfig
from service.store.db import Store

BASE_ACTIONS_PREFIX = "base_actions_raw_"  # + rule name: that rule's action at each logged state


def site_base_rules(site: SiteConfig) -> tuple[str, ...]:
    """The rules whose actions an export of this site records (g36 only where the site has AHUs)."""
    return ("rbc", "rbc_min_airflow") + (("g36",) if site.ahus else ())


def base_rule_actions(site: SiteConfig, rule: str, states: np.ndarray, zone_ids: np.ndarray,
                      tick_times: list[datetime]) -> np.ndarray:
    """``rule``'s physical action (N, 3) at each logged state (rows in any order); g36 is replayed
    tick by tick in time order, every zone of a tick in one call."""
    from service.control.decide import rbc_config_for
    from service.control.g36 import G36Rule

    n = len(states)
    out = np.full((n, ACTION_DIM), np.nan)
    if n == 0:
        return out
    by_tick: dict[datetime, list[int]] = {}
    for i, ts in enumerate(tick_times):
        by_tick.setdefault(ts, []).append(i)
    tick_s = site.site.tick_minutes * 60.0
    if rule == "g36":
        g36 = G36Rule(site)
        index = {z: k for k, z in enumerate(g36.zone_ids)}
        last = None
        for ts in sorted(by_tick):
            rows = [i for i in by_tick[ts] if zone_ids[i] in index]
            full = np.full((len(index), STATE_DIM), np.nan)
            for i in rows:
                full[index[zone_ids[i]]] = states[i]
            # the calendar and outdoor columns are the same for every zone of a tick
            for col in ("hour", "weekday", "month", "outdoor_air_temp_c"):
                full[:, STATE_INDEX[col]] = states[rows[0], STATE_INDEX[col]] if rows else np.nan
            dt = tick_s if last is None else (ts - last).total_seconds()
            acts = g36.zone_actions(full, ts, dt)
            for i in rows:
                out[i] = acts[index[zone_ids[i]]]
            last = ts
        return out
    if rule not in ("rbc", "rbc_min_airflow"):
        raise ValueError(f"unknown base rule {rule!r}: one of rbc, rbc_min_airflow, g36")
    # algorithm 4 is a function of the state and its context (it nudges the setpoints in force)
    cfg = rbc_config_for(site, "safe_floor" if rule == "rbc_min_airflow" else "hold")
    return rbc_actions(states, cfg)


def export_dataset(store: Store, out: Path, *, site_id: int | None = None, since: datetime | None = None,
                   until: datetime | None = None, zone_ids: set[str] | None = None,
                   site: SiteConfig | None = None) -> dict:
    obs, act, act_raw, rew, nxt, term, tout, zones, times, sources = [], [], [], [], [], [], [], [], [], []
    prev_key = None
    keep: list[bool] = []  # the zone filter, applied after the base rules ran over every zone
    for t in store.transitions(site_id=site_id, since=since, until=until):
        keep.append(zone_ids is None or t.zone_id in zone_ids)
        if site is None and not keep[-1]:
            keep.pop()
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
    spec = FeatureSpec().to_dict()
    base: dict[str, np.ndarray] = {}
    if site is not None:
        n_all = len(obs)
        states64 = np.asarray(obs, dtype=np.float64).reshape(n_all, STATE_DIM)
        ticks = [datetime.fromisoformat(x) for x in times]
        zone_arr = np.asarray(zones, dtype=str)
        mask = np.asarray(keep, dtype=bool)
        for rule in site_base_rules(site):
            acts = base_rule_actions(site, rule, states64, zone_arr, ticks)
            base[BASE_ACTIONS_PREFIX + rule] = acts[mask].astype(np.float32).reshape(-1, ACTION_DIM)
        def sel(xs):
            return [x for x, k in zip(xs, keep) if k]

        obs, act, act_raw, rew, nxt, term, tout, zones, times, sources = (
            sel(x) for x in (obs, act, act_raw, rew, nxt, term, tout, zones, times, sources))
    n = len(obs)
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
        **base,
    )
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    with open(out, "wb") as fh:
        np.savez_compressed(fh, **arrays)
    digest = hashlib.sha256(out.read_bytes()).hexdigest()
    info = {"path": str(out), "transitions": n, "sha256": digest,
            "zones": len(set(zones)), "terminals": int(arrays["terminals"].sum())}
    if site is not None:
        info["base_rules"] = sorted(k[len(BASE_ACTIONS_PREFIX):] for k in base)
    return info
