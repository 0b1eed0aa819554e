"""What one machine can run: threads against its cores, memory against the networks, streams against the episodes.

The config's own bounds (:meth:`~pimbot_rl.config.schema.TrainConfig.validate`) do not depend
on the machine; these do, so the trainer checks them where it runs (a sweep's launcher may
run on another machine than its jobs). Each failure is a
:class:`~pimbot_rl.config.schema.ConfigError` that says what to change.
"""

from __future__ import annotations

import itertools
import math
import os
from collections.abc import Sequence

import torch

from pimbot_rl.config.schema import ConfigError

#: the per-seed random streams repeat after this many draws (:mod:`pimbot_rl.rng` hashes a
#: 32-bit draw counter)
STREAM_PERIOD = 2**32

#: a run needs at least this many times the bytes of its parameters (gradients, the lookahead's
#: θ̂ and its graph, Adam's two moments, the checkpoint's copy)
MEMORY_FACTOR = 6


def usable_cores() -> int:
    """The cores this process may run on (its CPU affinity, e.g. a SLURM allocation)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):  # pragma: no cover - not Linux
        return max(1, os.cpu_count() or 1)


def available_memory() -> int | None:
    """Bytes of memory available to a new allocation (``MemAvailable``), ``None`` where unknown."""
    try:
        with open("/proc/meminfo", encoding="ascii") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    return None


def check_threads(threads: int) -> None:
    """Refuse more torch threads than this process has cores."""
    cores = usable_cores()
    if threads > cores:
        raise ConfigError(
            f"threads: {threads} torch threads but this process may use {cores} core(s); more threads "
            f"than cores only slow a run down (threads=1 is fastest for these networks)"
        )


def mlp_parameters(n_in: int, hidden: Sequence[int], n_out: int) -> int:
    """Weights and biases of an MLP ``n_in -> hidden... -> n_out``."""
    sizes = [n_in, *hidden, n_out]
    return sum(a * b + b for a, b in itertools.pairwise(sizes))


def learner_bytes(
    rows: int, n_agents: int, obs_dim: int, n_actions: int, policy_hidden, incentive_hidden, lio: bool
) -> int:
    """The bytes of a learner's float32 parameters: every row's and agent's policy (and incentive) MLP."""
    per_agent = mlp_parameters(obs_dim, policy_hidden, n_actions)
    if lio:
        per_agent += mlp_parameters(obs_dim + (n_agents - 1) * n_actions, incentive_hidden, n_agents)
    return 4 * rows * n_agents * per_agent


def check_memory(held: int, what: str) -> None:
    """Refuse a run whose parameters (``held`` bytes) leave too little memory to train them.

    Checked before the networks are built (a run that cannot fit must not allocate first);
    ``what`` describes the run's size in the message (its seeds and network sizes).
    """
    have = available_memory()
    if have is None:
        return
    if held * MEMORY_FACTOR > have:
        raise ConfigError(
            f"{what}: its parameters take {held / 2**30:.2f} GiB and training needs about "
            f"{MEMORY_FACTOR}x that, but {have / 2**30:.2f} GiB are available; use fewer seeds "
            "(n_seeds) or smaller networks (algorithm.policy_hidden, algorithm.incentive_hidden)"
        )


def check_stream_budget(counter: int, per_call: int, calls_left: int, unit: str) -> None:
    """Refuse a run whose random streams would repeat before it ends.

    ``counter`` draws were made, ``per_call`` per ``unit`` (``"iteration"`` or
    ``"evaluation"``), and ``calls_left`` of those are to come.
    """
    need = counter + per_call * calls_left
    if need >= STREAM_PERIOD:
        hint = (
            "train fewer episodes"
            if unit == "iteration"
            else "evaluate less often (eval_every) or less (n_eval)"
        )
        raise ConfigError(
            f"episodes: this run would draw {need:,} times from its seeds' {unit} streams ({per_call} per "
            f"{unit}), but they repeat after 2**32 draws, and repeated draws are not a new run; {hint}"
        )


def is_out_of_memory(err: BaseException) -> bool:
    """Whether ``err`` is torch (or Python) failing to allocate memory."""
    if isinstance(err, MemoryError):
        return True
    oom = getattr(torch, "OutOfMemoryError", None)
    if oom is not None and isinstance(err, oom):
        return True
    return isinstance(err, RuntimeError) and (
        "can't allocate memory" in str(err) or "out of memory" in str(err).lower()
    )


def out_of_memory_message(err: BaseException, what: str) -> str:
    """The one line for an allocation failure of the run ``what``."""
    text = str(err)
    size = ""
    marker = "you tried to allocate "
    if marker in text:
        try:
            n = int(text.split(marker, 1)[1].split()[0])
            size = f" (an allocation of {n / 2**30:.2f} GiB failed)"
        except (ValueError, IndexError):
            pass
    return (
        f"out of memory{size}: {what} needs more memory than this machine has; use fewer seeds (n_seeds) "
        "or smaller networks (algorithm.policy_hidden, algorithm.incentive_hidden)"
    )


def run_size(cfg) -> str:
    """``n_seeds=10, policy_hidden=[64, 32], incentive_hidden=[64, 16]``: what sizes a run."""
    a = cfg.algorithm
    return (
        f"the run of {len(cfg.seed_list)} seed(s) with algorithm.policy_hidden={list(a.policy_hidden)}, "
        f"incentive_hidden={list(a.incentive_hidden)}"
    )


def iterations_left(episode: int, episodes: int, per_iter: int) -> int:
    """Iterations from ``episode`` to ``episodes`` at ``per_iter`` episodes each."""
    return max(0, math.ceil((episodes - episode) / per_iter))
