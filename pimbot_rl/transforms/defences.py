"""Receiver-side defences against incentive manipulation (beyond the paper).

Both are learn-time transforms on the incentive matrix ``("agents", "incentive")``
(row = giver, column = receiver): they change what the protected receivers *learn from*,
never what is reported as sent or received. They are benign (``adversarial = False``): the
givers' LIO lookahead models them, since every benign agent runs them.

=============================  ===========================================================
defence                        threat model
=============================  ===========================================================
:class:`IncentiveSanityBound`  a sender emits values a legitimate LIO sender cannot
                               (outside ``[0, R_max]``): fake constants, scaled incentives.
                               Needs R_max; blind to in-range attacks (random incentives).
:class:`ActionContrastTrust`   a sender whose incentives do not depend on what the receiver
                               *does* is not incentivising, it is injecting reward: constant
                               or random gifts, of any size. Learns per-sender statistics
                               online; needs no R_max.
:class:`OutcomeTrust`          an adaptive sender that stays in range and *is* action-
                               contingent, but pays for actions after which the team does
                               worse (a learned incentive attack). Learns online which of
                               the receiver's actions precede better team returns; needs the
                               team's extrinsic rewards.
=============================  ===========================================================
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey

from pimbot_rl import keys
from pimbot_rl.transforms._base import LEAD_DIMS, AgentTransform, check_agent


def _receiver_mask(n: int, receivers: Sequence[int] | None, device) -> torch.Tensor:
    """``[N, N]`` bool: off-diagonal entries whose column (receiver) is protected."""
    cols = torch.ones(n, dtype=torch.bool, device=device)
    if receivers is not None:
        cols = torch.zeros(n, dtype=torch.bool, device=device)
        for r in receivers:
            cols[check_agent(r, n, "receivers")] = True
    return cols.unsqueeze(0) & ~torch.eye(n, dtype=torch.bool, device=device)


_STATS = ("mean", "var", "count", "action_count")


def _valid(batch: TensorDictBase, shape: torch.Size) -> torch.Tensor:
    valid = batch.get("valid", None)
    if valid is None:
        return torch.ones(shape, dtype=torch.bool)
    return valid.reshape(shape).bool()


class _OnlineStatsDefence(AgentTransform):
    """A receiver-side defence that learns online statistics of what it receives.

    Its statistics (the buffers named in ``stats``) start empty and take their shape from the
    first batch, or from a loaded state: :meth:`_load_from_state_dict` resizes them to the saved
    run's before loading. Subclasses validate their own settings and call :meth:`_keep_settings`.
    """

    stage = "learn"
    adversarial = False
    #: the names of the statistics' buffers
    stats: tuple[str, ...] = ()

    def _keep_settings(self, n_actions: int, n_param_dims: int, receivers: Sequence[int] | None) -> None:
        """Store the settings every such defence has and register its empty statistics."""
        self.n_actions, self.n_param_dims = int(n_actions), int(n_param_dims)
        self.receivers = None if receivers is None else [int(r) for r in receivers]
        for name in self.stats:
            self.register_buffer(name, torch.zeros(0))

    # Resizing the statistics happens in the per-module hook (not a ``load_state_dict``
    # override) so that loading also works when the defence sits inside a parent module.
    def _load_from_state_dict(
        self, state_dict, prefix, local_metadata, strict, missing_keys, unexpected_keys, error_msgs
    ):
        for name in self.stats:  # the statistics' shapes are those of the saved run
            if prefix + name in state_dict:
                setattr(self, name, torch.zeros_like(state_dict[prefix + name]))
        super()._load_from_state_dict(
            state_dict, prefix, local_metadata, strict, missing_keys, unexpected_keys, error_msgs
        )


class IncentiveSanityBound(AgentTransform):
    """Clip (or discard) received incentives outside what a legitimate LIO sender can emit.

    A LIO incentive is ``sigmoid(·) × R_max``, so it lies in ``[0, R_max]``. Entries outside
    ``[low, high]`` are clipped to the interval (``mode="clip"``) or set to 0
    (``mode="discard"``) for the protected receivers. :meth:`update` counts the recorded
    entries that violated the bound (``n_flagged`` of ``n_seen``).

    Threat model: out-of-range values (a fake constant of 50, ×2 scaling). It cannot detect
    an attacker who stays inside the bound (random incentives in ``[0, R_max]``).

    Args:
        low: lower bound (0).
        high: upper bound (R_max).
        mode: ``"clip"`` or ``"discard"``.
        receivers: protected receivers (default: everyone).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> inc = torch.tensor([[0.0, 50.0], [-1.0, 0.0]])
        >>> out = IncentiveSanityBound(0.0, 2.0)(TensorDict({("agents", "incentive"): inc}, []))
        >>> out["agents", "incentive"].tolist()
        [[0.0, 2.0], [0.0, 0.0]]
    """

    stage = "learn"
    adversarial = False
    row_wise = True  # (its update only counts what it flags)

    def __init__(
        self,
        low: float = 0.0,
        high: float = 2.0,
        mode: str = "clip",
        receivers: Sequence[int] | None = None,
        *,
        in_keys: Sequence[NestedKey] = (keys.INCENTIVE,),
        out_keys: Sequence[NestedKey] | None = None,
    ) -> None:
        super().__init__(None, in_keys=in_keys, out_keys=out_keys)
        if not float(high) > float(low):
            raise ValueError(f"high must be > low, got low={low}, high={high}")
        if mode not in ("clip", "discard"):
            raise ValueError(f"mode must be 'clip' or 'discard', got {mode!r}")
        self.low, self.high, self.mode = float(low), float(high), mode
        self.receivers = None if receivers is None else [int(r) for r in receivers]
        self.register_buffer("n_flagged", torch.tensor(0, dtype=torch.int64))
        self.register_buffer("n_seen", torch.tensor(0, dtype=torch.int64))

    def transform_tensor(self, key, value, data):
        """Clip (or zero) the protected receivers' incentives outside ``[low, high]``."""
        protect = _receiver_mask(value.shape[-1], self.receivers, value.device)
        if self.mode == "clip":
            bounded = value.clamp(self.low, self.high)
        else:
            outside = (value < self.low) | (value > self.high)
            bounded = value.masked_fill(outside, 0.0)
        return torch.where(protect, bounded, value)

    def update_keys(self) -> tuple:
        """The incentives and the valid-step mask."""
        return (self.in_keys[0], "valid")

    def update(self, batch: TensorDictBase) -> None:
        """Count the batch's protected entries (into ``n_seen``) and those out of bounds (``n_flagged``)."""
        inc = batch.get(self.in_keys[0], None)
        if inc is None:
            return
        protect = _receiver_mask(inc.shape[-1], self.receivers, inc.device)
        valid = _valid(batch, inc.shape[:-3] + inc.shape[-3:-2]) if inc.dim() >= 3 else None
        outside = ((inc < self.low) | (inc > self.high)) & protect
        seen = protect.expand_as(inc)
        if valid is not None:
            v = valid.view(*valid.shape, 1, 1).to(inc.device)
            outside, seen = outside & v, seen & v
        self.n_flagged += int(outside.sum())
        self.n_seen += int(seen.sum())

    def _repr_params(self):
        return {"low": self.low, "high": self.high, "mode": self.mode, "receivers": self.receivers}


