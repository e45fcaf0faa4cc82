"""Prometheus metrics (one ``regula_`` prefix, base units, ``_total`` counters, histograms for durations).

Metrics live in a registry of their own so tests and several loops in one process stay apart.

Units: every metric is exposed in base units (seconds, celsius, watts, joules, cubic metres per
second, bytes). The loop works in site units (cfm, kWh); the few metrics it feeds in those units
(``zone_airflow``, ``zone_airflow_sp``, ``zone_safe_airflow``, ``hvac_energy``) convert on the way
in, so callers keep passing cfm and kWh.

Label sets that dashboards and alerts rely on are created at zero up front (tick outcomes,
decision sources, BMS operations, fallback reasons, retrain outcomes), so ``rate()`` has a series
before the first event and a dashboard shows 0 rather than "no data".
"""

from __future__ import annotations

import logging
import platform
import threading
import time
from typing import Any, Callable, Iterable

import numpy as np
from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, Info, ProcessCollector
from prometheus_client.core import GaugeMetricFamily

from service import __version__
from service.control.names import Source

try:  # no *_created series beside every counter/histogram (prometheus-client >= 0.17)
    from prometheus_client import disable_created_metrics

    disable_created_metrics()
except ImportError:  # pragma: no cover
    pass

log = logging.getLogger(__name__)

CFM_TO_M3_PER_S = 0.00047194745  # 1 ft^3/min in m^3/s
KWH_TO_JOULES = 3.6e6
COMFORT_VIOLATION_PMV = 0.5  # |PMV| above this is a violation (the KPI's comfort_violation_pct)
MAX_PER_ZONE_SERIES = 1000  # per-zone series only where the cardinality is sane (as the loop does)

TICK_OUTCOMES = ("ok", "degraded", "all_degraded", "read_failed", "failed")
DECISION_SOURCES = tuple(Source)
BMS_OPERATIONS = ("read", "write", "relinquish")
FALLBACK_REASONS = ("policy_error", "non_finite_action", "out_of_distribution", "outside_policy_months")
RETRAIN_OUTCOMES = ("promoted", "rejected", "failed", "skipped")
RETRAIN_KINDS = ("retrain", "finetune")
ENERGY_CARRIERS = ("electricity", "natural_gas")
# The Spool's default size limit; the persister sets the configured one on spool_max_bytes.
DEFAULT_SPOOL_MAX_BYTES = 512 * 1024 * 1024


class _ScaledChild:
    def __init__(self, child, factor: float):
        self._child, self._factor = child, factor

    def set(self, value: float) -> None:
        self._child.set(float(value) * self._factor)

    def inc(self, amount: float = 1.0) -> None:
        self._child.inc(float(amount) * self._factor)


class _Scaled:
    """A labelled metric fed in site units (cfm, kWh) and exposed in base units (m^3/s, J)."""

    def __init__(self, metric, factor: float):
        self.metric, self._factor = metric, factor

    def labels(self, *values, **kw) -> _ScaledChild:
        return _ScaledChild(self.metric.labels(*values, **kw), self._factor)

    def __getattr__(self, name: str) -> Any:  # remove(), clear(), _name ... go to the metric
        return getattr(self.metric, name)


# The per-zone gauges (zone label): name, help, the factor from the site unit the loop feeds (cfm)
# to the base unit exposed, in the order of ZoneGauges.update's columns and of /metrics.
ZONE_GAUGES: tuple[tuple[str, str, float | None], ...] = (
    ("regula_zone_air_temperature_celsius", "Zone air temperature", None),
    ("regula_zone_heating_setpoint_celsius", "Heating setpoint in force", None),
    ("regula_zone_cooling_setpoint_celsius", "Cooling setpoint in force", None),
    ("regula_zone_supply_airflow_cubic_meters_per_second", "Zone supply airflow", CFM_TO_M3_PER_S),
    ("regula_zone_supply_airflow_setpoint_cubic_meters_per_second", "VAV minimum airflow setpoint", CFM_TO_M3_PER_S),
    ("regula_zone_safe_airflow_floor_cubic_meters_per_second", "Safe airflow floor (10 L/s per design occupant)",
     CFM_TO_M3_PER_S),
    ("regula_zone_comfort_index", "Predicted comfort index (PMV scale)", None),
    ("regula_zone_hvac_power_watts", "Zone HVAC power, heat-transfer estimate", None),
    ("regula_zone_occupancy_people", "Zone occupants in the last reading", None),
)


