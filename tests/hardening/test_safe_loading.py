"""Safe loading: a corrupt, truncated or foreign checkpoint is a clear ``CheckpointError`` that
names the file — never a traceback from deep inside torch, and never code execution.

Also: every YAML read in the code base uses a safe loader.
"""

from __future__ import annotations

import io
import os
import pickle
import re
import zipfile
from pathlib import Path

import pytest
import torch
from _common import small_config

from pimbot_rl import cli
from pimbot_rl.trainers import Trainer
from pimbot_rl.trainers.io import CheckpointError, load_checkpoint, save_checkpoint

PACKAGE = Path(__file__).resolve().parents[2] / "pimbot_rl"


class _Evil:
    """Unpickling this would create ``marker`` (it must never happen)."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return (Path.touch, (self.marker,))


def _no_chained_traceback(err: BaseException) -> bool:
    """The error does not drag torch's (or pickle's) exception along in its traceback."""
    return err.__cause__ is None and (err.__context__ is None or err.__suppress_context__)


@pytest.fixture(scope="module")
def run_fields():
    """This module's runs (tests/conftest.py): 10 episodes, evaluated and checkpointed every 5."""
    return dict(checkpoint_every=5)


@pytest.fixture(scope="module")
def good_checkpoint(tmp_path_factory, run_fields) -> Path:
    d = tmp_path_factory.mktemp("good") / "run"
    Trainer(small_config(d, **run_fields)).train()
    return d / "checkpoint.pt"


def _malicious_files(tmp: Path, marker: Path) -> dict[str, bytes]:
    evil = {"producer": "pimbot_rl", "format": 1, "payload": _Evil(marker)}
    buf_zip, buf_legacy = io.BytesIO(), io.BytesIO()
    torch.save(evil, buf_zip)  # a real torch zip checkpoint whose pickle calls a function
    torch.save(evil, buf_legacy, _use_new_zipfile_serialization=False)
    return {
        "raw_pickle.pt": pickle.dumps(evil),
        "torch_zip_with_code.pt": buf_zip.getvalue(),
        "torch_legacy_with_code.pt": buf_legacy.getvalue(),
    }


def test_pickled_code_is_never_executed(tmp_path):
    marker = tmp_path / "PWNED"
    for name, data in _malicious_files(tmp_path, marker).items():
        path = tmp_path / name
        path.write_bytes(data)
        with pytest.raises(CheckpointError, match=re.escape(str(path))) as info:
            load_checkpoint(path)
        assert not marker.exists(), f"{name}: loading executed code"
        assert _no_chained_traceback(info.value)
        assert "weights_only` set to `False`" not in str(info.value)  # no advice to load unsafely
    # the marker mechanism itself works: an unsafe load would have created it
    pickle.loads(pickle.dumps(_Evil(marker)))
    assert marker.exists()


