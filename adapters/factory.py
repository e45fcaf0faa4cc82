"""Build the adapter a site file names. Protocol libraries are imported only here, lazily."""

from __future__ import annotations

from typing import Any

from adapters.base import BMSAdapter
from service.site import AdapterConfig, SiteConfig


def with_adapter_options(site: SiteConfig, **options: Any) -> SiteConfig:
    """A copy of the site with some adapter options replaced (``None`` values are ignored)."""
    merged = {**site.adapter.options, **{k: v for k, v in options.items() if v is not None}}
    return site.model_copy(update={"adapter": AdapterConfig(kind=site.adapter.kind, options=merged)})


def make_adapter(site: SiteConfig) -> BMSAdapter:
    options = dict(site.adapter.options)
    faults = options.pop("fault_injection", None)
    if faults is not None:  # chaos drills only: wrap the real adapter
        from adapters.faults import FaultInjectingAdapter, FaultInjection

        inner = make_adapter(site.model_copy(update={"adapter": AdapterConfig(kind=site.adapter.kind, options=options)}))
        return FaultInjectingAdapter(inner, FaultInjection.model_validate(faults))
    kind = site.adapter.kind
    if kind == "energyplus":
        from adapters.energyplus import EnergyPlusBuilding

        return EnergyPlusBuilding(site)
    if kind == "bacnet":
        from adapters.bacnet import BACnetAdapter

        return BACnetAdapter(site)
    raise ValueError(f"unknown adapter kind {kind!r}")