class ZoneGauges:
    """The per-zone gauges as one collector: each zone's values of its last valid reading, turned
    into gauge families when scraped.

    Nine Gauge children set per zone and tick (each set takes its child's lock) were ~0.2 ms of
    a 15-zone simulated tick (bench/sim_speed.py); a tick now stores one row per valid zone. The
    exposition is the one those Gauges gave: a zone's series appear from its first valid reading
    (in that order), keep the values of its last valid one, and the site-unit columns are
    converted as ``float(value) * factor``.
    """

    def __init__(self, registry: CollectorRegistry):
        self._rows: dict[str, tuple] = {}  # zone -> its last valid row, in first-valid order
        self._lock = threading.Lock()
        registry.register(self)

    def update(self, zone_ids, valid, columns) -> None:
        """``columns``: one sequence per ZONE_GAUGES entry (site units), in ``zone_ids`` order."""
        rows = zip(zone_ids, valid, zip(*columns))
        with self._lock:
            self._rows.update((zid, row) for zid, ok, row in rows if ok)

    def describe(self):
        return [GaugeMetricFamily(name, doc, labels=["zone"]) for name, doc, _ in ZONE_GAUGES]

    def collect(self):
        with self._lock:
            rows = list(self._rows.items())
        for k, (name, doc, factor) in enumerate(ZONE_GAUGES):
            family = GaugeMetricFamily(name, doc, labels=["zone"])
            for zid, row in rows:
                family.add_metric([zid], float(row[k]) if factor is None else float(row[k]) * factor)
            yield family


