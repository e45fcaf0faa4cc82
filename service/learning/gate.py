"""The promotion gate: nothing reaches the BMS unless shown, before promotion, to be at least as
good and as safe as what runs now.

A candidate passes only if every check holds:

* ``fqe``: fitted-Q evaluation on the held-out week estimates its value above the incumbent's
  (the promoted bundle, or the RBC where none is) by ``fqe_margin``; both spreads reported;
* ``simulation`` (simulated buildings only): a closed-loop replay of the held-out period scores it
  no worse than the incumbent and the RBC on metered energy and on thermal discomfort, and only
  on a replay it controlled: the share of zone-ticks its policy decided (not the RBC fallback)
  must reach ``min_decision_share``, or KPIs equal to the RBC's would pass a policy that never acted;
* ``safety``: on held-out states the guard would pull no more than ``max_clamp_share`` of its
  actions back from an unsafe value (non-finite, outside the setpoint or deadband bounds, below the
  safe airflow floor, above the box maximum); rate-limit clamps are not unsafe and are reported
  apart (``rate_limit_share``, for information). Its actions stay within ``max_action_divergence``
  of the data's (mean absolute difference in the policies' [-1, 1] space).
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field
from typing import Callable, Mapping

import numpy as np

from policies.features import denormalize_actions
from policies.guard import SafetyGuard
from policies.rbc import BASE_RULES, RBCConfig, base_rule_config, rbc_actions, rbc_actions_normalized
from policies.rl.fqe import FQEConfig, fqe_values
from service.control.names import Source
from service.site import SiteConfig

PolicyFn = Callable[[np.ndarray], np.ndarray]


@dataclass(frozen=True)
class GateConfig:
    fqe_margin: float = 0.0
    fqe: FQEConfig = field(default_factory=FQEConfig)
    energy_tolerance_pct: float = 0.0  # candidate energy <= reference * (1 + tol)
    tdis_tolerance_kh_per_zone: float = 0.25  # candidate discomfort <= reference + tol
    # Most share of held-out actions the guard may pull back from an unsafe value (rate-limit
    # clamps excluded); actions in the regula-state/2 safe box make this 0 for a sound policy.
    max_clamp_share: float = 0.2
    max_action_divergence: float = 0.5
    # Least share of the replay's zone-ticks the candidate's policy must decide itself (the rest
    # fell back to the RBC); below it the simulation check fails: the replay did not judge it.
    min_decision_share: float = 0.5

# A pull smaller than this (degC, cfm) is float rounding at the safe box's edge, not an unsafe value.
_PULL_TOL = 1e-6


def policy_fn(policy, site: SiteConfig | None = None, holdout: Mapping[str, np.ndarray] | None = None) -> PolicyFn:
    """A bundle (``act`` -> (actions, ood)) as raw states -> actions in the safe box's [-1, 1].

    A residual bundle's actions are its base rule's plus its corrections, mapped back to [-1, 1]:
    the rule's action at a held-out state is the export's (``base_actions_raw_<rule>``, found by
    the state); at any other state (the FQE's next states) algorithm 4 runs on the state, and g36's
    is taken as the setpoints in force (its zone setpoints change only with its mode)."""
    if getattr(policy, "action_mode", "absolute") != "residual":
        return lambda states: policy.act(states)[0]
    from policies.features import STATE_INDEX, normalize_actions, residual_to_physical
    from service.control.decide import rbc_config_for

    rule = policy.base_rule
    known: dict[bytes, np.ndarray] = {}
    key = f"base_actions_raw_{rule}"
    if holdout is not None and key in holdout:
        obs = np.asarray(holdout["observations"], dtype=np.float64)
        for s, b in zip(obs, np.asarray(holdout[key], dtype=np.float64)):
            if np.isfinite(b).all():
                known[s.tobytes()] = b

    def base_of(states: np.ndarray) -> np.ndarray:
        s = np.asarray(states, dtype=np.float64)
        if rule in ("rbc", "rbc_min_airflow") and site is not None:
            out = rbc_actions(s, rbc_config_for(site, "safe_floor" if rule == "rbc_min_airflow" else "hold"))
        else:
            heat, cool = s[:, STATE_INDEX["heating_setpoint_c"]], s[:, STATE_INDEX["cooling_setpoint_c"]]
            out = np.stack([(heat + cool) / 2, cool - heat, s[:, STATE_INDEX["safe_airflow_floor_cfm"]]], axis=1)
        for k, row in enumerate(s):
            b = known.get(row.tobytes())
            if b is not None:
                out[k] = b
        return out

    def act(states: np.ndarray) -> np.ndarray:
        s = np.asarray(states, dtype=np.float64)
        raw = residual_to_physical(policy.act(s)[0], base_of(s), s, getattr(policy, "residual_bounds", None))
        return np.clip(normalize_actions(raw, s), -1.0, 1.0)

    return act


def rbc_policy(site: SiteConfig) -> PolicyFn:
    """The site's rule (its ``fallback_controller``: what serves where no policy is promoted) on
    states; g36, whose AHU reset and optimal start need more than one state, is judged offline by its
    zone logic's nearest state rule: algorithm 4 with the VAV minimum at the ventilation floor."""
    name = site.site.fallback_controller if site.site.fallback_controller in BASE_RULES else "rbc_min_airflow"
    cfg = base_rule_config(name, min_deadband_c=site.site.deadband_c, summer_months=site.site.summer_months)
    return lambda states: rbc_actions_normalized(states, cfg)


def fqe_check(holdout: Mapping[str, np.ndarray], candidate: PolicyFn, incumbent: PolicyFn, cfg: GateConfig,
              seed: int = 0) -> dict:
    values = fqe_values(holdout, {"candidate": candidate, "incumbent": incumbent}, cfg.fqe, seed)  # fitted together
    cand, inc = values["candidate"], values["incumbent"]
    return {"passed": cand["mean"] > inc["mean"] + cfg.fqe_margin, "candidate": cand, "incumbent": inc,
            "margin": cfg.fqe_margin, "transitions": int(len(holdout["rewards"]))}


def safety_check(holdout: Mapping[str, np.ndarray], candidate: PolicyFn, site: SiteConfig, zone_ids: np.ndarray,
                 cfg: GateConfig) -> dict:
    states = np.asarray(holdout["observations"], dtype=np.float64)
    a_unit = np.asarray(candidate(states), dtype=np.float64)
    raw = denormalize_actions(a_unit, states)
    guard = SafetyGuard({z.id: z for z in site.zones}, site.guard, site.site.deadband_c)
    known = np.isin(zone_ids, list(guard.zones))
    proposed = raw[known]
    safe, clamps = guard.check_many(list(zone_ids[known]), proposed, rate_limit=False)
    with np.errstate(invalid="ignore"):
        pulled = ~np.isfinite(proposed).all(axis=1) | (np.abs(safe - proposed) > _PULL_TOL).any(axis=1)
    unsafe_share = float(np.mean(pulled)) if len(pulled) else 0.0
    clamp_share = float(np.mean([bool(c) for c in clamps])) if clamps else 0.0
    divergence = float(np.mean(np.abs(a_unit - np.asarray(holdout["actions"], dtype=np.float64))))
    return {"passed": unsafe_share <= cfg.max_clamp_share and divergence <= cfg.max_action_divergence,
            "unsafe_share": unsafe_share, "max_clamp_share": cfg.max_clamp_share,
            "rate_limit_share": _rate_limit_share(holdout, states, proposed, zone_ids[known], known, guard),
            "clamp_share": clamp_share,
            "action_divergence": divergence, "max_action_divergence": cfg.max_action_divergence}


def _rate_limit_share(holdout: Mapping[str, np.ndarray], states: np.ndarray, proposed: np.ndarray,
                      zone_ids: np.ndarray, known: np.ndarray, guard: SafetyGuard) -> float | None:
    """Share of held-out actions the guard's per-tick rate limit would clamp, against the data's
    action one tick earlier in the same zone (for information: a rate limit is not unsafe)."""
    if "tick_times" not in holdout or len(proposed) < 2:
        return None
    prev_data = denormalize_actions(np.asarray(holdout["actions"], dtype=np.float64)[known], states[known])
    times = np.asarray(holdout["tick_times"], dtype=str)[known]
    order = np.lexsort((times, zone_ids))
    same_zone = zone_ids[order][1:] == zone_ids[order][:-1]
    cur, prev = proposed[order][1:][same_zone], prev_data[order][:-1][same_zone]
    if not len(cur):
        return None
    step = guard.config
    with np.errstate(invalid="ignore"):
        limited = ((np.abs(cur[:, 0] - prev[:, 0]) > step.max_temp_step_c_per_tick + _PULL_TOL)
                   | (np.abs(cur[:, 2] - prev[:, 2]) > step.max_airflow_step_cfm_per_tick + _PULL_TOL))
    return float(np.mean(limited))


def decision_share(kpis: Mapping[str, float]) -> float:
    """Share of a replay's decided zone-ticks the policy decided, not its RBC fallback."""
    by_source = kpis.get("decisions_by_source") or {}
    policy = by_source.get(Source.POLICY, 0)
    decided = policy + by_source.get(Source.RBC, 0)
    return policy / decided if decided else 0.0


def simulation_check(kpis: Mapping[str, Mapping[str, float]], cfg: GateConfig) -> dict:
    """``kpis``: {"candidate": ..., "incumbent": ..., "rbc": ...} from closed-loop replays."""
    cand = kpis["candidate"]
    verdicts = {}
    for ref in ("incumbent", "rbc"):
        if ref not in kpis:
            continue
        r = kpis[ref]
        energy_ok = cand["energy_kwh"] <= r["energy_kwh"] * (1 + cfg.energy_tolerance_pct / 100.0)
        tdis_ok = cand["tdis_kh_per_zone"] <= r["tdis_kh_per_zone"] + cfg.tdis_tolerance_kh_per_zone
        verdicts[ref] = {"energy_ok": energy_ok, "tdis_ok": tdis_ok}
    share = decision_share(cand)
    controlled = share >= cfg.min_decision_share
    summary = {k: {m: v[m] for m in ("energy_kwh", "tdis_kh_per_zone", "comfort_violation_pct", "days", "wall_s")
                   if m in v} for k, v in kpis.items()}
    out = {"passed": controlled and all(v["energy_ok"] and v["tdis_ok"] for v in verdicts.values()),
           "versus": verdicts, "kpis": summary, "decision_share": round(share, 5),
           "min_decision_share": cfg.min_decision_share, "energy_tolerance_pct": cfg.energy_tolerance_pct,
           "tdis_tolerance_kh_per_zone": cfg.tdis_tolerance_kh_per_zone}
    if not controlled:
        out["reason"] = (f"candidate decided {share:.1%} of the replay's zone-ticks (< {cfg.min_decision_share:.0%}): "
                         "it fell back to the RBC, so the replay did not judge it")
    return out


def evaluate(holdout: Mapping[str, np.ndarray], candidate: PolicyFn, incumbent: PolicyFn, site: SiteConfig,
             cfg: GateConfig, simulate: Callable[[], Mapping[str, Mapping[str, float]]] | None = None,
             seed: int = 0) -> dict:
    timings: dict[str, float] = {}

    def timed(name: str, run: Callable[[], dict]) -> dict:
        t0 = time.perf_counter()
        try:
            return run()
        finally:
            timings[name] = round(time.perf_counter() - t0, 3)

    checks = {
        "safety": timed("safety", lambda: safety_check(holdout, candidate, site, np.asarray(holdout["zone_ids"]), cfg)),
        "fqe": timed("fqe", lambda: fqe_check(holdout, candidate, incumbent, cfg, seed)),
    }
    if simulate is not None:
        checks["simulation"] = timed("simulation", lambda: simulation_check(simulate(), cfg))
    failed = [name for name, c in checks.items() if not c["passed"]]
    return {"passed": not failed, "failed_checks": failed, "checks": checks, "timings_s": timings,
            "config": {k: (asdict(v) if hasattr(v, "__dataclass_fields__") else v) for k, v in asdict(cfg).items()}}
