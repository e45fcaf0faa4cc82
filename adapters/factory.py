"""Build the adapter a site names. Protocol libraries are imported only here, lazily."""

from __future__ import annotations

from typing import Any, Protocol, TypeVar

from adapters.base import AdapterConfig, AdapterSite, BMSAdapter, SupportsAdapterSite, as_adapter_site


class _HasAdapter(Protocol):
    """A pydantic site description holding an ``[adapter]`` table (the service's ``SiteConfig``)."""

    adapter: AdapterConfig

    def model_copy(self, *, update: dict[str, Any] | None = None, deep: bool = False) -> Any: ...


SiteT = TypeVar("SiteT", bound=_HasAdapter)


def with_adapter_options(site: SiteT, **options: Any) -> SiteT:
    """A copy of the site with some adapter options replaced (``None`` values are ignored)."""
    merged = {**site.adapter.options, **{k: v for k, v in options.items() if v is not None}}
    return site.model_copy(update={"adapter": AdapterConfig(kind=site.adapter.kind, options=merged)})


def without_fault_injection(site: SiteT) -> SiteT:
    """A copy of the site without its ``fault_injection`` adapter options (the site itself when
    it has none): a model's evaluation on the simulated building is not the building being drilled."""
    if "fault_injection" not in site.adapter.options:
        return site
    options = {k: v for k, v in site.adapter.options.items() if k != "fault_injection"}
    return site.model_copy(update={"adapter": AdapterConfig(kind=site.adapter.kind, options=options)})


def make_adapter(site: AdapterSite | SupportsAdapterSite) -> BMSAdapter:
    """The adapter of ``site.adapter.kind``, wrapped in fault injection when its options ask for it."""
    spec = as_adapter_site(site)
    options = dict(spec.adapter.options)
    faults = options.pop("fault_injection", None)
    if faults is not None:  # chaos drills only: wrap the real adapter
        from adapters.faults import FaultInjectingAdapter, FaultInjection

        inner = make_adapter(spec.with_options(options))
        return FaultInjectingAdapter(inner, FaultInjection.model_validate(faults))
    kind = spec.adapter.kind
    if kind == "energyplus":
        from adapters.energyplus import EnergyPlusBuilding

        return EnergyPlusBuilding(spec)
    if kind == "bacnet":
        from adapters.bacnet import BACnetAdapter

        return BACnetAdapter(spec)
    raise ValueError(f"unknown adapter kind {kind!r}")
