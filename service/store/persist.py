"""Where a tick's rows go.

* :class:`DirectPersister` writes each tick straight to the store after the BMS write
  (a killed run resumes by deterministic replay instead); :class:`BackgroundPersister`
  (``regula simulate``) does the same on a worker thread, one tick behind at most.
* :class:`SpoolPersister` (the daemon) appends the tick to the local spool, fsync'd, *before*
  the BMS write, confirms the write outcome, then drains the spool into the store in order.
  While the store is down the spool keeps everything, and the tick goes on controlling; when
  the store returns, the backlog lands exactly once. A site row that could not be created at
  start (store down) is created at the first drain. In the usual case (the store answers,
  nothing waits in the spool) the tick's PostgreSQL write begins early, on the rows the decision
  and the BMS write do not change (``Store.begin_tick``, a worker thread; before the decision
  where the last tick's write kept its connection, else as the tick is spooled), and commits
  where the one-shot write would: the server's work overlaps the tick instead of following it.
"""

from __future__ import annotations

import logging
import time
from concurrent.futures import Future, ThreadPoolExecutor
from datetime import datetime
from typing import Callable, Protocol

from service.metrics import Metrics
from service.store.columns import assign
from service.store.spool import Spool, SpoolFull
from service.store.db import Store, TickBatch, TickWrite

log = logging.getLogger(__name__)


class Persister(Protocol):
    def begin(self, batch: TickBatch) -> None: ...
    def confirm(self, tick_time: datetime, written: list[str], failed: dict[str, str], **ahus) -> None:
        """The BMS write's outcome: zones written / failed; ``ahus`` (only for a site with AHU rows):
        ``ahu_written`` (ids) and ``ahu_failed`` (id -> reason) of the SAT writes."""
        ...

    def commit(self, batch: TickBatch) -> None: ...


class DirectPersister:
    def __init__(self, store: Store, metrics: Metrics):
        self.store = store
        self.metrics = metrics

    def begin(self, batch: TickBatch) -> None:
        pass

    def confirm(self, tick_time, written, failed, **ahus) -> None:
        pass

    def commit(self, batch: TickBatch) -> None:
        self._timed(lambda: self.store.write_tick(batch), len(batch.transitions))

    def _timed(self, write: Callable[[], None], n_transitions: int) -> None:
        t0 = time.perf_counter()
        try:
            write()
            self.metrics.transitions_written.inc(n_transitions)
        except Exception:
            self.metrics.store_failures.inc()
            raise
        finally:
            self.metrics.store_latency.observe(time.perf_counter() - t0)


class BackgroundPersister(DirectPersister):
    """:class:`DirectPersister` whose writes run on one worker thread, in tick order, at most one
    in flight: a tick's write and its commit's fsync overlap the next tick's simulation step and
    decision instead of following them. On SQLite the rows are inserted in the loop's thread and
    only the commit (the fsync) is left to the worker (:meth:`Store.stage_tick`): it then waits in
    SQLite, which releases the GIL, and takes no GIL for Python of its own while the loop and
    EnergyPlus' callbacks want it. The write was 4-6 ms of a 15-zone simulated tick's ~13 on
    SQLite, the fsync 2-3 ms of it (bench/sim_speed.py).

    A failed write raises from the next :meth:`commit` or from :meth:`close`, which waits for
    the last one: the run stops one tick later than it would inline, and the stored run (what a
    resume replays) is the same. The loop leaves a batch alone once committed.
    """

    def __init__(self, store: Store, metrics: Metrics):
        super().__init__(store, metrics)
        self._writer = ThreadPoolExecutor(max_workers=1, thread_name_prefix="tick-writer")
        self._pending: Future | None = None

    def commit(self, batch: TickBatch) -> None:
        self.wait()
        try:
            write = self.store.stage_tick(batch)
        except Exception:
            self.metrics.store_failures.inc()
            raise
        self._pending = self._writer.submit(self._timed, write, len(batch.transitions))

    def wait(self) -> None:
        """Until the last committed tick is in the store (its error raised here)."""
        pending, self._pending = self._pending, None
        if pending is not None:
            pending.result()

    def close(self) -> None:
        try:
            self.wait()
        finally:
            self._writer.shutdown(wait=True)


