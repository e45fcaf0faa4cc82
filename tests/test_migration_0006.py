"""Migration 0006 (the lean time-series layout) on a real PostgreSQL, on a store with data: the
transitions' vector columns JSON -> packed float64 bytes in place (every row kept, every number
bit for bit) and back; observations and transitions without their unused id key; the write
path (COPY, its replay through staging, a Core insert) and every reader on the new layout; a
writer running across the upgrade; SQLite untouched (JSON)."""

from __future__ import annotations

import math
import random
import struct
from datetime import datetime, timedelta

import orjson
import pytest
from alembic import command
from sqlalchemy import insert, text

from policies.features import STATE_DIM
from service.store import vectors
from service.store.db import Store, alembic_config
from service.store.models import Observation, Transition
from tests.test_fleet_store import TICK, ZONE_TABLES, misfiled, tick_batch

VECTORS = ("state", "action", "action_raw", "next_state")


def _bits(xs) -> list[bytes]:
    """Each number's float64 bits (NaN for None): equal bits, equal numbers, -0.0 and NaN included."""
    return [struct.pack(">d", math.nan if x is None else x) for x in xs]


def _odd_numbers(rnd: random.Random, n: int) -> list[float]:
    """float64s whose text is long or unusual: random bit patterns (finite), extremes, -0.0."""
    out = []
    while len(out) < n:
        x = struct.unpack(">d", rnd.getrandbits(64).to_bytes(8, "big"))[0]
        if math.isfinite(x):
            out.append(x)
    return out + [0.0, -0.0, 5e-324, -2.2250738585072014e-308, 1.7976931348623157e308, 0.1, 1 / 3]


def _with_vectors(batch, rnd: random.Random, null_at: int | None = None):
    for k, tr in enumerate(batch.transitions):
        tr["state"] = _odd_numbers(rnd, STATE_DIM - 7)
        tr["next_state"] = [rnd.uniform(-50, 50) for _ in range(STATE_DIM)]
        tr["action"] = [rnd.uniform(-1, 1) for _ in range(3)]
        if k == null_at:  # a JSON null inside a vector (NaN written by an old build): NaN after 0006
            tr["action_raw"] = [22.5, None, 100.0]
    return batch


def _json_vectors(store: Store) -> dict[tuple, dict]:
    """(site, zone, tick time) -> the vector columns as the JSON layout holds them, parsed."""
    with store.engine.connect() as c:
        rows = c.execute(text("SELECT site_id, zone_id, tick_time, " + ", ".join(f"CAST({v} AS text)" for v in VECTORS)
                              + " FROM transitions")).all()
    return {tuple(r[:3]): {v: orjson.loads(r[3 + i]) for i, v in enumerate(VECTORS)} for r in rows}


def _orm_vectors(store: Store) -> dict[tuple, dict]:
    return {(t.site_id, t.zone_id, t.tick_time): {v: getattr(t, v) for v in VECTORS} for t in store.transitions()}


def _other_columns(store: Store) -> dict[str, list[str]]:
    """Every row of the zone tables but the vectors, as JSON text, in id order."""
    drop = "".join(f" - '{v}'" for v in VECTORS)
    with store.engine.connect() as c:
        return {t: list(c.execute(text(f"SELECT (row_to_json(r)::jsonb{drop})::text FROM {t} r ORDER BY id")).scalars())
                for t in ZONE_TABLES}


def _constraints(store: Store) -> set[str]:
    with store.engine.connect() as c:
        return set(c.execute(text(
            "SELECT conname FROM pg_constraint WHERE contype IN ('u', 'p') AND conrelid = ANY(ARRAY["
            "'observations'::regclass, 'decisions'::regclass, 'transitions'::regclass])")).scalars())


def _vector_types(store: Store) -> set[str]:
    with store.engine.connect() as c:
        return set(c.execute(text("SELECT DISTINCT data_type FROM information_schema.columns WHERE table_name = "
                                  "'transitions' AND column_name = ANY(:v)"), {"v": list(VECTORS)}).scalars())


