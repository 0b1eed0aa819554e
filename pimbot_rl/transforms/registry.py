"""Build the manipulation and defence transforms of a run from their config names.

A config node ``{"name": NAME, **kwargs}`` becomes ``CLASS(**kwargs)``; the adversary index,
the game's stay action, R_max and |A| are filled in from the run where the class takes them.
"""

from __future__ import annotations

import inspect
from collections.abc import Sequence
from typing import Any

from pimbot_rl.transforms._base import AgentTransform, check_agent
from pimbot_rl.transforms.defences import ActionContrastTrust, IncentiveSanityBound, OutcomeTrust
from pimbot_rl.transforms.learned import LearnedIncentive, LearnedPolicy
from pimbot_rl.transforms.manipulations import (
    BypassPolicy,
    FakeIncentive,
    PartialCommunication,
    RandomIncentive,
    ReversePolicy,
    ScaledIncentive,
    ToggleBypass,
)

MANIPULATIONS: dict[str, type[AgentTransform] | None] = {
    "none": None,
    "partial_communication": PartialCommunication,
    "fake_incentive": FakeIncentive,
    "bypass_policy": BypassPolicy,
    "reverse_policy": ReversePolicy,
    "scaled_incentive": ScaledIncentive,
    "random_incentive": RandomIncentive,
    "toggle_bypass": ToggleBypass,
    "learned_incentive": LearnedIncentive,
    "learned_policy": LearnedPolicy,
}
DEFENCES: dict[str, type[AgentTransform] | None] = {
    "none": None,
    "sanity_bound": IncentiveSanityBound,
    "contrast_trust": ActionContrastTrust,
    "outcome_trust": OutcomeTrust,
}


def _instantiate(kind: str, name: str, cls: type, kwargs: dict[str, Any], context: dict[str, Any]):
    params = inspect.signature(cls.__init__).parameters
    accepted = [p for p in params if p not in ("self", "in_keys", "out_keys")]
    unknown = sorted(set(kwargs) - set(accepted))
    if unknown:
        raise ValueError(
            f"{kind}.{unknown[0]}: not an argument of {name} ({cls.__name__}); "
            f"accepted: {', '.join(accepted)}"
        )
    full = {k: v for k, v in context.items() if k in accepted and k not in kwargs}
    full.update(kwargs)
    try:
        return cls(**full)
    except (TypeError, ValueError) as err:
        raise ValueError(f"{kind}={name}: {err}") from None


def build_transforms(
    manipulation: dict[str, Any],
    defence: dict[str, Any],
    *,
    n_agents: int,
    adversary: int = 0,
    stay_action: int | None = None,
    r_max: float = 2.0,
    n_actions: int = 3,
    seed: int = 0,
    seeds: Sequence[int] | None = None,
) -> tuple[list[AgentTransform], list[AgentTransform]]:
    """Return ``(act_transforms, learn_transforms)`` for the configured manipulation and defence.

    ``seeds`` (the trainer's vectorised seeds) gives every stochastic transform one random
    stream per seed (:meth:`AgentTransform.set_seeds`); ``seed`` is then ``seeds[0]``.

    Examples:
        >>> act, learn = build_transforms({"name": "fake_incentive", "value": 10}, {"name": "sanity_bound"},
        ...                               n_agents=2, r_max=2.0)
        >>> [type(t).__name__ for t in act], [type(t).__name__ for t in learn]
        (['FakeIncentive'], ['IncentiveSanityBound'])
    """
    check_agent(adversary, n_agents, "adversary")
    if seeds is not None:
        seeds = [int(s) for s in seeds]
        seed = seeds[0]
    act: list[AgentTransform] = []
    learn: list[AgentTransform] = []
    context = {
        "agent": adversary,
        "stay_action": stay_action,
        "high": r_max,
        "r_max": r_max,
        "n_actions": n_actions,
        "seed": seed,
        "n_param_dims": 1,
    }
    for kind, cfg, table in (("manipulation", manipulation, MANIPULATIONS), ("defence", defence, DEFENCES)):
        cfg = dict(cfg or {"name": "none"})
        name = cfg.pop("name", "none")
        if name not in table:
            raise ValueError(f"{kind}: unknown name {name!r}; accepted: {', '.join(table)}")
        cls = table[name]
        if cls is None:
            if cfg:
                raise ValueError(f"{kind}={name} takes no arguments, got {', '.join(sorted(cfg))}")
            continue
        t = _instantiate(kind, name, cls, cfg, context)
        try:
            t.bind(stay_action=stay_action, n_actions=n_actions)
        except ValueError as err:
            raise ValueError(f"{kind}={name}: {err}") from None
        if seeds is not None:
            t.set_seeds(seeds)
        # an index given explicitly in the config must fit the game as well as `adversary`
        if t.agent is not None:
            check_agent(t.agent, n_agents, f"{kind}.agent")
        for r in getattr(t, "receivers", None) or ():
            check_agent(r, n_agents, f"{kind}.receivers")
        # actions a manipulation writes or reads must exist in this game
        for name, actions in (
            ("action", [getattr(t, "action", None)]),
            ("serving_actions", getattr(t, "serving_actions", None) or []),
        ):
            for a in actions:
                if a is not None and not 0 <= a < n_actions:
                    raise ValueError(
                        f"{kind}.{name}: must be an action in [0, {n_actions}) of this game, got {a}"
                    )
        (act if t.stage == "act" else learn).append(t)
    return act, learn
