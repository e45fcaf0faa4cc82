"""The site file: one TOML document describing the site, its adapter and every zone.

Validated by pydantic; every error names the file, the field and the allowed range.
"""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

# Each layer owns its part of the file: the guard's and the reward's tables live with them.
from policies.guard import GuardConfig  # noqa: F401 - re-exported: the site file's [guard]
from policies.reward import RewardConfig  # noqa: F401 - re-exported: the site file's [reward]
# The [adapter] table and what an adapter is built from belong to the adapters; the site file
# composes them (the options themselves are validated by the adapter when it is built).
from adapters.base import AdapterAhu, AdapterConfig, AdapterSite, AdapterZone
# The lowest supply-air temperature the guard ever lets through (documented there).
from policies.ahu_guard import SAT_DEW_POINT_SAFE_MIN_C

# 10 L/s per person (ASHRAE / REHVA / CDC minimum safe ventilation), in cfm.
SAFE_AIRFLOW_CFM_PER_PERSON = 21.19


class SiteFileError(ValueError):
    """A site file that cannot be used; the message says which file and field, and why."""


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class ZoneConfig(_Strict):
    id: str = Field(min_length=1, max_length=64, pattern=r"^[A-Za-z0-9_.\-]+$")
    floor: int = Field(ge=-10, le=200)
    area_m2: float = Field(gt=0, le=100_000)
    height_m: float = Field(gt=0, le=50)
    design_occupancy_people: float = Field(ge=0, le=10_000)
    setpoint_min_c: float = Field(default=15.5, ge=5, le=35)
    setpoint_max_c: float = Field(default=28.0, ge=5, le=35)
    supply_airflow_min_cfm: float = Field(default=0.0, ge=0, le=1_000_000)
    supply_airflow_max_cfm: float = Field(gt=0, le=1_000_000)
    # The lowest flow the VAV box can control (hardware); the guard never goes below it.
    box_min_airflow_cfm: float = Field(default=0.0, ge=0, le=1_000_000)
    # Adapter point names for this zone (keys depend on the adapter).
    points: dict[str, Any] = Field(default_factory=dict)

    @model_validator(mode="after")
    def _ranges(self) -> "ZoneConfig":
        if self.setpoint_min_c >= self.setpoint_max_c:
            raise ValueError(
                f"setpoint_min_c ({self.setpoint_min_c}) must be below setpoint_max_c ({self.setpoint_max_c})"
            )
        if self.supply_airflow_min_cfm > self.supply_airflow_max_cfm:
            raise ValueError("supply_airflow_min_cfm must not exceed supply_airflow_max_cfm")
        if self.safe_airflow_floor_cfm > self.supply_airflow_max_cfm:
            raise ValueError(
                f"the safe airflow floor ({self.safe_airflow_floor_cfm:.1f} cfm for "
                f"{self.design_occupancy_people} people) exceeds supply_airflow_max_cfm "
                f"({self.supply_airflow_max_cfm}): this zone cannot be ventilated safely"
            )
        return self

    @property
    def safe_airflow_floor_cfm(self) -> float:
        """max(box minimum, configured minimum, 10 L/s per design occupant)."""
        return max(
            self.box_min_airflow_cfm,
            self.supply_airflow_min_cfm,
            SAFE_AIRFLOW_CFM_PER_PERSON * self.design_occupancy_people,
        )

    @property
    def group(self) -> str:
        """The zone group a policy serves: the floor."""
        return f"floor-{self.floor}"


class AhuConfig(_Strict):
    """One air handler (``[[ahus]]``): the zones it serves, its SAT bounds, adapter points."""

    id: str = Field(min_length=1, max_length=64, pattern=r"^[A-Za-z0-9_.\-]+$")
    zones: tuple[str, ...] = Field(min_length=1, max_length=10_000)
    sat_min_c: float = Field(default=SAT_DEW_POINT_SAFE_MIN_C, ge=SAT_DEW_POINT_SAFE_MIN_C, le=30)
    sat_max_c: float = Field(default=18.0, ge=SAT_DEW_POINT_SAFE_MIN_C, le=40)
    # Adapter point names for this AHU (EnergyPlus: ``air_loop``).
    points: dict[str, Any] = Field(default_factory=dict)

    @model_validator(mode="after")
    def _bounds(self) -> "AhuConfig":
        if self.sat_min_c >= self.sat_max_c:
            raise ValueError(f"sat_min_c ({self.sat_min_c}) must be below sat_max_c ({self.sat_max_c})")
        return self


class SiteSection(_Strict):
    name: str = Field(min_length=1, max_length=200)
    timezone: str = "UTC"
    tick_minutes: float = Field(default=9.0, gt=0, le=120)
    deadband_c: float = Field(default=3.0, ge=0.5, le=12)
    comfort_model: Literal["gbdt", "iso"] = "gbdt"
    # Season for clothing insulation in the comfort model: clo 0.5 in these months, else 1.0.
    summer_months: tuple[int, ...] = (6, 7, 8, 9)
    # The rule where no policy decides (daemon, policy runs) and RUBICON's pi_rbc: algorithm 4
    # ("rbc"), algorithm 4 with the VAV minimum at the ventilation floor, or Guideline 36 (zones and
    # AHU supply air). Unset in a site file: "g36" when the site declares AHUs, else
    # "rbc_min_airflow" (issue 15, item 4: the best rule the site's points allow).
    fallback_controller: Literal["rbc", "rbc_min_airflow", "g36"] = "rbc_min_airflow"
    # A learned policy for the site's first start: registered and promoted for every zone group
    # when the store has never held a policy for this site, so the site runs it (with the fallback
    # above) from its first tick. "shipped:NAME" (policies/bundles) or a bundle directory, relative
    # to the site file. Resolved to an absolute path at load.
    initial_policy: str | None = Field(default=None, min_length=1, max_length=4096)
    # Months a learned policy decides in (None: every month); in the others its zones run the
    # fallback rule (fallback reason "outside_policy_months"). Why: a policy validated better than
    # the rule in one season only (bench/README "Session 12": the cooling season) serves there.
    policy_months: tuple[int, ...] | None = Field(default=None, min_length=1, max_length=12)

    @field_validator("policy_months")
    @classmethod
    def _months(cls, v: tuple[int, ...] | None) -> tuple[int, ...] | None:
        if v is None:
            return v
        if any(not 1 <= m <= 12 for m in v) or len(set(v)) != len(v):
            raise ValueError(f"policy_months must be distinct months 1-12, got {list(v)}")
        return tuple(sorted(v))

    @field_validator("timezone")
    @classmethod
    def _tz(cls, v: str) -> str:
        from zoneinfo import ZoneInfo

        try:
            ZoneInfo(v)
        except Exception as exc:  # noqa: BLE001 - any lookup failure is a config error
            raise ValueError(f"unknown timezone {v!r}") from exc
        return v


