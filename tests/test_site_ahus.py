"""``[[ahus]]`` in the site file: validated at load, refused with file, field and reason."""

from __future__ import annotations

from pathlib import Path

import pytest

from service.site import SiteFileError, load_site

SITES = Path(__file__).resolve().parents[1] / "sites"

BASE = '''
[site]
name = "t"

[[zones]]
id = "a"
floor = 1
area_m2 = 100
height_m = 3
design_occupancy_people = 5
supply_airflow_max_cfm = 1000

[[zones]]
id = "b"
floor = 1
area_m2 = 100
height_m = 3
design_occupancy_people = 5
supply_airflow_max_cfm = 1000
'''


def _load(tmp_path, ahus: str):
    f = tmp_path / "site.toml"
    f.write_text(BASE + ahus)
    return load_site(f), f


def test_example_sites_declare_the_three_ahus():
    for name in ("medium-office-chicago.toml", "medium-office-bacnet.toml"):
        site = load_site(SITES / name)
        assert [a.id for a in site.ahus] == ["vav_1", "vav_2", "vav_3"]
        served = [z for a in site.ahus for z in a.zones]
        assert sorted(served) == sorted(site.zone_ids)  # every zone, once
        assert site.ahu("vav_2").zones[0] == "core_mid"
        assert all(a.sat_min_c == 12.8 and a.sat_max_c == 35.0 for a in site.ahus)
    assert load_site(SITES / "medium-office-chicago.toml").ahu("vav_1").points == {"air_loop": "VAV_1"}


def test_valid_ahu(tmp_path):
    site, _ = _load(tmp_path, '[[ahus]]\nid = "ahu1"\nzones = ["a", "b"]\n')
    (a,) = site.ahus
    assert (a.sat_min_c, a.sat_max_c) == (12.8, 18.0)


@pytest.mark.parametrize("ahus, field, reason", [
    ('[[ahus]]\nid = "x"\nzones = ["a", "nope"]\n', "ahus.0.zones", "'nope', which is not a zone of this site"),
    ('[[ahus]]\nid = "x"\nzones = ["a"]\n[[ahus]]\nid = "y"\nzones = ["b", "a"]\n', "ahus.1.zones",
     "zone 'a' is served by both 'x' and 'y'"),
    ('[[ahus]]\nid = "x"\nzones = ["a"]\n[[ahus]]\nid = "x"\nzones = ["b"]\n', "ahus.1.id", "duplicate AHU id"),
    ('[[ahus]]\nid = "x"\nzones = ["a"]\nsat_min_c = 10.0\n', "ahus.0.sat_min_c", "greater than or equal to 12.8"),
    ('[[ahus]]\nid = "x"\nzones = ["a"]\nsat_min_c = 20.0\nsat_max_c = 16.0\n', "ahus.0", "must be below sat_max_c"),
    ('[[ahus]]\nid = "x"\nzones = []\n', "ahus.0.zones", "at least 1"),
])
def test_bad_ahus_are_refused_naming_file_field_and_reason(tmp_path, ahus, field, reason):
    with pytest.raises(SiteFileError) as exc:
        _load(tmp_path, ahus)
    msg = str(exc.value)
    assert str(tmp_path / "site.toml") in msg
    assert field in msg and reason in msg, msg
