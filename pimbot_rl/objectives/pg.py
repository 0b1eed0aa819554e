"""The independent policy-gradient (REINFORCE) baseline of LIO: no incentives at all."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule
from tensordict.utils import NestedKey
from torchrl.envs.transforms import Transform
from torchrl.objectives import LossModule

from pimbot_rl import keys
from pimbot_rl.modules.lio import PolicyNet
from pimbot_rl.objectives import functional as F
from pimbot_rl.objectives.lio import _as_tuple, find_submodule


class PGLoss(LossModule):
    """Independent REINFORCE on each agent's extrinsic return (the PG baseline of LIO, docs/SCIENCE.md §3.11).

    Every agent maximises ``J = Σ_t log π(a_t|o_t)·G_t + c_H·H_t`` with ``G_t`` its discounted
    extrinsic reward-to-go; the LIO trainer steps θ with plain SGD of size ``lr_actor``.

    Args:
        actor_network: a module containing a :class:`~pimbot_rl.modules.PolicyNet`.

    Keyword Args:
        gamma: discount (0.99).
        entropy_coeff: weight of the entropy bonus.
        learn_transforms: learn-time manipulations (reverse policy) applied to what the agents
            learn from (there are no incentives in this baseline).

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
        """Keys read by :class:`PGLoss` (see :class:`~pimbot_rl.objectives.LIOLoss`)."""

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
        entropy_coeff: float = 0.01,
        learn_transforms: Sequence[Transform] = (),
    ) -> None:
        super().__init__()
        F.check_coefficients(gamma=gamma, entropy_coeff=entropy_coeff)
        self.policy_net: PolicyNet = find_submodule(actor_network, PolicyNet)
        self.convert_to_functional(actor_network, "actor_network")
        self.gamma = float(gamma)
        self.entropy_coeff = float(entropy_coeff)
        self.learn_transforms = list(learn_transforms)
        self.n_agents = self.policy_net.n_agents
        self.n_param_dims = len(self.policy_net.param_shape)

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    def objective(self, td: TensorDictBase, params: Sequence[torch.Tensor] | None = None) -> torch.Tensor:
        """Per-agent objective ``[*P, N]`` (with graph to the policy parameters)."""
        k = self.tensor_keys
        obs, action = td.get(k.observation), td.get(k.action)
        reward = td.get(("next", *_as_tuple(k.reward)))
        valid = td.get(k.valid, None)
        if valid is None:
            valid = F.valid_mask(td.get(("next", *_as_tuple(k.done))))
        valid = valid.reshape(action.shape[:-1]).bool()
        scale = None
        if self.learn_transforms:
            data = {
                keys.REWARD: reward.reshape(1, *action.shape, 1).to(obs.dtype),
                keys.INCENTIVE: torch.zeros(
                    (1, *action.shape, self.n_agents), dtype=obs.dtype, device=obs.device
                ),
                keys.OBJECTIVE_SCALE: torch.ones((1, *action.shape, 1), dtype=obs.dtype, device=obs.device),
                keys.LEAD_DIMS: 1,
            }
            for t in self.learn_transforms:
                data = t.apply_to(data)
            reward = data[keys.REWARD][0]
            scale = data[keys.OBJECTIVE_SCALE][0].squeeze(-1)
        reward = reward.reshape(action.shape).to(obs.dtype)
        params = self.policy_net.parameter_list() if params is None else params
        probs = self.policy_net.functional(params, obs)
        logp, entropy = F.log_prob_and_entropy(probs, action)
        returns = F.discounted_returns(reward, self.gamma, valid)
        per_step = (logp * returns + self.entropy_coeff * entropy) * valid.unsqueeze(-1)
        if scale is not None:
            per_step = per_step * scale
        return F.reduce_episodes(per_step, self.n_param_dims, 1)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        j = self.objective(tensordict)
        return TensorDict({"loss_actor": -j.sum(), "objective_mean": j.detach().mean()}, batch_size=[])
