"""``pimbot-rl demo`` and ``pimbot-rl quickstart``: what they print, and how they refuse bad input."""

from __future__ import annotations

import pytest

from pimbot_rl.cli import main


def test_demo_rolls_out_every_abstract_env_with_a_random_policy(capsys):
    main(["demo", "4"])
    out = capsys.readouterr().out.strip().splitlines()
    assert len(out) == 5  # ER(2,1), ER(3,2), ER(4,2), ER(4,3), the IPD
    assert out[0].startswith("EscapeRoomEnv(n_agents=2, min_at_lever=1") and "batch_size=(4,)" in out[0]
    assert out[-1].startswith("IteratedPrisonersDilemmaEnv(")
    # one mean return per agent, a number each
    for line, n in zip(out, (2, 3, 4, 4, 2)):
        returns = line.split("= ")[-1].split(", ")
        assert len(returns) == n and all(float(r) == float(r) for r in returns)


@pytest.mark.parametrize("argv", [["x"], ["0"], ["4", "5"]])
def test_demo_refuses_a_bad_batch(argv, capsys):
    with pytest.raises(SystemExit) as err:
        main(["demo", *argv])
    assert err.value.code == 2 and "usage: pimbot-rl demo [BATCH]" in capsys.readouterr().err


def test_quickstart_refuses_an_unknown_override_in_one_line(capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(SystemExit) as err:
        main(["quickstart", "nonsense=1"])
    msg = capsys.readouterr().err
    assert err.value.code == 2 and "Could not override 'nonsense'" in msg and "Traceback" not in msg
    assert not (tmp_path / "runs").exists()  # nothing was trained or written
