"""RowAdam: Adam with one learning rate per row, whose rows are torch's Adam run on those rows alone.

A packed sweep over ``lr_incentive``/``lr_cost`` steps every job's rows of the incentive network
with one :class:`~pimbot_rl.objectives.optim.RowAdam`; a job's checkpoint holds its rows of that
optimiser, which a ``torch.optim.Adam`` of the job alone must resume (and vice versa).
"""

from __future__ import annotations

import pytest
import torch

from pimbot_rl.modules import IncentiveNet, PolicyNet
from pimbot_rl.objectives import IncentiveUpdater, LIOLoss
from pimbot_rl.objectives.optim import RowAdam

LRS = [1e-4, 1e-3, 3e-3]


def _grads(shape, n: int, seed: int = 1) -> list[torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return [torch.randn(shape, generator=g) * 0.1 for _ in range(n)]


def _steps(opt: torch.optim.Optimizer, w: torch.nn.Parameter, grads) -> None:
    for g in grads:
        w.grad = g.clone()
        opt.step()


@pytest.mark.parametrize("shape", [(3, 2, 7, 64), (3, 2, 16, 3)])
def test_each_row_steps_as_torch_adam_alone(shape):
    """Row r with lr[r] is torch's fused Adam with lr[r] on row r (to the last ulp, tested here at 1e-6)."""
    w0 = torch.randn(shape, generator=torch.Generator().manual_seed(0))
    grads = _grads(shape, 50)
    w = torch.nn.Parameter(w0.clone())
    _steps(RowAdam([w], lr=torch.tensor(LRS, dtype=torch.float64)), w, grads)
    for r, lr in enumerate(LRS):
        x = torch.nn.Parameter(w0[r : r + 1].clone())
        _steps(torch.optim.Adam([x], lr=lr, fused=True), x, [g[r : r + 1] for g in grads])
        torch.testing.assert_close(w.detach()[r : r + 1], x.detach(), rtol=1e-6, atol=1e-7)


def test_row_states_resume_in_torch_adam_and_back():
    """An updater's state of a block of rows is torch Adam's state of those rows alone, both ways."""
    torch.manual_seed(0)
    pol, inc = PolicyNet(7, 3, 2, param_shape=(3,)), IncentiveNet(7, 3, 2, param_shape=(3,))
    loss = LIOLoss(pol, inc, lookahead_lr=1e-2)
    updater = IncentiveUpdater(loss, lr_incentive=torch.tensor(LRS, dtype=torch.float64), lr_cost=1e-4)
    assert isinstance(updater.opt_incentive[0], RowAdam) and type(updater.opt_cost[0]) is torch.optim.Adam
    eta = inc.parameter_list()
    grads = [[torch.randn_like(p) * 0.1 for p in eta] for _ in range(4)]
    for gs in grads[:2]:
        updater._step(updater.opt_incentive[0], gs)
    # rows 1:2 alone: the state is torch Adam's, with the row's rate as a float
    state = updater.state_dict(slice(1, 2))["opt_incentive"]
    assert state["param_groups"][0]["lr"] == LRS[1]
    alone_params = [torch.nn.Parameter(p.detach()[1:2].clone()) for p in eta]
    alone = torch.optim.Adam(alone_params, lr=LRS[1], fused=True)
    assert state["param_groups"] == [{**alone.state_dict()["param_groups"][0]}]
    alone.load_state_dict(state)
    for gs in grads[2:]:
        updater._step(updater.opt_incentive[0], gs)
        for p, g in zip(alone_params, gs):
            p.grad = g[1:2].clone()
        alone.step()
    for p, q in zip(eta, alone_params):
        torch.testing.assert_close(p.detach()[1:2], q.detach(), rtol=1e-6, atol=1e-7)
    # and back: torch Adam's state loads into a RowAdam, which keeps its own rates
    back = RowAdam(
        [torch.nn.Parameter(p.detach()[1:2].clone()) for p in eta],
        lr=torch.tensor([5e-3], dtype=torch.float64),
    )
    back.load_state_dict(alone.state_dict())
    assert back.param_groups[0]["lr"].tolist() == [5e-3]
    assert all(
        torch.equal(back.state[p]["exp_avg"], alone.state[q]["exp_avg"])
        for p, q in zip(back.param_groups[0]["params"], alone_params)
    )


def test_rows_of_one_rate_is_a_float_and_mixed_rows_a_tensor():
    pol, inc = PolicyNet(7, 3, 2, param_shape=(3,)), IncentiveNet(7, 3, 2, param_shape=(3,))
    updater = IncentiveUpdater(
        LIOLoss(pol, inc, lookahead_lr=1e-2),
        lr_incentive=torch.tensor([1e-3, 1e-3, 2e-3], dtype=torch.float64),
        lr_cost=1e-4,
    )
    assert updater.state_dict(slice(0, 2))["opt_incentive"]["param_groups"][0]["lr"] == 1e-3
    mixed = updater.state_dict(slice(1, 3))["opt_incentive"]["param_groups"][0]["lr"]
    assert isinstance(mixed, torch.Tensor) and mixed.tolist() == [1e-3, 2e-3]
    assert updater.state_dict(slice(0, 1), cost=False)["opt_cost"] is None
