"""Independent policy gradient (REINFORCE): the PG baseline of LIO and the inner objective of LIO.

:class:`PGLoss` owns everything policy-gradient: reading a rollout, the learn-time transforms,
and the per-agent objective ``J``. :class:`~pimbot_rl.objectives.LIOLoss` specialises it: its
inner step ascends the same ``J`` on a learning reward that adds the incentives received.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule
from tensordict.utils import NestedKey, unravel_key
from torchrl.envs.transforms import Transform
from torchrl.objectives import LossModule

from pimbot_rl import keys
from pimbot_rl.modules import rows as R
from pimbot_rl.modules.interfaces import FunctionalPolicy, find_submodule
from pimbot_rl.objectives import functional as F
from pimbot_rl.objectives.episodes import INCOMPLETE, EpisodeLayout, align_episodes, needs_alignment
from pimbot_rl.transforms.groups import apply_chain


class PGLoss(LossModule):
    """Independent REINFORCE on each agent's extrinsic return (the PG baseline of LIO, docs/SCIENCE.md §3.11).

    Every agent maximises ``J = Σ_t log π(a_t|o_t)·G_t + c_H·H_t`` with ``G_t`` its discounted
    extrinsic reward-to-go; the LIO trainer steps θ with plain SGD of size ``lr_actor``.

    Args:
        actor_network: a module containing a :class:`~pimbot_rl.modules.interfaces.FunctionalPolicy`,
            e.g. a :class:`~pimbot_rl.modules.PolicyNet` or the actor of :func:`~pimbot_rl.modules.make_actor`.

    Keyword Args:
        gamma: discount (0.99).
        entropy_coeff: weight of the entropy bonus: a number, or one per row (a tensor of the
            policy's ``param_shape``, :mod:`pimbot_rl.modules.rows`).
        learn_transforms: learn-time manipulations (reverse policy) applied to what the agents
            learn from (there are no incentives in this baseline).
        incomplete_episodes: on a batch laid out one episode per row (:meth:`episodes`), what to
            do with the steps of episodes the batch cuts off, whose reward-to-go needs steps after
            it: ``"drop"`` them (the default; reported as ``frames_dropped``) or ``"error"``.

    Examples:
        >>> import torch
        >>> from pimbot_rl.envs import EscapeRoomEnv
        >>> from pimbot_rl.modules import PolicyNet, make_actor
        >>> env = EscapeRoomEnv(2, 1, batch_size=(4,))
        >>> pol = PolicyNet(7, 3, 2, epsilon=0.5)
        >>> td = env.rollout(5, make_actor(pol), break_when_any_done=False)
        >>> out = PGLoss(pol)(td)
        >>> g = torch.autograd.grad(out["loss_actor"], pol.parameter_list())
        >>> len(g) == len(pol.parameter_list())
        True
    """

    @dataclass
    class _AcceptedKeys:
        """Keys read by :class:`PGLoss`; change them with :meth:`set_keys`.

        Attributes:
            observation: per-agent observation. Defaults to ``("agents", "observation")``.
            action: executed joint action. Defaults to ``("agents", "action")``.
            reward: extrinsic reward, read under ``"next"``. Defaults to ``("agents", "reward")``.
            done: done flag, read under ``"next"``. Defaults to ``"done"``.
            valid: optional ``[*B, T]`` mask of the real steps of a batch laid out one episode
                per row (what the trainer records). Without it, a batch that holds anything but
                one episode per row from its reset (a collector's: several episodes a row, the
                first begun in the previous batch) is laid out so by
                :func:`~pimbot_rl.objectives.episodes.align_episodes`. Defaults to ``"valid"``.
        """

        observation: NestedKey = keys.OBSERVATION
        action: NestedKey = keys.ACTION
        reward: NestedKey = keys.REWARD
        done: NestedKey = keys.DONE
        valid: NestedKey = "valid"

    default_keys = _AcceptedKeys
    out_keys = ["loss_actor"]

    actor_network: TensorDictModule
    actor_network_params: TensorDictBase
    target_actor_network_params: TensorDictBase

    def __init__(
        self,
        actor_network: torch.nn.Module,
        *,
        gamma: float = 0.99,
        entropy_coeff: R.RowValue = 0.01,
        learn_transforms: Sequence[Transform] = (),
        incomplete_episodes: str = "drop",
    ) -> None:
        if incomplete_episodes not in INCOMPLETE:
            raise ValueError(
                f"incomplete_episodes must be one of {', '.join(INCOMPLETE)}, got {incomplete_episodes!r}"
            )
        super().__init__()
        policy_net: FunctionalPolicy = find_submodule(actor_network, FunctionalPolicy, "actor_network")
        F.check_coefficients(policy_net.param_shape, gamma=gamma, entropy_coeff=entropy_coeff)
        self.policy_net = policy_net
        self.convert_to_functional(actor_network, "actor_network")
        self.gamma = float(gamma)
        self.entropy_coeff = R.row_value(entropy_coeff)
        self.learn_transforms = list(learn_transforms)
        self.n_agents = self.policy_net.n_agents
        self.n_param_dims = len(self.policy_net.param_shape)
        self.incomplete_episodes = incomplete_episodes

    def _forward_value_estimator_keys(self, **kwargs) -> None:  # REINFORCE returns, no value estimator
        pass

    # ------------------------------------------------------------------ data
    def episodes(self, td: TensorDictBase) -> tuple[TensorDictBase, EpisodeLayout | None]:
        """``td`` as the loss reads it, and what was left out of it (``None``: used as it is).

        A batch with ``"valid"``, or one that holds exactly one episode per row from its reset,
        is used as it is; any other (a collector's) is laid out one episode per row by
        :func:`~pimbot_rl.objectives.episodes.align_episodes`: every complete episode is used,
        and the steps of episodes the batch cuts off are left out (``incomplete_episodes=
        "drop"``, counted in the layout and in :meth:`forward`'s ``frames_dropped``) or refused
        (``"error"``).
        """
        k = self.tensor_keys
        if td.get(k.valid, None) is not None or not needs_alignment(td, k.done):
            return td, None
        return align_episodes(td, self.n_param_dims, incomplete=self.incomplete_episodes, done_key=k.done)

    def _read(self, td: TensorDictBase):
        """``(obs, action, reward, valid)`` of a rollout.

        ``reward`` is ``[*B, T, N]`` in the observation dtype, ``valid`` ``[*B, T]`` bool (the
        ``valid`` key, else the first episode).
        """
        k = self.tensor_keys
        obs = td.get(k.observation)
        action = td.get(k.action)
        reward = td.get(unravel_key(("next", k.reward)))
        if reward.dim() == action.dim() + 1:
            reward = reward.squeeze(-1)
        valid = td.get(k.valid, None)
        if valid is None:
            valid = F.valid_mask(td.get(unravel_key(("next", k.done))))
        elif valid.dim() == action.dim():
            valid = valid.squeeze(-1)
        return obs, action, reward.to(obs.dtype), valid.bool()

    def _apply_learn_transforms(
        self, transforms: Sequence[Transform], incentive: torch.Tensor, reward: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
        """Run learn-time transforms on ``[G, *B, T, N, N]`` incentives and ``[G, *B, T, N]`` rewards.

        Returns the transformed ``(incentive, reward, objective scale)``; the scale is ``None``
        (and the inputs come back untouched) when there is no transform.
        """
        if not transforms:
            return incentive, reward, None
        shape = incentive.shape[:-2]
        data = {
            keys.INCENTIVE: incentive,
            keys.REWARD: reward.unsqueeze(-1).expand(*shape, self.n_agents, 1),
            keys.OBJECTIVE_SCALE: torch.ones(
                (*shape, self.n_agents, 1), dtype=reward.dtype, device=reward.device
            ),
            keys.LEAD_DIMS: 1,
        }
        data = apply_chain(transforms, data)
        return data[keys.INCENTIVE], data[keys.REWARD].squeeze(-1), data[keys.OBJECTIVE_SCALE].squeeze(-1)

    # ------------------------------------------------------------- objective
    def _inner_objective(self, params, obs, action, learning_reward, valid, scale, n_param_dims):
        """Per-agent J = Σ_t logπ(a_t)·G_t + c_H·H_t (times the objective scale), ``[*P, N]``.

        ``n_param_dims`` leading dims of ``params`` (and of the data) are parameter batch dims:
        the seeds, plus LIO's giver copies.
        """
        probs = self.policy_net.functional(params, obs, n_param_dims=n_param_dims)
        logp, entropy = F.log_prob_and_entropy(probs, action)
        returns = F.discounted_returns(learning_reward, self.gamma, valid)
        bonus = R.scale_rows(self.entropy_coeff, entropy, n_param_dims - len(self.policy_net.param_shape))
        per_step = (logp * returns + bonus) * valid.unsqueeze(-1)
        if scale is not None:
            per_step = per_step * scale  # reverse policy: the whole objective changes sign
        return F.reduce_episodes(per_step, n_param_dims, 1)

    def objective(self, td: TensorDictBase, params: Sequence[torch.Tensor] | None = None) -> torch.Tensor:
        """Per-agent objective ``[*P, N]`` on the extrinsic reward (with graph to the policy parameters)."""
        td, _ = self.episodes(td)
        obs, action, reward, valid = self._read(td)
        scale = None
        if self.learn_transforms:
            zeros = torch.zeros((1, *action.shape, self.n_agents), dtype=obs.dtype, device=obs.device)
            _, rewards, scales = self._apply_learn_transforms(
                self.learn_transforms, zeros, reward.unsqueeze(0)
            )
            reward, scale = rewards[0], scales[0]
        params = self.policy_net.parameter_list() if params is None else params
        return self._inner_objective(params, obs, action, reward, valid, scale, self.n_param_dims)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """``loss_actor`` (``-Σ`` of :meth:`objective`) and the diagnostic ``objective_mean``.

        On a batch that had to be laid out one episode per row (:meth:`episodes`) it adds
        ``episodes`` (the complete episodes used) and ``frames_dropped`` (steps of episodes the
        batch cut off, left out).
        """
        td, layout = self.episodes(tensordict)
        j = self.objective(td)
        out = {"loss_actor": -j.sum(), "objective_mean": j.detach().mean()}
        if layout is not None:
            out["episodes"] = torch.tensor(layout.episodes)
            out["frames_dropped"] = torch.tensor(layout.frames_dropped)
        return TensorDict(out, batch_size=[])