def _assert_same_numbers(got: dict, want: dict) -> None:
    assert got.keys() == want.keys()
    for key, cols in want.items():
        for v in VECTORS:
            assert _bits(got[key][v]) == _bits(cols[v]), (key, v, got[key][v], cols[v])


@pytest.mark.postgres
def test_0006_converts_a_store_with_data_in_place_bit_for_bit_and_back(pg_url, example_site):
    rnd = random.Random(6)
    store = Store(pg_url)
    store.upgrade("0005")
    sids = [store.ensure_site(example_site, controller="rbc", name=n) for n in ("a", "b")]
    t0 = datetime(2026, 1, 31, 23, 40)  # across a month boundary; site a with 250 zones a tick
    for k in range(4):
        store.write_tick(_with_vectors(tick_batch(sids[0], t0 + k * TICK, 250), rnd, null_at=7 if k == 1 else None))
        store.write_tick(_with_vectors(tick_batch(sids[1], t0 + k * TICK, 3), rnd))
    json_before = _json_vectors(store)
    others_before = _other_columns(store)
    assert len(json_before) == 4 * 253
    assert json_before[(sids[0], "z0007", t0 + TICK - TICK)]["action_raw"] == [22.5, None, 100.0]
    assert {"observations_pkey", "transitions_pkey", "decisions_pkey"} <= _constraints(store)

    store.upgrade("0006")  # (0007's keys: tests/test_migration_0007.py)
    assert _vector_types(store) == {"bytea"}
    with store.engine.connect() as c:
        assert c.execute(text("SELECT version_num FROM alembic_version")).scalar() == "0006"
        n_bytes = c.execute(text("SELECT octet_length(state) FROM transitions LIMIT 1")).scalar()
    assert n_bytes == 8 * (STATE_DIM - 7 + 7)  # 8 bytes a number, nothing else
    _assert_same_numbers(_orm_vectors(store), json_before)  # every row, every number, bit for bit
    assert _other_columns(store) == others_before  # and every other value, every id
    uniq = _constraints(store)
    assert "observations_pkey" not in uniq and "transitions_pkey" not in uniq
    assert {"decisions_pkey", "uq_obs_site_zone_time", "uq_dec_site_zone_time", "uq_tr_site_zone_time"} <= uniq

    # The write path on the new layout: a new tick (COPY), its replay (staging, ON CONFLICT), a Core insert.
    new = _with_vectors(tick_batch(sids[0], t0 + 4 * TICK, 250), rnd)
    store.write_tick(new)
    store.write_tick(new)
    core = dict(new.transitions[0], zone_id="core", state=[1.5, -0.0, 2], action=[], next_state=[None, 3.25])
    with store.engine.begin() as c:
        c.execute(insert(Transition), [core])
    after = _orm_vectors(store)
    assert len(after) == len(json_before) + 250 + 1 and misfiled(store) == []
    assert store.count(Observation, sids[0]) == 5 * 250
    for tr in new.transitions:
        assert _bits(after[(sids[0], tr["zone_id"], tr["tick_time"])]["state"]) == _bits(tr["state"])
    core_back = after[(sids[0], "core", core["tick_time"])]
    assert _bits(core_back["state"]) == _bits([1.5, -0.0, 2.0]) and core_back["action"] == []
    assert math.isnan(core_back["next_state"][0]) and core_back["next_state"][1] == 3.25
    others_after = _other_columns(store)

    # Down to 0005: JSON numbers again, equal to every stored value (NaN: null, as orjson wrote it).
    command.downgrade(alembic_config(pg_url), "0005")
    assert _vector_types(store) == {"json"}
    assert {"observations_pkey", "transitions_pkey"} <= _constraints(store)
    json_down = _json_vectors(store)
    assert json_down.keys() == after.keys()
    for key, cols in after.items():
        for v in VECTORS:
            assert json_down[key][v] == [None if math.isnan(x) else x for x in cols[v]], (key, v)
    assert _other_columns(store) == others_after
    store.upgrade("0006")
    _assert_same_numbers(_orm_vectors(store), after)
    assert _other_columns(store) == others_after
    store.close()


