"""Prometheus metrics (one ``regula_`` prefix, base units, ``_total`` counters).

Metrics live in a registry of their own so tests and several loops in one process stay apart.
"""

from __future__ import annotations

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, Info

from service import __version__


class Metrics:
    def __init__(self, registry: CollectorRegistry | None = None):
        self.registry = registry or CollectorRegistry()
        r = self.registry
        self.build_info = Info("regula_build", "Build information", registry=r)
        self.build_info.info({"version": __version__})
        self.tick_duration = Histogram(
            "regula_tick_duration_seconds", "Wall time of one control tick", ["outcome"], registry=r,
            buckets=(0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1, 2.5, 5, 10, 30, 60),
        )
        self.ticks = Counter("regula_ticks_total", "Control ticks by outcome", ["outcome"], registry=r)
        self.last_success = Gauge("regula_last_successful_tick_timestamp_seconds",
                                  "Unix time of the last tick that completed", registry=r)
        self.zones_controlled = Gauge("regula_zones_controlled", "Zones with a valid reading in the last tick", registry=r)
        self.zones_degraded = Gauge("regula_zones_degraded", "Zones degraded in the last tick", registry=r)
        self.decisions = Counter("regula_decisions_total", "Decisions by source", ["source"], registry=r)
        self.guard_clamps = Counter("regula_guard_clamps_total", "Guard changes by reason", ["reason"], registry=r)
        self.fallbacks = Counter("regula_fallbacks_total", "Policy fallbacks to the RBC or hold, by reason", ["reason"], registry=r)
        self.degraded = Counter("regula_zone_degraded_total", "Zone readings rejected, by reason", ["reason"], registry=r)
        self.bms_errors = Counter("regula_bms_errors_total", "BMS read/write errors", ["operation"], registry=r)
        self.bms_latency = Histogram("regula_bms_latency_seconds", "BMS read/write latency", ["operation"], registry=r,
                                     buckets=(0.001, 0.005, 0.01, 0.05, 0.1, 0.25, 0.5, 1, 2.5, 5, 10))
        self.store_latency = Histogram("regula_store_write_duration_seconds", "Store write latency per tick", registry=r,
                                       buckets=(0.001, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1, 2.5, 5))
        self.store_failures = Counter("regula_store_write_failures_total", "Failed store writes", registry=r)
        self.transitions_written = Counter("regula_transitions_written_total", "Transitions persisted", registry=r)
        self.comfort_fallback = Counter("regula_comfort_model_fallback_total",
                                        "Times the GBDT comfort model could not load and ISO PMV served", registry=r)
        self.policy_load_failures = Counter("regula_policy_load_failures_total", "Policy bundles refused at load", registry=r)
        zl = ["zone"]
        self.zone_air_temp = Gauge("regula_zone_air_temperature_celsius", "Zone air temperature", zl, registry=r)
        self.zone_heating_sp = Gauge("regula_zone_heating_setpoint_celsius", "Heating setpoint in force", zl, registry=r)
        self.zone_cooling_sp = Gauge("regula_zone_cooling_setpoint_celsius", "Cooling setpoint in force", zl, registry=r)
        self.zone_airflow = Gauge("regula_zone_supply_airflow_cfm", "Zone supply airflow (cfm)", zl, registry=r)
        self.zone_airflow_sp = Gauge("regula_zone_supply_airflow_setpoint_cfm", "VAV minimum airflow setpoint (cfm)", zl, registry=r)
        self.zone_safe_airflow = Gauge("regula_zone_safe_airflow_floor_cfm", "Safe airflow floor (cfm)", zl, registry=r)
        self.zone_comfort = Gauge("regula_zone_comfort_index", "Predicted comfort index (PMV scale)", zl, registry=r)
        self.zone_power = Gauge("regula_zone_hvac_power_watts", "Zone HVAC power, heat-transfer estimate", zl, registry=r)
        self.hvac_energy = Counter("regula_hvac_energy_kwh_total", "Metered HVAC energy", ["carrier"], registry=r)
        self.active_overrides = Gauge("regula_active_overrides", "Active operator overrides", registry=r)
        self.control_mode = Gauge("regula_control_mode", "1 for the mode in force per scope", ["scope", "mode"], registry=r)
        self.model_info = Gauge("regula_model_info", "Policy in use per zone group", ["group", "algorithm", "version"], registry=r)
