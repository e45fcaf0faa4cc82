"""The decision of one tick: modes -> policy per zone group -> RBC -> overrides -> guard.

A degraded zone holds (nothing written); a zone in mode ``hold`` holds; ``relinquish`` (or the
``native`` controller) hands the zone to the BMS and only observes it. The other zones get their
group's policy (one batched forward pass per group) where it is sure (finite action, OOD score
within the bundle's threshold), the RBC (algorithm 4) otherwise, then any active operator
override, and everything passes the guard. Simulation and learning wrap this from outside
(``service.sim.behaviour``, ``service.sim.replay``, ``service.learning.exploration``).

A residual policy (bundle ``action_mode`` residual, policies.features) outputs a bounded correction
to its ``base_rule``; its command is that rule's action this tick (:meth:`Decider.rule`: the site's
fallback, computed from the state and its context, never excited or perturbed by a wrapper) plus
the correction, placed in the safe box. A residual policy whose base rule is not the rule this
loop falls back to is refused (its zones fall back, reason ``base_rule_mismatch``): its
corrections would be added to another rule's commands. Under g36 the AHUs' supply air stays the
rule's (the policy decides the zones only).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from datetime import datetime
from typing import Callable, Mapping

import numpy as np

from adapters.base import ZoneCommand
from policies.features import (
    ACTION_MODE_ABSOLUTE,
    ACTION_MODE_RESIDUAL,
    denormalize_actions,
    residual_to_physical,
)
from policies.rbc import RBCConfig, RuleTrack, rbc_actions
from service.control.actuator import Actuator
from service.control.names import Controller, Mode, Source
from service.control.ports import NoOverrides, OverrideSource, Policy, StoredAhuDecision
from service.control.report import ZoneOutcome
from service.metrics import Metrics
from service.site import ZoneConfig

log = logging.getLogger(__name__)

PolicyFor = Callable[[str], "Policy | None"]


def policy_commands(policy, a_unit: np.ndarray, states: np.ndarray, base: Callable[[], np.ndarray]) -> np.ndarray:
    """Physical commands of a policy's [-1, 1] outputs: placed in the safe box (absolute), or the
    base rule's command ``base()`` plus the bounded correction, in the safe box (residual)."""
    a = np.asarray(a_unit, dtype=np.float64)
    if getattr(policy, "action_mode", ACTION_MODE_ABSOLUTE) == ACTION_MODE_RESIDUAL:
        return residual_to_physical(a, base(), states, getattr(policy, "residual_bounds", None))
    return denormalize_actions(a, states)


@dataclass
class Decision:
    outcomes: list[ZoneOutcome]
    versions: dict[str, str | None] = field(default_factory=dict)  # zone -> "algorithm:version"
    persist: bool = True  # False: a stored decision re-applied (service.sim.replay)
    # A replayed tick: the AHUs' stored decisions, written again in place of the rule's (None: live).
    replayed_ahus: dict[str, StoredAhuDecision] | None = None
    to_release: list[str] = field(default_factory=list)


@dataclass
class _Work:
    """The decision being built for the live zones of one tick."""

    n: int
    outcomes: list = field(init=False)
    proposed: np.ndarray = field(init=False)
    source: list = field(init=False)
    fallback: list = field(init=False)
    ood: np.ndarray = field(init=False)
    versions: dict = field(default_factory=dict)
    groups: list = field(default_factory=list)  # each row's zone group (this tick)

    def __post_init__(self):
        self.outcomes = [None] * self.n
        self.proposed = np.full((self.n, 3), np.nan)
        self.source = [Source.HOLD] * self.n
        self.fallback = [None] * self.n
        self.ood = np.full(self.n, np.nan)


