"""The public policy module (``LIOActor`` / ``make_lio_policy``): keys, sampling, exploration type."""

from __future__ import annotations

import torch
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, set_exploration_type

from pimbot_rl import keys
from pimbot_rl.envs import EscapeRoomEnv
from pimbot_rl.modules import IncentiveNet, LIOActor, PolicyNet, make_lio_policy
from pimbot_rl.rng import sample_categorical
from pimbot_rl.transforms import BypassPolicy, FakeIncentive


def _nets(seed: int = 0):
    torch.manual_seed(seed)
    return PolicyNet(7, 3, 2, (8,), epsilon=0.3), IncentiveNet(7, 3, 2, (8,))


def test_out_keys_follow_the_configuration():
    pol, inc = _nets()
    assert LIOActor(pol).out_keys == [keys.ACTION]
    assert make_lio_policy(pol, inc).out_keys == [keys.ACTION, keys.INCENTIVE]
    actor = make_lio_policy(
        pol, None, act_transforms=[BypassPolicy(0, action=1), FakeIncentive(1, value=2.0)]
    )
    assert actor.out_keys == [keys.ACTION, keys.INCENTIVE, keys.INTENDED_ACTION]
    td = actor(TensorDict({keys.OBSERVATION: torch.zeros(4, 2, 7)}, [4]))
    assert td[keys.INCENTIVE][:, 1, 0].tolist() == [2.0] * 4 and bool((td[keys.ACTION][:, 0] == 1).all())


def test_scripted_uniforms_drive_the_inverse_cdf_sampler():
    pol, inc = _nets()
    obs = torch.rand(5, 2, 7)
    u = torch.rand(5, 2)
    td = make_lio_policy(pol, inc, uniform=lambda shape: u)(TensorDict({keys.OBSERVATION: obs}, [5]))
    assert torch.equal(td[keys.ACTION], sample_categorical(pol(obs), u))
    with torch.no_grad():
        torch.testing.assert_close(td[keys.INCENTIVE], inc(obs, td[keys.ACTION]))


def test_deterministic_exploration_takes_the_most_likely_move():
    pol, inc = _nets()
    obs = torch.rand(6, 2, 7)
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        td = make_lio_policy(pol, inc)(TensorDict({keys.OBSERVATION: obs}, [6]))
    assert torch.equal(td[keys.ACTION], pol(obs).argmax(-1))


def test_env_gives_the_manipulations_the_game():
    pol, inc = _nets()
    env = EscapeRoomEnv(2, 1, batch_size=(3,))
    bypass = BypassPolicy(1)
    make_lio_policy(pol, inc, act_transforms=[bypass], env=env)
    assert bypass.action == env.core.stay_action
