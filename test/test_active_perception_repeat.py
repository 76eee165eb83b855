"""scripts/active_perception_repeat.py: trials in one process, with --set overrides."""
import pytest

from script_module import load_script


def _script():
    return load_script('active_perception_repeat')


def test_repeat_is_deterministic_and_takes_overrides(capsys):
    mod = _script()
    mod.main(['room:0:known-map', 'room:0:known-map', '--set', 'steps=40'])
    lines = [ln for ln in capsys.readouterr().out.splitlines() if ln.startswith('room 0')]
    assert len(lines) == 2 and lines[0] == lines[1]
    assert 'goal inf steps 41 ' in lines[0]      # 40 steps (and the start), the goal not reached
    with pytest.raises(ValueError, match='unknown setting'):
        mod.main(['room:0:known-map', '--set', 'nope=1'])
