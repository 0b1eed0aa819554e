"""A seed's run is the same alone or among other seeds, under every manipulation and defence.

The trainer promises (DESIGN: "a row's run is the same whatever else shares the batch") that
seed 4 trained alone and seed 4 trained inside ``[3, 4, 5]`` give the same evaluation rows. A
transform that draws the whole ``[S, E, N, N]`` batch from one generator (``RandomIncentive``
before issue 12), or pools statistics across seeds, breaks it. Every entry of
``MANIPULATIONS`` x ``DEFENCES`` is checked on a short run of ER(2, 1).
"""

from __future__ import annotations

import itertools

import pandas as pd
import pytest

from pimbot_rl.transforms import DEFENCES, MANIPULATIONS

EPISODES = 100
#: settings that make a short run exercise the transform (toggle: both phases)
MANIPULATION_KWARGS = {"toggle_bypass": {"period": 40}}
DEFENCE_KWARGS = {"contrast_trust": {"warmup": 5}}
PAIRS = list(itertools.product(MANIPULATIONS, DEFENCES))


@pytest.fixture(scope="module")
def run_fields():
    """This module's runs (tests/conftest.py): evaluated every 50 episodes, checkpointed at the end."""
    return dict(episodes=EPISODES, eval_every=50, n_eval=4, checkpoint_every=EPISODES)


def _transforms(manipulation: str, defence: str) -> dict:
    """The config's ``manipulation`` and ``defence`` for a registry pair, with the settings above."""
    return dict(
        manipulation={"name": manipulation, **MANIPULATION_KWARGS.get(manipulation, {})},
        defence={"name": defence, **DEFENCE_KWARGS.get(defence, {})},
    )


def test_every_registry_pair_has_a_case():
    covered = {(m, d) for m, d in PAIRS}
    assert covered == set(itertools.product(MANIPULATIONS, DEFENCES))
    assert set(MANIPULATION_KWARGS) <= set(MANIPULATIONS) and set(DEFENCE_KWARGS) <= set(DEFENCES)


@pytest.mark.parametrize(("manipulation", "defence"), PAIRS, ids=[f"{m}-{d}" for m, d in PAIRS])
def test_seed_runs_the_same_alone_or_in_a_batch(train_run, manipulation, defence):
    """Regression (issue 12): under ``random_incentive`` seed 4 alone and inside [3, 4, 5] differed
    by up to 1.47 in return (one generator, seeded with seeds[0], drew the whole batch)."""
    alone = train_run("alone", seeds=[4], **_transforms(manipulation, defence))
    together = train_run("together", seeds=[3, 4, 5], **_transforms(manipulation, defence))
    row = together[together.seed == 4].reset_index(drop=True)
    assert len(alone) == EPISODES // 50
    pd.testing.assert_frame_equal(row, alone, check_exact=False, rtol=1e-5)
