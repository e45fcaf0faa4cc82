"""Process settings from ``REGULA_*`` environment variables (one pydantic-settings class)."""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path

from pydantic import Field, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

REPO_ROOT = Path(__file__).resolve().parent.parent
DEFAULT_SITE_FILE = REPO_ROOT / "sites" / "medium-office-chicago.toml"


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="REGULA_", extra="ignore")

    data_dir: Path = Field(default=Path("data"), description="Where the SQLite store, spool and models live")
    database_url: str = Field(default="", description="SQLAlchemy URL; default sqlite:///<data_dir>/regula.db")
    model_dir: Path | None = Field(default=None, description="Policy bundles and the comfort model; default <data_dir>/models")
    site_file: Path = Field(default=DEFAULT_SITE_FILE, description="The site TOML file")
    api_host: str = "127.0.0.1"
    api_port: int = Field(default=8080, ge=0, le=65535)
    # Ticks back to back in simulated time instead of every tick period of wall time.
    accelerated: bool = False
    # Torch intra-op threads in the daemon: 1 keeps inference latency steady beside other work.
    torch_threads: int = Field(default=1, ge=1, le=64)
    log_level: str = "INFO"
    # Nightly retrain (site time), gated promotion.
    retrain_enabled: bool = True
    retrain_hour: int = Field(default=2, ge=0, le=23)
    retrain_minute: int = Field(default=0, ge=0, le=59)
    # BCM and RUBICON are what the service ships; the others are baselines (bench/control.py).
    # RUBICON by default: 0.45 GFLOP per update against BCM's 5.0 (docs/bench/train_speed.json), so
    # a weekly 20k-step retrain takes minutes of a night on 2 cores where BCM's took over an hour.
    retrain_algorithm: str = Field(default="rubicon", pattern="^(bcm|rubicon|bcq|td3bc|bc|wismaq)$")
    retrain_steps: int = Field(default=20_000, ge=1)
    retrain_time_budget_s: float = Field(default=3600.0, gt=0)
    retrain_memory_mb: int = Field(default=8192, ge=256)
    retrain_warm_start: bool = Field(default=False, description="Start from the incumbent's networks (same algorithm)")
    # The full retrain's policy starts from scratch; its separate OOD VAE (RUBICON, TD3+BC) continues
    # the same-algorithm incumbent's for a quarter of retrain_steps (a warm-started fine-tune continues
    # it too): fitted from scratch, 20k VAE steps were ~40 % of a retrain's training (docs/bench/deployment.md).
    retrain_ood_warm_start: bool = Field(default=True, description="Continue the incumbent's OOD VAE in a full retrain")
    # Extra fine-tunes on a wall-clock (site-clock when accelerated) interval, beside the nightly
    # one (retrain_every_days below), e.g. WISMAQ's online phase every few hours. 0 h = off.
    finetune_every_hours: float = Field(default=0.0, ge=0, le=24 * 7)
    finetune_holdout_days: float = Field(default=1.0, gt=0)
    finetune_max_window_days: float = Field(default=7.0, gt=0)
    finetune_updates_per_transition: float = Field(default=1.0, gt=0)
    finetune_max_updates: int = Field(default=20_000, ge=1)
    finetune_time_budget_s: float = Field(default=1800.0, gt=0)
    # Gaussian exploration added to learned policies' actions (std in their [-1, 1] space; the
    # guard still clamps): what WISMAQ's online phase learns from. 0 = off, as on most buildings.
    exploration_noise: float = Field(default=0.0, ge=0.0, le=1.0)
    # The local spool that keeps every tick while the store is unreachable; alarm at 80 %.
    spool_max_bytes: int = Field(default=512 * 1024 * 1024, ge=1024)
    # At shutdown, how long to keep trying to drain spooled ticks into the store (an outage at the
    # end of a run); what is left stays in the spool for the next start.
    shutdown_drain_s: float = Field(default=30.0, ge=0)
    # Partitioned PostgreSQL store (`regula db maintain`): months of partitions created ahead, and
    # the months kept (older whole-month partitions are dropped); 0 = keep everything.
    store_partitions_ahead_months: int = Field(default=2, ge=0, le=24)
    store_retention_months: int = Field(default=0, ge=0)
    # Operator API (service/api): longest override accepted, allowed CORS origins (none by
    # default: the console is served by the same origin), and the largest request body.
    api_max_override_hours: float = Field(default=24.0, gt=0, le=24 * 31)
    api_cors_origins: list[str] = Field(default_factory=list, description="Origins allowed by CORS; empty = closed")
    api_max_body_bytes: int = Field(default=64 * 1024, ge=1024, le=16 * 1024 * 1024)
    # The learning cadence a real site uses (issue #15, item 5): a full retrain of
    # ``retrain_algorithm`` every ``retrain_every_days`` nights at retrain_hour:retrain_minute (the
    # first on the first night with enough data: a skipped night does not count), and on every other
    # night a warm-started fine-tune of each promoted policy: BCM / RUBICON / the other offline
    # algorithms continue from the incumbent's weights.pt for ``finetune_steps`` updates on the last
    # ``finetune_max_window_days`` (the newest ``finetune_holdout_days`` held out for the gate);
    # WISMAQ runs its online phase (finetune_updates_per_transition). 1 = the full retrain nightly.
    retrain_every_days: int = Field(default=7, ge=1, le=365)
    finetune_steps: int = Field(default=2_000, ge=1)
    # The retrain's hold-out: the newest ``retrain_holdout_days`` of the store, except while it holds
    # less than ``retrain_short_history_days``: then only the newest ``retrain_short_holdout_days``
    # (a first retrain after 2 nights, not after 8).
    retrain_holdout_days: float = Field(default=7.0, gt=0)
    retrain_short_history_days: float = Field(default=14.0, ge=0)
    retrain_short_holdout_days: float = Field(default=1.0, gt=0)
    # Commissioning exploration in the daemon: a site that starts with no learned policy runs its
    # rule with bounded excitation (service.sim.explore, source "explore") on the zones the rule
    # decides, for this many days of site time from its first stored tick; 0 = off. An operator
    # stops it as any mode (mode rbc / hold); the guard clamps every excited action as any other.
    # Off by default: on the example site in January, 14 days of it cost +17 % energy and twice the
    # rule's tdis (docs/bench/deployment-28d.json), so an operator opts in when commissioning.
    explore_days: float = Field(default=0.0, ge=0)
    explore_hold_ticks: int = Field(default=4, ge=1)
    # How far the excitation moves the rule's centre and deadband (K; service.sim.explore, at most 3).
    explore_setpoint_span_c: float = Field(default=1.0, gt=0, le=3.0)
    explore_deadband_span_c: float = Field(default=1.0, gt=0, le=3.0)
    explore_seed: int = 0
    # Accelerated mode: a learning job holds the simulated clock (no tick while it runs: the
    # simulated night lasts as long as the job needs), as a job of minutes would on a real night.
    # False: jobs run beside the ticks (then a year can pass during one training).
    accelerated_jobs_hold_clock: bool = True
    # What one retrain trains: "site" = one policy for every zone (promoted for the group "*"; all
    # zones' transitions, a third of the training time of three floors), "floor" = one per zone
    # group (floor), each on its own zones' transitions.
    retrain_scope: str = Field(default="site", pattern="^(site|floor)$")
    # The fleet retrain (`regula fleet retrain`): the Ray cluster it submits to (ray://HOST:PORT,
    # HOST:PORT, auto, or local = a cluster of this machine), and the directory of the sites' TOML files.
    fleet_ray_address: str = Field(default="local", min_length=1)
    fleet_site_dir: Path = Field(default=REPO_ROOT / "sites", description="The fleet's site TOML files, by site name")

    @model_validator(mode="after")
    def _derive(self) -> "Settings":
        if not self.database_url:
            self.database_url = f"sqlite:///{(self.data_dir / 'regula.db').as_posix()}"
        if self.model_dir is None:
            self.model_dir = self.data_dir / "models"
        return self


@lru_cache(maxsize=1)
def get_settings() -> Settings:
    return Settings()
