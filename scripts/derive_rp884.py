#!/usr/bin/env python
"""Derive the comfort model's training file from the ASHRAE Global Thermal Comfort Database II.

    python scripts/derive_rp884.py [DB_DIR] [--out-dir policies/data]

DB_DIR (default ``../shared/data/ashrae-db-II``, relative to the repository root) holds the
database's ``db_measurements_v2.1.0.csv.gz`` and ``db_metadata.csv``, unchanged. The script keeps
the RP-884 records (buildings whose metadata ``database`` column is 1, joined on
``building_id``) that have all of ta, tr, rh, vel, met, clo and thermal_sensation, and writes:

* ``rp884_comfort.csv.gz``: columns ``record_id, building_id, ta, tr, rh, vel, met, clo,
  thermal_sensation, pmv`` (``pmv`` is the database's own, empty where it has none), rows sorted
  by ``record_id``, floats as ``%.6g``, gzip level 9 with mtime 0 and no file name, so the bytes
  depend only on the input (and zlib): re-running gives the identical file;
* ``ATTRIBUTION.md``: licence, citation, what was derived and how, and the file's SHA-256.

The database's ``pmv`` is empty where it computed none: inputs outside the standard's
applicability ranges (ta > 30 degC, vel > 1 m/s, ...; 2,780 rows) or |PMV| > 2 (most of the other
573); ``policies.comfort_gbdt`` trains on the rows where it is present (15,092 of 18,445), as the
baselines did, see its ``TRAINING_SUBSET``.
"""

from __future__ import annotations

import argparse
import gzip
import hashlib
import io
import sys
from pathlib import Path

import pandas as pd

REPO = Path(__file__).resolve().parents[1]
DEFAULT_DB_DIR = REPO / ".." / "shared" / "data" / "ashrae-db-II"
DEFAULT_OUT_DIR = REPO / "policies" / "data"
MEASUREMENTS = "db_measurements_v2.1.0.csv.gz"
METADATA = "db_metadata.csv"
OUT_NAME = "rp884_comfort.csv.gz"
COLUMNS = ("record_id", "building_id", "ta", "tr", "rh", "vel", "met", "clo", "thermal_sensation", "pmv")
REQUIRED = ("ta", "tr", "rh", "vel", "met", "clo", "thermal_sensation")
FLOAT_FORMAT = "%.6g"


def derive_frame(db_dir: Path) -> pd.DataFrame:
    meta = pd.read_csv(db_dir / METADATA, usecols=["building_id", "database"])
    rp884 = set(meta.loc[meta["database"] == 1, "building_id"].astype(int))
    meas = pd.read_csv(db_dir / MEASUREMENTS, usecols=list(COLUMNS), low_memory=False)
    rows = meas[meas["building_id"].isin(rp884)].dropna(subset=list(REQUIRED))
    rows = rows.loc[:, list(COLUMNS)].sort_values("record_id", kind="mergesort").reset_index(drop=True)
    rows["record_id"] = rows["record_id"].astype("int64")
    rows["building_id"] = rows["building_id"].astype("int64")
    if not rows["record_id"].is_unique:
        raise SystemExit("record_id is not unique in the RP-884 subset; the database changed?")
    return rows


def encode(rows: pd.DataFrame) -> bytes:
    text = rows.to_csv(index=False, float_format=FLOAT_FORMAT, lineterminator="\n")
    buf = io.BytesIO()
    with gzip.GzipFile(filename="", mode="wb", fileobj=buf, compresslevel=9, mtime=0) as gz:
        gz.write(text.encode("utf-8"))
    return buf.getvalue()


def attribution(rows: pd.DataFrame, sha256: str) -> str:
    n_pmv = int(rows["pmv"].notna().sum())
    return f"""# policies/data: derived data and its attribution

## `{OUT_NAME}`

Derived from the **ASHRAE Global Thermal Comfort Database II**, version 2.1.0
(files `{MEASUREMENTS}` and `{METADATA}` of the official repository
CenterForTheBuiltEnvironment/ashrae-db-II, folder v2.1.0, commit c527d61 of 2023-05-10; the same
database is published on Dryad, doi:10.6078/D1F671).

- Licence: **CC0 1.0** (public-domain dedication), as the Dryad release. No restriction on use;
  the citation below is requested scientific courtesy.
- Cite: Földváry Ličina V., Cheung T., Zhang H., de Dear R., Parkinson T., Arens E., et al.,
  "Development of the ASHRAE Global Thermal Comfort Database II", *Building and Environment* 142
  (2018) 502-512. Data: doi:10.6078/D1F671.

### What was derived, and how

`scripts/derive_rp884.py` (run it to regenerate; the output is byte-for-byte reproducible):

1. buildings with `database == 1` in `{METADATA}` (the original ASHRAE RP-884 database),
   joined to the measurements on `building_id`;
2. rows with all of `ta, tr, rh, vel, met, clo, thermal_sensation` present;
3. columns `{", ".join(COLUMNS)}`,
   unchanged in meaning and units (degC, degC, %, m/s, met, clo, ASHRAE 7-point vote -3..+3,
   the database's PMV), rows sorted by `record_id`, numbers
   written with `{FLOAT_FORMAT}` (6 significant digits), gzip with mtime 0.

Rows: {len(rows)}; of them {n_pmv} have the database's `pmv` (the database leaves it empty where
the inputs are outside the standard's applicability ranges or |PMV| > 2). The comfort model
trains on those {n_pmv} rows.

SHA-256 of `{OUT_NAME}`: `{sha256}`
"""


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("db_dir", nargs="?", type=Path, default=DEFAULT_DB_DIR)
    ap.add_argument("--out-dir", type=Path, default=DEFAULT_OUT_DIR)
    args = ap.parse_args(argv)
    for name in (MEASUREMENTS, METADATA):
        if not (args.db_dir / name).is_file():
            print(f"error: {args.db_dir / name} not found", file=sys.stderr)
            return 2
    rows = derive_frame(args.db_dir)
    data = encode(rows)
    sha = hashlib.sha256(data).hexdigest()
    args.out_dir.mkdir(parents=True, exist_ok=True)
    (args.out_dir / OUT_NAME).write_bytes(data)
    (args.out_dir / "ATTRIBUTION.md").write_text(attribution(rows, sha), encoding="utf-8")
    print(f"{args.out_dir / OUT_NAME}: {len(rows)} rows, {len(data)} bytes, sha256 {sha}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
