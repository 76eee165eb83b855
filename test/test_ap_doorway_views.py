"""scripts/ap_doorway_views.py: the hall's doorway found, and views from in front of it fused."""
import sys

import pytest

from script_module import load_script


def _script():
    return load_script('ap_doorway_views')


@pytest.mark.parametrize('seed', [0, 2])
def test_doorway_is_the_gap_on_the_start_line(seed):
    from semsafe_ros.sim.scenes import make_scene
    scene = make_scene('hall', seed)
    xp, (y0, y1) = _script().doorway(scene)
    assert 1.2 - 1e-9 <= y1 - y0 <= 1.4 + 1e-9
    assert abs(0.5 * (y0 + y1) - scene.start[1]) < 0.4
    assert scene.start[0] < xp < scene.goal[0]


def test_doorway_of_another_kind_is_refused():
    from semsafe_ros.sim.scenes import make_scene
    with pytest.raises(SystemExit):
        _script().doorway(make_scene('corridor', 0))


def test_views_are_fused_and_reported(monkeypatch, capsys):
    monkeypatch.setattr(sys, 'argv', ['ap_doorway_views.py', '0', '--frames', '1'])
    _script().main()
    lines = capsys.readouterr().out.strip().splitlines()
    assert lines[0].startswith('hall 0: doorway')
    rows = [ln.split('|') for ln in lines[2:]]
    assert [int(r[0]) for r in rows] == [0, 1]
    assert rows[0][2].split()[0] == 'no'      # the prior's risk grid: round the partition
