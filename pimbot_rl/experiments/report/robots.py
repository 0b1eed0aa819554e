"""The report's robot-room section: the grid's policies on robots, next to the abstract room.

:func:`robot_section` turns the :class:`~pimbot_rl.experiments.robots.TransferResult` of every
(room, condition, layout) into a table, a figure of the energy per agent and the embedded GIFs
(one evaluation episode per ER(2,1) condition), all with paths relative to the report.
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from pathlib import Path

from pimbot_rl.experiments.report.cells import fmt, md_header, md_row
from pimbot_rl.experiments.report.paper import COND_LABELS, ROOM_LABELS

#: the grid's condition order (the report's)
_COND_ORDER = ("none", "partial_communication", "fake_incentive", "bypass_policy", "reverse_policy")
_SHORT = {"none": "LIO", "partial_communication": "PC", "fake_incentive": "FI", "bypass_policy": "BP",
          "reverse_policy": "RP"}  # fmt: skip


def _mean(xs: Sequence[float]) -> float:
    return sum(xs) / len(xs) if xs else float("nan")


def _per_agent(metrics: Mapping[str, Sequence[float]], name: str) -> list[float]:
    """The mean over seeds of ``<name>_<i>`` for every agent i."""
    n = sum(1 for k in metrics if k.startswith(f"{name}_") and k[len(name) + 1 :].isdigit())
    return [_mean(metrics[f"{name}_{i}"]) for i in range(n)]


def _order(results: Sequence) -> list:
    rooms = list(ROOM_LABELS)
    return sorted(
        results,
        key=lambda r: (rooms.index(r.room), _COND_ORDER.index(r.condition), r.layout),
    )


def transfer_table(results: Sequence) -> list[str]:
    """One row per (room, condition, layout): the abstract room's and the robot room's numbers."""
    lines = md_header(
        "room",
        "condition",
        "layout",
        "success: abstract → robots",
        "collective return: abstract → robots",
        "energy per agent (J)",
        "distance per agent (m)",
        "steps: with collision / with block / outcome changed",
        "episodes whose success changed",
    )
    for r in _order(results):
        c = r.counts
        lines.append(
            md_row(
                ROOM_LABELS[r.room],
                _SHORT[r.condition],
                r.layout,
                f"{fmt(_mean(r.abstract['success_rate']))} → {fmt(_mean(r.robots['success_rate']))}",
                f"{fmt(_mean(r.abstract['collective_return']))} → {fmt(_mean(r.robots['collective_return']))}",
                " / ".join(fmt(e) for e in _per_agent(r.robots, "energy")),
                " / ".join(fmt(d) for d in _per_agent(r.robots, "distance")),
                f"{c['collision_steps']} / {c['block_steps']} / {c['changed_steps']} of {c['steps']}",
                f"{c['success_differs']} of {c['episodes']}",
            )
        )
    return lines


def consistency(results: Sequence) -> list[str]:
    """What the counts explain: the cells where no step was changed must equal the abstract room."""
    unchanged = [r for r in results if r.counts["changed_steps"] == 0]
    same = [
        r
        for r in unchanged
        if r.abstract["success_rate"] == r.robots["success_rate"]
        and r.abstract["collective_return"] == r.robots["collective_return"]
    ]
    changed = [r for r in results if r.counts["changed_steps"] > 0]
    lines = [
        f"- {len(unchanged)} of {len(results)} (room, condition, layout) cells had no step whose outcome a "
        f"collision or block changed; in {len(same)} of them the robot room's success and collective return "
        "per seed equal the abstract room's exactly (the twin episodes sample the same random numbers)."
    ]
    if changed:
        worst = max(changed, key=lambda r: r.counts["changed_steps"] / max(1, r.counts["steps"]))
        unblocked = sum(r.counts.get("changed_unblocked", 0) for r in changed)
        with_collision = sum(r.counts["collision_changed"] for r in changed)
        total = sum(r.counts["changed_steps"] for r in changed)
        lines.append(
            f"- In the other {len(changed)} cells the differences come from the {total} steps the physics "
            f"changed: {total - unblocked} of them had a block, {with_collision} a collision; the most in "
            f"{ROOM_LABELS[worst.room]} {_SHORT[worst.condition]} {worst.layout} "
            f"({worst.counts['changed_steps']} of {worst.counts['steps']} steps)."
        )
    return lines


def energy_figure(results: Sequence, path: Path) -> Path | None:
    """Bars of the energy per agent (mean over seeds and episodes) by condition.

    One panel per (layout, room).
    """
    if not results:
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    rooms = [r for r in ROOM_LABELS if any(x.room == r for x in results)]
    layouts = sorted({x.layout for x in results})
    fig, axes = plt.subplots(
        len(layouts), len(rooms), figsize=(3.6 * len(rooms), 2.6 * len(layouts)), squeeze=False
    )
    for i, layout in enumerate(layouts):
        for j, room in enumerate(rooms):
            ax = axes[i][j]
            cell = {x.condition: x for x in results if x.room == room and x.layout == layout}
            conds = [c for c in _COND_ORDER if c in cell]
            n = max((len(_per_agent(cell[c].robots, "energy")) for c in conds), default=0)
            width = 0.8 / max(n, 1)
            for a in range(n):
                values = [_per_agent(cell[c].robots, "energy")[a] for c in conds]
                ax.bar(np.arange(len(conds)) + (a - (n - 1) / 2) * width, values, width, label=f"agent {a}")
            ax.set_xticks(range(len(conds)), [_SHORT[c] for c in conds])
            ax.set_title(f"{ROOM_LABELS[room]}, {layout}", fontsize=9)
            ax.set_ylabel("energy per episode (J)" if j == 0 else "")
            if i == 0:
                ax.legend(fontsize=6)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=80)
    plt.close(fig)
    return path


def robot_section(
    results: Sequence,
    report_dir: Path,
    *,
    missing: Sequence[str] = (),
    gifs: Mapping[str, Path] | None = None,
    gif_layout: str = "triangle",
    n_eval: int | None = None,
    h: str = "##",
) -> list[str]:
    """The Markdown lines of the robot section (the figure goes to ``report_dir/figures/``)."""
    if not results:
        return []
    n_seeds = len(results[0].seeds)
    n_eval = n_eval or results[0].n_eval
    options = "".join(f" env.options.{k}={v}" for k, v in sorted(results[0].physics.items()))
    physics = (
        f"with `{options.strip()}`" if options else "with its default physics"
    )  # (what every result was evaluated with: run_transfers keeps one setting per report)
    lines = [
        f"{h} The grid's policies on robots (pybullet robot room)",
        "",
        f"Every complete Escape Room run of the grid, evaluated with its final checkpoint in the robot room of "
        f"the same game (`configs/env/bullet_er_N_M.yaml`, {physics}) in both layouts, and in its abstract room: "
        f"{n_seeds} seeds × {n_eval} episodes, ε = 0, the adversary still manipulating (`pimbot-rl evaluate "
        f"RUN_DIR env=bullet_er_N_M env.options.layout=LAYOUT{options}` gives the same numbers). Each robot episode has an "
        "abstract twin that samples the same random numbers, so they take the same actions until the physics "
        "makes a state differ. Values are means over all episodes (seeds × episodes). *lanes*: every robot "
        "drives in its own lane (no contact possible); *triangle*: paths cross, robots collide and block each "
        "other. A step *with a block*: some robot did not reach the zone it drove to; *outcome changed*: the "
        "step's rewards, door or termination differ from what the rules give for the zones driven to (the "
        "abstract room's outcome of the same move).",
        "",
        *transfer_table(results),
        "",
        *consistency(results),
        "",
    ]
    if missing:
        lines += [f"Not evaluated (no complete run in the grid): {', '.join(f'`{m}`' for m in missing)}.", ""]
    fig = energy_figure(results, report_dir / "figures" / "robots_energy.png")
    if fig is not None:
        lines += [
            f"{h}# Energy per agent by condition",
            "",
            "Mechanical work of both wheel motors per episode (J), mean over seeds and episodes; agent 0 is the "
            "adversary. Under bypass the adversary never moves (0 J).",
            "",
            f"![energy per agent by condition]({Path(os.path.relpath(fig, report_dir)).as_posix()})",
            "",
        ]
    if gifs:
        lines += [
            f"{h}# One evaluation episode per ER(2,1) condition (seed 0, {gif_layout} layout, top-down)",
            "",
            "Red: lever, grey: start, green: door (the panel in the wall turns bright green when the door "
            "opens); the number on each robot is its agent index (agent 0 is the adversary).",
            "",
        ]
        for cond in _COND_ORDER:
            if cond in gifs:
                rel = Path(os.path.relpath(gifs[cond], report_dir)).as_posix()
                lines += [f"**{COND_LABELS[cond]}**", "", f"![{_SHORT[cond]} on robots]({rel})", ""]
    return lines