class Metrics:
    def __init__(self, registry: CollectorRegistry | None = None):
        self.registry = registry or CollectorRegistry()
        r = self.registry
        self._lock = threading.Lock()
        # process_start_time_seconds, process_resident_memory_bytes, ... (Linux /proc; no-op elsewhere)
        ProcessCollector(registry=r)
        self.build_info = Info("regula_build", "Build information", registry=r)
        self.build_info.info({"version": __version__, "python_version": platform.python_version()})

        # ---- ticks
        self.tick_duration = Histogram(
            "regula_tick_duration_seconds", "Wall time of one control tick, by outcome", ["outcome"], registry=r,
            buckets=(0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1, 2.5, 5, 10, 30, 60),
        )
        self.ticks = Counter("regula_ticks_total", "Control ticks by outcome", ["outcome"], registry=r)
        self.last_success = Gauge("regula_last_successful_tick_timestamp_seconds",
                                  "Unix time of the last tick that completed", registry=r)
        self.tick_period = Gauge("regula_tick_period_seconds", "Configured tick period of the site", registry=r)
        self.zones_controlled = Gauge("regula_zones_controlled", "Zones with a valid reading in the last tick", registry=r)
        self.zones_degraded = Gauge("regula_zones_degraded", "Zones degraded in the last tick", registry=r)
        self.zones_occupied = Gauge("regula_zones_occupied", "Valid zones occupied in the last tick", registry=r)
        self.zones_comfort_violated = Gauge(
            "regula_zones_comfort_violated", "Occupied valid zones with |comfort index| > 0.5 in the last tick", registry=r)
        self.occupied_zone_ticks = Counter("regula_occupied_zone_ticks_total",
                                           "Occupied valid zone-ticks (denominator of the comfort violation share)",
                                           registry=r)
        self.comfort_violation_zone_ticks = Counter(
            "regula_comfort_violation_zone_ticks_total",
            "Occupied valid zone-ticks with |comfort index| > 0.5 (the KPI comfort_violation_pct)", registry=r)

        # ---- decisions
        self.decisions = Counter("regula_decisions_total", "Zone decisions by source", ["source"], registry=r)
        self.guard_clamps = Counter("regula_guard_clamps_total", "Guard changes by reason", ["reason"], registry=r)
        self.fallbacks = Counter("regula_fallbacks_total", "Policy fallbacks to the RBC or hold, by reason", ["reason"], registry=r)
        self.degraded = Counter("regula_zone_degraded_total", "Zone readings rejected, by reason", ["reason"], registry=r)

        # ---- BMS and store
        self.bms_errors = Counter("regula_bms_errors_total", "BMS read/write/relinquish errors", ["operation"], registry=r)
        self.bms_latency = Histogram("regula_bms_latency_seconds", "BMS read/write latency", ["operation"], registry=r,
                                     buckets=(0.001, 0.005, 0.01, 0.05, 0.1, 0.25, 0.5, 1, 2.5, 5, 10))
        self.store_latency = Histogram("regula_store_write_duration_seconds", "Store write latency per tick", registry=r,
                                       buckets=(0.001, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1, 2.5, 5))
        self.store_failures = Counter("regula_store_write_failures_total", "Failed store writes", registry=r)
        self.transitions_written = Counter("regula_transitions_written_total", "Transitions persisted", registry=r)

        # ---- models
        self.comfort_fallback = Counter("regula_comfort_model_fallback_total",
                                        "Times the GBDT comfort model could not load and ISO PMV served", registry=r)
        self.policy_load_failures = Counter("regula_policy_load_failures_total", "Policy bundles refused at load", registry=r)
        self.model_info = Gauge("regula_model_info",
                                "1 per model in use: kind=policy per zone group (algorithm rbc: no policy, the "
                                "rule-based controller) and kind=comfort for the site",
                                ["kind", "group", "algorithm", "version"], registry=r)
        self._model_rows: set[tuple[str, str, str, str]] = set()
        # kind: "retrain" (the nightly offline retrain) or "finetune" (WISMAQ online, between them)
        self.retrain_runs = Counter("regula_retrain_runs_total", "Retrain and fine-tune runs by kind and outcome",
                                    ["kind", "outcome"], registry=r)
        self.retrain_duration = Histogram("regula_retrain_duration_seconds", "Wall time of one retrain or fine-tune run",
                                          ["kind"], registry=r, buckets=(60, 300, 600, 1800, 3600, 7200, 14400, 28800))
        self.retrain_last_success = Gauge("regula_retrain_last_success_timestamp_seconds",
                                          "Unix time of the last run of the kind that finished (promoted or rejected)",
                                          ["kind"], registry=r)

        # ---- per zone (zone label)
        zl = ["zone"]
        self.zones = ZoneGauges(r)  # the per-zone gauges (ZONE_GAUGES)
        self.zone_decisions = Counter("regula_zone_decisions_total", "Decisions per zone by source", ["zone", "source"],
                                      registry=r)
        self.hvac_energy = _Scaled(Counter("regula_hvac_energy_joules_total", "Metered HVAC energy", ["carrier"],
                                           registry=r), KWH_TO_JOULES)
        # labels() takes the metric's lock and builds its key on every call: 15 zones x 10 series a
        # tick were 0.2 ms of a simulated tick's ~4 ms. A zone's series is never removed, so its
        # children are looked up once (bench/sim_speed.py).
        self._zone_decision_series: dict[tuple[str, str], Any] = {}

        # ---- per air handler (ahu label; service.control.ahus)
        al = ["ahu"]
        self.ahu_sat_sp = Gauge("regula_ahu_supply_air_temperature_setpoint_celsius",
                                "AHU supply-air temperature setpoint in force (as read)", al, registry=r)
        self.ahu_sat = Gauge("regula_ahu_supply_air_temperature_celsius", "AHU measured supply-air temperature", al,
                             registry=r)
        self.ahu_degraded = Gauge("regula_ahu_degraded", "1 when the AHU's reading was unusable last tick (SAT not "
                                  "written)", al, registry=r)
        self.ahu_decisions = Counter("regula_ahu_decisions_total", "AHU SAT decisions by source", ["source"],
                                     registry=r)

        # ---- operator state
        self.active_overrides = Gauge("regula_active_overrides", "Active operator overrides", registry=r)
        self.control_mode = Gauge("regula_control_mode", "1 for the mode in force per scope", ["scope", "mode"], registry=r)

        # ---- fault tolerance (service.store.spool / service.store.persist / the loop's relinquish after failures)
        self.spool_bytes = Gauge("regula_spool_bytes", "Size of the local spool awaiting the store", registry=r)
        self.spool_max_bytes = Gauge("regula_spool_max_bytes", "Size limit of the local spool", registry=r)
        self.spool_max_bytes.set(DEFAULT_SPOOL_MAX_BYTES)
        self.spool_pending_ticks = Gauge("regula_spool_pending_ticks", "Ticks in the spool not yet in the store", registry=r)
        self.spool_full = Counter("regula_spool_full_total", "Ticks that could not be spooled (spool full)", registry=r)
        self.zones_relinquished = Counter("regula_zone_relinquished_total",
                                          "Zones handed back to the BMS after consecutive failed ticks", registry=r)
        # Formed by the loop (the daemon counts them): formed - written = lost (or still spooled).
        self.transitions_formed = Counter("regula_transitions_formed_total", "Transitions formed by the loop", registry=r)
        self.unsafe_writes = Counter("regula_unsafe_writes_total",
                                     "Commands the actuator's post-check refused as unsafe (a broken guard)", registry=r)

        for labels, metric in ((TICK_OUTCOMES, self.ticks), (DECISION_SOURCES, self.decisions),
                               (DECISION_SOURCES, self.ahu_decisions),
                               (BMS_OPERATIONS, self.bms_errors), (FALLBACK_REASONS, self.fallbacks),
                               (ENERGY_CARRIERS, self.hvac_energy.metric)):
            for v in labels:
                metric.labels(v)
        for kind in RETRAIN_KINDS:
            self.retrain_duration.labels(kind)
            for v in RETRAIN_OUTCOMES:
                self.retrain_runs.labels(kind, v)
        for outcome in ("ok", "degraded", "all_degraded"):
            self.tick_duration.labels(outcome)
        for op in ("read", "write"):
            self.bms_latency.labels(op)

    # ------------------------------------------------------------------ fed by the loop
    def observe_report(self, report) -> None:
        """Per tick, from the loop's TickReport: occupied and comfort-violated zones, per-zone
        decisions, the tick period (the per-zone gauges: ``zones.update``). Never raises (metrics
        must not stop a tick)."""
        try:
            self.tick_period.set(float(report.tick_hours) * 3600.0)
            valid = np.asarray(report.valid, dtype=bool)
            # NaN compares false: what nan_to_num's 0 (and its finite stand-ins for inf) gave, without its cost
            occupied = valid & (np.asarray(report.occupancy_people, dtype=float) > 0)
            with np.errstate(invalid="ignore"):
                violated = occupied & (np.abs(np.asarray(report.comfort_index, dtype=float)) > COMFORT_VIOLATION_PMV)
            self.zones_occupied.set(int(occupied.sum()))
            self.zones_comfort_violated.set(int(violated.sum()))
            self.occupied_zone_ticks.inc(int(occupied.sum()))
            self.comfort_violation_zone_ticks.inc(int(violated.sum()))
            if len(report.zone_ids) <= MAX_PER_ZONE_SERIES:
                for o in report.outcomes:
                    self.zone_decision_series(o.zone_id, o.source).inc()
        except Exception:  # noqa: BLE001
            log.exception("metrics: observe_report failed")

    def zone_decision_series(self, zone_id: str, source: str):
        """``zone_decisions.labels(zone_id, source)``, looked up once."""
        key = (zone_id, source)
        child = self._zone_decision_series.get(key)
        if child is None:
            child = self._zone_decision_series[key] = self.zone_decisions.labels(zone_id, source)
        return child

    def observe_ahus(self, outcomes, reading) -> None:
        """Per tick, the AHU outcomes (service.control.g36.AhuOutcome) and the reading they came from.
        A measured value that is missing or non-finite drops its series (no stale value shown)."""
        try:
            for o in outcomes:
                self.ahu_decisions.labels(str(o.source)).inc()
                self.ahu_degraded.labels(o.ahu_id).set(0 if o.valid else 1)
                r = reading.ahus.get(o.ahu_id) if reading is not None else None
                for gauge, v in ((self.ahu_sat_sp, getattr(r, "sat_setpoint_c", None)),
                                 (self.ahu_sat, getattr(r, "supply_air_temp_c", None))):
                    if o.valid and v is not None and np.isfinite(v):
                        gauge.labels(o.ahu_id).set(float(v))
                    else:
                        try:
                            gauge.remove(o.ahu_id)
                        except KeyError:
                            pass
        except Exception:  # noqa: BLE001
            log.exception("metrics: observe_ahus failed")

    def observe_models(self, comfort: Any, policy_for: Callable[[str], Any], groups: Iterable[str]) -> None:
        """The models in use this tick as ``regula_model_info`` rows (stale rows removed)."""
        try:
            rows = {("comfort", "site", str(getattr(comfort, "name", type(comfort).__name__)), _comfort_version(comfort))}
            for g in sorted(set(groups)):
                p = policy_for(g)
                if p is None:
                    rows.add(("policy", g, "rbc", __version__))
                else:
                    rows.add(("policy", g, str(getattr(p, "algorithm", "unknown")), str(getattr(p, "version", "unknown"))))
            with self._lock:
                if rows == self._model_rows:  # asked every tick: the rows in force are the series already
                    return
                for stale in self._model_rows - rows:
                    try:
                        self.model_info.remove(*stale)
                    except KeyError:
                        pass
                for row in rows:
                    self.model_info.labels(*row).set(1)
                self._model_rows = rows
        except Exception:  # noqa: BLE001
            log.exception("metrics: observe_models failed")

    # ------------------------------------------------------------------ for the retrain job
    def observe_retrain(self, outcome: str, duration_s: float, kind: str = "retrain") -> None:
        self.retrain_runs.labels(kind, outcome).inc()
        self.retrain_duration.labels(kind).observe(duration_s)
        if outcome in ("promoted", "rejected"):
            self.retrain_last_success.labels(kind).set(time.time())


