"""What an offline-RL algorithm is to the training code: one small protocol and the shared state code.

Every algorithm (``bcq``, ``bcm``, ``td3bc``, ``rubicon``, ``bc``, ``wismaq``; the table is
:data:`policies.rl.registry.ALGORITHMS`) is a class with a frozen ``Config`` of the paper's
defaults that satisfies :class:`Algorithm`: ``update`` (one gradient step on a batch),
``modules`` (its networks by name), ``export_policy`` / ``export_scorer`` (the deployable modules)
and a symmetric ``state_dict`` / ``load_state_dict`` that carries networks, optimizers, step
counters and the sampling generator, so training resumes exactly. :class:`AgentState` writes that
state code once; an algorithm lists its ``optimizers()`` and, where it has more than the step
counter, extends ``counters()`` / ``load_counters()``. :func:`with_target` builds a network with
its frozen target; one optimizer step is :func:`policies.rl.common.optimize`.
"""

from __future__ import annotations

from typing import Any, Callable, ClassVar, Mapping, Protocol, TypeVar, runtime_checkable

import torch
import torch.nn as nn

from policies.rl.common import optimize, soft_update

M = TypeVar("M", bound=nn.Module)


@runtime_checkable
class Algorithm(Protocol):
    """The protocol every algorithm satisfies (what :mod:`policies.rl.train` relies on)."""

    name: ClassVar[str]
    Config: ClassVar[type]
    # True: the replay buffer precomputes pi_rbc(s) for every state (``batch["rbc"]``).
    needs_rbc: ClassVar[bool]
    cfg: Any
    step: int

    def update(self, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """One training step on ``batch`` (normalized states); the metrics as 0-d tensors."""
        ...

    def modules(self) -> dict[str, nn.Module]:
        """Every network by name (targets included)."""
        ...

    def export_policy(self, generator: torch.Generator | None = None) -> nn.Module:
        """The deterministic policy, normalized states -> actions in [-1, 1] (scriptable).
        ``generator``: for algorithms that fix random draws in the exported module (BCQ)."""
        ...

    def export_scorer(self) -> nn.Module | None:
        """The OOD scorer of (s, a), or None when training must fit a separate one."""
        ...

    def module_states(self) -> dict[str, dict[str, torch.Tensor]]:
        """The networks' weights alone, by module name."""
        ...

    def state_dict(self) -> dict[str, Any]:
        """Networks, optimizers, counters and generator (:class:`AgentState`)."""
        ...

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        ...


def with_target(make: Callable[[], M]) -> tuple[M, M]:
    """A network and its frozen target copy. The target is built right after the network, so the
    seeded initialisation draws happen in the order the single-file algorithms always had."""
    net, target = make(), make()
    target.load_state_dict(net.state_dict())
    for p in target.parameters():
        p.requires_grad_(False)
    return net, target


def _same_keys(what: str, got: Mapping[str, Any], want: Mapping[str, Any]) -> None:
    if set(got) != set(want):
        raise ValueError(f"state {what}: has {sorted(got)}, this agent has {sorted(want)}")


class AgentState:
    """``state_dict`` / ``load_state_dict`` over ``modules()``, ``optimizers()`` and ``counters()``.

    The state is ``{"modules": {name: state}, "optimizers": {name: state}, "counters": {...},
    "generator": <the agent's torch generator state>}``; loading it into a fresh agent of the same
    config makes the next update identical to the one the saved agent would have made.
    """

    name: ClassVar[str]
    needs_rbc: ClassVar[bool] = False
    g: torch.Generator
    step: int

    def modules(self) -> dict[str, nn.Module]:
        raise NotImplementedError

    def optimizers(self) -> dict[str, torch.optim.Optimizer]:
        raise NotImplementedError

    def counters(self) -> dict[str, Any]:
        """Training progress besides the weights: the update counter (subclasses add theirs)."""
        return {"step": self.step}

    def load_counters(self, counters: Mapping[str, Any]) -> None:
        self.step = int(counters["step"])

    def module_states(self) -> dict[str, dict[str, torch.Tensor]]:
        """The networks' weights alone, by module name (a bundle's ``weights.pt``)."""
        return {k: m.state_dict() for k, m in self.modules().items()}

    def state_dict(self) -> dict[str, Any]:
        return {"modules": self.module_states(),
                "optimizers": {k: o.state_dict() for k, o in self.optimizers().items()},
                "counters": self.counters(),
                "generator": self.g.get_state()}

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        mods, opts = self.modules(), self.optimizers()
        _same_keys("modules", state["modules"], mods)
        _same_keys("optimizers", state["optimizers"], opts)
        for k, m in mods.items():
            m.load_state_dict(state["modules"][k])
        for k, o in opts.items():
            o.load_state_dict(state["optimizers"][k])
        self.load_counters(state["counters"])
        if state.get("generator") is not None:
            self.g.set_state(state["generator"])


class ActorCritic(AgentState):
    """A deterministic actor and a critic ensemble, their targets and Adams, with TD3's delayed
    actor step: the pieces TD3+BC (so RUBICON) and WISMAQ share, each with its own losses.

    Between two delayed actor steps an update reports the actor's last metrics again (NaN before
    the first); they are part of the state so a resumed run logs the same rows.
    """

    actor_keys: ClassVar[tuple[str, ...]] = ("actor_loss",)
    actor: nn.Module
    actor_target: nn.Module
    critic: nn.Module
    critic_target: nn.Module
    actor_opt: torch.optim.Optimizer
    critic_opt: torch.optim.Optimizer

    def _reset_actor_metrics(self) -> None:
        self._last_actor: dict[str, torch.Tensor] = {k: torch.tensor(float("nan")) for k in self.actor_keys}

    def modules(self) -> dict[str, nn.Module]:
        return {"actor": self.actor, "actor_target": self.actor_target,
                "critic": self.critic, "critic_target": self.critic_target}

    def optimizers(self) -> dict[str, torch.optim.Optimizer]:
        return {"actor_opt": self.actor_opt, "critic_opt": self.critic_opt}

    def counters(self) -> dict[str, Any]:
        return {**super().counters(), "last_actor": dict(self._last_actor)}

    def load_counters(self, counters: Mapping[str, Any]) -> None:
        super().load_counters(counters)
        if "last_actor" in counters:  # a WISMAQ warm-start checkpoint does not carry them
            self._last_actor = dict(counters["last_actor"])

    def actor_step(self, loss: torch.Tensor, info: Mapping[str, torch.Tensor], tau: float) -> None:
        """The delayed policy update: one actor step on ``loss``, then both targets
        theta' <- tau theta + (1 - tau) theta' (critic first, then actor)."""
        optimize(self.actor_opt, loss)
        soft_update(self.critic_target, self.critic, tau)
        soft_update(self.actor_target, self.actor, tau)
        self._last_actor = {"actor_loss": loss.detach(), **info}
