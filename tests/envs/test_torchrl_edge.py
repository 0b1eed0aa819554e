"""What a TorchRL user gets: one action key, the MAPPO tutorial unchanged, incentives folded into a reward.

* ``incentives=False`` (every env, and ``make_env``): ``("agents", "action")`` is the one action
  key; the TorchRL multi-agent PPO tutorial (``ProbabilisticActor(spec=env.action_spec_unbatched,
  ...)``, ``MultiAgentMLP``, a collector, ``ClipPPOLoss`` with GAE) runs on our envs as written,
  with a categorical distribution for our discrete moves;
* :class:`~pimbot_rl.transforms.IncentiveReward` gives a standard learner extrinsic + received
  (and, with ``pay=True``, minus given) as the reward it reads.
"""

from __future__ import annotations

import pytest
import torch
from tensordict.nn import TensorDictModule
from torch import nn
from torch.distributions import Categorical
from torchrl.collectors import Collector
from torchrl.envs import RewardSum, TransformedEnv
from torchrl.envs.utils import check_env_specs
from torchrl.modules import MultiAgentMLP, ProbabilisticActor
from torchrl.objectives import ClipPPOLoss, ValueEstimators

import pimbot_rl
from pimbot_rl import keys
from pimbot_rl.envs import EscapeRoomEnv
from pimbot_rl.transforms import IncentiveReward


def _tutorial(env, iterations: int = 2) -> list[float]:
    """The multi-agent PPO tutorial's training loop, condensed; returns the losses."""
    n = env.n_agents
    obs = env.observation_spec["agents", "observation"].shape[-1]
    n_actions = env.full_action_spec_unbatched[env.action_key].space.n
    policy_net = MultiAgentMLP(
        n_agent_inputs=obs, n_agent_outputs=n_actions, n_agents=n, centralised=False, share_params=True,
        depth=2, num_cells=32, activation_class=nn.Tanh,
    )  # fmt: skip
    module = TensorDictModule(
        policy_net, in_keys=[("agents", "observation")], out_keys=[("agents", "logits")]
    )
    policy = ProbabilisticActor(
        module=module,
        spec=env.action_spec_unbatched,
        in_keys=[("agents", "logits")],
        out_keys=[env.action_key],
        distribution_class=Categorical,
        return_log_prob=True,
        log_prob_key=("agents", "sample_log_prob"),
    )
    critic_net = MultiAgentMLP(
        n_agent_inputs=obs, n_agent_outputs=1, n_agents=n, centralised=True, share_params=True, depth=2,
        num_cells=32, activation_class=nn.Tanh,
    )  # fmt: skip
    critic = TensorDictModule(
        critic_net, in_keys=[("agents", "observation")], out_keys=[("agents", "state_value")]
    )
    frames = env.batch_size.numel() * 10
    collector = Collector(
        env,
        policy,
        frames_per_batch=frames,
        total_frames=frames * iterations,
        auto_register_policy_transforms=False,
    )
    loss = ClipPPOLoss(actor_network=policy, critic_network=critic, clip_epsilon=0.2, entropy_coeff=0.01)
    loss.set_keys(
        reward=env.reward_key,
        action=env.action_key,
        sample_log_prob=("agents", "sample_log_prob"),
        value=("agents", "state_value"),
        done=("agents", "done"),
        terminated=("agents", "terminated"),
    )
    loss.make_value_estimator(ValueEstimators.GAE, gamma=0.99, lmbda=0.9)
    opt = torch.optim.Adam(loss.parameters(), 3e-4)
    losses = []
    for td in collector:
        shape = td.get_item_shape(("next", env.reward_key))
        td.set(("next", "agents", "done"), td.get(("next", "done")).unsqueeze(-1).expand(shape))
        td.set(("next", "agents", "terminated"), td.get(("next", "terminated")).unsqueeze(-1).expand(shape))
        with torch.no_grad():
            loss.value_estimator(
                td, params=loss.critic_network_params, target_params=loss.target_critic_network_params
            )
        out = loss(td.reshape(-1))
        total = out["loss_objective"] + out["loss_critic"] + out["loss_entropy"]
        opt.zero_grad()
        total.backward()
        opt.step()
        losses.append(float(total.detach()))
    collector.shutdown()
    return losses