def _comfort_version(comfort: Any) -> str:
    meta = getattr(comfort, "metadata", None)
    if isinstance(meta, dict):
        sha = meta.get("model_sha256")
        return str(meta.get("created_utc") or "") + (f"-{sha[:8]}" if sha else "") or "unknown"
    if getattr(comfort, "name", "") == "iso_pmv":
        return "iso7730"
    return "unknown"


# ---------------------------------------------------------------------- the fleet retrain (regula fleet retrain)
# promoted / rejected / skipped (not enough data): as a site's nightly job; already_done: this night's
# job ran before (an idempotent rerun); failed: the job's own error; timeout: killed over its budget
# (or when the night window closed); lost: its worker died more often than the retries allow.
FLEET_OUTCOMES = ("promoted", "rejected", "skipped", "already_done", "failed", "timeout", "lost")


class FleetMetrics:
    """One fleet retrain run's metrics (its own registry: a batch job exposes them as a node-exporter
    textfile, ``regula fleet retrain --metrics-file``)."""

    def __init__(self, registry: CollectorRegistry | None = None):
        self.registry = r = registry or CollectorRegistry()
        self.jobs = Counter("regula_fleet_jobs_total", "Fleet retrain jobs (site, zone group) by outcome", ["outcome"],
                            registry=r)
        self.job_duration = Histogram("regula_fleet_job_duration_seconds", "Wall time of one fleet retrain job, by outcome",
                                      ["outcome"], registry=r,
                                      buckets=(10, 30, 60, 300, 600, 1800, 3600, 7200, 14400))
        self.run_duration = Gauge("regula_fleet_run_duration_seconds", "Wall time of the last fleet retrain run", registry=r)
        self.last_run = Gauge("regula_fleet_last_run_timestamp_seconds", "Unix time the last fleet retrain run ended",
                              registry=r)
        for outcome in FLEET_OUTCOMES:
            self.jobs.labels(outcome)
            self.job_duration.labels(outcome)

    def observe_job(self, outcome: str, duration_s: float) -> None:
        self.jobs.labels(outcome).inc()
        self.job_duration.labels(outcome).observe(max(0.0, float(duration_s)))

    def observe_run(self, duration_s: float) -> None:
        self.run_duration.set(duration_s)
        self.last_run.set(time.time())

    def write_textfile(self, path) -> None:
        from prometheus_client import write_to_textfile

        write_to_textfile(str(path), self.registry)