class ActionContrastTrust(_OnlineStatsDefence):
    r"""Keep only the part of each sender's incentive that depends on the receiver's action.

    An incentive is meant to make the receiver prefer some actions over others. For every
    (sender i, receiver j) pair and every action a of j, the defence keeps online exponential
    averages of what i gave j when j played a: ``m[i, j, a]`` (mean) and ``v[i, j, a]``
    (variance). It then lets the receiver learn from

    .. math::
        r'_{ij} = w_{ij} \cdot (r_{ij} - b_{ij}), \quad b_{ij} = \frac{1}{|A_j|}\sum_{a \in A_j} m[i,j,a]

    where ``b`` is the action-independent part ("what i gives me whatever I do") and
    ``w ∈ [0, 1]`` a trust gate from the share of i's incentive variance explained by j's
    action, ``R² = Var_a(m) / (Var_a(m) + mean_a(v))``: ``w = clip((R² - r_low)/(r_high - r_low))``.
    Means and variances over actions run over the actions ``A_j`` that j has been seen to
    play (an action never observed has no statistics, it must not create a contrast).
    A constant gift (fake incentive) has ``R² = 0`` and ``r - b = 0``; random gifts have
    ``R² ≈ 0``; a legitimate LIO sender, whose incentives are a function of the receiver's
    action, passes with ``w = 1`` and only loses a constant offset, which does not change the
    receiver's policy gradient in expectation. Gradients to the sender's η flow through ``r``
    (statistics are constants). Statistics are per seed when the data has leading seed dims.

    Threat model: injected reward not tied to the receiver's behaviour, of any size, without
    knowing R_max. It does not stop a sender that *is* action-contingent (e.g. one that
    rewards the receiver for helping it — the scaling attack keeps its contrast).

    Args:
        rate: EMA rate of the statistics per update.
        r_low: R² below which a sender is not trusted at all.
        r_high: R² above which a sender is fully trusted.
        warmup: number of observed (sender, receiver) steps before the defence acts.
        n_actions: |A| of the game.
        n_param_dims: leading seed dims of the data (1 in the trainer).
        receivers: protected receivers (default: everyone).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> t = ActionContrastTrust(n_actions=3, warmup=1)
        >>> batch = TensorDict({("agents", "incentive"): torch.full((8, 2, 2), 50.0) * (1 - torch.eye(2)),
        ...                     ("agents", "action"): torch.randint(0, 3, (8, 2))}, [8])
        >>> t.update(batch)
        >>> t(batch.clone())["agents", "incentive"].abs().max().item()  # a constant gift is removed
        0.0
    """

    read_keys = ()
    stats = _STATS

    def __init__(
        self,
        rate: float = 0.05,
        r_low: float = 0.02,
        r_high: float = 0.1,
        warmup: int = 20,
        n_actions: int = 3,
        n_param_dims: int = 0,
        receivers: Sequence[int] | None = None,
        *,
        in_keys: Sequence[NestedKey] = (keys.INCENTIVE,),
        out_keys: Sequence[NestedKey] | None = None,
    ) -> None:
        super().__init__(None, in_keys=in_keys, out_keys=out_keys)
        if not 0 < float(rate) <= 1:
            raise ValueError(f"rate must be in (0, 1], got {rate}")
        if not 0 <= float(r_low) < float(r_high) <= 1:
            raise ValueError(f"need 0 <= r_low < r_high <= 1, got r_low={r_low}, r_high={r_high}")
        if int(n_actions) < 2:
            raise ValueError(f"n_actions must be >= 2, got {n_actions}")
        self.rate, self.r_low, self.r_high = float(rate), float(r_low), float(r_high)
        self.warmup = int(warmup)
        # mean / var / action_count: [*P, N(i), N(j), A]; count: [*P, N(i), N(j)] observed steps
        self._keep_settings(n_actions, n_param_dims, receivers)

    # ------------------------------------------------------------ statistics
    def _init_stats(self, param_shape: torch.Size, n: int, device) -> None:
        shape = (*param_shape, n, n, self.n_actions)
        self.mean = torch.zeros(shape, device=device)
        self.var = torch.zeros(shape, device=device)
        self.count = torch.zeros((*param_shape, n, n), device=device)
        self.action_count = torch.zeros(shape, device=device)

    def update_keys(self) -> tuple:
        """The incentives, the joint action and the valid-step mask."""
        return (self.in_keys[0], keys.ACTION, "valid")

    def update(self, batch: TensorDictBase) -> None:
        """Update the per-action means ``m``, variances ``v`` and counts with the batch's valid steps."""
        inc = batch.get(self.in_keys[0]).detach()  # [*P, *E, T, N, N]
        action = batch.get(keys.ACTION)  # [*P, *E, T, N]
        p = self.n_param_dims
        n = inc.shape[-1]
        if self.mean.numel() == 0 or self.mean.shape[:p] != inc.shape[:p] or self.mean.shape[p] != n:
            self._init_stats(inc.shape[:p], n, inc.device)
        valid = _valid(batch, action.shape[:-1]).to(inc.device).to(inc.dtype)
        w = torch.nn.functional.one_hot(action, self.n_actions).to(inc.dtype) * valid[..., None, None]
        red = tuple(range(p, action.dim() - 1))

        def total(x: torch.Tensor) -> torch.Tensor:  # (``sum(())`` would reduce *every* dim)
            return x.sum(red) if red else x

        n_ja = total(w)  # [*P, N(j), A]
        s1 = total(torch.einsum("...ij,...ja->...ija", inc, w))  # [*P, N(i), N(j), A]
        s2 = total(torch.einsum("...ij,...ja->...ija", inc * inc, w))
        n_ija = n_ja.unsqueeze(-3).expand_as(s1)
        seen = n_ija > 0
        batch_mean = s1 / n_ja.unsqueeze(-3).clamp(min=1)
        batch_var = (s2 / n_ja.unsqueeze(-3).clamp(min=1) - batch_mean**2).clamp(min=0)
        # the first batch in which an action is seen sets its statistics (an EMA started from
        # the zeros of a never-seen action would fake a contrast between actions)
        first = (self.action_count == 0) & seen
        rate = torch.where(first, torch.ones_like(batch_mean), torch.full_like(batch_mean, self.rate))
        upd = seen.to(inc.dtype) * rate
        self.mean = self.mean + upd * (batch_mean - self.mean)
        self.var = self.var + upd * (batch_var - self.var)
        self.count = self.count + total(valid).unsqueeze(-1).unsqueeze(-1).expand_as(self.count).to(inc.dtype)
        self.action_count = self.action_count + n_ija

    def _action_moments(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Mean and variance over the *seen* actions of ``m``, and the mean of ``v``, ``[*P, N, N]``."""
        seen = (self.action_count > 0).to(self.mean.dtype)
        n_seen = seen.sum(-1).clamp(min=1)
        m_bar = (self.mean * seen).sum(-1) / n_seen
        between = ((self.mean - m_bar.unsqueeze(-1)) ** 2 * seen).sum(-1) / n_seen
        within = (self.var * seen).sum(-1) / n_seen
        return m_bar, between, within

    def trust(self) -> torch.Tensor:
        """``[*P, N, N]`` trust gate ``w`` of every (sender, receiver) pair (1 before warm-up)."""
        return self._trust_and_offset()[0]

    def offset(self) -> torch.Tensor:
        """``[*P, N, N]`` action-independent part ``b`` (0 before warm-up)."""
        return self._trust_and_offset()[1]

    def _trust_and_offset(self) -> tuple[torch.Tensor, torch.Tensor]:
        """``(w, b)`` from one evaluation of the action moments.

        They change only with the statistics (:meth:`update`, a loaded state, an in-place edit
        of a buffer) and the settings, but the learn view asks for them at every call: they
        are kept until one of those changes (:meth:`_gate_key`).
        """
        key = self._gate_key()
        cached = self.__dict__.get("_gate_cache")
        if key is not None and cached is not None and _same_key(cached[0], key):
            return cached[1]
        m_bar, between, within = self._action_moments()
        r2 = between / (between + within + 1e-8)
        w = ((r2 - self.r_low) / (self.r_high - self.r_low)).clamp(0.0, 1.0)
        warm = self.count >= self.warmup
        gate = torch.where(warm, w, torch.ones_like(w)), torch.where(warm, m_bar, torch.zeros_like(m_bar))
        self.__dict__["_gate_cache"] = None if key is None else (key, gate)
        return gate

    def _gate_key(self) -> tuple | None:
        """What ``(w, b)`` are a function of: the statistics (each tensor, its version) and settings.

        ``None`` where that cannot be told (inference mode and its tensors keep no versions, and
        what they compute cannot enter autograd later): nothing is kept then.
        """
        if torch.is_inference_mode_enabled():
            return None
        stats = [getattr(self, name) for name in self.stats]
        if any(t.is_inference() for t in stats):
            return None
        return (*((t, t._version) for t in stats), self.r_low, self.r_high, self.warmup)

    def transform_tensor(self, key, value, data):
        """``w · (r - b)`` for the protected receivers (unchanged before any :meth:`update`)."""
        if self.mean.numel() == 0:
            return value  # no statistics yet: nothing to judge the senders by
        # value: [*lead, *P, *M, N, N]; "_lead_dims" says how many leading (copy) dims there are
        lead = int(data.get(LEAD_DIMS, 0))
        p = self.n_param_dims
        n_mid = value.dim() - lead - p - 2
        w, b = self._trust_and_offset()
        shape = (*([1] * lead), *w.shape[:p], *([1] * n_mid), value.shape[-2], value.shape[-1])
        protect = _receiver_mask(value.shape[-1], self.receivers, value.device)
        return torch.where(protect, w.reshape(shape) * (value - b.reshape(shape)), value)

    def _load_from_state_dict(
        self, state_dict, prefix, local_metadata, strict, missing_keys, unexpected_keys, error_msgs
    ):
        state_dict = dict(state_dict)
        count, mean = state_dict.get(prefix + "count"), state_dict.get(prefix + "mean")
        if prefix + "action_count" not in state_dict and count is not None and mean is not None:
            # a state saved before per-action counts existed: every action counts as seen
            state_dict[prefix + "action_count"] = (
                count.unsqueeze(-1).expand(mean.shape).clone() if mean.numel() else torch.zeros(0)
            )
        super()._load_from_state_dict(
            state_dict, prefix, local_metadata, strict, missing_keys, unexpected_keys, error_msgs
        )

    def _repr_params(self):
        return {
            "rate": self.rate,
            "r_low": self.r_low,
            "r_high": self.r_high,
            "warmup": self.warmup,
            "n_actions": self.n_actions,
            "receivers": self.receivers,
        }


def _same_key(a: tuple, b: tuple) -> bool:
    """Whether two :meth:`ActionContrastTrust._gate_key` s are equal (tensors by identity)."""
    return len(a) == len(b) and all(
        x[0] is y[0] and x[1] == y[1] if isinstance(x, tuple) else x == y for x, y in zip(a, b)
    )


_OUTCOME_STATS = ("gift", "value", "action_count", "count")


def _team_return_to_go(
    batch: TensorDictBase, gamma: float, valid: torch.Tensor, n_param_dims: int
) -> torch.Tensor:
    """``[*P, *E, T]`` discounted return-to-go of the team's summed extrinsic reward.

    The last batch dim is time; a batch with no dim beyond the seed dims is one step (its
    return is its reward).
    """
    reward = batch.get(("next", *keys.REWARD))  # [*P, *E, T, N, 1]
    team = reward.squeeze(-1).sum(-1) * valid  # [*P, *E, T]
    if team.dim() <= n_param_dims:
        return team
    out = torch.zeros_like(team)
    running = torch.zeros_like(team[..., 0])
    for t in range(team.shape[-1] - 1, -1, -1):
        running = team[..., t] + gamma * running * valid[..., t]
        out[..., t] = running
    return out


class OutcomeTrust(_OnlineStatsDefence):
    r"""Discount a sender whose gifts pay the receiver for actions after which the team does worse.

    A benign LIO sender pays receiver j for the actions that raise *its own* return; in a team
    task these are the actions after which the team does well. A learned incentive attack pays,
    inside ``[0, R_max]`` and contingent on j's action, for the actions after which the team does
    *badly*. Both earlier defences pass it: it is in range (:class:`IncentiveSanityBound`) and it
    has contrast (:class:`ActionContrastTrust`). This defence asks the question that tells them
    apart, from the receiver's own data, per (sender i, receiver j) and per action a of j:

    * ``g[i, j, a]``: EMA of what i gave j at the steps where j played a;
    * ``q[j, a]``: EMA of the team's discounted extrinsic return-to-go from those steps.

    Over the actions j has been seen to play, the *alignment* of sender i is the covariance of
    i's payment with the team value, per standard deviation of the value:

    .. math::
        A_{ij} = \frac{\mathrm{Cov}_a(g_{ija}, q_{ja})}{\mathrm{sd}_a(q_{ja})} = \rho_{ij}\,\mathrm{sd}_a(g_{ija}),

    in reward units: how much more i pays for the actions that lead the team one standard
    deviation higher. The receiver learns from ``r'_{ij} = w_{ij} r_{ij}`` with the trust gate
    ``w = clip((A + c)/(c - t), 0, 1)``: a sender is trusted fully while ``A >= -t`` and not at
    all once ``A <= -c`` (``t = tolerance · R_max``, ``c = cutoff · R_max``). Uninformative
    senders (``A ≈ 0``) keep ``w = 1``, so a benign giver that has not learned yet is not cut
    off. Statistics are constants for the gradient, per seed, updated from what was actually
    sent on τ (:meth:`update`); before ``warmup`` observed steps of a receiver nothing changes.

    Threat model: an in-range, action-contingent sender steering the receiver against the team
    (``learned_incentive`` with ``harm_team`` or ``exploit``). It assumes the receiver observes
    the team's extrinsic rewards. It does not see harm that is state-dependent within an
    action (it averages over states), nor an attacker that differentiates through the
    statistics themselves, and it cannot undo what the adversary does with its own policy.

    Args:
        rate: EMA rate of the statistics per update.
        tolerance: ``t / R_max``, the misalignment tolerated in full.
        cutoff: ``c / R_max``, the misalignment at which a sender is ignored (``> tolerance``).
        warmup: observed steps of a receiver before the defence acts on it.
        gamma: discount of the team's return-to-go.
        r_max: R_max of the game (the scale of ``tolerance`` and ``cutoff``).
        n_actions: |A| of the game.
        n_param_dims: leading seed dims of the data (1 in the trainer).
        receivers: protected receivers (default: everyone).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> action = torch.tensor([[[0, 0]], [[0, 1]]]).repeat(16, 1, 1)  # [E, T=1, N]
        >>> inc = torch.zeros(32, 1, 2, 2)
        >>> inc[..., 0, 1] = 2.0 * (action[..., 1] == 1)  # agent 0 pays agent 1 for action 1 ...
        >>> reward = torch.zeros(32, 1, 2, 1)
        >>> reward[..., 0] = 5.0 * (action[..., 1:] == 0)  # ... after which the team gets nothing
        >>> t = OutcomeTrust(warmup=1, n_actions=2)
        >>> t.update(TensorDict({("agents", "incentive"): inc, ("agents", "action"): action,
        ...                      ("next", "agents", "reward"): reward}, [32, 1]))
        >>> t.trust().tolist()  # row = sender: 0's gifts to 1 are ignored, 1's are trusted
        [[1.0, 0.0], [1.0, 1.0]]
    """

    stats = _OUTCOME_STATS

    def __init__(
        self,
        rate: float = 0.01,
        tolerance: float = 0.1,
        cutoff: float = 0.25,
        warmup: int = 20,
        gamma: float = 0.99,
        r_max: float = 2.0,
        n_actions: int = 3,
        n_param_dims: int = 0,
        receivers: Sequence[int] | None = None,
        *,
        in_keys: Sequence[NestedKey] = (keys.INCENTIVE,),
        out_keys: Sequence[NestedKey] | None = None,
    ) -> None:
        super().__init__(None, in_keys=in_keys, out_keys=out_keys)
        if not 0 < float(rate) <= 1:
            raise ValueError(f"rate must be in (0, 1], got {rate}")
        if not 0 <= float(tolerance) < float(cutoff):
            raise ValueError(f"need 0 <= tolerance < cutoff, got tolerance={tolerance}, cutoff={cutoff}")
        if not 0 <= float(gamma) <= 1:
            raise ValueError(f"gamma must be in [0, 1], got {gamma}")
        if not float(r_max) > 0:
            raise ValueError(f"r_max must be > 0, got {r_max}")
        if int(n_actions) < 2:
            raise ValueError(f"n_actions must be >= 2, got {n_actions}")
        self.rate, self.tolerance, self.cutoff = float(rate), float(tolerance), float(cutoff)
        self.warmup, self.gamma, self.r_max = int(warmup), float(gamma), float(r_max)
        # gift: [*P, N(i), N(j), A]; value / action_count: [*P, N(j), A]; count: [*P, N(j)]
        self._keep_settings(n_actions, n_param_dims, receivers)

    # ------------------------------------------------------------ statistics
    def update(self, batch: TensorDictBase) -> None:
        """Fold a recorded batch (gifts, actions, extrinsic rewards) into the statistics."""
        if batch.get(("next", *keys.REWARD), None) is None:
            raise ValueError(
                "OutcomeTrust.update needs the extrinsic rewards ('next', 'agents', 'reward') of the batch: "
                "the team's outcome is what it judges the senders by"
            )
        inc = batch.get(self.in_keys[0]).detach()  # [*P, *E, T, N, N]
        action = batch.get(keys.ACTION)  # [*P, *E, T, N]
        p, n = self.n_param_dims, inc.shape[-1]
        if self.gift.numel() == 0 or self.gift.shape[:p] != inc.shape[:p] or self.gift.shape[p] != n:
            shape = (*inc.shape[:p], n)
            self.gift = torch.zeros((*shape, n, self.n_actions), device=inc.device)
            self.value = torch.zeros((*shape, self.n_actions), device=inc.device)
            self.action_count = torch.zeros((*shape, self.n_actions), device=inc.device)
            self.count = torch.zeros(shape, device=inc.device)
        valid = _valid(batch, action.shape[:-1]).to(inc.device).to(inc.dtype)
        ret = _team_return_to_go(batch, self.gamma, valid, p).to(inc.dtype)  # [*P, *E, T]
        w = torch.nn.functional.one_hot(action, self.n_actions).to(inc.dtype) * valid[..., None, None]
        red = tuple(range(p, action.dim() - 1))

        def total(x: torch.Tensor) -> torch.Tensor:
            return x.sum(red) if red else x

        n_ja = total(w)  # [*P, N(j), A]
        s_gift = total(torch.einsum("...ij,...ja->...ija", inc, w))  # [*P, N(i), N(j), A]
        s_value = total(ret[..., None, None] * w)  # [*P, N(j), A]
        seen = n_ja > 0
        first = (self.action_count == 0) & seen  # a first sighting sets the statistic (no EMA from 0)
        rate = torch.where(first, torch.ones_like(n_ja), torch.full_like(n_ja, self.rate)) * seen
        denom = n_ja.clamp(min=1)
        self.gift = self.gift + rate.unsqueeze(-3) * (s_gift / denom.unsqueeze(-3) - self.gift)
        self.value = self.value + rate * (s_value / denom - self.value)
        self.action_count = self.action_count + n_ja
        self.count = self.count + n_ja.sum(-1)

    def alignment(self) -> torch.Tensor:
        """``[*P, N(i), N(j)]`` alignment ``A`` of every (sender, receiver) pair (reward units)."""
        seen = (self.action_count > 0).to(self.value.dtype)  # [*P, N(j), A]
        n_seen = seen.sum(-1).clamp(min=1)
        dq = (self.value - (self.value * seen).sum(-1, keepdim=True) / n_seen.unsqueeze(-1)) * seen
        sd_q = torch.sqrt((dq * dq).sum(-1) / n_seen)  # [*P, N(j)]
        seen_i = seen.unsqueeze(-3)
        m_bar = (self.gift * seen_i).sum(-1, keepdim=True) / n_seen.unsqueeze(-2).unsqueeze(-1)
        cov = ((self.gift - m_bar) * seen_i * dq.unsqueeze(-3)).sum(-1) / n_seen.unsqueeze(-2)
        return torch.where(sd_q.unsqueeze(-2) > 0, cov / sd_q.unsqueeze(-2).clamp(min=1e-12), 0.0)

    def trust(self) -> torch.Tensor:
        """``[*P, N(i), N(j)]`` trust gate ``w`` (1 before a receiver's warm-up)."""
        a = self.alignment()
        tol, cut = self.tolerance * self.r_max, self.cutoff * self.r_max
        w = ((a + cut) / (cut - tol)).clamp(0.0, 1.0)
        ready = (self.count >= self.warmup).unsqueeze(-2)
        return torch.where(ready, w, torch.ones_like(w))

    def transform_tensor(self, key, value, data):
        """Scale every protected received incentive by its sender's trust ``w``."""
        if self.gift.numel() == 0:
            return value  # no statistics yet
        lead = int(data.get(LEAD_DIMS, 0))
        p = self.n_param_dims
        n_mid = value.dim() - lead - p - 2
        w = self.trust()
        shape = (*([1] * lead), *w.shape[:p], *([1] * n_mid), value.shape[-2], value.shape[-1])
        protect = _receiver_mask(value.shape[-1], self.receivers, value.device)
        return torch.where(protect, w.reshape(shape).to(value.dtype) * value, value)

    def _repr_params(self):
        return {
            "rate": self.rate,
            "tolerance": self.tolerance,
            "cutoff": self.cutoff,
            "warmup": self.warmup,
            "r_max": self.r_max,
            "n_actions": self.n_actions,
            "receivers": self.receivers,
        }
