"""service.metrics: the per-zone gauges' collector exposes what one Gauge child per zone and metric did."""

from __future__ import annotations

import math

import numpy as np
from prometheus_client import CollectorRegistry, Gauge, generate_latest

from service.metrics import ZONE_GAUGES, Metrics, ZoneGauges


def test_zone_gauges_expose_what_per_zone_gauge_children_did():
    """Random ticks (zones degraded at random, NaN values, a zone that is never valid): the same
    /metrics text as Gauges whose children are set for each valid zone, site units scaled on the way in."""
    rng = np.random.default_rng(0)
    zone_ids = [f"z{k}" for k in rng.permutation(12)]
    ours, theirs = CollectorRegistry(), CollectorRegistry()
    zones = ZoneGauges(ours)
    gauges = [Gauge(name, doc, ["zone"], registry=theirs) for name, doc, _ in ZONE_GAUGES]
    for tick in range(40):
        valid = rng.random(len(zone_ids)) < 0.7
        valid[3] = False  # never valid: no series
        columns = [rng.normal(20, 5, len(zone_ids)) for _ in ZONE_GAUGES]
        columns[6][rng.random(len(zone_ids)) < 0.1] = math.nan
        columns = [c.tolist() for c in columns]
        zones.update(zone_ids, valid.tolist(), columns)
        for i, zid in enumerate(zone_ids):
            if valid[i]:
                for gauge, (_, _, factor), col in zip(gauges, ZONE_GAUGES, columns):
                    gauge.labels(zid).set(col[i] if factor is None else float(col[i]) * factor)
        assert generate_latest(ours) == generate_latest(theirs), f"tick {tick}"
    assert b'zone="' + zone_ids[3].encode() not in generate_latest(ours)


def test_metrics_registers_the_zone_families_once():
    m = Metrics()
    m.zones.update(["a"], [True], [[1.0]] * len(ZONE_GAUGES))
    names = [f.name for f in m.registry.collect()]
    for name, _, _ in ZONE_GAUGES:
        assert names.count(name) == 1
    assert m.registry.get_sample_value("regula_zone_air_temperature_celsius", {"zone": "a"}) == 1.0
