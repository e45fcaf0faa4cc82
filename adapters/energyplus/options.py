"""``[adapter.options]`` of an ``energyplus`` site: :class:`EnergyPlusOptions` and its constants."""

from __future__ import annotations

from datetime import date, datetime, timedelta
from pathlib import Path
from typing import Any

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from adapters.base import parse_options
from adapters.energyplus.runtime import _data_dir

DEFAULT_MODEL = "RefBldgMediumOfficeNew2004_Chicago.idf"
DEFAULT_WEATHER = "USA_IL_Chicago-OHare.Intl.AP.725300_TMY3.epw"
# Calendar year of every run period: not a leap year, January 1st is a Sunday (as in the DOE
# reference models' RunPeriod "day of week for start day" = Sunday).
SIM_YEAR = 2017
M3S_TO_CFM = 2118.880003  # 1 m3/s in ft3/min
J_PER_KWH = 3.6e6
# The constant VAV minimum fraction of the reference models; kept for sizing the reheat coils.
DEFAULT_MIN_FLOW_FRACTION = 0.3
_VALID_TIMESTEPS = (1, 2, 3, 4, 5, 6, 10, 12, 15, 20, 30, 60)
_VAV_TERMINALS = ("AirTerminal:SingleDuct:VAV:Reheat", "AirTerminal:SingleDuct:VAV:NoReheat")


class EnergyPlusOptions(BaseModel):
    """``[adapter.options]`` of a site whose adapter kind is ``energyplus``."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    model: str = Field(default=DEFAULT_MODEL, min_length=1)
    weather: str = Field(default=DEFAULT_WEATHER, min_length=1)
    start_month: int = Field(default=1, ge=1, le=12)
    start_day: int = Field(default=1, ge=1, le=31)
    days: int = Field(default=365, ge=1, le=365)
    timesteps_per_hour: int = 20
    ticks_timesteps: int = Field(default=3, ge=1, le=60)
    sensor_noise_c: float = Field(default=0.0, ge=0.0, le=5.0)
    seed: int = 0
    # False drops the model's RunPeriodControl:DaylightSavingTime (schedules then run on standard
    # time, like the timestamps).
    daylight_saving: bool = True
    # How long one tick may take before the adapter gives up (the first one includes sizing).
    step_timeout_s: float = Field(default=300.0, gt=0, le=3600)
    # Size the HVAC with this weather file instead of ``weather`` (None: size with the run's
    # weather, EnergyPlus' own behaviour). The design sizes of a sizing pass with this file
    # (terminal max flows, coil, fan, outdoor-air and loop sizes) are written into the copy of the
    # model as fixed values, then the run uses ``weather``: the building stays the same and only
    # the weather changes (an honest "unseen weather" test).
    sizing_weather: str | None = Field(default=None, min_length=1)
    # EnergyPlus takes the VAV minimum in force at the start of the run period's environment as a
    # floor for the whole run: a "<zone> MinFlowFrac" command *below* it (0.3) is reported by the
    # schedule but the terminal keeps 0.3 (raising it works). True primes the floor: the first
    # warmup timesteps of the run period run with the minimum actuated to 0 (night, fans off),
    # then the actuator is released, so every later command down to 0 takes effect.
    prime_vav_minimum: bool = True  # without it, VAV-minimum commands below 0.3 do nothing
    # True: the loop's end of writes (``advance``) starts the next tick's timesteps at once, so
    # EnergyPlus computes them while the loop stores, counts and reports this tick (the same
    # actions at the same timesteps: only the wall time changes). A write after ``advance`` waits
    # for the tick after, so only a caller that writes nothing between ticks (``regula simulate``,
    # the benches: no API applying an override at once) turns it on.
    step_ahead: bool = False

    @field_validator("timesteps_per_hour")
    @classmethod
    def _tph(cls, v: int) -> int:
        if v not in _VALID_TIMESTEPS:
            raise ValueError(f"timesteps_per_hour must divide 60, one of {list(_VALID_TIMESTEPS)}")
        return v

    @model_validator(mode="after")
    def _start_date(self) -> "EnergyPlusOptions":
        try:
            date(SIM_YEAR, self.start_month, self.start_day)
        except ValueError:
            raise ValueError(
                f"start_month/start_day {self.start_month}/{self.start_day} is not a date in a non-leap year"
            ) from None
        return self

    @property
    def timestep_minutes(self) -> float:
        return 60.0 / self.timesteps_per_hour

    @property
    def tick_minutes(self) -> float:
        return self.timestep_minutes * self.ticks_timesteps

    @property
    def start(self) -> datetime:
        return datetime(SIM_YEAR, self.start_month, self.start_day)

    @property
    def end_date(self) -> date:
        """The last simulated day (inclusive)."""
        return (self.start + timedelta(days=self.days - 1)).date()

    @property
    def total_timesteps(self) -> int:
        return self.days * 24 * self.timesteps_per_hour

    @classmethod
    def parse(cls, options: dict[str, Any] | None) -> "EnergyPlusOptions":
        """Validate ``adapter.options``; errors become one ``ValueError`` naming each field."""
        return parse_options(cls, "energyplus", options)

    def model_path(self) -> Path:
        return _resolve(self.model, "model", ("*.idf", "*.epJSON"))

    def weather_path(self) -> Path:
        return _resolve(self.weather, "weather", ("*.epw",))

    def sizing_weather_path(self) -> Path | None:
        """The weather file the HVAC is hard-sized with; None when it is the run's own."""
        if self.sizing_weather is None:
            return None
        p = _resolve(self.sizing_weather, "weather", ("*.epw",))
        return None if p == self.weather_path() else p


def _resolve(name: str, kind: str, patterns: tuple[str, ...]) -> Path:
    p = Path(name).expanduser()
    if p.is_file():
        return p.resolve()
    sub = _data_dir() / kind
    q = sub / name
    if q.is_file():
        return q
    available = sorted(f.name for pat in patterns for f in sub.glob(pat))
    raise ValueError(
        f"adapter.options.{kind}: {name!r} is neither a file nor one of the packaged {kind}s "
        f"in {sub}: {', '.join(available)}"
    )

