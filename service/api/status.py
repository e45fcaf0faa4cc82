"""GET /api/v1/status: what the daemon is doing (the start-up facts and the status line's
counters), for ``regula status`` and monitoring scripts. Viewer role."""

from __future__ import annotations

from fastapi import APIRouter
from fastapi.concurrency import run_in_threadpool
from pydantic import BaseModel

from service.api.deps import DaemonDep, Viewer
from service.api.errors import AUTH


class StartOut(BaseModel):
    version: str
    site: str
    zones: int
    adapter: str
    store: str
    store_ready: bool
    api: str
    console: str
    metrics: str
    comfort_model: str
    policies: dict[str, str]
    mode: str


class EnergyOut(BaseModel):
    electricity: float
    gas: float
    total: float


class LearningJobOut(BaseModel):
    kind: str
    elapsed_s: float
    time_budget_s: float | None


class LastLearningJobOut(BaseModel):
    kind: str
    outcome: str | None
    duration_s: float
    finished_at: str


class LiveOut(BaseModel):
    ticks_done: int
    clock: str | None
    clock_kind: str
    last_tick_duration_s: float | None
    zones: int
    degraded_zones: list[str]
    decisions_by_source: dict[str, int]
    energy_kwh: EnergyOut
    learning_job: LearningJobOut | None
    last_learning_job: LastLearningJobOut | None
    uptime_s: float
    store_ok: bool
    spooled_bytes: int
    last_error: str | None


class StatusOut(BaseModel):
    start: StartOut
    status: LiveOut


router = APIRouter(prefix="/api/v1")


@router.get("/status", tags=["read"], response_model=StatusOut, responses=AUTH,
            summary="What the daemon is doing: start-up facts, ticks, degraded zones, decisions by source, "
                    "energy since start, the learning job running")
async def status(*, _: Viewer, daemon: DaemonDep):
    from service.run_status import status_summary

    return await run_in_threadpool(status_summary, daemon)  # reads the registry (the store)