class Decider:
    def __init__(self, zones: Mapping[str, ZoneConfig], zone_ids: list[str], controller: Controller,
                 actuator: Actuator, metrics: Metrics, rbc_config: RBCConfig, *,
                 policy_source: Callable[[], PolicyFor], modes: Callable[[], dict[str, str]],
                 overrides: OverrideSource | None = None, comfort=None, rule_name: str | None = None,
                 tick_s: float = 540.0, policy_months: tuple[int, ...] | None = None):
        self.zones, self.zone_ids = zones, zone_ids
        self.index = {z: i for i, z in enumerate(zone_ids)}
        self.controller = controller
        self.actuator = actuator
        self.metrics = metrics
        self.rbc_config = rbc_config
        # Rule actions of every zone for this tick (the g36 rule, service.control.g36); None: algorithm 4.
        self.rule_actions: np.ndarray | None = None
        self.policy_source = policy_source  # called once per tick: a promotion never lands mid-tick
        self.modes = modes
        self.overrides = overrides or NoOverrides()
        self.comfort = comfort  # for the model-info metric
        # The rule deciding where no policy does (a residual policy's base must be this one).
        self.rule_name = str(rule_name) if rule_name is not None else None
        self._mismatch_logged: set[str] = set()
        self._groups_key: tuple = ()  # see _zone_groups
        self._groups: list[str] = []
        self.tick_s = float(tick_s)
        self._track: RuleTrack | None = None  # algorithm 4 from its own last command (residual base)
        self.policy_months = policy_months  # months a policy decides in (None: all; site.policy_months)

    # ---------------------------------------------------------------- hooks (wrapped by sim)
    def rule(self, states: np.ndarray, idx: list[int]) -> np.ndarray:
        """The site's rule alone (no wrapper's excitation or noise): the fallback and a residual
        policy's base."""
        if self.rule_actions is not None:  # the g36 rule has decided every zone this tick
            return np.asarray(self.rule_actions)[idx]
        return rbc_actions(states[idx], self.rbc_config)

    def rbc(self, states: np.ndarray, idx: list[int], maxflow_cfm: np.ndarray) -> np.ndarray:
        return Decider.rule(self, states, idx)

    def residual_base(self, ts: datetime, states: np.ndarray, idx: list[int]) -> np.ndarray:
        """A residual policy's base this tick: g36's zone actions, or algorithm 4 as it runs alone
        (policies.rbc.RuleTrack: from its own last command, so corrections are not integrated)."""
        if self.rule_actions is not None:
            return np.asarray(self.rule_actions)[idx]
        if self._track is None or self._track.config != self.rbc_config:
            self._track = RuleTrack(self.rbc_config, self.tick_s)
        return self._track.actions(ts, [self.zone_ids[i] for i in idx], states[idx])

    def native_episodes(self, states: np.ndarray, native_idx: list[int], maxflow_cfm: np.ndarray):
        """Zones the BMS's operators take over this tick (none in service): {row: action}, [ended rows]."""
        return {}, []

    def hand_back_failing(self, valid: np.ndarray) -> None:
        """Zones invalid N ticks in a row go back to the BMS's own control (a replay does it too:
        the building saw it)."""
        self.actuator.relinquish_failing(self.zone_ids, valid, native=self.controller == Controller.NATIVE)

    # ---------------------------------------------------------------- the decision
    def decide(self, ts: datetime, states: np.ndarray, valid: np.ndarray, reasons: list[str | None],
               maxflow_cfm: np.ndarray) -> Decision:
        w = _Work(len(self.zone_ids))
        native = self.controller == Controller.NATIVE
        self.hand_back_failing(valid)
        modes = self.modes() if self.controller == Controller.AUTO else {}
        policy_for = self.policy_source()
        w.groups = self._zone_groups()
        self.metrics.observe_models(self.comfort, policy_for, set(w.groups))
        for i in np.flatnonzero(~np.asarray(valid, dtype=bool)).tolist():
            w.outcomes[i] = ZoneOutcome(self.zone_ids[i], False, reasons[i], Source.HOLD, None)
        live, native_idx, to_release = self._by_mode(w, modes)
        if native and native_idx:
            # Operator episodes in a logged BMS history: written like overrides, then given back.
            started, ended = self.native_episodes(states, native_idx, maxflow_cfm)
            for i, action in started.items():
                w.outcomes[i], w.proposed[i], w.source[i] = None, action, Source.OVERRIDE
                live.append(i)
            to_release.extend(self.zone_ids[i] for i in ended)
        self.actuator.relinquish(to_release)
        if self.controller in (Controller.AUTO, Controller.POLICY) and live:
            self._policies(w, live, modes, policy_for, states, ts)
        fallbacks: dict[str, int] = {}
        for reason in w.fallback:
            if reason:
                key = reason.split(":")[0]
                fallbacks[key] = fallbacks.get(key, 0) + 1
        for key, count in fallbacks.items():
            self.metrics.fallbacks.labels(key).inc(count)
        decided = (Source.POLICY, Source.OVERRIDE)
        rbc_idx = [i for i in live if w.source[i] not in decided]
        if rbc_idx:
            w.proposed[rbc_idx] = self.rbc(states, rbc_idx, maxflow_cfm)
            for i in rbc_idx:
                w.source[i] = Source.RBC
        self._overrides(w, ts)
        self._guard(w, live)
        return Decision(w.outcomes, w.versions)

    def _zone_groups(self) -> list[str]:
        """Each zone's group, in row order: made again only when a reload put other zone objects
        in place (their identities, read at C speed, are the key; a 10,000-zone tick made 10,000
        group names every tick)."""
        zones = self.zones
        key = tuple(map(id, map(zones.__getitem__, self.zone_ids)))
        if key != self._groups_key:
            self._groups_key, self._groups = key, [zones[zid].group for zid in self.zone_ids]
        return self._groups

    def mode(self, zone: ZoneConfig, modes: dict[str, str]) -> str:
        mode = modes.get(zone.group) or modes.get("site") or Mode.AUTO
        if self.controller in (Controller.RBC, Controller.RBC_MIN_AIRFLOW, Controller.G36) and mode == Mode.AUTO:
            return Mode.RBC
        return mode

    def _by_mode(self, w: _Work, modes: dict[str, str]) -> tuple[list[int], list[int], list[str]]:
        """Relinquished / native and held zones are decided here; the rest stay live."""
        native = self.controller == Controller.NATIVE
        live, native_idx, to_release = [], [], []
        mode_of = self._modes_by_group(w, modes)
        outcomes, groups = w.outcomes, w.groups
        for i in range(w.n):
            if outcomes[i] is not None:
                continue
            mode = mode_of[groups[i]]
            if native or mode == Mode.RELINQUISH:
                zone = self.zones[self.zone_ids[i]]
                if not native and zone.id not in self.actuator.relinquished:
                    to_release.append(zone.id)
                outcomes[i] = ZoneOutcome(zone.id, True, None, Source.NATIVE if native else Source.RELINQUISH, None)
                native_idx.append(i)
                continue
            if mode == Mode.HOLD:
                outcomes[i] = ZoneOutcome(self.zone_ids[i], True, None, Source.HOLD, None)
                continue
            live.append(i)
        if self.actuator.relinquished:  # a live zone is no longer handed back
            self.actuator.relinquished.difference_update(self.zone_ids[i] for i in live)
        return live, native_idx, to_release

    def _modes_by_group(self, w: _Work, modes: dict[str, str]) -> dict[str, str]:
        """Group -> its zones' mode: :meth:`mode` depends on the zone's group only, so it is asked
        once per group (a 10,000-zone tick has 100 groups, not 10,000 questions)."""
        first: dict[str, int] = {}
        for i, g in enumerate(w.groups):
            first.setdefault(g, i)
        return {g: self.mode(self.zones[self.zone_ids[i]], modes) for g, i in first.items()}

    def _policies(self, w: _Work, live: list[int], modes: dict[str, str], policy_for: PolicyFor,
                  states: np.ndarray, ts: datetime | None = None) -> None:
        """Each group's policy where it is sure; the reason where it is not (RBC then). Groups that
        one policy serves (one bundle for the site, a shipped bundle) go through it in one batch:
        its rows are independent: the same actions as group by group (the OOD scores to float32
        rounding: a batch of a few rows takes other kernels), at one call's cost."""
        groups: dict[str, list[int]] = {}
        mode_of = self._modes_by_group(w, modes)
        for i in live:
            g = w.groups[i]
            if mode_of[g] == Mode.AUTO:
                groups.setdefault(g, []).append(i)
        if self.policy_months is not None and ts is not None and ts.month not in self.policy_months:
            for group, idx in groups.items():
                if policy_for(group) is not None:  # a zone without a policy is no fallback
                    for i in idx:
                        w.fallback[i] = "outside_policy_months"
            return
        served: dict[int, tuple[object, list[str], list[int]]] = {}  # id(policy) -> (policy, groups, rows)
        for group, idx in groups.items():
            policy = policy_for(group)
            if policy is None:
                continue
            base_rule = getattr(policy, "base_rule", None)
            if (getattr(policy, "action_mode", ACTION_MODE_ABSOLUTE) == ACTION_MODE_RESIDUAL
                    and self.rule_name is not None and base_rule != self.rule_name):
                key = f"{getattr(policy, 'version', '?')}:{group}"
                if key not in self._mismatch_logged:
                    self._mismatch_logged.add(key)
                    log.error("policy %s corrects the rule %r but this site falls back to %r: refused for group %s",
                              getattr(policy, "version", "?"), base_rule, self.rule_name, group)
                for i in idx:
                    w.fallback[i] = "base_rule_mismatch"
                continue
            entry = served.setdefault(id(policy), (policy, [], []))
            entry[1].append(group)
            entry[2].extend(idx)
        for policy, group_names, idx in served.values():
            try:
                a_unit, score = policy.act(states[idx])
                a_raw = policy_commands(policy, a_unit, states[idx], lambda idx=idx: Decider.residual_base(self, ts, states, idx))
            except Exception as exc:  # noqa: BLE001 - a broken policy must never stop the tick
                log.exception("policy %s failed for group(s) %s", getattr(policy, "version", "?"), ", ".join(group_names))
                for i in idx:
                    w.fallback[i] = f"policy_error:{type(exc).__name__}"
                continue
            rows = np.asarray(idx, dtype=np.intp)
            score = np.asarray(score, dtype=np.float64).reshape(-1)
            a_raw = np.asarray(a_raw, dtype=np.float64)
            w.ood[rows] = score
            finite_action = np.isfinite(a_raw).all(axis=1)
            with np.errstate(invalid="ignore"):
                sure = np.isfinite(score) & ~(score > policy.ood_threshold)
            for k in np.flatnonzero(~finite_action).tolist():
                w.fallback[idx[k]] = "non_finite_action"
            for k in np.flatnonzero(finite_action & ~sure).tolist():
                w.fallback[idx[k]] = "out_of_distribution"
            take = np.flatnonzero(finite_action & sure)
            w.proposed[rows[take]] = a_raw[take]
            version = f"{policy.algorithm}:{policy.version}"
            for i in rows[take].tolist():
                w.source[i] = Source.POLICY
                w.versions[self.zone_ids[i]] = version

    def _overrides(self, w: _Work, ts: datetime) -> None:
        for zid, ov in self.overrides.active(ts).items():
            i = self.index.get(zid)
            if i is None or w.outcomes[i] is not None:
                continue  # degraded, held or relinquished zones take no override this tick
            for col, value in enumerate((ov.zone_temp_setpoint_c, ov.deadband_c, ov.supply_airflow_setpoint_cfm)):
                if value is not None:
                    w.proposed[i, col] = value
            w.source[i] = Source.OVERRIDE

    def _guard(self, w: _Work, live: list[int]) -> None:
        if not live:
            return
        live_ids = [self.zone_ids[i] for i in live]
        proposed = w.proposed[live]
        safe, clamps = self.actuator.guard.check_many(live_ids, proposed)
        counts: dict[str, int] = {}
        for c in (c for cl in clamps if cl for c in cl):
            counts[c] = counts.get(c, 0) + 1
        safe_rows, proposed_rows, ood = safe.tolist(), proposed.tolist(), w.ood[live].tolist()
        for k, i in enumerate(live):
            zid = live_ids[k]
            t, db, flow = safe_rows[k]
            w.outcomes[i] = ZoneOutcome(zid, True, w.fallback[i], w.source[i], ZoneCommand(zid, t, db, flow),
                                        clamps[k], proposed=tuple(proposed_rows[k]), ood_score=ood[k])
        for c, k in counts.items():
            self.metrics.guard_clamps.labels(c).inc(k)


def rbc_config_for(site, airflow_mode: str) -> RBCConfig:
    """Algorithm 4's settings from the site file (deadband, summer months) and the airflow mode."""
    return RBCConfig(min_deadband_c=site.site.deadband_c, airflow_mode=airflow_mode,
                     summer_months=site.site.summer_months)
