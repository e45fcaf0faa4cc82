"""The safety guard of the air handlers' supply-air temperature (SAT) setpoint.

Every SAT command is kept finite (a non-finite one becomes the AHU's last safe value), moved at
most ``max_step_c_per_tick`` from the last safe value, then clamped to the AHU's bounds, which
never reach below :data:`SAT_DEW_POINT_SAFE_MIN_C`. Bounds are applied after the rate limit, so
they always win. Like :class:`policies.guard.SafetyGuard`, the guard returns the safe value with
the reasons it changed anything, and only what it returns is written.

The dew-point-safe minimum, 12.8 degC (55 degF): the supply-air temperature the reference model's
coils, ducts and (non-cold-air) diffusers are designed for, and G36's default Min_ClgSAT, which
it says should be "no lower than the design coil leaving air temperature". Room air at the
24 degC / 50 % RH design condition has a dew point of 12.9 degC, so duct and diffuser surfaces
carrying 12.8 degC air sit at that dew point already: any colder and they condense. No site file
may set ``sat_min_c`` below it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

SAT_DEW_POINT_SAFE_MIN_C = 12.8

# Clamp reasons, in the order they are applied.
NON_FINITE_SAT = "non_finite_sat"
SAT_RATE_LIMIT = "sat_rate_limit"
SAT_BOUNDS = "sat_bounds"


@dataclass(frozen=True, slots=True)
class SatBounds:
    sat_min_c: float
    sat_max_c: float

    def __post_init__(self) -> None:
        if not (math.isfinite(self.sat_min_c) and math.isfinite(self.sat_max_c)) or self.sat_min_c >= self.sat_max_c:
            raise ValueError(f"SAT bounds must be finite with min < max, got {self.sat_min_c}..{self.sat_max_c}")

    @property
    def low_c(self) -> float:
        return max(self.sat_min_c, SAT_DEW_POINT_SAFE_MIN_C)

    @property
    def high_c(self) -> float:
        return max(self.sat_max_c, self.low_c)


@dataclass(frozen=True, slots=True)
class SatGuardResult:
    ahu_id: str
    sat_setpoint_c: float
    clamps: tuple[str, ...]


class SatGuard:
    """Stateful per AHU: remembers the last safe SAT for the rate limit and NaN fallback."""

    def __init__(self, bounds: dict[str, SatBounds], max_step_c_per_tick: float):
        if not (math.isfinite(max_step_c_per_tick) and max_step_c_per_tick > 0):
            raise ValueError(f"max_step_c_per_tick must be > 0, got {max_step_c_per_tick}")
        self.bounds = dict(bounds)
        self.max_step_c_per_tick = float(max_step_c_per_tick)
        self.last_safe: dict[str, float] = {}

    def _b(self, ahu_id: str) -> SatBounds:
        try:
            return self.bounds[ahu_id]
        except KeyError:
            raise KeyError(f"SAT guard: unknown AHU {ahu_id!r}") from None

    def seed_last_safe(self, ahu_id: str, sat_setpoint_c: float) -> None:
        """Start rate limiting from what is in force (the AHU's current setpoint)."""
        res = self.check(ahu_id, sat_setpoint_c, rate_limit=False)
        self.last_safe[ahu_id] = res.sat_setpoint_c

    def check(self, ahu_id: str, proposed_c: float, *, rate_limit: bool = True, commit: bool = False) -> SatGuardResult:
        b = self._b(ahu_id)
        clamps: list[str] = []
        last = self.last_safe.get(ahu_id, b.low_c)
        try:
            v = float(proposed_c)
        except (TypeError, ValueError, OverflowError):
            v = math.nan
        if not math.isfinite(v):
            v = last
            clamps.append(NON_FINITE_SAT)
        if rate_limit and ahu_id in self.last_safe:
            r = min(max(v, last - self.max_step_c_per_tick), last + self.max_step_c_per_tick)
            if r != v:
                clamps.append(SAT_RATE_LIMIT)
            v = r
        c = min(max(v, b.low_c), b.high_c)
        if c != v:
            clamps.append(SAT_BOUNDS)
        if commit:
            self.last_safe[ahu_id] = c
        return SatGuardResult(ahu_id, c, tuple(clamps))

    def is_safe(self, ahu_id: str, sat_setpoint_c: float) -> bool:
        """Independent post-check right before a write."""
        b = self._b(ahu_id)
        try:
            v = float(sat_setpoint_c)
        except (TypeError, ValueError, OverflowError):
            return False
        eps = 1e-9
        return math.isfinite(v) and v >= SAT_DEW_POINT_SAFE_MIN_C - eps and b.low_c - eps <= v <= b.high_c + eps
