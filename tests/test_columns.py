"""The loop's tables as columns (service.store.columns.ColumnRows): the same rows as the dicts
they replace, through the spool, its confirm and the unconfirmed marking."""

from __future__ import annotations

import copy
from datetime import datetime

from service.control.names import NOT_WRITTEN
from service.store.columns import ColumnRows, assign, column
from service.store.db import TickBatch, mark_decisions_written, mark_unconfirmed
from service.store.spool import UNCONFIRMED, Spool

T0 = datetime(2017, 1, 2, 8, 0)


def decision_rows() -> list[dict]:
    return [dict(site_id=1, zone_id=f"z{k}", tick_time=T0, source=src, written=False, write_error=None,
                 clamps=["temp_rate_limit"] if k == 1 else [], temp_setpoint_c=22.0 + k if src != "hold" else None)
            for k, src in enumerate(["rbc", "policy", "hold", "rbc"])]


def as_columns(rows: list[dict]) -> ColumnRows:
    return ColumnRows({k: [r[k] for r in rows] for k in rows[0]})


def test_columns_are_the_rows_and_a_row_changed_in_place_stays_changed():
    rows = decision_rows()
    cols = as_columns(copy.deepcopy(rows))
    assert len(cols) == 4 and cols.columns is not None
    assert list(cols[1:3]) == rows[1:3]  # a slice keeps columns
    assert column(cols, "zone_id") == ["z0", "z1", "z2", "z3"]
    assert column(cols, "absent", None) == [None] * 4
    assign(cols, "site_id", 7, each=False)
    assert list(cols) == [{**r, "site_id": 7} for r in rows]
    assert cols.columns is None  # iterated: the object holds the dicts now
    for r in cols:
        r["written"] = True
    assert column(cols, "written") == [True] * 4


def test_written_and_unconfirmed_marks_are_the_same_on_columns_and_on_dicts():
    written, failed = {"z0"}, {"z3": "outranked:" + "x" * 400}
    dicts, cols = decision_rows(), as_columns(decision_rows())
    mark_decisions_written(dicts, written, failed)
    mark_decisions_written(cols, written, failed)
    assert list(cols) == dicts
    assert dicts[3]["write_error"] == failed["z3"][:300] and dicts[0]["written"] and not dicts[1]["written"]
    dicts, cols = decision_rows(), as_columns(decision_rows())
    dicts[3]["write_error"] = "write_error:timeout"
    assign(cols, "write_error", [None, None, None, "write_error:timeout"])
    mark_unconfirmed(dicts, NOT_WRITTEN, UNCONFIRMED)
    mark_unconfirmed(cols, NOT_WRITTEN, UNCONFIRMED)
    assert list(cols) == dicts
    assert [d["write_error"] for d in dicts] == [UNCONFIRMED, UNCONFIRMED, None, "write_error:timeout"]


def test_a_batch_spooled_as_columns_reads_back_as_the_same_rows(tmp_path):
    t1 = datetime(2017, 1, 2, 8, 9)
    obs = [dict(site_id=1, zone_id=f"z{k}", tick_time=t1, zone_air_temp_c=21.5 + k, valid=k != 2,
                degraded_reason="stale" if k == 2 else None) for k in range(4)]
    trs = [dict(site_id=1, zone_id="z0", tick_time=T0, next_tick_time=t1, state=[1.0, 2.5], action=[0.1, -0.2, 1.0],
                reward=-1.25, done=False)]
    decisions = decision_rows()
    for d in decisions:
        d["tick_time"] = t1
    spool = Spool(tmp_path / "spool.jsonl")
    for t, cols in ((T0, False), (t1, True)):
        wrap = as_columns if cols else (lambda rows: rows)
        spool.append_batch(TickBatch(tick={"site_id": 1, "tick_time": t}, observations=wrap(copy.deepcopy(obs)),
                                     decisions=wrap(copy.deepcopy(decisions)), transitions=wrap(copy.deepcopy(trs))))
        if cols:
            spool.confirm(t, ["z0"], {"z3": "write_error:timeout"})
    as_dicts, as_cols = spool.entries()
    spool.close()
    assert isinstance(as_cols.observations, ColumnRows) and not isinstance(as_dicts.observations, ColumnRows)
    assert list(as_cols.observations) == obs and list(as_cols.transitions) == trs
    assert [d["written"] for d in as_cols.decisions] == [True, False, False, False]
    assert [d["write_error"] for d in as_cols.decisions] == [None, None, None, "write_error:timeout"]
    # The unconfirmed tick (spooled as dicts): the same marks as before the columns existed.
    assert [d["write_error"] for d in as_dicts.decisions] == [UNCONFIRMED, UNCONFIRMED, None, UNCONFIRMED]


