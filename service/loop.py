"""One control tick: read -> validate -> comfort -> reward -> decide -> override -> guard ->
write -> persist.

One bad zone never blocks the rest: a zone whose reading is missing, NaN, stale, physically
impossible or jumps impossibly is *degraded* and holds its last safe values (nothing is written
to it). Every command that reaches the adapter has passed the guard, and is checked again by
:meth:`SafetyGuard.is_safe` right before the write.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field
from datetime import datetime, timedelta
from typing import Callable, Protocol, Sequence

import numpy as np

from adapters.base import AdapterError, BMSAdapter, SimulationFinished, SiteReading, ZoneCommand, ZoneReading
from policies.comfort import ComfortModel, IsoPmvComfort, comfort_inputs
from policies.features import REBUILD_HOURS, StateBuilder, ZoneStatics, denormalize_actions, normalize_actions
from policies.guard import SafetyGuard
from policies.power import PowerModel
from policies.rbc import RBCConfig, rbc_actions
from policies.reward import episode_done, reward
from service.behaviour import BehaviourNoise
from service.metrics import Metrics
from service.site import SiteConfig, ZoneConfig
from service.persist import DirectPersister, Persister
from service.store.db import Store, TickBatch

log = logging.getLogger(__name__)

REQUIRED_FIELDS = (
    "zone_air_temp_c", "zone_rh_pct", "supply_airflow_cfm", "supply_air_temp_c", "occupancy_people",
    "heating_setpoint_c", "cooling_setpoint_c", "supply_airflow_setpoint_cfm",
)
# Physically possible ranges of each reading; outside them a sensor is broken, not the room.
PLAUSIBLE = {
    "zone_air_temp_c": (-20.0, 60.0),
    "zone_rh_pct": (0.0, 100.0),
    # The reference model's reheat coils have no discharge-temperature cap: EnergyPlus reports up to
    # ~80 degC at morning warm-up and 100-130 degC at a low VAV minimum. Above 150 the sensor is broken.
    "supply_air_temp_c": (-10.0, 150.0),
    "heating_setpoint_c": (0.0, 45.0),
    "cooling_setpoint_c": (0.0, 50.0),
    "occupancy_people": (0.0, 1e5),
}
MAX_TEMP_JUMP_C_PER_TICK = 8.0

CONTROL_MODES = ("auto", "rbc", "hold", "relinquish")
SOURCES = ("policy", "rbc", "override", "hold", "native", "relinquish")


class Policy(Protocol):
    """What the loop needs of a loaded policy bundle (policies.rl.bundle.PolicyBundle)."""

    algorithm: str
    version: str
    ood_threshold: float

    def act(self, states_raw: np.ndarray) -> tuple[np.ndarray, np.ndarray]: ...


@dataclass
class Pending:
    """(s_t, a_t) waiting for s_{t+1}."""

    tick_time: datetime
    state: np.ndarray
    action_raw: np.ndarray | None  # None for native: taken from the next reading
    source: str
    policy_version: str | None


@dataclass
class ZoneOutcome:
    zone_id: str
    valid: bool
    reason: str | None
    source: str
    command: ZoneCommand | None
    clamps: tuple[str, ...] = ()
    written: bool = False
    proposed: tuple[float, float, float] | None = None  # before the guard
    ood_score: float = float("nan")


@dataclass
class TickReport:
    tick_time: datetime
    outcome: str
    duration_s: float
    zone_ids: list[str]
    valid: np.ndarray
    comfort_index: np.ndarray
    iso_pmv: np.ndarray
    occupancy_people: np.ndarray
    zone_air_temp_c: np.ndarray
    power_estimate_w: np.ndarray
    month: int
    tick_hours: float
    hvac_electricity_kwh: float | None
    hvac_gas_kwh: float | None
    outcomes: list[ZoneOutcome] = field(default_factory=list)
    transitions: int = 0
    rewards: list[float] = field(default_factory=list)
    unsafe_writes: int = 0
    timings: dict[str, float] = field(default_factory=dict)  # seconds per phase


class ControlLoop:
    def __init__(
        self,
        site: SiteConfig,
        adapter: BMSAdapter,
        store: Store | None,
        *,
        persister: "Persister | None" = None,
        site_id: int | None = None,
        comfort: ComfortModel | None = None,
        controller: str = "auto",
        policies: Callable[[str], Policy | None] | None = None,
        policy_snapshot: Callable[[], Callable[[str], Policy | None]] | None = None,
        modes: Callable[[], dict[str, str]] | None = None,
        rbc_config: RBCConfig | None = None,
        power_model: PowerModel | None = None,
        metrics: Metrics | None = None,
        iso_comfort: ComfortModel | None = None,
        behaviour: "BehaviourNoise | None" = None,
        shadow_snapshot: Callable[[datetime], list] | None = None,
        exploration_noise: float = 0.0,
        exploration_seed: int = 0,
    ):
        if controller not in ("auto", "rbc", "rbc_min_airflow", "native", "policy"):
            raise ValueError(f"unknown controller {controller!r}")
        self.site = site
        self.adapter = adapter
        self.store = store
        self.site_id = site_id

        self.controller = controller
        self.comfort = comfort or IsoPmvComfort()
        self.iso = iso_comfort or IsoPmvComfort()
        self.policies = policies or (lambda group: None)
        # Called once at the start of every tick: a promotion never lands mid-tick.
        self.policy_snapshot = policy_snapshot
        self.modes = modes or (lambda: {})
        self.rbc_config = rbc_config or RBCConfig(
            min_deadband_c=site.site.deadband_c,
            airflow_mode="safe_floor" if controller == "rbc_min_airflow" else "hold",
            summer_months=site.site.summer_months,
        )
        self.power = power_model or PowerModel()
        # Behaviour variability for dataset generation (service.behaviour); None in service.
        self.behaviour = behaviour
        # Candidates deciding in shadow: logged beside the live decisions, never written.
        self.shadow_snapshot = shadow_snapshot
        # Online exploration for fine-tuning (algorithm 5: a = pi(s) + eps, eps ~ N(0, sigma) in the
        # policy's [-1, 1] action space); 0 = off. The OOD check stays on pi(s); the guard clamps a.
        if not (0.0 <= exploration_noise <= 1.0):
            raise ValueError(f"exploration_noise must be in [0, 1], got {exploration_noise}")
        self.exploration_noise = float(exploration_noise)
        self._explore_rng = np.random.default_rng(exploration_seed)
        self.metrics = metrics or Metrics()
        # Where the rows go: the spool then the store (daemon), or straight to the store.
        self.persister = persister or (DirectPersister(store, self.metrics) if store is not None else None)
        self.zones: dict[str, ZoneConfig] = {z.id: z for z in site.zones}
        self.zone_ids = list(self.zones)
        self._index = {z: i for i, z in enumerate(self.zone_ids)}
        self.guard = SafetyGuard(self.zones, site.guard, site.site.deadband_c)
        self.pending: dict[str, Pending] = {}
        self.last_temp: dict[str, float] = {}
        self.tick_period = timedelta(minutes=site.site.tick_minutes)
        self.seq = 0
        self.relinquished: set[str] = set()
        self.fail_streak: dict[str, int] = {}
        # tick_time -> {zone_id: stored decision} for resuming a simulated run.
        self.replay: dict[datetime, dict[str, object]] = {}
        self._zone_arrays()
        self.states = StateBuilder(self._statics())  # policies.features: the state and its history

    def _statics(self) -> ZoneStatics:
        return ZoneStatics.from_zones([self.zones[z] for z in self.zone_ids], self.site.guard.min_deadband_c,
                                      self.site.guard.max_deadband_c)

    def _zone_arrays(self) -> None:
        self._floor = np.array([self.zones[z].safe_airflow_floor_cfm for z in self.zone_ids])
        self._maxflow = np.array([self.zones[z].supply_airflow_max_cfm for z in self.zone_ids])
        self._area = np.array([self.zones[z].area_m2 for z in self.zone_ids])
        self._height = np.array([self.zones[z].height_m for z in self.zone_ids])

    def apply_site(self, site: SiteConfig) -> None:
        """A reloaded site file with the same zones: new bounds, guard, reward, RBC settings."""
        if site.zone_ids != self.site.zone_ids:
            raise ValueError("apply_site: the zones differ; a restart is needed")
        self.site = site
        self.zones = {z.id: z for z in site.zones}
        last_safe = self.guard.last_safe
        self.guard = SafetyGuard(self.zones, site.guard, site.site.deadband_c)
        self.guard.last_safe = last_safe
        self.rbc_config = RBCConfig(min_deadband_c=site.site.deadband_c, airflow_mode=self.rbc_config.airflow_mode,
                                    summer_months=site.site.summer_months)
        self._zone_arrays()
        self.states.set_statics(self._statics())

    # ------------------------------------------------------------------ validation
    def _validate(self, zid: str, r: ZoneReading | None, ts: datetime, error: str | None) -> str | None:
        if r is None:
            return f"missing:{error}" if error else "missing"
        for f in REQUIRED_FIELDS:
            v = getattr(r, f)
            if v is None:
                return f"missing:{f}"
            if not math.isfinite(v):
                return f"non_finite:{f}"
        for f, (lo, hi) in PLAUSIBLE.items():
            v = getattr(r, f)
            if not lo <= v <= hi:
                return f"impossible:{f}"
        zone = self.zones[zid]
        if r.supply_airflow_cfm < 0 or r.supply_airflow_cfm > 3 * zone.supply_airflow_max_cfm:
            return "impossible:supply_airflow_cfm"
        if r.supply_airflow_setpoint_cfm < 0:
            return "impossible:supply_airflow_setpoint_cfm"
        if r.sampled_at is not None and ts - r.sampled_at > 2 * self.tick_period:
            return "stale"
        prev = self.last_temp.get(zid)
        if prev is not None and abs(r.zone_air_temp_c - prev) > MAX_TEMP_JUMP_C_PER_TICK:
            return "jump:zone_air_temp_c"
        return None

    # ------------------------------------------------------------------ the tick
    def tick(self) -> TickReport:
        t0 = time.perf_counter()
        started_at = datetime.utcnow()
        try:
            with self.metrics.bms_latency.labels("read").time():
                reading = self.adapter.read_zones()
        except SimulationFinished:
            raise
        except AdapterError as exc:
            self.metrics.bms_errors.labels("read").inc()
            log.error("BMS read failed, nothing written this tick: %s", exc)
            self.metrics.ticks.labels("read_failed").inc()
            raise
        self._timings = {"read": time.perf_counter() - t0}
        return self._process(reading, t0, started_at)

    def _lap(self, phase: str) -> None:
        now = time.perf_counter()
        self._timings[phase] = self._timings.get(phase, 0.0) + now - self._lap_t
        self._lap_t = now

    def _process(self, reading: SiteReading, t0: float, started_at: datetime) -> TickReport:
        self._lap_t = time.perf_counter()
        ts = reading.timestamp
        n = len(self.zone_ids)
        month = ts.month
        outdoor_ok = all(v is not None and math.isfinite(v) for v in (reading.outdoor_air_temp_c, reading.outdoor_rh_pct))

        valid = np.zeros(n, dtype=bool)
        reasons: list[str | None] = [None] * n
        raw = np.full((n, len(REQUIRED_FIELDS)), np.nan)
        reheat = np.full(n, np.nan)
        for i, zid in enumerate(self.zone_ids):
            r = reading.zones.get(zid)
            reason = "outdoor_invalid" if not outdoor_ok else self._validate(zid, r, ts, reading.zone_errors.get(zid))
            if r is not None:
                raw[i] = [getattr(r, f) if getattr(r, f) is not None else np.nan for f in REQUIRED_FIELDS]
                if r.reheat_power_w is not None:
                    reheat[i] = r.reheat_power_w
            reasons[i] = reason
            valid[i] = reason is None
            if reason is None:
                self.last_temp[zid] = r.zone_air_temp_c
            else:
                self.metrics.degraded.labels(reason.split(":")[0]).inc()
        col = {f: raw[:, j] for j, f in enumerate(REQUIRED_FIELDS)}
        self._lap("validate")

        # Comfort for every zone (NaN where the reading is unusable); the site's model and ISO PMV.
        comfort_index = np.full(n, np.nan)
        iso_pmv = np.full(n, np.nan)
        if valid.any():
            v = valid
            inputs = comfort_inputs(col["zone_air_temp_c"][v], col["zone_rh_pct"][v], col["supply_airflow_cfm"][v],
                                    self._area[v], self._height[v], month, self.site.site.summer_months)
            comfort_index[v] = self.comfort.predict(**inputs)
            iso_pmv[v] = comfort_index[v] if self.comfort.name == self.iso.name else self.iso.predict(**inputs)
        power_w = self.power.zone_power_w(col["supply_airflow_cfm"], col["zone_air_temp_c"], col["supply_air_temp_c"], reheat)
        self._lap("comfort")

        states = self.states.build(col, reading.outdoor_air_temp_c if outdoor_ok else np.nan,
                                   reading.outdoor_rh_pct if outdoor_ok else np.nan, comfort_index, ts)

        if self.seq == 0:
            # Rate limits start from what the BMS has in force now.
            for i in np.flatnonzero(valid):
                zid = self.zone_ids[i]
                h, c = col["heating_setpoint_c"][i], col["cooling_setpoint_c"][i]
                self.guard.seed_last_safe(ZoneCommand(zid, (h + c) / 2, c - h, col["supply_airflow_setpoint_cfm"][i]))

        # ---- transitions of the previous step (reward eq. 2.1/A.1 on its outcome)
        occupied = np.nan_to_num(col["occupancy_people"]) > 0
        rewards = reward(comfort_index, power_w, col["supply_airflow_cfm"], self._floor, occupied, self.site.reward)
        dones = episode_done(comfort_index, occupied, self.site.reward)
        transitions: list[dict] = []
        steps: list[tuple[int, Pending, np.ndarray]] = []
        finite_state = np.isfinite(states).all(axis=1)
        for i, zid in enumerate(self.zone_ids):
            p = self.pending.pop(zid, None)
            if p is None or not valid[i] or ts - p.tick_time > 1.5 * self.tick_period:
                continue
            a_raw = p.action_raw
            if a_raw is None:  # the BMS's own action: what was in force over the step
                h, c = col["heating_setpoint_c"][i], col["cooling_setpoint_c"][i]
                a_raw = np.array([(h + c) / 2, c - h, col["supply_airflow_setpoint_cfm"][i]])
            if not finite_state[i] or not all(math.isfinite(x) for x in a_raw):
                continue  # e.g. a comfort model that did not converge: no usable transition
            steps.append((i, p, a_raw))
        if steps:
            idx = np.array([i for i, _, _ in steps])
            a_raw_all = np.array([a for _, _, a in steps])
            a_unit_all = normalize_actions(a_raw_all, np.array([p.state for _, p, _ in steps])).tolist()
            prev_states = np.array([p.state for _, p, _ in steps]).tolist()
            next_states = states[idx].tolist()
            r_list, d_list, a_raw_list = rewards[idx].tolist(), dones[idx].tolist(), a_raw_all.tolist()
            for k, (i, p, _) in enumerate(steps):
                transitions.append(dict(
                    site_id=self.site_id, zone_id=self.zone_ids[i], tick_time=p.tick_time, next_tick_time=ts,
                    state=prev_states[k], action=a_unit_all[k], action_raw=a_raw_list[k], reward=r_list[k],
                    next_state=next_states[k], done=d_list[k], source=p.source, policy_version=p.policy_version,
                ))
        self._lap("transitions")
        # ---- decide
        outcomes = self._decide(ts, states, valid, reasons, col)
        self._lap("decide_guard")

        # ---- the rows of this tick go to the spool (fsync'd) before anything reaches the BMS
        to_write = [o.command for o in outcomes if o.command is not None and o.source not in ("hold", "native", "relinquish")]
        persist = self.persister is not None and ts not in self.replay
        batch = None
        if persist:
            batch = self._batch(reading, started_at, states, reasons, col, comfort_index, iso_pmv, power_w,
                                outcomes, transitions, valid)
            batch.shadow_decisions = self._shadow(ts, states, valid, outcomes)
            self.persister.begin(batch)
        self._lap("spool")

        # ---- write (guarded; checked once more right here)
        unsafe_mask = self.guard.unsafe_mask(to_write)
        unsafe = [c for c, bad in zip(to_write, unsafe_mask) if bad]
        if unsafe:  # cannot happen unless the guard is broken; refuse the whole write then
            log.critical("guard post-check failed for %s; nothing written", [c.zone_id for c in unsafe])
            to_write = []
        write_failed: dict[str, str] = {}
        if to_write:
            try:
                with self.metrics.bms_latency.labels("write").time():
                    result = self.adapter.write_setpoints(to_write)
                write_failed = {**result.failed, **{k: f"outranked:{v}" for k, v in result.outranked.items()}}
            except AdapterError as exc:
                write_failed = {c.zone_id: f"write_error:{exc}" for c in to_write}
            if write_failed:
                self.metrics.bms_errors.labels("write").inc(len(write_failed))
        written_ids = {c.zone_id for c in to_write} - set(write_failed)
        for o in outcomes:
            if o.zone_id in written_ids:
                o.written = True
                self.guard.last_safe[o.zone_id] = o.command
        if persist:
            for d in batch.decisions:
                d["written"] = d["zone_id"] in written_ids
                if d["zone_id"] in write_failed:
                    d["write_error"] = write_failed[d["zone_id"]][:300]
            self.persister.confirm(ts, sorted(written_ids), write_failed)
        self._lap("write")

        # ---- pending (s_t, a_t) for the next tick's transitions
        for i, o in enumerate(outcomes):
            if not valid[i]:
                continue
            if o.source == "native" or o.source == "relinquish":
                a_raw = None
            elif o.written:
                c = o.command
                a_raw = np.array([c.zone_temp_setpoint_c, c.deadband_c, c.supply_airflow_setpoint_cfm])
            else:
                continue  # nothing known to be in force: no transition for this step
            if finite_state[i]:
                self.pending[o.zone_id] = Pending(ts, states[i].copy(), a_raw, o.source, self._versions.get(o.zone_id))

        # ---- persist: spool drained into the store in order (one transaction per tick)
        if persist:
            batch.tick["duration_s"] = time.perf_counter() - t0
            self.persister.commit(batch)
        self._lap("persist")

        duration = time.perf_counter() - t0
        n_valid = int(valid.sum())
        outcome = "ok" if n_valid == n else ("degraded" if n_valid else "all_degraded")
        report = TickReport(
            tick_time=ts, outcome=outcome, duration_s=duration, zone_ids=self.zone_ids, valid=valid,
            comfort_index=comfort_index, iso_pmv=iso_pmv, occupancy_people=col["occupancy_people"],
            zone_air_temp_c=col["zone_air_temp_c"], power_estimate_w=power_w, month=int(month),
            tick_hours=self.tick_period.total_seconds() / 3600.0,
            hvac_electricity_kwh=reading.hvac_electricity_kwh, hvac_gas_kwh=reading.hvac_gas_kwh,
            outcomes=outcomes, transitions=len(transitions), rewards=[t["reward"] for t in transitions],
            unsafe_writes=len(unsafe),
            timings=dict(self._timings),
        )
        self._timings = {}
        self.seq += 1
        self._observe(report, col)
        return report

    # ------------------------------------------------------------------ decide
    def _mode(self, zone: ZoneConfig, modes: dict[str, str]) -> str:
        mode = modes.get(zone.group) or modes.get("site") or "auto"
        if self.controller in ("rbc", "rbc_min_airflow") and mode == "auto":
            return "rbc"
        return mode

    def _decide(self, ts: datetime, states: np.ndarray, valid: np.ndarray, reasons: list[str | None], col) -> list[ZoneOutcome]:
        n = len(self.zone_ids)
        self._versions: dict[str, str | None] = {}
        outcomes: list[ZoneOutcome | None] = [None] * n
        proposed = np.full((n, 3), np.nan)
        source = ["hold"] * n
        fallback: list[str | None] = [None] * n
        ood = np.full(n, np.nan)

        replay = self.replay.get(ts)
        if replay is not None:
            return self._replayed(replay, valid, reasons)

        self._relinquish_failing(valid, reasons)
        modes = self.modes() if self.controller == "auto" else {}
        policy_for = self.policy_snapshot() if self.policy_snapshot is not None else self.policies
        self.metrics.observe_models(self.comfort, policy_for, {z.group for z in self.site.zones})
        for i, zid in enumerate(self.zone_ids):
            if not valid[i]:
                outcomes[i] = ZoneOutcome(zid, False, reasons[i], "hold", None)
        live = [i for i in range(n) if outcomes[i] is None]

        # Relinquish: hand zones back to the BMS (once), then only observe them.
        to_release = []
        native_idx: list[int] = []
        keep: list[int] = []
        for i in live:
            zone = self.zones[self.zone_ids[i]]
            mode = self._mode(zone, modes)
            if self.controller == "native" or mode == "relinquish":
                if self.controller != "native" and zone.id not in self.relinquished:
                    to_release.append(zone.id)
                outcomes[i] = ZoneOutcome(zone.id, True, None, "native" if self.controller == "native" else "relinquish", None)
                native_idx.append(i)
                continue
            if mode == "hold":
                outcomes[i] = ZoneOutcome(zone.id, True, None, "hold", None)
                continue
            if zone.id in self.relinquished:
                self.relinquished.discard(zone.id)
            keep.append(i)
        live = keep
        if self.behaviour is not None and self.controller == "native" and native_idx:
            # Operator episodes in a logged BMS history: written like overrides, then given back.
            started, ended = self.behaviour.native_episodes(states, native_idx, self._maxflow)
            for i, action in started.items():
                outcomes[i] = None
                proposed[i] = action
                source[i] = "override"
                live.append(i)
            to_release.extend(self.zone_ids[i] for i in ended)
        if to_release:
            try:
                self.adapter.relinquish(to_release)
                self.relinquished.update(to_release)
            except AdapterError as exc:
                self.metrics.bms_errors.labels("relinquish").inc()
                log.error("relinquish failed: %s", exc)

        # Policy per zone group (one batched forward pass per group), RBC otherwise.
        if self.controller in ("auto", "policy") and live:
            groups: dict[str, list[int]] = {}
            for i in live:
                zone = self.zones[self.zone_ids[i]]
                if self._mode(zone, modes) == "auto":
                    groups.setdefault(zone.group, []).append(i)
            for group, idx in groups.items():
                policy = policy_for(group)
                if policy is None:
                    continue
                try:
                    a_unit, score = policy.act(states[idx])
                    if self.exploration_noise > 0:
                        noise = self._explore_rng.normal(0.0, self.exploration_noise, np.shape(a_unit))
                        a_unit = np.clip(a_unit + noise, -1.0, 1.0)
                    a_raw = _denorm(a_unit, states[idx])
                except Exception as exc:  # noqa: BLE001 - a broken policy must never stop the tick
                    log.exception("policy %s failed for group %s", getattr(policy, "version", "?"), group)
                    for i in idx:
                        fallback[i] = f"policy_error:{type(exc).__name__}"
                    continue
                for k, i in enumerate(idx):
                    ood[i] = score[k]
                    if not np.all(np.isfinite(a_raw[k])):
                        fallback[i] = "non_finite_action"
                    elif not np.isfinite(score[k]) or score[k] > policy.ood_threshold:
                        fallback[i] = "out_of_distribution"
                    else:
                        proposed[i] = a_raw[k]
                        source[i] = "policy"
                        self._versions[self.zone_ids[i]] = f"{policy.algorithm}:{policy.version}"
        for reason in fallback:
            if reason:
                self.metrics.fallbacks.labels(reason.split(":")[0]).inc()

        rbc_idx = [i for i in live if source[i] not in ("policy", "override")]
        if rbc_idx:
            proposed[rbc_idx] = rbc_actions(states[rbc_idx], self.rbc_config)
            if self.behaviour is not None:
                proposed[rbc_idx] = self.behaviour.perturb(proposed[rbc_idx], self._maxflow[rbc_idx])
            for i in rbc_idx:
                source[i] = "rbc"

        overrides = self._overrides(ts)
        for zid, ov in overrides.items():
            i = self._index.get(zid)
            if i is None or outcomes[i] is not None:
                continue  # degraded, held or relinquished zones take no override this tick
            for col, value in enumerate((ov.zone_temp_setpoint_c, ov.deadband_c, ov.supply_airflow_setpoint_cfm)):
                if value is not None:
                    proposed[i, col] = value
            source[i] = "override"

        if live:
            live_ids = [self.zone_ids[i] for i in live]
            safe, clamps = self.guard.check_many(live_ids, proposed[live])
            counts: dict[str, int] = {}
            for k, i in enumerate(live):
                zid = live_ids[k]
                for c in clamps[k]:
                    counts[c] = counts.get(c, 0) + 1
                outcomes[i] = ZoneOutcome(zid, True, fallback[i], source[i],
                                          ZoneCommand(zid, float(safe[k, 0]), float(safe[k, 1]), float(safe[k, 2])),
                                          clamps[k], proposed=tuple(proposed[i]), ood_score=float(ood[i]))
            for c, k in counts.items():
                self.metrics.guard_clamps.labels(c).inc(k)
        return outcomes  # type: ignore[return-value]

    def _shadow(self, ts: datetime, states: np.ndarray, valid: np.ndarray, outcomes: list[ZoneOutcome]) -> list[dict]:
        """What each shadow candidate would decide for the valid zones of its group: through the
        guard's bounds (no state change), logged only - this never reaches the adapter."""
        if self.shadow_snapshot is None:
            return []
        rows: list[dict] = []
        for model_id, group, policy in self.shadow_snapshot(ts):
            idx = [i for i in np.flatnonzero(valid) if group is None or self.zones[self.zone_ids[i]].group == group]
            if not idx:
                continue
            try:
                a_unit, score = policy.act(states[idx])
            except Exception:  # noqa: BLE001 - a broken shadow never disturbs control
                log.exception("shadow model %s failed", model_id)
                continue
            raw = _denorm(a_unit, states[idx])
            ids = [self.zone_ids[i] for i in idx]
            safe, clamps = self.guard.check_many(ids, raw, rate_limit=False, commit=False)
            for k, i in enumerate(idx):
                live = outcomes[i].command
                rows.append(dict(
                    site_id=self.site_id, zone_id=ids[k], tick_time=ts, model_id=model_id,
                    temp_setpoint_c=float(safe[k, 0]), deadband_c=float(safe[k, 1]), airflow_setpoint_cfm=float(safe[k, 2]),
                    ood_score=float(score[k]) if np.isfinite(score[k]) else None,
                    would_fall_back=bool(not np.isfinite(score[k]) or score[k] > policy.ood_threshold),
                    clamps=list(clamps[k]), live_source=outcomes[i].source,
                    live_temp_setpoint_c=live.zone_temp_setpoint_c if live else None,
                    live_deadband_c=live.deadband_c if live else None,
                    live_airflow_setpoint_cfm=live.supply_airflow_setpoint_cfm if live else None,
                ))
        return rows

    def _relinquish_failing(self, valid: np.ndarray, reasons: list[str | None]) -> None:
        """After N failed ticks in a row a zone goes back to the BMS's own control."""
        limit = self.site.guard.relinquish_after_failed_ticks
        give_back = []
        for i, zid in enumerate(self.zone_ids):
            if valid[i]:
                self.fail_streak[zid] = 0
                continue
            self.fail_streak[zid] = self.fail_streak.get(zid, 0) + 1
            if self.fail_streak[zid] >= limit and zid not in self.relinquished and self.controller != "native":
                give_back.append(zid)
        if give_back:
            try:
                self.adapter.relinquish(give_back)
                self.relinquished.update(give_back)
                self.metrics.zones_relinquished.inc(len(give_back))
                log.error("zones %s failed %d ticks in a row: relinquished to the BMS", give_back, limit)
            except AdapterError as exc:
                self.metrics.bms_errors.labels("relinquish").inc()
                log.error("relinquish of failing zones failed: %s", exc)

    def _replayed(self, replay: dict[str, object], valid: np.ndarray, reasons) -> list[ZoneOutcome]:
        """Resume: re-apply exactly what the stored run decided at this tick."""
        out = []
        for i, zid in enumerate(self.zone_ids):
            d = replay.get(zid)
            if d is None or not valid[i]:
                out.append(ZoneOutcome(zid, bool(valid[i]), reasons[i], "hold", None))
                continue
            cmd = None
            if d.temp_setpoint_c is not None:
                cmd = ZoneCommand(zid, d.temp_setpoint_c, d.deadband_c, d.airflow_setpoint_cfm)
            self._versions[zid] = d.policy_version
            out.append(ZoneOutcome(zid, True, d.fallback_reason, d.source, cmd, tuple(d.clamps or ())))
        return out

    def _overrides(self, ts: datetime) -> dict:
        if self.store is None or self.site_id is None:
            return {}
        try:
            ov = self.store.active_overrides(self.site_id, ts)
        except Exception:  # noqa: BLE001 - the store being down must not stop control
            log.warning("overrides unavailable this tick (store error)")
            return {}
        self.metrics.active_overrides.set(len(ov))
        return ov

    # ------------------------------------------------------------------ persistence rows
    def _batch(self, reading, started_at, states, reasons, col, comfort_index, iso_pmv, power_w,
               outcomes, transitions, valid) -> TickBatch:
        ts = reading.timestamp
        sid = self.site_id

        def f(x):
            return None if x is None or not np.isfinite(x) else float(x)

        def column(values: np.ndarray) -> list:
            return [v if math.isfinite(v) else None for v in np.asarray(values, dtype=float).tolist()]

        columns = {k: column(col[k]) for k in REQUIRED_FIELDS}
        columns.update(comfort_index=column(comfort_index), iso_pmv=column(iso_pmv), power_estimate_w=column(power_w))
        constant = dict(site_id=sid, tick_time=ts, outdoor_air_temp_c=f(reading.outdoor_air_temp_c),
                        outdoor_rh_pct=f(reading.outdoor_rh_pct))
        keys = list(columns)
        valid_list = valid.tolist()
        obs = [dict(constant, zone_id=zid, valid=valid_list[i], degraded_reason=reasons[i],
                    **dict(zip(keys, vals)))
               for i, (zid, vals) in enumerate(zip(self.zone_ids, zip(*columns.values())))]
        nan3 = (math.nan, math.nan, math.nan)
        proposed = np.array([o.proposed if o.proposed is not None else nan3 for o in outcomes], dtype=float)
        final = np.array([(o.command.zone_temp_setpoint_c, o.command.deadband_c, o.command.supply_airflow_setpoint_cfm)
                          if o.command is not None else nan3 for o in outcomes], dtype=float)
        dcols = {
            "proposed_temp_setpoint_c": column(proposed[:, 0]), "proposed_deadband_c": column(proposed[:, 1]),
            "proposed_airflow_setpoint_cfm": column(proposed[:, 2]), "temp_setpoint_c": column(final[:, 0]),
            "deadband_c": column(final[:, 1]), "airflow_setpoint_cfm": column(final[:, 2]),
            "ood_score": column(np.array([o.ood_score for o in outcomes], dtype=float)),
        }
        dkeys = list(dcols)
        decs = [dict(site_id=sid, zone_id=o.zone_id, tick_time=ts, source=o.source,
                     policy_version=self._versions.get(o.zone_id), clamps=list(o.clamps), fallback_reason=o.reason,
                     written=False, write_error=None, **dict(zip(dkeys, vals)))
                for o, vals in zip(outcomes, zip(*dcols.values()))]
        n_valid = int(valid.sum())
        tick = dict(
            site_id=sid, tick_time=ts, seq=self.seq, started_at=started_at, duration_s=0.0,
            outcome="ok" if n_valid == len(valid) else ("degraded" if n_valid else "all_degraded"),
            zones_ok=n_valid, zones_degraded=len(valid) - n_valid,
            outdoor_air_temp_c=f(reading.outdoor_air_temp_c),
            hvac_electricity_kwh=f(reading.hvac_electricity_kwh) if reading.hvac_electricity_kwh is not None else None,
            hvac_gas_kwh=f(reading.hvac_gas_kwh) if reading.hvac_gas_kwh is not None else None,
        )
        return TickBatch(tick=tick, observations=obs, decisions=decs, transitions=transitions)

    def _observe(self, report: TickReport, col) -> None:
        m = self.metrics
        m.tick_duration.labels(report.outcome).observe(report.duration_s)
        m.ticks.labels(report.outcome).inc()
        m.last_success.set(time.time())
        m.zones_controlled.set(int(report.valid.sum()))
        m.zones_degraded.set(int((~report.valid).sum()))
        m.observe_report(report)  # occupancy, comfort violations, per-zone decisions, tick period
        for o in report.outcomes:
            m.decisions.labels(o.source).inc()
        if report.hvac_electricity_kwh:
            m.hvac_energy.labels("electricity").inc(report.hvac_electricity_kwh)
        if report.hvac_gas_kwh:
            m.hvac_energy.labels("natural_gas").inc(report.hvac_gas_kwh)
        if len(self.zone_ids) <= 1000:  # per-zone series only where the cardinality is sane
            for i, zid in enumerate(self.zone_ids):
                if not report.valid[i]:
                    continue
                m.zone_air_temp.labels(zid).set(col["zone_air_temp_c"][i])
                m.zone_heating_sp.labels(zid).set(col["heating_setpoint_c"][i])
                m.zone_cooling_sp.labels(zid).set(col["cooling_setpoint_c"][i])
                m.zone_airflow.labels(zid).set(col["supply_airflow_cfm"][i])
                m.zone_airflow_sp.labels(zid).set(col["supply_airflow_setpoint_cfm"][i])
                m.zone_safe_airflow.labels(zid).set(self._floor[i])
                m.zone_comfort.labels(zid).set(report.comfort_index[i])
                m.zone_power.labels(zid).set(report.power_estimate_w[i])

    # ------------------------------------------------------------------ resume
    def restore_pending(self) -> int:
        """After a restart: (s_t, a_t) of the last stored tick, so the first tick after the
        restart completes its transition (when it comes within one tick period)."""
        if self.store is None or self.site_id is None:
            return 0
        last = self.store.last_tick(self.site_id)
        if last is None:
            return 0
        # The state builder's history (trends, occupied hours) from the stored observations.
        rows = self.store.observations_between(self.site_id, last.tick_time - timedelta(hours=REBUILD_HOURS),
                                               last.tick_time)
        by_time: dict[datetime, dict[str, object]] = {}
        for o in rows:
            by_time.setdefault(o.tick_time, {})[o.zone_id] = o

        def tick_rows():
            for t in sorted(by_time):
                ob = by_time[t]
                col = {f: np.array([getattr(ob[z], f) if z in ob and getattr(ob[z], f) is not None else np.nan
                                    for z in self.zone_ids]) for f in REQUIRED_FIELDS}
                comfort = np.array([ob[z].comfort_index if z in ob and ob[z].comfort_index is not None else np.nan
                                    for z in self.zone_ids])
                any_obs = next(iter(ob.values()))
                out_t = any_obs.outdoor_air_temp_c if any_obs.outdoor_air_temp_c is not None else np.nan
                out_rh = any_obs.outdoor_rh_pct if any_obs.outdoor_rh_pct is not None else np.nan
                yield t, col, out_t, out_rh, comfort

        states = self.states.rebuild(tick_rows())
        obs = by_time.get(last.tick_time, {})
        decs = {d.zone_id: d for d in self.store.decisions_at(self.site_id, last.tick_time)}
        if states is None:
            self.seq = last.seq + 1
            return 0
        restored = 0
        for i, zid in enumerate(self.zone_ids):
            o, d = obs.get(zid), decs.get(zid)
            if o is None or d is None or not o.valid:
                continue
            if d.source in ("native", "relinquish"):
                a_raw = None
            elif d.written and d.temp_setpoint_c is not None:
                a_raw = np.array([d.temp_setpoint_c, d.deadband_c, d.airflow_setpoint_cfm])
                self.guard.last_safe[zid] = ZoneCommand(zid, d.temp_setpoint_c, d.deadband_c, d.airflow_setpoint_cfm)
            else:
                continue
            self.pending[zid] = Pending(last.tick_time, states[i], a_raw, d.source, d.policy_version)
            self.last_temp[zid] = o.zone_air_temp_c
            restored += 1
        self.seq = last.seq + 1
        return restored

    def load_replay(self) -> int:
        """For a simulated building: the stored decisions of this run, to re-apply on resume."""
        if self.store is None or self.site_id is None:
            return 0
        times = self.store.stored_tick_times(self.site_id)
        for t in times:
            self.replay[t] = {d.zone_id: d for d in self.store.decisions_at(self.site_id, t)}
        return len(times)


def _denorm(a_unit: np.ndarray, states: np.ndarray) -> np.ndarray:
    """[-1, 1] -> physical, inside each zone's safe box (read from its state)."""
    return denormalize_actions(np.asarray(a_unit, dtype=np.float64), states)
