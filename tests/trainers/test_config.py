"""The one answer to "does this config change a run?" (issue 13): run-only and schedule fields.

Resume (the trainer), multirun jobs (``pimbot_rl.sweeps``), grid reuse (``experiments.grid``)
and Hydra's job directory names all read :data:`RUN_ONLY_FIELDS` / :data:`SCHEDULE_FIELDS`.
"""

from __future__ import annotations

import dataclasses

import pytest
import yaml

from pimbot_rl import sweeps
from pimbot_rl.config.schema import (
    RUN_ONLY_FIELDS,
    SCHEDULE_FIELDS,
    AlgorithmConfig,
    EnvConfig,
    TrainConfig,
    config_differences,
)


def test_run_only_and_schedule_fields_are_distinct_config_fields():
    names = {f.name for f in dataclasses.fields(TrainConfig)}
    assert set(RUN_ONLY_FIELDS) <= names and set(SCHEDULE_FIELDS) <= names
    assert not set(RUN_ONLY_FIELDS) & set(SCHEDULE_FIELDS)
    assert "device" not in RUN_ONLY_FIELDS  # another device gives other floating-point results
    assert sweeps.RUN_ONLY_KEYS == RUN_ONLY_FIELDS  # the alias sweeps kept


def test_hydra_directory_names_leave_out_the_run_only_fields_and_the_device():
    """``override_dirname`` must not name what does not change a run; it leaves out ``device`` as
    well, so that a sweep's directories do not depend on the machine (see RUN_ONLY_FIELDS)."""
    cfg = yaml.safe_load(sweeps.CONFIG_DIR.joinpath("config.yaml").read_text())
    exclude = cfg["hydra"]["job"]["config"]["override_dirname"]["exclude_keys"]
    assert len(exclude) == len(set(exclude))
    assert set(exclude) == {*RUN_ONLY_FIELDS, "device"}


@pytest.mark.parametrize(
    "change",
    [
        dict(episodes=900),
        dict(eval_every=7),
        dict(checkpoint_every=3),
        dict(eval_video=True),
        dict(run_dir="elsewhere", resume=True, overwrite=True),
        dict(logger=["csv", "wandb"], progress=False, threads=4),
        dict(seed=0, n_seeds=None, seeds=[0, 1]),  # the same seeds, spelled as a list
    ],
)
def test_a_resume_may_change_the_schedule_and_run_only_fields(change):
    base = TrainConfig(seed=0, n_seeds=2)
    other = TrainConfig(**{"seed": 0, "n_seeds": 2, **change})
    assert base.learning_signature() == other.learning_signature()
    assert base.learning_differences(other) == []


@pytest.mark.parametrize(
    "change,field",
    [
        (dict(algorithm=AlgorithmConfig(lr_actor=0.5)), "algorithm.lr_actor"),
        (dict(env=EnvConfig(max_steps=9)), "env.max_steps"),
        (dict(n_eval=3), "n_eval"),
        (dict(episodes_per_iter=2), "episodes_per_iter"),
        (dict(device="meta"), "device"),
        (dict(seed=5), "seeds"),
        (dict(manipulation={"name": "fake_incentive", "value": 3.0}), "manipulation.value"),
    ],
)
def test_a_resume_refuses_another_learning_problem(change, field):
    assert field in TrainConfig().learning_differences(TrainConfig(**change))


def test_a_complete_run_differs_in_its_schedule_but_not_in_run_only_fields():
    base = TrainConfig(episodes=100)
    assert base.run_differences(TrainConfig(episodes=100, progress=False, threads=3, run_dir="x")) == []
    assert base.run_differences(TrainConfig(episodes=200)) == ["episodes"]  # more episodes: not reused
    assert base.run_differences(TrainConfig(episodes=100, device="meta")) == ["device"]
    # a saved config.yaml is compared as written: a field it lacks is a difference
    saved = base.to_dict()
    del saved["algorithm"]["cost_units"]
    assert base.run_differences(saved) == ["algorithm.cost_units"]
    assert base.run_differences(TrainConfig.from_dict(saved)) == []  # through the dataclasses: its default


def test_config_differences_flattens_and_ignores_run_only_fields():
    a = {"env": {"n_agents": 2, "options": {"x": 1}}, "logger": ["csv"], "seeds": [0, 1]}
    b = {"env": {"n_agents": 2, "options": {"x": 2}}, "logger": [], "seeds": [0, 1], "new": 1}
    assert config_differences(a, b) == ["env.options.x", "new"]
    assert config_differences(a, b, ignore=()) == ["env.options.x", "logger", "new"]


def test_an_env_option_at_its_default_is_the_same_run_as_the_option_left_out():
    """A preset that names a default it used to leave out (the robot room's ``physics: fast``)
    must not make its older runs another configuration: they resume and count as complete."""
    pytest.importorskip("pybullet")
    older = TrainConfig(
        env=EnvConfig(name="bullet_er_2_1", kind="bullet_escape_room", options={"layout": "lanes"})
    )
    named = dataclasses.replace(
        older, env=dataclasses.replace(older.env, options={"layout": "lanes", "physics": "fast"})
    )
    other = dataclasses.replace(
        older, env=dataclasses.replace(older.env, options={"layout": "lanes", "physics": "planar"})
    )
    assert named.learning_differences(older) == [] and named.run_differences(older.to_dict()) == []
    assert other.learning_differences(older) == ["env.options.physics"]
    assert other.run_differences(older.to_dict()) == ["env.options.physics"]
    # an unknown option is compared as written
    odd = dataclasses.replace(older, env=dataclasses.replace(older.env, options={"layout": "lanes", "x": 1}))
    assert odd.learning_differences(older) == ["env.options.x"]
