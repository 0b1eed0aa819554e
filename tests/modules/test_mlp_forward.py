"""One MLP forward (issue 12): acting, the losses and the gradient kernels evaluate the same network.

``agent_mlp`` (losses, with graph), ``PreparedMLP`` (rollouts) and the per-sample gradient
factors of ``PolicyNet.log_prob_grad_features`` all run ``block_forward``. Before, the gradient
factors had their own inline copy that hard-coded ReLU.
"""

from __future__ import annotations

import pytest
import torch

from pimbot_rl.modules import IncentiveNet, PolicyNet
from pimbot_rl.modules.lio import gradient_kernel

ACTIVATIONS = {"relu": torch.relu, "tanh": torch.tanh, "softplus": torch.nn.functional.softplus}


def _policy(activation, dtype=torch.float64):
    gens = [torch.Generator().manual_seed(s) for s in (0, 1)]
    return PolicyNet(5, 3, 2, (6, 4), (2,), 0.2, gens, activation=activation).to(dtype)


@pytest.mark.parametrize("name", list(ACTIVATIONS))
def test_acting_and_loss_forwards_are_bit_identical(name):
    pol = _policy(ACTIVATIONS[name], torch.float32)
    obs = torch.randn(2, 3, 4, 2, 5, generator=torch.Generator().manual_seed(0))
    params = pol.parameter_list()
    with torch.no_grad():
        functional = pol.functional(params, obs, 0.2)
        acting = pol.prepared(None, 0.2)(obs)
        one_step = pol.prepared(None, 0.2)(obs[:, :1, :1])  # the rows == 1 layout
    assert torch.equal(functional, acting)
    torch.testing.assert_close(one_step, functional[:, :1, :1])  # other matmul sizes: last bits
    inc = IncentiveNet(5, 3, 2, (6, 4), param_shape=(2,), activation=ACTIVATIONS[name])
    action = torch.randint(0, 3, (2, 3, 4, 2), generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        assert torch.equal(inc(obs, action), inc.prepared()(obs, action))


@pytest.mark.parametrize("name", list(ACTIVATIONS))
def test_the_activation_is_honoured(name):
    """The network is ``W_L·act(... act(W_1·x + b_1) ...) + b_L`` with the configured activation."""
    act = ACTIVATIONS[name]
    pol = _policy(act)
    obs = torch.randn(2, 4, 2, 5, dtype=torch.float64)  # [S, E, N, D]
    h = obs
    layers = list(zip(pol.mlp.weights(), pol.mlp.biases()))
    for l, (w, b) in enumerate(layers):
        h = torch.einsum("seni,snio->seno", h, w) + b.unsqueeze(1)
        if l < len(layers) - 1:
            h = act(h)
    expected = 0.8 * torch.softmax(h, -1) + 0.2 / 3
    torch.testing.assert_close(pol(obs), expected)
    if name != "relu":
        assert not torch.allclose(pol(obs), _policy(torch.relu)(obs))


@pytest.mark.parametrize("name", list(ACTIVATIONS))
def test_gradient_kernel_matches_autograd_for_any_activation(name):
    """``K[block, r, r'] = ∇ log π(a_r|o_r) · ∇ log π(a_r'|o_r')`` against per-sample autograd."""
    pol = _policy(ACTIVATIONS[name])
    g = torch.Generator().manual_seed(2)
    s, rows, n = 2, 3, 2
    obs = torch.randn(s, rows, n, 5, generator=g, dtype=torch.float64)
    action = torch.randint(0, 3, (s, rows, n), generator=g)
    params = [p.detach().clone().requires_grad_(True) for p in pol.parameter_list()]
    feats = pol.log_prob_grad_features([p.detach() for p in params], obs, action)
    kernel = gradient_kernel(feats, feats)  # [S·N, R, R]
    logp = torch.log(pol.functional(params, obs).gather(-1, action.unsqueeze(-1)).squeeze(-1))  # [S, R, N]
    for si in range(s):
        for ni in range(n):
            grads = []
            for r in range(rows):
                gr = torch.autograd.grad(logp[si, r, ni], params, retain_graph=True)
                grads.append(torch.cat([x[si, ni].flatten() for x in gr]))
            ref = torch.stack(grads) @ torch.stack(grads).T
            torch.testing.assert_close(kernel[si * n + ni], ref)
