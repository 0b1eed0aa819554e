"""Typed, validated training configuration.

Hydra composes the YAML presets under ``configs/``; :func:`TrainConfig.from_dict` turns the
result into these dataclasses and :meth:`TrainConfig.validate` checks every field, raising a
:class:`ConfigError` that names the field and the accepted values. Python users can build the
dataclasses directly.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any

from pimbot_rl.envs import rules
from pimbot_rl.envs.games import Game, game_of
from pimbot_rl.envs.registry import KINDS as ENV_KINDS

ALGORITHMS = ("lio", "pg")
LOOKAHEAD_MODES = ("first_order", "create_graph", "auto")
LOGGERS = ("csv", "wandb")

#: seeds lie in [SEED_MIN, SEED_MAX]: the random streams hash a seed's 64 bits (pimbot_rl.rng) and
#: the initial weights draw from a generator seeded with its low 63, so in this range no two seeds
#: share a stream or initial weights (2**64 was seed 0 again)
SEED_MIN, SEED_MAX = -(2**62), 2**62 - 1
#: more torch threads than this only thrash (and torch crashes at some tens of thousands); this
#: library's networks gain nothing past a few
MAX_THREADS = 256
#: a network layer wider than this is a typo (2^16 units; a hidden layer of the paper has 64)
MAX_HIDDEN = 2**16
#: the per-seed streams repeat after 2^32 draws, and a run draws several per episode: no run can
#: have more episodes (the trainer checks the exact budget after its first iteration)
MAX_EPISODES = 2**32
#: more rows (seeds) than this in one process is a typo; memory is checked by the trainer
MAX_SEEDS = 10**6

#: Fields that never change what a run writes (eval.csv, checkpoints): where its files go,
#: what happens to a directory that already holds a run, what is shown or logged on the side,
#: and torch's intra-op threads. Two configs that differ only in them describe the same run
#: (:meth:`TrainConfig.run_differences`).
#:
#: ``device`` is *not* among them: another device gives other floating-point results for the
#: same seeds, so a resume and the reuse of a complete run both refuse a change of device.
#: Hydra's job directory names leave it out all the same (``configs/config.yaml``:
#: ``hydra.job.config.override_dirname.exclude_keys`` is these fields and ``device``): a
#: sweep's directories name the experiment, not the machine, so a sweep re-launched on another
#: device finds its runs there and refuses to mix them, instead of silently starting a second
#: copy of every run in new directories.
RUN_ONLY_FIELDS: tuple[str, ...] = ("run_dir", "resume", "overwrite", "logger", "progress", "threads")

#: Fields that change how long a run goes on or what it records, but not what it learns: a
#: resumed run may differ from its checkpoint in them (train on to more ``episodes``,
#: evaluate more often, film the end), so they stay out of :meth:`TrainConfig.learning_signature`.
#: A *complete* run that differs in them is another run (its eval.csv has other rows).
SCHEDULE_FIELDS: tuple[str, ...] = ("episodes", "eval_every", "checkpoint_every", "eval_video")


class ConfigError(ValueError):
    """A configuration field has an invalid value; the message names the field."""


@dataclass
class EnvConfig:
    """Which game to play."""

    name: str = "er_2_1"
    """preset name (free text, used in run names)"""
    kind: str = "escape_room"
    """one of ``escape_room``, ``ipd``, ``bullet_escape_room``"""
    n_agents: int = 2
    """N (Escape Room); IPD always has 2"""
    min_at_lever: int = 1
    """M, agents needed at the lever (Escape Room)"""
    max_steps: int = 5
    """episode length limit T"""
    randomize: bool = False
    """Escape Room: random start positions"""
    options: dict[str, Any] = field(default_factory=dict)
    """extra keyword arguments of the env constructor (robot room physics, ...)"""
    reference: dict[str, Any] = field(default_factory=dict)
    """the reference hyperparameters of this game (read by the algorithm presets)"""

    @property
    def game(self) -> str:
        """The name of the game this kind plays (``escape_room`` or ``ipd``)."""
        return self.game_info.name

    @property
    def game_info(self) -> Game:
        """The :class:`~pimbot_rl.envs.games.Game` this kind plays (its capabilities)."""
        return game_of(self.kind)

    def registry_kwargs(self) -> dict[str, Any]:
        """Keyword arguments of :func:`~pimbot_rl.envs.registry.make_core` / ``make_env``."""
        return {
            "n_agents": self.n_agents,
            "min_at_lever": self.min_at_lever,
            "max_steps": self.max_steps,
            "randomize": self.randomize,
            "options": self.options,
        }


@dataclass
class AlgorithmConfig:
    """LIO / PG hyperparameters (defaults: the Escape Room reference values, docs/SCIENCE.md §3.10)."""

    name: str = "lio"
    """``lio`` or ``pg``"""
    policy_hidden: list[int] = field(default_factory=lambda: [64, 32])
    """hidden sizes of the policy MLP"""
    incentive_hidden: list[int] = field(default_factory=lambda: [64, 16])
    """hidden sizes of the incentive MLP"""
    r_max: float = 2.0
    """incentives lie in [0, r_max]"""
    lr_actor: float = 1e-4
    """β: SGD step of the policy (and of the lookahead)"""
    lr_incentive: float = 1e-3
    """Adam learning rate of the incentive objective"""
    lr_cost: float = 1e-4
    """Adam learning rate of the cost of giving (separate optimiser)"""
    cost_coeff: float = 1.0
    """weight of the L1 cost of giving (0: no cost)"""
    entropy_coeff: float = 0.01
    """entropy bonus of the policy objective"""
    gamma: float = 0.99
    """discount"""
    epsilon_start: float = 0.5
    """exploration ε at episode 0"""
    epsilon_end: float = 0.1
    """final exploration ε"""
    epsilon_div: int = 1000
    """episodes over which ε decays linearly"""
    lookahead_models_adversary: bool = False
    """if true, the givers' lookahead knows the adversary's learn-time manipulation"""
    separate_givers: bool | None = None
    """one lookahead copy per giver (default: when N > 2)"""
    lookahead_mode: str = "first_order"
    """how the incentive gradient goes through θ̂: ``first_order`` (per-agent gradient kernels,
    no second-order graph; ~1.5x faster with 4 agents) or ``create_graph`` (the double-backward
    reference); both give the same gradient (tested to 1e-9); ``auto``: first_order unless the
    coupled rule with more than 2 agents needs create_graph"""
    incentive_update: str = "own"
    """which parameters a giver's incentive loss moves (docs/SCIENCE.md §3): ``own`` (the paper:
    only its η) or ``coupled`` (the reference code: every η and the recipients' θ, agent after
    agent, one Adam each; needs ``lookahead_mode=create_graph``)"""
    outer_epsilon: float | None = None
    """ε of the policy mixture in the outer log-probability of the incentive loss (null: the
    current ε; 0: the plain softmax, as the reference code)"""
    adam_eps_style: str = "torch"
    """``torch`` or ``tf`` (TensorFlow 1's Adam: ε added before the bias correction)"""
    cost_units: str = "incentive"
    """``incentive`` (cost on the incentives sent) or ``sigmoid`` (the reference: on the sigmoid
    output, before ×R_max)"""


@dataclass
class TrainConfig:
    """Everything a training run needs."""

    env: EnvConfig = field(default_factory=EnvConfig)
    algorithm: AlgorithmConfig = field(default_factory=AlgorithmConfig)
    manipulation: dict[str, Any] = field(default_factory=lambda: {"name": "none"})
    """``{"name": ..., **constructor kwargs}`` of the adversary's manipulation"""
    defence: dict[str, Any] = field(default_factory=lambda: {"name": "none"})
    """``{"name": ..., **constructor kwargs}`` of the receivers' defence"""
    adversary: int = 0
    """index of the manipulating agent"""
    n_seeds: int = 1
    """independent runs trained together (vectorised)"""
    seed: int = 0
    """first seed; the run uses seeds ``seed, seed+1, ...`` unless ``seeds`` is given"""
    seeds: list[int] | None = None
    """explicit seed list (overrides ``seed``/``n_seeds``)"""
    episodes: int = 25000
    """training episodes per seed"""
    episodes_per_iter: int = 1
    """episodes per seed per LIO iteration (the reference: 1)"""
    eval_every: int = 100
    """evaluate every this many episodes"""
    n_eval: int = 10
    """evaluation episodes per seed"""
    checkpoint_every: int = 5000
    """checkpoint every this many episodes (and at the end)"""
    run_dir: str = "runs/default"
    """where eval.csv, config.yaml and checkpoints go"""
    resume: bool = False
    """continue from run_dir/checkpoint.pt"""
    overwrite: bool = False
    """replace an existing run in run_dir (without it, an existing run is never touched)"""
    logger: list[str] = field(default_factory=lambda: ["csv"])
    """TorchRL loggers: any of ``csv``, ``wandb`` (offline)"""
    progress: bool = True
    """show a progress bar"""
    threads: int = 1
    """torch intra-op threads (1 is fastest at these sizes)"""
    device: str = "cpu"
    """torch device"""
    eval_video: bool = False
    """robot rooms: log one evaluation episode as a video"""
    init_from: str | None = None
    """a run directory (or checkpoint file) whose trained weights start this run instead of the
    seeds' random ones: same game, agents, networks and seeds, any env of that game (fine-tune a
    policy of the abstract room on robots); the run counts its own episodes from 0"""

    # ----------------------------------------------------------------- helpers
    @property
    def resolved_lookahead_mode(self) -> str:
        """``algorithm.lookahead_mode`` with ``auto`` resolved for this room."""
        a = self.algorithm
        if a.lookahead_mode != "auto":
            return a.lookahead_mode
        return "create_graph" if a.incentive_update == "coupled" and self.env.n_agents > 2 else "first_order"

    @property
    def seed_list(self) -> list[int]:
        """The run's seeds: ``seeds`` if given, else ``seed, seed + 1, ..., seed + n_seeds - 1``."""
        if self.seeds is not None:
            return [int(s) for s in self.seeds]
        return [self.seed + i for i in range(self.n_seeds)]

    def to_dict(self) -> dict[str, Any]:
        """The config as nested plain dicts (:func:`dataclasses.asdict`)."""
        return dataclasses.asdict(self)

    # ------------------------------------------- does another config change the run?
    def learning_signature(self) -> dict[str, Any]:
        """What a resumed run must share with the checkpoint it continues.

        Every field but :data:`RUN_ONLY_FIELDS` and :data:`SCHEDULE_FIELDS`, with the seeds as
        their list (``seed=3, n_seeds=2`` is ``seeds=[3, 4]``).

        Examples:
            >>> a = TrainConfig(seed=3, n_seeds=2, episodes=100).learning_signature()
            >>> a == TrainConfig(seeds=[3, 4], episodes=900, run_dir="elsewhere").learning_signature()
            True
        """
        d = self.to_dict()
        for k in (*RUN_ONLY_FIELDS, *SCHEDULE_FIELDS, "seed", "n_seeds"):
            d.pop(k, None)
        d["seeds"] = self.seed_list
        return d

    def learning_differences(self, other: TrainConfig) -> list[str]:
        """Flattened names of the fields in which ``other`` learns something else than this config.

        Empty: a checkpoint of one can be resumed by the other.
        """
        return config_differences(other.learning_signature(), self.learning_signature())

    def run_differences(self, other: TrainConfig | dict[str, Any]) -> list[str]:
        """Flattened names of the fields in which ``other`` is another complete run than this one.

        ``other`` is a config or a saved ``config.yaml`` as a dict (compared as it was written:
        a field it lacks differs). Only :data:`RUN_ONLY_FIELDS` may differ in the same run; a
        schedule field (e.g. ``episodes``) makes another run.

        Examples:
            >>> TrainConfig(episodes=100).run_differences(TrainConfig(episodes=200, progress=False))
            ['episodes']
        """
        theirs = other.to_dict() if isinstance(other, TrainConfig) else other
        return config_differences(theirs, self.to_dict())

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> TrainConfig:
        """Build from nested dicts (e.g. a resolved Hydra config); unknown fields are errors."""
        if not isinstance(data, dict):
            raise ConfigError(f"config: expected a mapping of fields, got {type(data).__name__}")
        data = dict(data)
        data.pop("hydra", None)
        env = _build(EnvConfig, data.pop("env", {}) or {}, "env")
        algo = _build(AlgorithmConfig, data.pop("algorithm", {}) or {}, "algorithm")
        cfg = _build(cls, data, "", env=env, algorithm=algo)
        for name in ("manipulation", "defence"):
            value = getattr(cfg, name)
            if isinstance(value, str):
                setattr(cfg, name, {"name": value})
            elif value is None:
                setattr(cfg, name, {"name": "none"})
            elif not isinstance(value, dict):
                raise ConfigError(f"{name}: expected a name or a mapping with a 'name', got {value!r}")
            else:
                setattr(cfg, name, dict(value))
        return cfg

    def validate(self) -> TrainConfig:
        """Check every field; raise :class:`ConfigError` naming the first bad one."""
        e, a = self.env, self.algorithm
        if not isinstance(e, EnvConfig):
            raise ConfigError(f"env: expected an EnvConfig (or a mapping), got {e!r}")
        if not isinstance(a, AlgorithmConfig):
            raise ConfigError(f"algorithm: expected an AlgorithmConfig (or a mapping), got {a!r}")
        if not isinstance(e.name, str) or not e.name:
            raise ConfigError(f"env.name: expected a non-empty string, got {e.name!r}")
        _choice("env.kind", e.kind, ENV_KINDS)
        _int("env.max_steps", e.max_steps, 1)
        if e.max_steps > 10**6:
            raise ConfigError(f"env.max_steps: at most 10**6 steps per episode, got {e.max_steps}")
        fixed = game_of(e.kind).fixed_n_agents
        if fixed is not None:
            if e.n_agents != fixed:
                raise ConfigError(
                    f"env.n_agents: the {e.game.upper()} has exactly {fixed} agents, got {e.n_agents}"
                )
        else:
            _int("env.n_agents", e.n_agents, 2)
            if e.n_agents > 1024:
                raise ConfigError(f"env.n_agents: at most 1024 agents, got {e.n_agents}")
            _int("env.min_at_lever", e.min_at_lever, 1)
            if e.min_at_lever >= e.n_agents:
                raise ConfigError(
                    f"env.min_at_lever: must be < env.n_agents (N > M), got "
                    f"min_at_lever={e.min_at_lever} with n_agents={e.n_agents}"
                )
            try:
                rules.validate_escape_room(e.n_agents, e.min_at_lever)
            except ValueError as err:  # pragma: no cover - covered by the checks above
                raise ConfigError(f"env: {err}") from err
        _bool("env.randomize", e.randomize)
        for name in ("options", "reference"):
            value = getattr(e, name)
            if not isinstance(value, dict) or any(not isinstance(k, str) for k in value):
                raise ConfigError(f"env.{name}: expected a mapping with string keys, got {value!r}")
        if self.init_from is not None and (not isinstance(self.init_from, str) or not self.init_from):
            raise ConfigError(
                f"init_from: expected a run directory or checkpoint path, got {self.init_from!r}"
            )
        _choice("algorithm.name", a.name, ALGORITHMS)
        _choice("algorithm.lookahead_mode", a.lookahead_mode, LOOKAHEAD_MODES)
        _choice("algorithm.incentive_update", a.incentive_update, ("own", "coupled"))
        _choice("algorithm.adam_eps_style", a.adam_eps_style, ("torch", "tf"))
        _choice("algorithm.cost_units", a.cost_units, ("incentive", "sigmoid"))
        if a.outer_epsilon is not None:
            _unit("algorithm.outer_epsilon", a.outer_epsilon)
        if a.incentive_update == "coupled" and e.n_agents > 2:
            if a.lookahead_mode == "first_order":
                raise ConfigError(
                    "algorithm.incentive_update=coupled needs algorithm.lookahead_mode=create_graph "
                    f"(or auto) with more than 2 agents (got {a.lookahead_mode!r})"
                )
            if a.separate_givers:
                raise ConfigError(
                    "algorithm.separate_givers=true contradicts algorithm.incentive_update=coupled "
                    "(every θ̂ is built from all givers' incentives); leave it null"
                )
        for name in ("policy_hidden", "incentive_hidden"):
            sizes = getattr(a, name)
            if (
                not isinstance(sizes, (list, tuple))
                or not sizes
                or any(isinstance(s, bool) or not isinstance(s, int) or s < 1 for s in sizes)
            ):
                raise ConfigError(
                    f"algorithm.{name}: expected a non-empty list of positive ints, got {sizes!r}"
                )
            if len(sizes) > 64 or max(sizes) > MAX_HIDDEN:
                raise ConfigError(
                    f"algorithm.{name}: at most 64 layers of at most {MAX_HIDDEN} units, got {list(sizes)!r} "
                    "(the paper's networks have two layers of 64 or fewer)"
                )
        _positive("algorithm.r_max", a.r_max)
        for name in ("lr_actor", "lr_incentive", "lr_cost", "cost_coeff", "entropy_coeff"):
            _nonneg(f"algorithm.{name}", getattr(a, name))
        _unit("algorithm.gamma", a.gamma)
        _unit("algorithm.epsilon_start", a.epsilon_start)
        _unit("algorithm.epsilon_end", a.epsilon_end)
        _int("algorithm.epsilon_div", a.epsilon_div, 1)
        _bool("algorithm.lookahead_models_adversary", a.lookahead_models_adversary)
        if a.separate_givers is not None and not isinstance(a.separate_givers, bool):
            raise ConfigError(
                f"algorithm.separate_givers: expected true, false or null, got {a.separate_givers!r}"
            )
        n = e.n_agents
        if (
            isinstance(self.adversary, bool)
            or not isinstance(self.adversary, int)
            or not 0 <= self.adversary < n
        ):
            raise ConfigError(
                f"adversary: must be an agent index in [0, {n}) for {e.name}, got {self.adversary!r}"
            )
        for name in ("manipulation", "defence"):
            value = getattr(self, name)
            if not isinstance(value, dict) or not isinstance(value.get("name"), str):
                raise ConfigError(f"{name}: expected a mapping with a string 'name', got {value!r}")
            if any(not isinstance(k, str) for k in value):
                raise ConfigError(f"{name}: argument names must be strings, got {sorted(map(repr, value))}")
        if self.seeds is not None:
            if (
                not isinstance(self.seeds, (list, tuple))
                or not self.seeds
                or any(isinstance(s, bool) or not isinstance(s, int) for s in self.seeds)
            ):
                raise ConfigError(f"seeds: expected a non-empty list of ints, got {self.seeds!r}")
            if len(set(self.seeds)) != len(self.seeds):
                raise ConfigError(f"seeds: must be distinct, got {self.seeds}")
            bad = [s for s in self.seeds if not SEED_MIN <= s <= SEED_MAX]
            if bad:
                raise ConfigError(
                    f"seeds: {bad[0]} is outside [-2**62, 2**62 - 1]; the random streams and the initial "
                    "weights are drawn from a seed's low bits, so it would repeat another seed's run"
                )
            if len(self.seeds) > MAX_SEEDS:
                raise ConfigError(f"seeds: at most {MAX_SEEDS} seeds in one run, got {len(self.seeds)}")
        else:
            _int("n_seeds", self.n_seeds, 1)
            if self.n_seeds > MAX_SEEDS:
                raise ConfigError(
                    f"n_seeds: at most {MAX_SEEDS} seeds in one run, got {self.n_seeds} (split them over "
                    "several runs: seed=..., or a multirun)"
                )
            _int("seed", self.seed, SEED_MIN)
            if self.seed + self.n_seeds - 1 > SEED_MAX:
                raise ConfigError(
                    f"seed: the seeds {self.seed}..{self.seed + self.n_seeds - 1} go past 2**62 - 1; the "
                    "random streams and the initial weights are drawn from a seed's low bits, so they "
                    "would repeat other seeds' runs"
                )
        _int("episodes", self.episodes, 1)
        if self.episodes > MAX_EPISODES:
            raise ConfigError(
                f"episodes: at most 2**32, got {self.episodes}: the seeds' random streams repeat after "
                "2**32 draws, and every episode draws at least once"
            )
        _int("episodes_per_iter", self.episodes_per_iter, 1)
        _int("eval_every", self.eval_every, 1)
        _int("n_eval", self.n_eval, 1)
        for name in ("episodes_per_iter", "n_eval"):
            if getattr(self, name) > 10**6:
                raise ConfigError(
                    f"{name}: at most 10**6 episodes per seed in one batch, got {getattr(self, name)}"
                )
        _int("checkpoint_every", self.checkpoint_every, 1)
        _int("threads", self.threads, 1)
        if self.threads > MAX_THREADS:
            raise ConfigError(
                f"threads: at most {MAX_THREADS}, got {self.threads} (torch's intra-op threads; these "
                "networks gain nothing past a few, and torch crashes at some tens of thousands)"
            )
        if not isinstance(self.run_dir, str) or not self.run_dir:
            raise ConfigError(f"run_dir: expected a non-empty path, got {self.run_dir!r}")
        loggers = [self.logger] if isinstance(self.logger, str) else self.logger
        if not isinstance(loggers, (list, tuple)):
            raise ConfigError(f"logger: expected a list of {LOGGERS}, got {self.logger!r}")
        for lg in loggers:
            _choice("logger", lg, LOGGERS)
        self.logger = list(loggers)
        for name in ("resume", "overwrite", "progress", "eval_video"):
            if not isinstance(getattr(self, name), bool):
                raise ConfigError(f"{name}: expected true or false, got {getattr(self, name)!r}")
        _device("device", self.device)
        return self


def config_differences(
    a: dict[str, Any], b: dict[str, Any], ignore: tuple[str, ...] = RUN_ONLY_FIELDS
) -> list[str]:
    """Sorted flattened names (``algorithm.lr_actor``) whose values differ between two config dicts.

    The fields named in ``ignore`` (by default the run-only ones) are left out.

    Examples:
        >>> config_differences({"env": {"n_agents": 2}, "threads": 1}, {"env": {"n_agents": 3}, "threads": 4})
        ['env.n_agents']
    """
    flat_a = {k: v for k, v in _flatten(_without_default_options(a)).items() if k not in ignore}
    flat_b = {k: v for k, v in _flatten(_without_default_options(b)).items() if k not in ignore}
    return sorted(k for k in set(flat_a) | set(flat_b) if flat_a.get(k, _MISSING) != flat_b.get(k, _MISSING))


_MISSING = "<missing>"


def _without_default_options(d: dict[str, Any]) -> dict[str, Any]:
    """``d`` without the env options set to their env's defaults: the same run as leaving them out.

    (A preset that names a default it used to leave implicit, e.g. the robot room's
    ``options.physics: fast``, must not make its older runs another configuration.)
    """
    env = d.get("env")
    if not isinstance(env, dict) or not isinstance(env.get("options"), dict) or not env["options"]:
        return d
    from pimbot_rl.envs.registry import option_defaults

    try:
        defaults = option_defaults(env.get("kind"))
    except (ValueError, ImportError):  # an unknown kind, or one whose package is missing: as written
        return d
    options = {k: v for k, v in env["options"].items() if k not in defaults or defaults[k] != v}
    return {**d, "env": {**env, "options": options}}


def _flatten(d: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    """Nested dicts to dotted names; other values (lists included) are kept as they are."""
    out: dict[str, Any] = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flatten(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def _build(cls, data: dict[str, Any], prefix: str, **fixed):
    if not isinstance(data, dict):
        raise ConfigError(f"{prefix or 'config'}: expected a mapping, got {data!r}")
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - names)
    if unknown:
        where = f"{prefix}." if prefix else ""
        raise ConfigError(
            f"unknown config field(s) {', '.join(where + u for u in unknown)}; "
            f"accepted: {', '.join(sorted(names))}"
        )
    kwargs = {k: v for k, v in data.items() if k not in fixed}
    return cls(**kwargs, **fixed)


def _choice(name: str, value: Any, choices: tuple[str, ...]) -> None:
    if value not in choices:
        raise ConfigError(f"{name}: must be one of {', '.join(choices)}; got {value!r}")


def _bool(name: str, value: Any) -> None:
    if not isinstance(value, bool):
        raise ConfigError(f"{name}: expected true or false, got {value!r}")


def _device(name: str, value: Any) -> None:
    if not isinstance(value, str) or not value:
        raise ConfigError(f"{name}: expected a torch device string such as 'cpu' or 'cuda:0', got {value!r}")
    import torch

    try:
        dev = torch.device(value)
    except (RuntimeError, ValueError):
        raise ConfigError(
            f"{name}: not a torch device: {value!r} (accepted: 'cpu', 'cuda', 'cuda:N', 'mps')"
        ) from None
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ConfigError(f"{name}: {value!r} was asked for but CUDA is not available here; use device=cpu")
    if dev.type == "cuda" and dev.index is not None and dev.index >= torch.cuda.device_count():
        raise ConfigError(
            f"{name}: {value!r} does not exist (this machine has {torch.cuda.device_count()} CUDA devices)"
        )
    if dev.type == "mps" and not torch.backends.mps.is_available():
        raise ConfigError(f"{name}: 'mps' was asked for but is not available here; use device=cpu")


def _int(name: str, value: Any, minimum: int) -> None:
    if isinstance(value, bool) or not isinstance(value, int):
        raise ConfigError(f"{name}: expected an integer, got {value!r} ({type(value).__name__})")
    if value < minimum:
        raise ConfigError(f"{name}: must be >= {minimum}, got {value}")


def _number(name: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ConfigError(f"{name}: expected a finite number, got {value!r}")
    return float(value)


def _positive(name: str, value: Any) -> None:
    if _number(name, value) <= 0:
        raise ConfigError(f"{name}: must be > 0, got {value}")


def _nonneg(name: str, value: Any) -> None:
    if _number(name, value) < 0:
        raise ConfigError(f"{name}: must be >= 0, got {value}")


def _unit(name: str, value: Any) -> None:
    v = _number(name, value)
    if not 0.0 <= v <= 1.0:
        raise ConfigError(f"{name}: must be in [0, 1], got {value}")
