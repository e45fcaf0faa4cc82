"""Site files: clear errors naming the file, the field and the allowed range."""

from __future__ import annotations

import pytest

from service.site import SiteFileError, load_site

GOOD = """
[site]
name = "t"
timezone = "America/Chicago"

[[zones]]
id = "z1"
floor = 1
area_m2 = 100
height_m = 3
design_occupancy_people = 5
supply_airflow_max_cfm = 1000
"""


def write(tmp_path, text):
    p = tmp_path / "site.toml"
    p.write_text(text)
    return p


def test_good_site(tmp_path):
    site = load_site(write(tmp_path, GOOD))
    assert site.zones[0].safe_airflow_floor_cfm == pytest.approx(105.95)
    assert site.site.tick_minutes == 9


def test_example_site_loads(example_site):
    assert len(example_site.zones) == 15
    assert {z.floor for z in example_site.zones} == {1, 2, 3}


@pytest.mark.parametrize("patch, needle", [
    (("area_m2 = 100", "area_m2 = -5"), "zones.0.area_m2"),
    (("height_m = 3", "height_m = 300"), "allowed: le 50"),
    (('timezone = "America/Chicago"', 'timezone = "Mars/Olympus"'), "unknown timezone"),
    (("floor = 1", "floor = 1\nbogus = 2"), "zones.0.bogus"),
    (("supply_airflow_max_cfm = 1000", "supply_airflow_max_cfm = 50"), "cannot be ventilated safely"),
])
def test_bad_fields_are_named(tmp_path, patch, needle):
    with pytest.raises(SiteFileError) as err:
        load_site(write(tmp_path, GOOD.replace(*patch)))
    assert str(tmp_path / "site.toml") in str(err.value)
    assert needle in str(err.value)


def test_not_toml_and_missing_file(tmp_path):
    with pytest.raises(SiteFileError, match="not valid TOML"):
        load_site(write(tmp_path, "[site\nname="))
    with pytest.raises(SiteFileError, match="cannot read"):
        load_site(tmp_path / "absent.toml")


def test_duplicate_zone(tmp_path):
    text = GOOD + GOOD[GOOD.index("[[zones]]"):]
    with pytest.raises(SiteFileError, match="duplicate zone id"):
        load_site(write(tmp_path, text))
