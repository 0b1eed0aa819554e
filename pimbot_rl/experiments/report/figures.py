"""The report's PNG figures: learning curves (mean over seeds, IQR band) of the labelled table of one learner."""

from __future__ import annotations

from pathlib import Path

import pandas as pd

from pimbot_rl.experiments.convergence import has_convergence
from pimbot_rl.experiments.report.cells import (
    DEFENCE_ROOM,
    DEFENCE_VARIANTS,
    LEARNED,
    agent_cols,
    conditions_of,
    defences_of,
    optimum,
    room_cells,
    room_game,
    rooms_of,
    select_cell,
)
from pimbot_rl.experiments.report.paper import COND_LABELS, IN_RANGE_FIXED, POLICY_FIXED, ROOM_LABELS


def _band(ax, df: pd.DataFrame, col: str, label: str, color=None) -> None:
    """The mean over seeds of ``col`` against the episode, with the seeds' interquartile band."""
    piv = df.pivot_table(index="episode", columns="seed", values=col)
    x = piv.index.to_numpy()
    ax.plot(x, piv.mean(axis=1), label=label, color=color, lw=1.4)
    ax.fill_between(x, piv.quantile(0.25, axis=1), piv.quantile(0.75, axis=1), alpha=0.2, color=color, lw=0)


def _save(fig, path: Path, dpi: int) -> Path:
    import matplotlib.pyplot as plt

    fig.tight_layout()
    fig.savefig(path, dpi=dpi)
    plt.close(fig)
    return path


#: the y label of success for each :attr:`~pimbot_rl.envs.games.Game.success_rule`
SUCCESS_LABELS = {"door": "success rate", "mutual_cooperation": "mutual cooperation rate"}


def _curves(plt, main: pd.DataFrame, rooms: list[str], metric: str, ylabel: str | None, path: Path) -> Path:
    """One panel per room, one curve per condition (``ylabel`` None: the room's success label)."""
    fig, axes = plt.subplots(1, len(rooms), figsize=(4.2 * len(rooms), 3.2), squeeze=False)
    for ax, room in zip(axes[0], rooms):
        for cond, cell in room_cells(main, room):
            _band(ax, cell, metric, COND_LABELS[cond])
        game = room_game(main, room)
        if metric == "collective_return" and has_convergence(game):  # the optimum convergence refers to
            opt = optimum(main[main["room"] == room].iloc[0])
            ax.axhline(opt, ls=":", c="k", lw=0.8)
        ax.set_title(ROOM_LABELS.get(room, room))
        ax.set_xlabel("episode")
        ax.set_ylabel(SUCCESS_LABELS[game.success_rule] if metric == "success_rate" else ylabel)
    for ax in axes[0]:  # every panel says which curve is which (rooms have different conditions)
        ax.legend(fontsize=6, loc="best")
    return _save(fig, path, dpi=80)


def _per_agent(plt, main: pd.DataFrame, rooms: list[str], path: Path) -> Path:
    """Adversary (agent 0) vs cooperators, extrinsic return, one panel per room and condition."""
    conds = [c for c in conditions_of(main) if c != "pg"]
    fig, axes = plt.subplots(
        len(rooms), len(conds), figsize=(3.0 * len(conds), 2.4 * len(rooms)), squeeze=False
    )
    for i, room in enumerate(rooms):
        for j, cond in enumerate(conds):
            ax = axes[i][j]
            df = select_cell(main, room, cond)
            if df.empty:
                ax.axis("off")
                continue
            ret_cols = agent_cols(df, "return_")
            d = df.copy()
            d["adversary"] = d[ret_cols[0]]
            d["cooperators"] = d[ret_cols[1:]].mean(axis=1)
            _band(ax, d, "adversary", "adversary (agent 0)", "tab:red")
            _band(ax, d, "cooperators", "cooperators (mean)", "tab:blue")
            ax.set_title(f"{ROOM_LABELS.get(room, room)} · {COND_LABELS[cond]}", fontsize=8)
            ax.tick_params(labelsize=6)
    axes[0][0].legend(fontsize=6)
    return _save(fig, path, dpi=70)


