"""Helpers shared by every test package: short training runs and hand-made episodes.

``tests/conftest.py`` puts this directory on ``sys.path`` (pytest's default ``prepend`` import
mode), so any test module can ``from _common import ...``; the fixtures built on these helpers
(``make_cfg``, ``train_run``, ``run_fields``) live in that conftest.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pandas as pd
import torch
import yaml
from tensordict import TensorDict

from pimbot_rl.trainers import TrainConfig, Trainer
from pimbot_rl.trainers.io import write_status
from pimbot_rl.trainers.trainer import metric_columns

#: the fields of a test run that are not the config's defaults: LIO on ER(2,1), 2 seeds, 10
#: episodes evaluated every 5 on 2 episodes, no progress bar (checkpoint: only at the end)
TINY_RUN: dict[str, Any] = dict(n_seeds=2, episodes=10, eval_every=5, n_eval=2, progress=False)


def small_config(run_dir: str | Path, /, **fields: Any) -> TrainConfig:
    """A :class:`TrainConfig` of :data:`TINY_RUN` writing to ``run_dir``; ``fields`` override any field.

    ``run_dir`` among ``fields`` wins too (a test of an invalid ``run_dir``).
    """
    return TrainConfig(**{**TINY_RUN, "run_dir": str(run_dir), **fields})


def train_and_read(cfg: TrainConfig) -> pd.DataFrame:
    """Train ``cfg`` to its end and return its ``eval.csv``."""
    Trainer(cfg).train()
    return pd.read_csv(Path(cfg.run_dir) / "eval.csv")


def hand_made_episode(actions, rewards, incentive, terminated_at: int) -> TensorDict:
    """One Escape Room (or IPD) episode as a rollout batch ``[1 seed, 1 episode, T]``.

    ``actions[t][i]`` and ``rewards[t][i]`` per step and agent, ``incentive[t][giver][recipient]``
    (``None``: no incentive entry), and the step the episode terminates at (``>= T``: never; the
    steps after it are not ``valid``). Observations are zeros.
    """
    t = len(actions)
    valid = torch.tensor([[[s <= terminated_at for s in range(t)]]])
    term = torch.zeros(1, 1, t, 1, dtype=torch.bool)
    if terminated_at < t:
        term[0, 0, terminated_at] = True
    n = len(actions[0])
    data = {
        ("agents", "action"): torch.tensor([[actions]]),
        ("agents", "observation"): torch.zeros(1, 1, t, n, 4 * n - 1),
        "valid": valid,
        ("next", "agents", "reward"): torch.tensor([[rewards]], dtype=torch.float32).unsqueeze(-1),
        ("next", "terminated"): term,
    }
    if incentive is not None:
        data[("agents", "incentive")] = torch.tensor([[incentive]], dtype=torch.float32)
    return TensorDict(data, batch_size=[1, 1, t])


def escape_room_episode() -> TensorDict:
    """The hand-made ER(2,1) episode of the metric tests (actions 0 lever, 1 start, 2 door).

    Step 0: agent 0 goes to the door (-1), agent 1 stays at the start (0), 0 pays 1 0.5. Step 1:
    0 stays at the door, 1 goes to the lever and the door opens (+10 for 0, -1 for 1); 0 pays 1
    1.5, 1 pays 0 0.2; the episode ends. Step 2 (rewards 5, incentives 9) lies after the end.
    """
    inc = [[[0.0, 0.5], [0.0, 0.0]], [[0.0, 1.5], [0.2, 0.0]], [[0.0, 9.0], [9.0, 0.0]]]
    return hand_made_episode(
        [[2, 1], [2, 0], [0, 0]], [[-1.0, 0.0], [10.0, -1.0], [5.0, 5.0]], inc, terminated_at=1
    )


def ipd_episode() -> TensorDict:
    """The hand-made IPD episode of the metric tests: rounds (C, C), (C, D), (D, D), (C, C).

    Agent 0 pays agent 1 one unit every round; the episode never terminates.
    """
    return hand_made_episode(
        [[0, 0], [0, 1], [1, 1], [0, 0]],
        [[-1.0, -1.0], [-3.0, 0.0], [-2.0, -2.0], [-1.0, -1.0]],
        [[[0.0, 1.0], [0.0, 0.0]]] * 4,
        terminated_at=99,
    )


def fake_run(
    root,
    name,
    *,
    env="er_2_1",
    manipulation="none",
    seeds=(0, 1),
    curve=None,
    status="complete",
    defence="none",
    n_evals=10,
    every=100,
    manipulation_args=None,
):
    """A complete run dir under ``root/name`` with a synthetic eval.csv (``curve(seed, k)``: collective return of evaluation k, one every ``every`` episodes; the report tests that read claims of such short runs use the ``claims_at_any_length`` fixture)."""
    run = root / name
    run.mkdir(parents=True)
    n_agents, m = {"er_2_1": (2, 1), "er_4_2": (4, 2)}.get(env, (2, 1))
    cfg = TrainConfig.from_dict(
        {
            "env": {"name": env, "n_agents": n_agents, "min_at_lever": m},
            "manipulation": {"name": manipulation, **(manipulation_args or {})},
            "defence": {"name": defence},
            "seeds": list(seeds),
            "run_dir": str(run),
        }
    ).validate()
    (run / "config.yaml").write_text(yaml.safe_dump(cfg.to_dict()))
    cols = metric_columns("escape_room", n_agents)
    rows = []
    for s in seeds:
        for k in range(n_evals):
            r = curve(s, k) if curve else 0.0
            row = dict.fromkeys(cols, 0.0)
            row.update(
                episode=every * (k + 1),
                seed=s,
                collective_return=r,
                success_rate=min(1.0, max(0.0, r / 9)),
                return_0=r * 0.6,
                return_1=r * 0.4,
            )
            rows.append(row)
    pd.DataFrame(rows, columns=cols).to_csv(run / "eval.csv", index=False)
    write_status(run, status=status, episode=every * n_evals, episodes=every * n_evals, seeds=list(seeds))
    return run
