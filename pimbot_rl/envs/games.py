"""What the rest of the package may know about a game without building it.

A :class:`Game` answers the questions that metrics, configs, the grid and the report ask about
a game ("what are its actions?", "does it have a stay action?", "are its metrics per round?",
"how many agents can it have?") so that none of them compares a kind's name to a string. Each
env kind of :mod:`pimbot_rl.envs.registry` maps to one game; the robot room plays Escape Room.

Examples:
    >>> from pimbot_rl.envs.games import game_of
    >>> game_of("ipd").action_names, game_of("ipd").has_stay_action
    (('coop', 'defect'), False)
    >>> game_of("bullet_escape_room").name, game_of("escape_room").optimum(4, 2)
    ('escape_room', 18.0)
"""

from __future__ import annotations

from dataclasses import dataclass

from pimbot_rl.envs import rules


@dataclass(frozen=True)
class Game:
    """A game's capabilities (see the module docstring).

    Examples:
        >>> ESCAPE_ROOM.per_agent_columns, ESCAPE_ROOM.stay_action
        (('lever', 'door'), 1)
    """

    name: str
    """``escape_room`` or ``ipd``"""
    action_names: tuple[str, ...]
    """the actions by index, as the ``received_<i>_<action>`` columns name them"""
    stay_action: int | None
    """the action that means "do nothing", or None (the IPD has none)"""
    per_round: bool
    """metrics are reported per round (episode sums / episode length), as LIO reports the IPD"""
    per_agent_columns: tuple[str, ...]
    """the game's own per-agent columns of ``eval.csv`` (after return/given/received)"""
    fixed_n_agents: int | None
    """the only possible number of agents, or None (any N > M)"""
    success_rule: str
    """what ``success_rate`` counts: ``door`` (the episode ended through the open door) or
    ``mutual_cooperation`` (the fraction of rounds where every agent cooperated)"""

    @property
    def has_stay_action(self) -> bool:
        """Whether an agent can "do nothing" (bypass policy needs an explicit action if not)."""
        return self.stay_action is not None

    @property
    def has_lever(self) -> bool:
        """Whether the game has N and M (Escape Room) rather than a fixed pair of players."""
        return self.fixed_n_agents is None

    def optimum(self, n_agents: int = 2, min_at_lever: int = 1) -> float:
        """Best collective extrinsic return: of an episode (Escape Room) or of a round (IPD)."""
        if self.name == IPD.name:
            return rules.ipd_optimum_per_step()
        return rules.escape_room_optimum(n_agents, min_at_lever)


ESCAPE_ROOM = Game(
    name="escape_room",
    action_names=("lever", "start", "door"),  # rules.LEVER, rules.START, rules.DOOR
    stay_action=rules.START,
    per_round=False,
    per_agent_columns=("lever", "door"),
    fixed_n_agents=None,
    success_rule="door",
)

IPD = Game(
    name="ipd",
    action_names=("coop", "defect"),  # rules.COOPERATE, rules.DEFECT
    stay_action=None,
    per_round=True,
    per_agent_columns=("coop",),
    fixed_n_agents=2,
    success_rule="mutual_cooperation",
)

GAMES: dict[str, Game] = {g.name: g for g in (ESCAPE_ROOM, IPD)}

#: env kind -> the game it plays (the one list of kinds; the registry builds them)
KIND_GAMES: dict[str, Game] = {
    "escape_room": ESCAPE_ROOM,
    "ipd": IPD,
    "bullet_escape_room": ESCAPE_ROOM,
}


def game_of(kind_or_game: str) -> Game:
    """The :class:`Game` of an env kind (or of a game name); a clear error for anything else."""
    game = KIND_GAMES.get(kind_or_game) or GAMES.get(kind_or_game)
    if game is None:
        raise ValueError(f"unknown env kind {kind_or_game!r}; accepted: {', '.join(KIND_GAMES)}")
    return game