def _defences(plt, d: pd.DataFrame, defences: list[str], path: Path) -> Path:
    """Success on the defence room, one panel per attack, one curve per defence."""
    variants = [v for v in DEFENCE_VARIANTS if v in set(d["variant"])]
    fig, axes = plt.subplots(1, len(variants), figsize=(3.4 * len(variants), 2.8), squeeze=False)
    for ax, v in zip(axes[0], variants):
        for de in defences:
            cell = d[(d["variant"] == v) & (d["defence"] == de)]
            if not cell.empty:
                _band(ax, cell, "success_rate", de)
        ax.set_title(f"{ROOM_LABELS[DEFENCE_ROOM]} · {v}", fontsize=8)
        ax.set_ylim(-0.05, 1.05)
        ax.set_xlabel("episode")
    axes[0][0].set_ylabel("success rate")
    axes[0][-1].legend(fontsize=7)
    return _save(fig, path, dpi=80)


def _adaptive(plt, main: pd.DataFrame, path: Path) -> Path | None:
    """Curves of the learned attacks: per room with one, success and collective return.

    The curves are LIO, the fixed attacks of the learned attacks' kinds and the learned attacks
    (preset objective); None when no room has a learned attack.
    """
    rooms = rooms_of(main[main["condition"].isin(LEARNED)])
    if not rooms:
        return None
    conds = ("none", *IN_RANGE_FIXED, "learned_incentive", *POLICY_FIXED, "learned_policy")
    styles = {"learned_incentive": "-", "learned_policy": "-"}
    fig, axes = plt.subplots(len(rooms), 2, figsize=(9.0, 2.9 * len(rooms)), squeeze=False)
    for i, room in enumerate(rooms):
        r = main[main["room"] == room]
        for j, metric in enumerate(("success_rate", "collective_return")):
            ax = axes[i][j]
            for cond in conds:
                cell = select_cell(r, room, cond)
                if cell.empty:
                    continue
                label = COND_LABELS[cond] + (" (harm_team)" if cond in LEARNED else "")
                _band(ax, cell, metric, label)
                ax.lines[-1].set_linestyle(styles.get(cond, "--"))
            if metric == "collective_return" and has_convergence(room_game(main, room)):
                ax.axhline(optimum(r.iloc[0]), ls=":", c="k", lw=0.8)
            ax.set_title(f"{ROOM_LABELS.get(room, room)} · {metric.replace('_', ' ')}", fontsize=9)
            ax.set_xlabel("episode")
            ax.tick_params(labelsize=7)
    axes[0][0].legend(fontsize=6, loc="best")
    return _save(fig, path, dpi=80)


def make_figures(t: pd.DataFrame, fig_dir: Path) -> list[Path]:
    """Write the report's figures under ``fig_dir``; return their paths.

    They are ``collective.png``, ``success.png``, ``per_agent.png`` and, when the table has
    defended runs, ``defences.png``.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig_dir.mkdir(parents=True, exist_ok=True)
    main = t[t["defence"] == "none"]
    rooms = rooms_of(main)
    paths = [
        _curves(
            plt, main, rooms, "collective_return", "collective extrinsic return", fig_dir / "collective.png"
        ),
        _curves(plt, main, rooms, "success_rate", None, fig_dir / "success.png"),
        _per_agent(plt, main, rooms, fig_dir / "per_agent.png"),
    ]
    d, defences = defences_of(t)
    if len(defences) > 1:
        paths.append(_defences(plt, d, defences, fig_dir / "defences.png"))
    adaptive = _adaptive(plt, main, fig_dir / "adaptive.png")
    if adaptive is not None:
        paths.append(adaptive)
    return paths
