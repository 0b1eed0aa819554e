"""The NaN/inf checks of a training run, and the one message they raise.

A non-finite loss, parameter, optimiser moment or evaluation metric stops the run with a
:class:`~pimbot_rl.trainers.errors.NonFiniteError` that says what went wrong, at which episode,
for which seeds, and which checkpoint is kept. A NaN policy still samples (always action 0),
so without these checks its evaluation rows would look plausible.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import torch

from pimbot_rl import keys
from pimbot_rl.trainers.errors import NonFiniteError

if TYPE_CHECKING:
    from pimbot_rl.trainers.trainer import Trainer

#: what a training rollout recorded that is checked for NaN/inf (name in messages, key)
_ROLLOUT_KEYS = (("rewards", ("next", *keys.REWARD)), ("incentives", keys.INCENTIVE))


def nonfinite_error(
    trainer: Trainer, what: str, bad_seeds: list[int], *, then: str, where: str = "", detail: str = ""
) -> NonFiniteError:
    """``non-finite <what> at episode <e><where> for seeds [...]<detail>; <then><the kept checkpoint>``."""
    seeds = (
        f"for seeds {bad_seeds} (of {trainer.seeds})" if bad_seeds else f"for some of seeds {trainer.seeds}"
    )
    return NonFiniteError(
        f"non-finite {what} at episode {trainer.episode}{where} {seeds}{detail}; {then}{kept_checkpoint(trainer)}"
    )


def kept_checkpoint(trainer: Trainer) -> str:
    """The end of a non-finite error message: which checkpoint, if any, is kept."""
    if trainer.last_checkpoint_episode is None:
        return "no checkpoint was written yet"
    return f"the last good checkpoint (episode {trainer.last_checkpoint_episode}) is kept"


def check_losses(trainer: Trainer, losses: dict[str, torch.Tensor]) -> None:
    """Raise if a loss of the last iteration is NaN/inf (naming the rollout's non-finite parts)."""
    bad = nonfinite_losses(losses)
    if bad:
        iteration = trainer.episode // trainer.cfg.episodes_per_iter
        raise nonfinite_error(
            trainer,
            ", ".join(bad),
            nonfinite_seeds(trainer),
            where=f" (iteration {iteration})",
            detail=_rollout_report(trainer),
            then="training stopped, ",
        )


def check_state(trainer: Trainer, then: str) -> None:
    """Raise if a parameter or an optimiser moment is NaN/inf; ``then`` says what happens next."""
    bad = nonfinite_state(trainer)
    if bad:
        raise nonfinite_error(trainer, ", ".join(bad), nonfinite_seeds(trainer), then=then)


def check_metrics(trainer: Trainer, metrics: dict[str, torch.Tensor]) -> None:
    """Raise if an evaluation metric (``{column: [S]}``) is NaN/inf."""
    bad_cols = [k for k, v in metrics.items() if not bool(torch.isfinite(v).all())]
    if bad_cols:
        bad = torch.zeros(trainer.n_seeds, dtype=torch.bool)
        for k in bad_cols:
            bad |= ~torch.isfinite(metrics[k]).reshape(trainer.n_seeds).cpu()
        seeds = [s for s, b in zip(trainer.seeds, bad.tolist()) if b]
        cols = f"{', '.join(bad_cols[:6])}{', ...' if len(bad_cols) > 6 else ''}"
        raise nonfinite_error(trainer, f"evaluation metrics ({cols})", seeds, then="")


def nonfinite_losses(losses: dict[str, torch.Tensor]) -> list[str]:
    """Names of the losses that are NaN/inf (one fused check in the common all-finite case)."""
    stacked = torch.stack([v.reshape(()) for v in losses.values()])
    if bool(torch.isfinite(stacked).all()):
        return []
    return [k for k, v in losses.items() if not bool(torch.isfinite(v).all())]


def nonfinite_state(trainer: Trainer) -> list[str]:
    """Which of the parameters and optimiser states are NaN/inf (``["policy parameters", ...]``)."""
    bad = []
    for name, net in trainer.learner.networks():
        if net is not None and not all(bool(torch.isfinite(p).all()) for p in net.parameter_list()):
            bad.append(f"{name} parameters")
    for name, opt in _optimizers(trainer):
        if not all(
            bool(torch.isfinite(v).all())
            for st in opt.state.values()
            for v in st.values()
            if isinstance(v, torch.Tensor)
        ):
            bad.append(f"{name} state")
    return bad


def nonfinite_seeds(trainer: Trainer) -> list[int]:
    """The seeds whose parameters, optimiser state or last rollout hold a NaN/inf."""
    n = trainer.n_seeds
    bad = torch.zeros(n, dtype=torch.bool)
    for t in _tensors_by_seed(trainer):
        bad |= ~torch.isfinite(t).reshape(n, -1).all(-1).cpu()
    for _, v in _rollout_values(trainer):
        bad |= ~torch.isfinite(v).reshape(n, -1).all(-1).cpu()
    return [s for s, b in zip(trainer.seeds, bad.tolist()) if b]


def _rollout_report(trainer: Trainer) -> str:
    """Which recorded quantities of the last training rollout are non-finite, and where."""
    parts = []
    for name, v in _rollout_values(trainer):
        per_seed = ~torch.isfinite(v).reshape(trainer.n_seeds, -1).all(-1).cpu()
        seeds = [s for s, b in zip(trainer.seeds, per_seed.tolist()) if b]
        if seeds:
            parts.append(f"{name} of seeds {seeds}")
    return f"; non-finite in the rollout: {', '.join(parts)}" if parts else ""


def _rollout_values(trainer: Trainer) -> list[tuple[str, torch.Tensor]]:
    td = trainer.last_rollout
    if td is None:
        return []
    values = [(name, td.get(key, None)) for name, key in _ROLLOUT_KEYS]
    return [(name, v) for name, v in values if v is not None and v.is_floating_point()]


def _optimizers(trainer: Trainer) -> list[tuple[str, torch.optim.Optimizer]]:
    return trainer.learner.optimizers()


def _tensors_by_seed(trainer: Trainer) -> list[torch.Tensor]:
    """Parameters and Adam moments, each with the seed dim first."""
    out = [p.detach() for p in trainer.learner.parameters()]
    for _, opt in _optimizers(trainer):
        for st in opt.state.values():
            out += [v for k, v in st.items() if k != "step" and isinstance(v, torch.Tensor)]
    return [t for t in out if t.dim() >= 1 and t.shape[0] == trainer.n_seeds]