def _bad_files(good: bytes) -> dict[str, bytes | None]:
    buf = io.BytesIO()
    torch.save({"weights": torch.zeros(3)}, buf)  # a valid torch file, not ours
    lst = io.BytesIO()
    torch.save([1, 2, 3], lst)
    fmt = io.BytesIO()
    torch.save({"producer": "pimbot_rl", "format": 99}, fmt)
    zrand = io.BytesIO()
    with zipfile.ZipFile(zrand, "w") as z:
        z.writestr("archive/data.pkl", os.urandom(300))
        z.writestr("archive/version", "3\n")
    flipped = bytearray(good)
    i = good.index(b"data/0")  # a byte inside the first tensor's data record
    flipped[i + 200] ^= 0x10
    return {
        "empty.pt": b"",
        "random.pt": os.urandom(2048),
        "zip_of_random_bytes.pt": zrand.getvalue(),
        "foreign_torch_dict.pt": buf.getvalue(),
        "torch_list.pt": lst.getvalue(),
        "future_format.pt": fmt.getvalue(),
        "text.pt": b"producer: pimbot_rl\n",
        "bit_flip.pt": bytes(flipped),
        **{f"truncated_{n}.pt": good[:n] for n in (1, 4, 100, len(good) // 2, len(good) - 1)},
    }


def test_damaged_and_foreign_files_are_clear_checkpoint_errors(tmp_path, good_checkpoint):
    good = good_checkpoint.read_bytes()
    for name, data in _bad_files(good).items():
        path = tmp_path / name
        path.write_bytes(data)
        with pytest.raises(CheckpointError) as info:
            load_checkpoint(path)
        msg = str(info.value)
        assert str(path) in msg, (name, msg)
        assert "\n" not in msg and len(msg) < 400, (name, msg)
        assert _no_chained_traceback(info.value), name
    with pytest.raises(CheckpointError, match="does not exist"):
        load_checkpoint(tmp_path / "missing.pt")
    with pytest.raises(CheckpointError, match="not a regular file"):
        load_checkpoint(tmp_path)
    assert load_checkpoint(good_checkpoint)["producer"] == "pimbot_rl"  # the good one still loads


def test_a_bad_checkpoint_in_a_run_dir_stops_resume_cleanly(tmp_path, make_cfg, good_checkpoint, capsys):
    d = tmp_path / "run"
    Trainer(make_cfg(d)).train()
    before = (d / "eval.csv").read_text()
    (d / "checkpoint.pt").write_bytes(good_checkpoint.read_bytes()[:300])
    with pytest.raises(CheckpointError, match="checkpoint.pt"):
        Trainer(make_cfg(d, resume=True, episodes=20)).train()
    assert (d / "eval.csv").read_text() == before  # nothing was touched
    # the CLI: one line, exit 2
    with pytest.raises(SystemExit) as info:
        cli.main(["train", f"run_dir={d}", "resume=true", "progress=false", "n_seeds=2", "episodes=20"])
    err = capsys.readouterr().err
    assert info.value.code == 2
    assert err.count("\n") == 1 and err.startswith("pimbot-rl: error: checkpoint ") and "Traceback" not in err


def _state(good_checkpoint: Path) -> dict:
    return load_checkpoint(good_checkpoint)


@pytest.mark.parametrize(
    "damage,match",
    [
        (lambda s: s.pop("policy"), "missing entry 'policy'"),
        (lambda s: s.pop("streams"), "missing entry 'streams'"),
        (lambda s: s["policy"].pop(), "policy parameters do not match"),
        (lambda s: s["policy"].__setitem__(0, "not a tensor"), "policy parameters do not match"),
        (lambda s: s["policy"][0].fill_(float("nan")), "policy parameters are not finite"),
        (lambda s: s["incentive"][1].fill_(float("inf")), "incentive parameters are not finite"),
        (lambda s: s["config"].__setitem__("seed", 7), "different configuration"),
        (lambda s: s["config"].__setitem__("bogus", 1), "bogus"),
        (lambda s: s.__setitem__("transforms", [{}]), "transform states"),
        (lambda s: s["streams"].__setitem__("seeds", [9, 9]), "seeds"),
    ],
)
def test_a_pimbot_checkpoint_with_damaged_content_is_refused(
    tmp_path, make_cfg, good_checkpoint, damage, match
):
    state = _state(good_checkpoint)
    damage(state)
    path = tmp_path / "checkpoint.pt"
    save_checkpoint(path, {k: v for k, v in state.items() if k not in ("producer", "format")})
    tr = Trainer(make_cfg("other"))
    with pytest.raises(CheckpointError, match=match):
        tr.load_state_dict(load_checkpoint(path), str(path))


def test_a_nonfinite_state_is_never_saved(tmp_path, make_cfg):
    from pimbot_rl.trainers import NonFiniteError

    d = tmp_path / "run"
    tr = Trainer(make_cfg(d))
    tr.train()
    good = (d / "checkpoint.pt").read_bytes()
    with torch.no_grad():
        tr.policy.parameter_list()[0][1].fill_(float("nan"))  # seed index 1
    with pytest.raises(NonFiniteError, match=r"policy parameters .* for seeds \[1\]"):
        tr.save_checkpoint()
    assert (d / "checkpoint.pt").read_bytes() == good


_UNSAFE_YAML = re.compile(
    r"yaml\.(load|load_all|unsafe_load|unsafe_load_all|full_load|full_load_all)\s*\(|Loader\s*="
)


def test_yaml_is_only_read_with_safe_loaders():
    offenders = []
    for path in PACKAGE.rglob("*.py"):
        for no, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
            if _UNSAFE_YAML.search(line) and "SafeLoader" not in line:
                offenders.append(f"{path.relative_to(PACKAGE.parent)}:{no}: {line.strip()}")
    assert not offenders, offenders


def test_yaml_config_with_python_tags_is_rejected(tmp_path, make_cfg):
    """A run's config.yaml is read back with ``yaml.safe_load``: python tags are refused."""
    import yaml

    d = tmp_path / "run"
    marker = tmp_path / "PWNED"
    d.mkdir()  # a run killed before its first checkpoint, with a tampered config.yaml
    (d / "eval.csv").write_text("episode,seed\n10,0\n")  # rows that must not be lost
    (d / "config.yaml").write_text(f"seed: !!python/object/apply:pathlib.Path.touch [{str(marker)!r}]\n")
    from pimbot_rl.trainers.trainer import RunDirExistsError

    with pytest.raises(RunDirExistsError, match="different configuration"):
        Trainer(make_cfg(d, resume=True)).train()
    assert not marker.exists()
    with pytest.raises(yaml.YAMLError):
        yaml.safe_load((d / "config.yaml").read_text())