class SiteConfig(_Strict):
    site: SiteSection
    adapter: AdapterConfig = AdapterConfig()
    guard: GuardConfig = GuardConfig()
    reward: RewardConfig = RewardConfig()
    zones: tuple[ZoneConfig, ...] = Field(min_length=1, max_length=100_000)
    ahus: tuple[AhuConfig, ...] = Field(default=(), max_length=10_000)

    @model_validator(mode="before")
    @classmethod
    def _default_fallback(cls, data):
        # A site with air handlers falls back to G36 (which also resets their supply air).
        site = data.get("site") if isinstance(data, dict) else None
        if isinstance(site, dict) and "fallback_controller" not in site and data.get("ahus"):
            data = {**data, "site": {**site, "fallback_controller": "g36"}}
        return data

    @model_validator(mode="after")
    def _unique_zones(self) -> "SiteConfig":
        seen: set[str] = set()
        for z in self.zones:
            if z.id in seen:
                raise ValueError(f"duplicate zone id {z.id!r}")
            seen.add(z.id)
        served: dict[str, str] = {}
        ahu_ids: set[str] = set()
        for k, a in enumerate(self.ahus):
            if a.id in ahu_ids:
                raise ValueError(f"ahus.{k}.id: duplicate AHU id {a.id!r}")
            ahu_ids.add(a.id)
            for zid in a.zones:
                if zid not in seen:
                    raise ValueError(f"ahus.{k}.zones: AHU {a.id!r} serves {zid!r}, which is not a zone of this site")
                if zid in served:
                    raise ValueError(f"ahus.{k}.zones: zone {zid!r} is served by both {served[zid]!r} and {a.id!r}")
                served[zid] = a.id
        return self

    def ahu(self, ahu_id: str) -> AhuConfig:
        for a in self.ahus:
            if a.id == ahu_id:
                return a
        raise KeyError(ahu_id)

    def zone(self, zone_id: str) -> ZoneConfig:
        for z in self.zones:
            if z.id == zone_id:
                return z
        raise KeyError(zone_id)

    @property
    def zone_ids(self) -> tuple[str, ...]:
        return tuple(z.id for z in self.zones)

    def adapter_site(self) -> AdapterSite:
        """The parts of this site its adapter is built from (:func:`adapters.factory.make_adapter`)."""
        return AdapterSite(adapter=self.adapter, zones=tuple(AdapterZone(z.id, z.points) for z in self.zones),
                           tick_minutes=self.site.tick_minutes, timezone=self.site.timezone,
                           ahus=tuple(AdapterAhu(a.id, tuple(a.zones), a.points) for a in self.ahus))


def _format_errors(path: Path, err: ValidationError) -> str:
    lines = [f"{path}: {err.error_count()} error(s) in the site file"]
    for e in err.errors():
        loc = ".".join(str(p) for p in e["loc"]) or "(root)"
        ctx = e.get("ctx") or {}
        bound = ", ".join(f"{k} {v}" for k, v in ctx.items() if k in {"gt", "ge", "lt", "le", "min_length", "max_length", "expected"})
        got = e.get("input")
        got_s = "" if isinstance(got, dict) else f" (got {got!r})"
        lines.append(f"  {loc}: {e['msg']}{' [allowed: ' + bound + ']' if bound else ''}{got_s}")
    return "\n".join(lines)


def parse_site(data: dict[str, Any], path: Path | str = "<site>") -> SiteConfig:
    path = Path(path)
    try:
        return SiteConfig.model_validate(data)
    except ValidationError as err:
        raise SiteFileError(_format_errors(path, err)) from None


def load_site(path: Path | str) -> SiteConfig:
    path = Path(path)
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise SiteFileError(f"{path}: cannot read the site file: {exc.strerror}") from None
    try:
        data = tomllib.loads(raw.decode("utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise SiteFileError(f"{path}: not valid TOML: {exc}") from None
    return _resolve_initial_policy(parse_site(data, path), path)


def _resolve_initial_policy(site: SiteConfig, path: Path) -> SiteConfig:
    """``[site] initial_policy`` as an absolute bundle directory (the daemon may run elsewhere)."""
    from policies.bundles import BundleRefError, resolve_bundle_ref

    ref = site.site.initial_policy
    if ref is None:
        return site
    try:
        bundle = resolve_bundle_ref(ref, relative_to=path.resolve().parent)
    except BundleRefError as exc:
        raise SiteFileError(f"{path}: site.initial_policy: {exc}") from None
    return site.model_copy(update={"site": site.site.model_copy(update={"initial_policy": str(bundle)})})
