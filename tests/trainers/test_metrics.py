"""The incentive received per receiver action (``received_<i>_<action>``) on hand-made episodes."""

from __future__ import annotations

import pandas as pd
import pytest
from _common import escape_room_episode, hand_made_episode, ipd_episode

from pimbot_rl.trainers import EnvConfig, episode_metrics, metric_columns

#: eval.csv's columns before the received-by-action ones were added (2 agents)
OLD_ER_COLUMNS = [
    "episode",
    "seed",
    "collective_return",
    "success_rate",
    "steps",
    "epsilon",
    *[
        f"{name}_{i}"
        for name in ("return", "total_return", "given", "received", "lever", "door")
        for i in (0, 1)
    ],
]


def test_escape_room_received_is_split_by_the_receivers_action_at_that_step():
    td = escape_room_episode()  # the door opens at step 1; step 2 lies after the end
    m = episode_metrics(td, "escape_room")
    assert m["received_0_door"].item() == pytest.approx(0.2)
    assert m["received_0_lever"].item() == 0.0 and m["received_0_start"].item() == 0.0
    assert m["received_1_start"].item() == pytest.approx(0.5)
    assert m["received_1_lever"].item() == pytest.approx(1.5)
    assert m["received_1_door"].item() == 0.0
    for i in (0, 1):  # the split adds up to what the agent received
        total = sum(m[f"received_{i}_{a}"].item() for a in ("lever", "start", "door"))
        assert total == pytest.approx(m[f"received_{i}"].item())


def test_ipd_received_by_action_is_per_round_like_received():
    td = ipd_episode()  # agent 1 cooperates in rounds 0 and 3, defects in 1, 2; gets 1 each round
    m = episode_metrics(td, "ipd")
    assert m["received_1_coop"].item() == pytest.approx(2.0 / 4)
    assert m["received_1_defect"].item() == pytest.approx(2.0 / 4)
    assert m["received_0_coop"].item() == 0.0 and m["received_0_defect"].item() == 0.0
    assert m["received_1_coop"].item() + m["received_1_defect"].item() == pytest.approx(
        m["received_1"].item()
    )


def test_received_by_action_is_zero_without_incentives():
    td = hand_made_episode([[2, 1], [2, 0]], [[-1.0, 0.0], [10.0, -1.0]], None, terminated_at=1)
    m = episode_metrics(td, "escape_room")
    assert all(m[f"received_{i}_{a}"].item() == 0.0 for i in (0, 1) for a in ("lever", "start", "door"))


def test_metric_columns_append_the_new_columns_after_the_old_ones():
    cols = metric_columns("escape_room", 2)
    assert cols[: len(OLD_ER_COLUMNS)] == OLD_ER_COLUMNS
    assert cols[len(OLD_ER_COLUMNS) :] == [
        "received_0_lever",
        "received_0_start",
        "received_0_door",
        "received_1_lever",
        "received_1_start",
        "received_1_door",
    ]
    ipd = metric_columns("ipd", 2)
    assert ipd[-4:] == ["received_0_coop", "received_0_defect", "received_1_coop", "received_1_defect"]
    robot = metric_columns("escape_room", 2, extras=["energy", "distance"])
    assert robot.index("distance_1") < robot.index("received_0_lever")  # extras stay before them


def test_eval_csv_holds_the_received_by_action_columns(train_run):
    df = train_run(
        "er", episodes=40, eval_every=20, n_eval=4, env=EnvConfig(name="er_3_2", n_agents=3, min_at_lever=2)
    )
    assert list(df.columns) == metric_columns("escape_room", 3)
    for i in range(3):
        split = df[[f"received_{i}_{a}" for a in ("lever", "start", "door")]].sum(axis=1)
        pd.testing.assert_series_equal(split, df[f"received_{i}"], check_names=False, atol=1e-4, rtol=1e-4)
    assert (df["received_0"] > 0).any()  # LIO agents do give incentives from the start


def test_resuming_a_run_written_with_fewer_columns_keeps_its_header(tmp_path):
    """A run started before new eval.csv columns existed still resumes (and keeps its header)."""
    from pimbot_rl.trainers.io import EvalCSV, EvalFileError

    path = tmp_path / "eval.csv"
    old = EvalCSV(path, ["episode", "seed", "collective_return"])
    old.append(
        [
            {"episode": 10, "seed": 0, "collective_return": 1.0},
            {"episode": 20, "seed": 0, "collective_return": 2.0},
        ]
    )
    new = EvalCSV(path, ["episode", "seed", "collective_return", "received_0_lever"], resume_episode=10)
    assert new.columns == ["episode", "seed", "collective_return"]
    new.append([{"episode": 20, "seed": 0, "collective_return": 3.0, "received_0_lever": 0.5}])
    assert path.read_text().splitlines() == ["episode,seed,collective_return", "10,0,1.0", "20,0,3.0"]
    with pytest.raises(EvalFileError, match="different configuration"):
        EvalCSV(path, ["episode", "seed", "success_rate"], resume_episode=10)
