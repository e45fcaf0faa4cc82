"""lean time-series rows on PostgreSQL: transitions' vectors as packed float64, no unused id keys

Fleet ingest (#16 item 2): the transitions' four vector columns (``state``, ``action``,
``action_raw``, ``next_state``: flat lists of numbers, service.store.models.FLOAT_VECTOR) were
``json``, text every backend lexed and validated on the way in. Now they are ``bytea``: the
numbers as IEEE 754 float64, big-endian, one after another (each 8 bytes exactly what
``float8send`` writes; service.store.vectors, which also says why not float8[] or real[]). They read
back bit for bit (JSON's shortest round-trip text parsed by float8in, correctly rounded, is the
float64 it came from); a JSON ``null`` element becomes NaN.

Converted in place, in the migration's transaction (``ALTER COLUMN ... TYPE ... USING`` a SQL
function made for the conversion and dropped after it: every partition rewritten, every row kept;
a stored value that is not a flat JSON list of numbers or nulls fails the cast and the whole
migration rolls back). The downgrade converts back the same way (each 8 bytes decoded exactly:
sign, exponent, mantissa, scaled by a power of two) to JSON numbers in their shortest exact text.

Indexes: ``observations`` and ``transitions`` lose their primary key (id, site_id, tick_time): no
query reads either table by id (the API pages decisions by id, which keep theirs; the others are
read by site, zone and time), and the unique natural key (site_id, zone_id, tick_time) is what
every query and every ON CONFLICT uses. ``id`` stays, filled by its sequence. ``ix_tr_site_time``
stays (the retrain window's min/max of tick_time per site).

SQLite (the embedded default) keeps its JSON columns and keys: nothing happens there.

Time: the transitions table is locked while it is rewritten. Measured on this 2-core VM (another
bench running): 260,000 rows (222 MB) up in 22 s (about 12,000 rows/s: the daemon's writes meanwhile
wait, time out and stay in its spool), down in 660 s (the decode is SQL arithmetic per number).

Revision ID: 0006
Revises: 0005
"""
from typing import Sequence, Union

from alembic import op
from sqlalchemy import text

revision: str = "0006"
down_revision: Union[str, None] = "0005"
branch_labels: Union[str, Sequence[str], None] = None
depends_on: Union[str, Sequence[str], None] = None

VECTOR_COLUMNS = ("state", "action", "action_raw", "next_state")
# Tables whose (id, site_id, tick_time) primary key no query uses.
UNKEYED_TABLES = ("observations", "transitions")

# json array -> its numbers' float8send bytes, in order (a null element: NaN).
JSON_TO_PACKED = """
CREATE FUNCTION pg_temp.regula_json_to_packed(v json) RETURNS bytea LANGUAGE sql IMMUTABLE STRICT AS $$
    SELECT COALESCE(string_agg(float8send(COALESCE(CAST(e AS float8), 'NaN')), ''::bytea ORDER BY i), ''::bytea)
    FROM json_array_elements_text(v) WITH ORDINALITY AS t(e, i)
$$
"""
# 8 big-endian bytes -> the float8 they encode, exactly: the integer significand scaled by a power
# of two (both exact in float8; power(2, n) is exact for integer n).
PACKED_ELEMENT = """
CREATE FUNCTION pg_temp.regula_packed_element(b bytea) RETURNS float8 LANGUAGE sql IMMUTABLE STRICT AS $$
    SELECT CASE
        WHEN e = 2047 AND m = 0 THEN CASE WHEN neg THEN CAST('-Infinity' AS float8) ELSE CAST('Infinity' AS float8) END
        WHEN e = 2047 THEN CAST('NaN' AS float8)
        ELSE (CASE WHEN neg THEN -1 ELSE 1 END)
             * CAST(CASE WHEN e = 0 THEN m ELSE m + 4503599627370496 END AS float8)
             * power(CAST(2 AS float8), CASE WHEN e = 0 THEN -1074 ELSE e - 1075 END)
    END
    FROM (SELECT bits < 0 AS neg, CAST((bits >> 52) & 2047 AS int) AS e, bits & 4503599627370495 AS m
          FROM (SELECT CAST(CAST(('x' || encode(b, 'hex')) AS bit(64)) AS bigint) AS bits) AS raw) AS parts
$$
"""
# packed bytes -> json array (NaN: null, as orjson wrote NaN before 0006).
PACKED_TO_JSON = """
CREATE FUNCTION pg_temp.regula_packed_to_json(b bytea) RETURNS json LANGUAGE sql IMMUTABLE STRICT AS $$
    SELECT COALESCE(json_agg(CASE WHEN x = CAST('NaN' AS float8) THEN NULL ELSE x END ORDER BY i), CAST('[]' AS json))
    FROM (SELECT i, pg_temp.regula_packed_element(substring(b FROM 8 * i + 1 FOR 8)) AS x
          FROM generate_series(0, length(b) / 8 - 1) AS i) AS elements
$$
"""


def _convert(conn, type_: str, function: str) -> None:
    conn.execute(text("ALTER TABLE transitions " + ", ".join(
        f'ALTER COLUMN "{c}" TYPE {type_} USING pg_temp.{function}("{c}")' for c in VECTOR_COLUMNS)))


def upgrade() -> None:
    conn = op.get_bind()
    if conn.dialect.name != "postgresql":
        return
    conn.execute(text(JSON_TO_PACKED))
    _convert(conn, "bytea", "regula_json_to_packed")
    conn.execute(text("DROP FUNCTION pg_temp.regula_json_to_packed(json)"))
    for table in UNKEYED_TABLES:
        conn.execute(text(f'ALTER TABLE "{table}" DROP CONSTRAINT "{table}_pkey"'))
    for table in UNKEYED_TABLES:
        conn.execute(text(f'ANALYZE "{table}"'))


def downgrade() -> None:
    conn = op.get_bind()
    if conn.dialect.name != "postgresql":
        return
    for table in UNKEYED_TABLES:
        conn.execute(text(f'ALTER TABLE "{table}" ADD CONSTRAINT "{table}_pkey" PRIMARY KEY (id, site_id, tick_time)'))
    conn.execute(text(PACKED_ELEMENT))
    conn.execute(text(PACKED_TO_JSON))
    _convert(conn, "json", "regula_packed_to_json")
    conn.execute(text("DROP FUNCTION pg_temp.regula_packed_to_json(bytea)"))
    conn.execute(text("DROP FUNCTION pg_temp.regula_packed_element(bytea)"))