def test_copy_texts_of_a_vector_column_are_its_json_and_the_spool_writes_the_same_document(tmp_path):
    """The COPY formatting encodes a ``float_vector`` column at once and keeps each row's text;
    the spool then writes those bytes: the very document it would have encoded, read back the same."""
    import orjson

    from service.store.db import _records, _vector_texts
    from service.store.models import Transition
    from service.store.spool import _encode

    t1 = datetime(2017, 1, 2, 8, 9)
    trs = [dict(site_id=1, zone_id=f"z{k}", tick_time=T0, next_tick_time=t1, state=[0.1 * k, -2.5e-7, 1e300, 3.0],
                action=[0.1, -0.2, 1.0] if k else [], action_raw=[22.0, 3.0, 120.5 + k], reward=-1.25, next_state=[1.0, k],
                done=False, source="rbc", policy_version=None, ahu_id=None, ahu_sat_setpoint_c=None,
                ahu_supply_air_temp_c=None) for k in range(3)]
    cols = as_columns(copy.deepcopy(trs))
    plain = _encode({"b": as_columns(copy.deepcopy(trs))})
    records = _records(Transition, cols)
    names = records.plan[3][1]
    for name in ("state", "action", "action_raw", "next_state"):
        texts = [r[names.index(name)] for r in records]
        assert [orjson.loads(t) for t in texts] == [r[name] for r in trs]
        assert cols.json_texts(name) == texts
    assert _encode({"b": cols}) == plain  # the kept texts, as fragments: the same bytes
    assign(cols, "state", [[9.0]] * 3)
    assert cols.json_texts("state") is None  # the old values' texts are dropped with them
    assert orjson.loads(_encode({"b": cols}))["b"]["columns"]["state"] == [[9.0]] * 3
    # Not n flat lists of numbers: no cut (the caller encodes value by value).
    assert _vector_texts([[1.0, [2.0]], 5, [3.0]]) is None and _vector_texts([[1.0], None]) is None
    assert _vector_texts([["a],[b"], [1.0]]) is None and _vector_texts([]) is None


def test_packed_vectors_come_from_the_kept_array_and_equal_the_lists_packed():
    """On a store at 0006 the COPY formatting packs a vector column from the 2-D array the loop made
    its lists from (kept with the columns): the same bytes as packing the lists; an assigned column
    drops its array (its lists are packed then)."""
    import numpy as np

    from service.store import vectors
    from service.store.db import _records
    from service.store.models import Transition

    rng = np.random.default_rng(0)
    states, acts = rng.normal(size=(4, 23)) * 30, rng.uniform(-1, 1, size=(4, 3)).astype(np.float32)
    t1 = datetime(2017, 1, 2, 8, 9)
    cols = ColumnRows({"site_id": [1] * 4, "zone_id": [f"z{k}" for k in range(4)], "tick_time": [T0] * 4,
                       "next_tick_time": [t1] * 4, "state": states.tolist(), "action": acts.tolist(),
                       "action_raw": [[22.0, 3.0, 100.0 + k] for k in range(4)], "reward": [-1.0] * 4,
                       "next_state": (states + 1).tolist(), "done": [False] * 4, "source": ["rbc"] * 4,
                       "policy_version": [None] * 4, "ahu_id": [None] * 4, "ahu_sat_setpoint_c": [None] * 4,
                       "ahu_supply_air_temp_c": [None] * 4})
    cols.keep_array("state", states)
    cols.keep_array("action", acts)
    assert cols.array("state") is states
    records = _records(Transition, cols, packed=True)
    names = records.plan[3][1]
    for name in ("state", "action", "action_raw", "next_state"):
        packed = [r[names.index(name)] for r in records]
        assert packed == vectors.pack_column(column(cols, name))
        assert [vectors.unpack(b) for b in packed] == column(cols, name)
    assign(cols, "state", [[9.0]] * 4)
    assert cols.array("state") is None
    assert [r[names.index("state")] for r in _records(Transition, cols, packed=True)] == [vectors.pack([9.0])] * 4
    cols.rows()
    assert cols.array("action") is None  # dicts from here on: nothing kept beside them
