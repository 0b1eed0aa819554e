"""The Protocols the objectives need from a network, and how the losses look them up."""

from __future__ import annotations

import pytest
import torch

from pimbot_rl.modules import (
    FirstOrderPolicy,
    FunctionalIncentive,
    FunctionalPolicy,
    IncentiveNet,
    PolicyNet,
    make_actor,
    make_incentive_module,
    make_lio_policy,
)
from pimbot_rl.modules.interfaces import check_interface, find_submodule, interface_members, missing_members


def test_pimbot_networks_implement_the_interfaces():
    pol, inc = PolicyNet(7, 3, 2), IncentiveNet(7, 3, 2)
    for obj, interface in [(pol, FunctionalPolicy), (pol, FirstOrderPolicy), (inc, FunctionalIncentive)]:
        assert missing_members(obj, interface) == []
        assert isinstance(obj, interface)  # the typing runtime check agrees
    assert not isinstance(inc, FunctionalPolicy) and not isinstance(pol, FunctionalIncentive)


def test_first_order_policy_adds_only_the_gradient_factors():
    extra = set(interface_members(FirstOrderPolicy)) - set(interface_members(FunctionalPolicy))
    assert extra == {"log_prob_grad_features"}
    with pytest.raises(TypeError, match="Protocol"):  # a concrete class has no member list to check
        find_submodule(PolicyNet(7, 3, 2), PolicyNet)


@pytest.mark.parametrize("wrap", ["bare", "actor", "lio_policy"])
def test_lookup_finds_the_network_not_a_forwarding_wrapper(wrap):
    """Regression: TensorDictModule forwards attribute access to the module it wraps, so a
    hasattr-based lookup would return the wrapper (and deep-copy it in ``acting_policy``)."""
    pol, inc = PolicyNet(7, 3, 2), IncentiveNet(7, 3, 2)
    actor = {"bare": pol, "actor": make_actor(pol), "lio_policy": make_lio_policy(pol, inc)}[wrap]
    assert find_submodule(actor, FunctionalPolicy) is pol
    assert find_submodule(make_incentive_module(inc), FunctionalIncentive) is inc
    assert find_submodule(make_lio_policy(pol, inc), FunctionalIncentive) is inc


def test_errors_name_what_the_module_lacks():
    with pytest.raises(TypeError, match=r"actor_network: .*FunctionalPolicy.*PolicyNet.*Linear.*functional"):
        find_submodule(torch.nn.Linear(2, 2), FunctionalPolicy, "actor_network")

    class NoFeatures(torch.nn.Module):  # everything but the first-order factors
        n_agents = 2
        param_shape = ()

        def parameter_list(self):
            return []

        def functional(self, params, obs, epsilon=None, n_param_dims=None):
            return obs

        def functional_log_probs(self, params, obs, epsilon=None, n_param_dims=None):
            return obs

    check_interface(NoFeatures(), FunctionalPolicy)
    with pytest.raises(
        TypeError, match=r"NoFeatures is not a FirstOrderPolicy.*lacks log_prob_grad_features$"
    ):
        check_interface(NoFeatures(), FirstOrderPolicy)
