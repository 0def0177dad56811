"""benchmarks/change_size.py: a change's physical size, against what it does by hand."""

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
from change_size import change_size, main  # noqa: E402


def test_a_weaker_push_changes_a_step_by_its_own_fraction_and_a_sensor_offset_by_nothing():
    # Only the velocities' changes carry the force (the positions move by dt x the old
    # velocity), and they dominate a step's change: a push 5 % weaker is a change of about 5 %.
    assert change_size("push=0.95", envs=16, steps=100) == pytest.approx(0.05, abs=0.003)
    assert change_size("push=0.97", envs=16, steps=100) == pytest.approx(0.03, abs=0.002)
    assert change_size("offset=0.002", envs=16, steps=100) == 0.0  # what is read, not what moves


def test_an_unknown_change_is_one_error_line(monkeypatch, capsys):
    monkeypatch.setattr(sys, "argv", ["change_size.py", "bogus=1"])
    with pytest.raises(SystemExit) as exit:
        main()
    assert exit.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert "unknown change 'bogus'" in err[-1] and "Traceback" not in "".join(err)


@pytest.mark.parametrize("option", [["--envs", "0"], ["--steps", "-3"], ["--flip", "nan"], ["--flip", "2"]])
def test_a_hostile_option_is_one_error_line(monkeypatch, capsys, option):
    monkeypatch.setattr(sys, "argv", ["change_size.py", "push=0.95", *option])
    with pytest.raises(SystemExit) as exit:
        main()
    assert exit.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert "error: argument " + option[0] in err[-1]