class SpoolPersister:
    def __init__(self, store: Store, spool: Spool, metrics: Metrics, site_id: Callable[[], int]):
        self.store = store
        self.spool = spool
        self.metrics = metrics
        self.site_id = site_id  # resolves (creating the site row if needed) once the store answers
        self.store_ok = True
        self.lost_ticks = 0
        self._spooled: set = set()
        self._ahead: TickWrite | None = None  # the usual case's store write, begun at begin()
        # Anything in the spool from before this process (a crash, an outage) is drained in full.
        self._backlog = spool.size_bytes() > 0

    def write_ahead(self, tick_time: datetime, site_id, observations, transitions) -> None:
        """A tick's observation and transition rows, final before its decision: where the last
        tick's write left a connection, this tick's starts on them now (Store.begin_tick: formatted
        here, sent by a worker while the tick decides); :meth:`begin` spools the whole tick."""
        self._cancel_ahead()  # a tick that raised before its commit left its write open
        if self.store_ok and not self._spooled and not self._backlog:
            self._ahead = self._begin_ahead(TickBatch(tick={"site_id": site_id, "tick_time": tick_time},
                                                      observations=observations, transitions=transitions),
                                            formatted_here=True)

    def begin(self, batch: TickBatch) -> None:
        if self._ahead is not None and not self._ahead.covers(batch):
            self._cancel_ahead()  # begun on other rows (a tick that raised before its commit)
        if self._ahead is None and self.store_ok and not self._spooled and not self._backlog:
            self._ahead = self._begin_ahead(batch)
        try:
            self.spool.append_batch(batch)
            self._spooled.add(batch.tick["tick_time"])
        except SpoolFull as exc:
            # Control goes on; this tick's rows cannot be kept. Loud, counted, alerted.
            self.lost_ticks += 1
            self.metrics.spool_full.inc()
            log.critical("%s: tick %s not kept", exc, batch.tick["tick_time"])
        self._gauges()

    def confirm(self, tick_time, written, failed, **ahus) -> None:
        if tick_time in self._spooled:
            self.spool.confirm(tick_time, written, failed, **ahus)

    def _begin_ahead(self, batch: TickBatch, formatted_here: bool = False) -> TickWrite | None:
        """The store write of a tick begun as it is spooled, before the BMS write (the usual case:
        the store answers, nothing is spooled before it); None when it cannot be."""
        try:
            if batch.tick["site_id"] is None or batch.tick["site_id"] != self.site_id():
                return None  # the loop's rows carry another site id: _write sets it, at commit
            return self.store.begin_tick(batch, formatted_here=formatted_here)
        except Exception as exc:  # noqa: BLE001 - commit() writes it the usual way (and sees the store down)
            log.debug("store write ahead not begun: %s", exc)
            return None

    def _cancel_ahead(self) -> None:
        ahead, self._ahead = self._ahead, None
        if ahead is not None:
            ahead.cancel()

    def _write(self, batch: TickBatch) -> None:
        sid = self.site_id()
        for rows in batch.rows():
            assign(rows, "site_id", sid, each=False)
        batch.tick["site_id"] = sid
        self.store.write_tick(batch)
        self.metrics.transitions_written.inc(len(batch.transitions))

    def commit(self, batch: TickBatch) -> None:
        if self._ahead is not None and not (self.store_ok and self._spooled == {batch.tick["tick_time"]}
                                            and not self._backlog):
            self._cancel_ahead()  # not the usual case after all (the spool was full): written below
        if batch.tick["tick_time"] not in self._spooled:  # spool full: try the store directly
            try:
                self._write(batch)
            except Exception as exc:  # noqa: BLE001
                self.metrics.store_failures.inc()
                log.error("store write failed and the spool is full: tick %s lost (%s)", batch.tick["tick_time"], exc)
            return
        if self.store_ok and self._spooled == {batch.tick["tick_time"]} and not self._backlog:
            # The usual case: the spool holds just this tick, and it is in memory already.
            t0 = time.perf_counter()
            ahead, self._ahead = self._ahead, None
            if ahead is not None and not ahead.covers(batch):
                ahead.cancel()
                ahead = None
            try:
                if ahead is not None:
                    ahead.finish(batch)
                    self.metrics.transitions_written.inc(len(batch.transitions))
                else:
                    self._write(batch)
                self.spool.truncate()
                self._spooled.clear()
                return
            except Exception as exc:  # noqa: BLE001
                log.error("store write failed, spooling locally: %s", exc)
                self.store_ok = False
                self.metrics.store_failures.inc()
                return
            finally:
                self.metrics.store_latency.observe(time.perf_counter() - t0)
                self._gauges()
        self.drain()

    def drain(self) -> int:
        t0 = time.perf_counter()
        try:
            n = self.spool.drain(self._write)
            self._backlog = False
            if not self.store_ok:
                log.warning("store reachable again: %d spooled tick(s) written", n)
            self.store_ok = True
            self._spooled.clear()
            return n
        except Exception as exc:  # noqa: BLE001 - store down: keep spooling, keep controlling
            if self.store_ok:
                log.error("store write failed, spooling locally: %s", exc)
            self.store_ok = False
            self.metrics.store_failures.inc()
            return 0
        finally:
            self.metrics.store_latency.observe(time.perf_counter() - t0)
            self._gauges()

    def _gauges(self) -> None:
        self.metrics.spool_bytes.set(self.spool.size_bytes())
        self.metrics.spool_pending_ticks.set(len(self._spooled))