@pytest.mark.postgres
def test_a_running_writer_follows_the_store_being_upgraded_to_0006(pg_url, example_site):
    """A daemon that formatted its COPY data as JSON (the store at 0005) must not write it into
    the bytea columns after `regula db upgrade` from elsewhere: it finds out in the tick's own
    transaction and writes the numbers packed (write_tick and the early TickWrite path)."""
    rnd = random.Random(7)
    store = Store(pg_url)
    store.upgrade("0005")
    (sid,) = [store.ensure_site(example_site, controller="rbc", name="a")]
    t0 = datetime(2026, 3, 2)
    store.write_tick(_with_vectors(tick_batch(sid, t0, 3), rnd))
    assert not store.packed_vectors()
    other = Store(pg_url)
    other.upgrade()
    other.close()
    one = _with_vectors(tick_batch(sid, t0 + TICK, 3), rnd)
    store.write_tick(one)  # the JSON layout still cached: asked again in the transaction
    assert store.packed_vectors()  # ... and the store knows from then on
    store._packed_vectors = False  # as a process that asked before the upgrade still believes
    two = _with_vectors(tick_batch(sid, t0 + 2 * TICK, 3), rnd)
    write = store.begin_tick(two)  # the early COPY in a worker, formatted as JSON
    write.finish(two)
    stored = _orm_vectors(store)
    for tr in one.transitions + two.transitions:
        assert _bits(stored[(sid, tr["zone_id"], tr["tick_time"])]["state"]) == _bits(tr["state"])
    assert store.packed_vectors() and len(stored) == 9
    store.close()


def test_0006_leaves_sqlite_json(tmp_path, example_site):
    store = Store(f"sqlite:///{tmp_path / 'r.db'}")
    store.upgrade()
    sid = store.ensure_site(example_site, controller="rbc")
    batch = tick_batch(sid, datetime(2026, 3, 1), 3)
    store.write_tick(batch)
    with store.engine.connect() as c:
        assert c.execute(text("SELECT version_num FROM alembic_version")).scalar() == "0007"  # head
        kinds = set(c.execute(text("SELECT typeof(state) || ':' || substr(state, 1, 1) FROM transitions")).scalars())
    assert kinds == {"text:["}
    assert [t.state for t in store.transitions(site_id=sid)] == [tr["state"] for tr in batch.transitions]
    store.close()


def test_vectors_pack_column_matches_pack_and_unpacks_exactly():
    rnd = random.Random(0)
    same_length = [_odd_numbers(rnd, 16) for _ in range(50)]
    assert vectors.pack_column(same_length) == [vectors.pack(v) for v in same_length]
    assert [vectors.unpack(b) for b in vectors.pack_column(same_length)] == same_length
    assert [_bits(vectors.unpack(b)) for b in vectors.pack_column(same_length)] == [_bits(v) for v in same_length]
    # Anything but one length of plain numbers goes value by value, with the same result.
    odd = [[1, 2.5], [], [3.0], None, [None, 1.0]]
    assert vectors.pack_column(odd) == [vectors.pack(v) for v in odd]
    assert vectors.unpack(vectors.pack([1, 2])) == [1.0, 2.0] and vectors.pack([]) == b""
    assert math.isnan(vectors.unpack(vectors.pack([None]))[0])
    assert vectors.unpack([1.0, 2.0]) == [1.0, 2.0]  # a json value (a store before 0006): as it is
    for bad in ([["1.5"]], [[{"a": 1}]], [[1.0, "x"]]):
        with pytest.raises(vectors.VectorError):
            vectors.pack_column(bad)
    with pytest.raises(vectors.VectorError):
        vectors.unpack(b"123")
