"""`semsafe render`: images from a map and a pose, JSON summary, clear errors."""
import json

import numpy as np
import pytest
from PIL import Image

from semsafe_ros.cli import main
from semsafe_ros.map import write_ply
from semsafe_ros.render.synthetic import plane_map


pytestmark = pytest.mark.usefixtures('one_torch_thread')


@pytest.fixture
def wall_ply(tmp_path):
    wall = plane_map([0, 0, 2.0], [1, 0, 0], [0, 1, 0], 3.0, 3.0, spacing=0.04)
    path = tmp_path / 'wall.ply'
    write_ply(path, wall)
    return path


def test_render_writes_depth_rgb_alpha(wall_ply, tmp_path, capsys):
    outs = [tmp_path / n for n in ('rgb.png', 'depth.png', 'alpha.png', 'depth.npy')]
    rc = main(['render', '--map', str(wall_ply), '--pose', ','.join(map(str, np.eye(4).ravel())),
               '--intrinsics', '65.625,65.625,39.5,29.5', '--size', '80x60',
               '--out', *map(str, outs), '--json'])
    assert rc == 0
    s = json.loads(capsys.readouterr().out)
    assert s['width'] == 80 and s['coverage'] > 0.99 and abs(s['depth_median'] - 2.0) < 1e-3
    depth = np.array(Image.open(outs[1]))
    assert depth.dtype == np.uint16 and depth.shape == (60, 80)
    assert np.median(depth) == 2000                      # millimetres, as the ICL data
    rgb = np.array(Image.open(outs[0]))
    assert rgb.shape == (60, 80, 3) and rgb.max() > 100
    assert np.array(Image.open(outs[2])).min() >= 250    # opaque wall
    assert np.allclose(np.load(outs[3]), 2.0, atol=1e-3)


def test_render_look_at_and_errors(wall_ply, tmp_path, capsys):
    assert main(['render', '--map', str(wall_ply), '--look-at', '0,0,0,0,0,2,0,-1,0',
                 '--size', '40x30', '--json']) == 0
    assert json.loads(capsys.readouterr().out)['coverage'] > 0.9
    assert main(['render', '--map', str(tmp_path / 'missing.ply'), '--pose', '0,0,0,1,0,0,0']) == 1
    assert main(['render', '--map', str(wall_ply), '--pose', '1,2,3']) == 1
    assert main(['render', '--map', str(wall_ply), '--pose', '0,0,0,1,0,0,0', '--size', '80']) == 1
    assert main(['render', '--map', str(wall_ply), '--pose', '0,0,0,1,0,0,0',
                 '--intrinsics', '1,2,3']) == 1
    err = capsys.readouterr().err
    assert 'pose' in err and 'WxH' in err and 'fx,fy,cx,cy' in err
