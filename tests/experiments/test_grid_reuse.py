"""A complete run of the grid is reused, also when it was saved before a config field existed."""

from __future__ import annotations

import yaml

from pimbot_rl.cli import compose_config
from pimbot_rl.experiments.grid import _complete
from pimbot_rl.trainers import Trainer


def test_a_run_saved_before_new_fields_existed_is_still_complete(tmp_path):
    run_dir = tmp_path / "run"
    overrides = ["env=er_2_1", "algorithm=lio", "episodes=20", "eval_every=10", "n_eval=2", "progress=false"]
    Trainer(compose_config([*overrides, f"run_dir={run_dir}"])).train()
    assert _complete(run_dir, overrides)
    saved = yaml.safe_load((run_dir / "config.yaml").read_text())
    for field in ("incentive_update", "outer_epsilon", "adam_eps_style", "cost_units"):
        saved["algorithm"].pop(field)  # what a run of an earlier version holds
    (run_dir / "config.yaml").write_text(yaml.safe_dump(saved))
    assert _complete(run_dir, overrides)
    assert not _complete(run_dir, [*overrides, "algorithm.lr_actor=0.01"])  # another configuration
    assert not _complete(run_dir, ["env=er_2_1", "algorithm=lio_reference", *overrides[2:]])
