"""PGLoss and LIOLoss on a TorchRL collector's batch: every complete episode, wherever it starts.

Regression (issue 26): on an ordinary ``Collector`` batch the losses used only the first episode
of each row and took every row to start at a reset (13–15 % of the frames were used; 72 % of
the rows of the second batch started mid-episode). Now a batch without ``"valid"`` is laid out
one episode per row (:func:`~pimbot_rl.objectives.episodes.align_episodes`), and the losses give
exactly what they give on the same episodes laid out by hand (a loop here, not the library's
indexing). The steps of episodes a batch cuts off are left out and reported, or refused.
"""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torchrl.collectors import Collector

from pimbot_rl import keys
from pimbot_rl.envs import EscapeRoomEnv
from pimbot_rl.modules import IncentiveNet, PolicyNet, make_lio_policy
from pimbot_rl.objectives import LIOLoss, PGLoss
from pimbot_rl.objectives.episodes import align_episodes, first_episode
from pimbot_rl.trainers.metrics import episode_metrics

ROWS, STEPS = 4, 13


@pytest.fixture(scope="module")
def collected():
    """Two consecutive batches of one collector: the second's rows start mid-episode."""
    torch.manual_seed(0)
    env = EscapeRoomEnv(2, 1, batch_size=(ROWS,))
    pol, inc = PolicyNet(7, 3, 2, epsilon=0.5), IncentiveNet(7, 3, 2)
    collector = Collector(
        env,
        make_lio_policy(pol, inc),
        frames_per_batch=ROWS * STEPS,
        total_frames=2 * ROWS * STEPS,
        auto_register_policy_transforms=False,
    )
    batches = [b.clone() for b in collector]
    collector.shutdown()
    assert (batches[1]["step_count"][:, 0] > 0).any()  # the second batch starts mid-episode
    return pol, inc, batches


def by_hand(td):
    """The complete episodes of a ``[R, T]`` batch, each at its steps' positions, in row order; and the cut steps."""
    done = td["next", "done"].squeeze(-1)
    episodes, cut = [], 0
    for r in range(td.batch_size[0]):
        steps = []
        for t in range(td.batch_size[1]):
            steps.append(t)
            if done[r, t]:
                episodes.append((r, steps))
                steps = []
        cut += len(steps)
    length = 1 + max(int(td["step_count"][r, s].max()) for r, s in episodes)
    rows = []
    for r, steps in episodes:
        ep = td[r, :1].expand(length).apply(torch.zeros_like)
        valid = torch.zeros(length, dtype=torch.bool)
        for t in steps:
            pos = int(td["step_count"][r, t])
            ep[pos] = td[r, t]
            valid[pos] = True
        ep.set("valid", valid)
        rows.append(ep)
    return torch.stack(rows), cut


def test_align_episodes_is_the_layout_by_hand(collected):
    _, _, batches = collected
    for td in batches:
        aligned, layout = align_episodes(td)
        hand, cut = by_hand(td)
        assert layout.episodes == hand.batch_size[0] and layout.frames_dropped == cut
        assert layout.frames + cut == ROWS * STEPS  # every step is used or counted as left out
        for key in (keys.ACTION, keys.INCENTIVE, keys.OBSERVATION, ("next", *keys.REWARD), "valid"):
            assert torch.equal(aligned.get(key), hand.get(key)), key


def test_pg_loss_on_a_collector_batch_is_the_loss_of_its_episodes(collected):
    pol, _, batches = collected
    loss = PGLoss(pol)
    for td in batches:
        hand, cut = by_hand(td)
        out, ref = loss(td), loss(hand)
        assert torch.equal(out["loss_actor"], ref["loss_actor"])
        assert int(out["episodes"]) == hand.batch_size[0] and int(out["frames_dropped"]) == cut
        g = torch.autograd.grad(out["loss_actor"], pol.parameter_list())
        h = torch.autograd.grad(ref["loss_actor"], pol.parameter_list())
        assert all(torch.equal(a, b) for a, b in zip(g, h))


@pytest.mark.parametrize("mode", ["first_order", "create_graph"])
def test_lio_loss_on_collector_batches_is_the_loss_of_their_episodes(collected, mode):
    pol, inc, (pre, post) = collected
    loss = LIOLoss(pol, inc, lookahead_lr=1e-2, lookahead_mode=mode)
    out = loss(TensorDict(pre=pre, post=post, batch_size=[]))
    ref = loss(TensorDict(pre=by_hand(pre)[0], post=by_hand(post)[0], batch_size=[]))
    for name in ("loss_actor", "loss_incentive", "loss_cost"):
        torch.testing.assert_close(out[name], ref[name], rtol=0, atol=0)
    assert int(out["post_frames_dropped"]) == by_hand(post)[1]
    eta = inc.parameter_list()
    g = torch.autograd.grad(out["loss_incentive"], eta, retain_graph=True)
    h = torch.autograd.grad(ref["loss_incentive"], eta, retain_graph=True)
    assert all(torch.equal(a, b) for a, b in zip(g, h))


def test_cut_off_episodes_can_be_refused(collected):
    pol, _, batches = collected
    with pytest.raises(ValueError, match="end inside an episode .*incomplete_episodes='drop'"):
        PGLoss(pol, incomplete_episodes="error")(batches[0])
    with pytest.raises(ValueError, match="incomplete_episodes must be one of drop, error"):
        PGLoss(pol, incomplete_episodes="keep")


def test_vectorised_seeds_with_uneven_episodes_are_refused_with_the_way_out():
    torch.manual_seed(1)
    env = EscapeRoomEnv(2, 1, batch_size=(3, 2))
    pol = PolicyNet(7, 3, 2, param_shape=(3,), epsilon=1.0)
    from pimbot_rl.modules import make_actor

    td = env.rollout(9, make_actor(pol), break_when_any_done=False)
    counts = td["next", "done"].squeeze(-1).sum((-1, -2))
    assert len(set(counts.tolist())) > 1  # the seeds' rows hold different numbers of episodes
    with pytest.raises(ValueError, match=r"first_episode\(td\)"):
        PGLoss(pol)(td)
    out = PGLoss(pol)(first_episode(td))  # the trainer's layout, said explicitly
    assert torch.isfinite(out["loss_actor"])


def test_episode_metrics_read_an_env_rollout():
    """Bug (fixed): ``episode_metrics`` on an ``env.rollout`` output failed with
    ``'NoneType' object has no attribute 'to'``."""
    from pimbot_rl.modules import make_actor

    torch.manual_seed(2)
    env = EscapeRoomEnv(2, 1, batch_size=(3,))
    td = env.rollout(23, make_actor(PolicyNet(7, 3, 2, epsilon=1.0)), break_when_any_done=False)
    m = episode_metrics(td, "escape_room")
    # each row (a "seed") averages over its own complete episodes
    done = td["next", "done"].squeeze(-1)
    for r in range(3):
        ends = torch.nonzero(done[r]).flatten().tolist()
        starts = [0, *(e + 1 for e in ends[:-1])]
        reward = td.get(("next", *keys.REWARD))[r].squeeze(-1).sum(-1)
        returns = [float(reward[s : e + 1].sum()) for s, e in zip(starts, ends)]
        assert m["collective_return"][r].item() == pytest.approx(sum(returns) / len(returns), rel=1e-6)
        assert m["steps"][r].item() == pytest.approx(sum(e - s + 1 for s, e in zip(starts, ends)) / len(ends))