@pytest.mark.parametrize("name", ["er_2_1", "er_4_2", "ipd"])
def test_the_torchrl_mappo_tutorial_runs_on_our_envs(name):
    """Bug (fixed): with the incentive as a second action key, ``env.action_key`` raised and the
    tutorial's ``ProbabilisticActor(spec=env.action_spec_unbatched, ...)`` did not match its keys."""
    torch.manual_seed(0)
    env = TransformedEnv(pimbot_rl.make_env(name, batch_size=(4,), incentives=False), IncentiveReward())
    env.append_transform(RewardSum(in_keys=[env.reward_key], out_keys=[("agents", "episode_reward")]))
    assert env.action_key == keys.ACTION and list(env.action_keys) == [keys.ACTION]
    check_env_specs(env, seed=0)
    losses = _tutorial(env)
    assert len(losses) == 2 and all(torch.isfinite(torch.tensor(losses)))


def test_an_env_without_incentives_refuses_a_policy_that_gives():
    env = EscapeRoomEnv(2, 1, batch_size=(2,), incentives=False)
    td = env.reset()
    td.set(keys.ACTION, torch.zeros(2, 2, dtype=torch.int64))
    td.set(keys.INCENTIVE, torch.ones(2, 2, 2))
    with pytest.raises(ValueError, match="made with incentives=False"):
        env.step(td)
    with pytest.raises(ValueError, match="incentives must be True or False"):
        EscapeRoomEnv(2, 1, incentives="no")


def _giving_policy(value: float):
    """Everyone moves to the lever and agent 0 gives ``value`` to agent 1 every step."""

    def act(td):
        b = td.batch_size
        td.set(keys.ACTION, torch.zeros(*b, 2, dtype=torch.int64))
        inc = torch.zeros(*b, 2, 2)
        inc[..., 0, 1] = value
        td.set(keys.INCENTIVE, inc)
        return td

    return act


@pytest.mark.parametrize("pay", [False, True])
def test_incentive_reward_folds_what_each_agent_received_and_paid(pay):
    bare = EscapeRoomEnv(2, 1, batch_size=(3,))
    folded = TransformedEnv(EscapeRoomEnv(2, 1, batch_size=(3,)), IncentiveReward(pay=pay))
    a = bare.rollout(4, _giving_policy(1.5), break_when_any_done=False)
    b = folded.rollout(4, _giving_policy(1.5), break_when_any_done=False)
    extrinsic = a.get(("next", *keys.REWARD))
    expected = extrinsic + a.get(("next", *keys.INCENTIVE_RECEIVED))
    if pay:
        expected = expected - a.get(("next", *keys.INCENTIVE_GIVEN))
    assert torch.equal(b.get(("next", *keys.REWARD)), expected)
    assert torch.equal(expected[..., 1, 0] - extrinsic[..., 1, 0], torch.full_like(extrinsic[..., 1, 0], 1.5))
    assert torch.equal(
        expected[..., 0, 0] - extrinsic[..., 0, 0], torch.full_like(extrinsic[..., 0, 0], -1.5 * pay)
    )


def test_incentive_reward_to_another_key_keeps_the_extrinsic_reward_and_works_on_a_batch():
    t = IncentiveReward(out_key=keys.LEARNING_REWARD)
    env = TransformedEnv(EscapeRoomEnv(2, 1, batch_size=(3,)), t)
    check_env_specs(env, seed=0)
    assert env.reward_key == keys.REWARD
    batch = EscapeRoomEnv(2, 1, batch_size=(3,)).rollout(4, _giving_policy(2.0), break_when_any_done=False)
    out = IncentiveReward(out_key=keys.LEARNING_REWARD)(batch.clone())  # a collected batch: its "next"
    learn = out.get(("next", *keys.LEARNING_REWARD))
    assert torch.equal(
        learn, batch.get(("next", *keys.REWARD)) + batch.get(("next", *keys.INCENTIVE_RECEIVED))
    )
    with pytest.raises(KeyError, match="IncentiveReward needs"):
        IncentiveReward()(batch.exclude(("next", *keys.INCENTIVE_RECEIVED)))
