"""`semsafe info`: the issue's contract (flags, JSON keys) and bad input."""
import json

import numpy as np
import pytest

from semsafe_ros.cli import main
from semsafe_ros.map import write_ply
from semsafe_ros.render.synthetic import plane_map


@pytest.fixture(scope='module')
def wall_ply(tmp_path_factory):
    # A wall 1.5 ahead of the origin, facing it (world z up, robot looking along +x).
    g = plane_map((1.5, 0.0, 0.0), (0, 1, 0), (0, 0, 1), 1.0, 0.6, 0.06, thickness=0.005,
                  rng=np.random.default_rng(0))
    path = tmp_path_factory.mktemp('info') / 'wall.ply'
    write_ply(path, g)
    return path


def run_json(capsys, *argv):
    assert main(['info', *argv, '--json']) == 0
    return json.loads(capsys.readouterr().out)


def test_info_json_contract(wall_ply, capsys):
    out = run_json(capsys, '--map', str(wall_ply), '--pose', '0,0,0,0', '--resolution', '32x24')
    for key in ('info', 'h_p', 'grad_pose', 'masked', 'time_ms'):
        assert key in out
    assert len(out['grad_pose']) == 4 and all(np.isfinite(out['grad_pose']))
    assert out['masked'] > 0 and out['info'] > 0 and out['time_ms'] > 0
    assert out['h_p'] == pytest.approx(out['info'] - out['info_threshold'])
    # Turned away from the wall (and the default path with it): nothing masked in view.
    away = run_json(capsys, '--map', str(wall_ply), '--pose', '0,0,0,3.14159',
                    '--resolution', '32x24', '--no-barrier')
    assert away['info'] == 0.0 and away['grad_pose'] == [0.0] * 4


def test_info_model_flag_both_models(wall_ply, capsys):
    outs = {m: run_json(capsys, '--map', str(wall_ply), '--pose', '0,0,0,0.1', '--resolution',
                        '32x24', '--model', m) for m in ('footprint', 'exact')}
    assert outs['footprint']['model'] == 'footprint' and outs['footprint']['gradient'] == 'autograd'
    assert outs['exact']['model'] == 'exact' and outs['exact']['gradient'] == 'fd'
    for out in outs.values():
        assert out['info'] > 0 and len(out['grad_pose']) == 4
    # the same masked set, and I on the same scale (docs/perception.md: the ratio)
    assert outs['footprint']['masked'] == outs['exact']['masked']
    assert 0.2 < outs['footprint']['info'] / outs['exact']['info'] < 5.0
    with pytest.raises(SystemExit):   # argparse: invalid choice
        main(['info', '--map', str(wall_ply), '--pose', '0,0,0,0', '--model', 'magic'])
    capsys.readouterr()


def test_info_path_file_and_text_output(wall_ply, tmp_path, capsys):
    csv = tmp_path / 'path.csv'
    csv.write_text('x,y\n1.3,-0.5\n1.3,0.5\n')  # along the wall, at the pose height
    out = run_json(capsys, '--map', str(wall_ply), '--pose', '0,0,0,0', '--path', str(csv),
                   '--resolution', '32x24', '--info-threshold', '1e9')
    assert out['masked'] > 0 and out['h_p'] < 0
    assert main(['info', '--map', str(wall_ply), '--pose', '0,0,0,0', '--path', str(csv),
                 '--resolution', '32x24']) == 0
    text = capsys.readouterr().out
    assert 'h_p' in text and 'masked' in text


@pytest.mark.parametrize('argv, message', [
    (['--pose', '0,0,0'], '--pose'),
    (['--pose', '0,0,nan,0'], '--pose'),
    (['--pose', '0,0,0,0', '--resolution', '80by60'], '--resolution'),
    (['--pose', '0,0,0,0', '--path', '/nonexistent.csv'], 'not found'),
])
def test_info_bad_input_is_one_line(wall_ply, capsys, argv, message):
    assert main(['info', '--map', str(wall_ply), *argv]) == 1
    err = capsys.readouterr().err
    assert message in err and err.count('\n') == 1


def test_info_bad_path_and_map_files(wall_ply, tmp_path, capsys):
    bad = tmp_path / 'bad.csv'
    bad.write_text('1,2,3\n1,x,3\n')
    assert main(['info', '--map', str(wall_ply), '--pose', '0,0,0,0', '--path', str(bad)]) == 1
    assert 'not a number' in capsys.readouterr().err
    assert main(['info', '--map', str(tmp_path / 'none.ply'), '--pose', '0,0,0,0']) == 1
    assert 'not found' in capsys.readouterr().err
