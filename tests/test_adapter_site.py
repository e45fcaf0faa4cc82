"""What an adapter is built from (``adapters.base.AdapterSite``): the site file composes it, an adapter
needs nothing else, and ``with_adapter_options`` keeps its meaning."""

from __future__ import annotations

import pytest

from adapters.bacnet import BACnetOptions, load_point_map
from adapters.base import AdapterAhu, AdapterConfig, AdapterSite, AdapterZone, as_adapter_site
from adapters.factory import with_adapter_options
from service.site import SiteConfig, load_site
from tests.conftest import EXAMPLE_SITE

BACNET_SITE = EXAMPLE_SITE.parent / "medium-office-bacnet.toml"


def test_site_file_composes_the_adapter_site():
    site = load_site(BACNET_SITE)
    spec = site.adapter_site()
    assert as_adapter_site(site) == spec and as_adapter_site(spec) is spec
    assert spec.adapter is site.adapter and isinstance(site.adapter, AdapterConfig)
    assert spec.zone_ids == site.zone_ids
    assert spec.tick_minutes == site.site.tick_minutes and spec.timezone == site.site.timezone
    assert [dict(z.points) for z in spec.zones] == [z.points for z in site.zones]


def test_an_adapter_site_alone_builds_the_same_point_map():
    site = load_site(BACNET_SITE)
    opts = BACnetOptions.parse(site.adapter.options)
    bare = AdapterSite(adapter=AdapterConfig(kind="bacnet", options=dict(site.adapter.options)),
                       zones=tuple(AdapterZone(z.id, dict(z.points)) for z in site.zones),
                       tick_minutes=site.site.tick_minutes, timezone=site.site.timezone,
                       ahus=tuple(AdapterAhu(a.id, tuple(a.zones), dict(a.points)) for a in site.ahus))
    assert load_point_map(bare, opts) == load_point_map(site, opts)
    assert len(load_point_map(bare, opts).ahus) == 3
    broken = bare.with_options({}).zones[:1] + (AdapterZone("extra", {"zone_air_temp_c": "analog-input,1"}),)
    with pytest.raises(ValueError, match=r"zones\.extra\.points\.zone_air_temp_c: no device"):
        load_point_map(AdapterSite(bare.adapter, broken, 9.0), opts)


def test_as_adapter_site_refuses_other_things():
    with pytest.raises(TypeError, match="AdapterSite"):
        as_adapter_site({"adapter": {}})


def test_with_adapter_options_replaces_some_options_and_ignores_none():
    site = load_site(EXAMPLE_SITE)
    before = dict(site.adapter.options)
    out = with_adapter_options(site, days=2, weather=None, seed=5)
    assert isinstance(out, SiteConfig) and out.adapter.kind == site.adapter.kind
    assert out.adapter.options == {**site.adapter.options, "days": 2, "seed": 5}
    assert site.adapter.options == before and before["days"] != 2  # the original is untouched
    assert out.zones == site.zones and out.site == site.site
    spec = out.adapter_site().with_options({"days": 1})
    assert spec.adapter.options == {"days": 1} and spec.adapter.kind == "energyplus" and spec.zones == out.adapter_site().zones
