"""Convergence of a run, exactly as docs/SCIENCE.md §5.4 defines it: one function for the report and the tests.

"Convergence episode" of a run: the first evaluation episode at which the mean of the
collective extrinsic evaluation return over the last ``window`` evaluations (that one and the
``window - 1`` before it) is at least ``threshold`` × the global optimum. A run that never gets
there has not converged (``None``).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pandas as pd

from pimbot_rl.envs.games import Game, game_of

WINDOW = 5
THRESHOLD = 0.9


def has_convergence(game: Game) -> bool:
    """Whether convergence applies to ``game``: it is defined on an episode's collective return.

    A per-round game (the IPD) reports per-round rewards whose optimum is no target to reach
    90 % of, so it has no convergence episode.

    Examples:
        >>> has_convergence(game_of("escape_room")), has_convergence(game_of("ipd"))
        (True, False)
    """
    return not game.per_round


def convergence_episode(
    episodes: Sequence[float],
    returns: Sequence[float],
    optimum: float,
    window: int = WINDOW,
    threshold: float = THRESHOLD,
) -> float | None:
    """First evaluation episode whose trailing ``window``-mean return is ``>= threshold·optimum``.

    Evaluations are taken in episode order. Rows with a NaN return are dropped first (an
    evaluation that could not be computed is not evidence either way); the window always
    spans ``window`` real evaluations, so the first ``window - 1`` evaluations can never
    qualify. ``optimum`` must be positive (Escape Room); the IPD has no such criterion.

    Examples:
        >>> convergence_episode([100, 200, 300, 400, 500, 600], [9, 9, 9, 9, 9, 9], optimum=9)
        500
        >>> convergence_episode([100, 200, 300], [9, 9, 9], optimum=9) is None
        True
    """
    if not optimum > 0:
        raise ValueError(f"convergence needs a positive optimum, got {optimum}")
    if window < 1:
        raise ValueError(f"window must be >= 1, got {window}")
    ep = np.asarray(episodes, dtype=float)
    ret = np.asarray(returns, dtype=float)
    if ep.shape != ret.shape:
        raise ValueError(f"episodes and returns differ in length: {ep.shape} vs {ret.shape}")
    keep = ~np.isnan(ret) & ~np.isnan(ep)
    ep, ret = ep[keep], ret[keep]
    order = np.argsort(ep, kind="stable")
    ep, ret = ep[order], ret[order]
    if len(ret) < window:
        return None
    trailing = np.convolve(ret, np.ones(window) / window, mode="valid")  # trailing[k] ends at k+window-1
    hits = np.nonzero(trailing >= threshold * optimum - 1e-9)[0]
    if len(hits) == 0:
        return None
    value = ep[hits[0] + window - 1]
    return int(value) if float(value).is_integer() else float(value)


def convergence_by_seed(df: pd.DataFrame, optimum: float, **kw) -> dict[int, float | None]:
    """``{seed: convergence episode}`` for a long-format eval table of one run/condition."""
    out: dict[int, float | None] = {}
    for seed, g in df.groupby("seed"):
        out[int(seed)] = convergence_episode(
            g["episode"].to_numpy(), g["collective_return"].to_numpy(), optimum, **kw
        )
    return out


def summarize_convergence(values: Sequence[float | None]) -> dict[str, float]:
    """Median and IQR over the seeds that converged, and how many did.

    Examples:
        >>> s = summarize_convergence([1000, 2000, None, 3000])
        >>> s["median"], s["n_converged"], s["n_seeds"]
        (2000.0, 3, 4)
    """
    conv = np.array([v for v in values if v is not None], dtype=float)
    n = len(values)
    if len(conv) == 0:
        return {"median": math.nan, "q25": math.nan, "q75": math.nan, "n_converged": 0, "n_seeds": n}
    return {
        "median": float(np.median(conv)),
        "q25": float(np.percentile(conv, 25)),
        "q75": float(np.percentile(conv, 75)),
        "n_converged": len(conv),
        "n_seeds": n,
    }


def summarize_run(run_dir: str | Path) -> str:
    """A few human-readable lines on a finished run (used by ``quickstart``)."""
    import yaml

    run_dir = Path(run_dir)
    cfg = yaml.safe_load((run_dir / "config.yaml").read_text())
    df = pd.read_csv(run_dir / "eval.csv")
    env = cfg["env"]
    game = game_of(env["kind"])
    if not has_convergence(game):
        last = df[df.episode == df.episode.max()]
        return f"IPD: final mean cooperation {last.filter(regex=r'^coop_[0-9]+$').mean().mean():.2f}"
    opt = game.optimum(env["n_agents"], env["min_at_lever"])
    conv = convergence_by_seed(df, opt)
    s = summarize_convergence(list(conv.values()))
    last = df[df.episode == df.episode.max()]
    when = (
        "none converged"
        if s["n_converged"] == 0
        else f"median episode {s['median']:.0f} (IQR {s['q25']:.0f}-{s['q75']:.0f})"
    )
    return (
        f"convergence (trailing mean of 5 evals >= 90% of optimum {opt:g}): "
        f"{s['n_converged']}/{s['n_seeds']} seeds, {when}; final success median {last.success_rate.median():.2f}"
    )
