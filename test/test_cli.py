"""The `semsafe` CLI: every subcommand has useful help; bad input is one clear line."""
import json
import pathlib
import subprocess
import sys

import pytest

from semsafe_ros.cli import SUBCOMMANDS, build_parser, main

SEMSAFE = str(pathlib.Path(sys.executable).parent / 'semsafe')


def test_top_level_help_lists_every_subcommand():
    out = subprocess.run([SEMSAFE, '--help'], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0
    for name in SUBCOMMANDS:
        assert name in out.stdout


@pytest.mark.parametrize('name', SUBCOMMANDS)
def test_subcommand_help(name, capsys):
    with pytest.raises(SystemExit) as e:
        build_parser().parse_args([name, '--help'])
    assert e.value.code == 0
    text = capsys.readouterr().out
    assert f'usage: semsafe {name}' in text and len(text.splitlines()) > 3


def test_inspect_plant_json(plant_ply, capsys):
    assert main(['inspect', '--map', str(plant_ply), '--json']) == 0
    s = json.loads(capsys.readouterr().out)
    assert s['gaussians'] == 113_648
    assert s['above_opacity_min'] < s['gaussians']


def test_missing_map_is_one_clear_line(tmp_path, capsys):
    assert main(['inspect', '--map', str(tmp_path / 'missing.ply')]) == 1
    err = capsys.readouterr().err
    assert 'map file not found' in err and 'Traceback' not in err


def test_footprint_balls_cover_the_car(capsys):
    import numpy as np
    assert main(['footprint', '--length', '0.55', '--width', '0.3', '--rear-overhang', '0.1',
                 '--json']) == 0
    out = json.loads(capsys.readouterr().out)
    d, r = np.array(out['body_offsets']), out['robot_radius']
    assert out['balls'] == len(d) == 2
    # every point of the rectangle (x ahead of the origin, y sideways) is inside some ball
    xs, ys = np.meshgrid(np.linspace(-0.1, 0.45, 56), np.linspace(-0.15, 0.15, 31))
    gap = np.min(np.hypot(xs[..., None] - d, ys[..., None]), axis=-1)
    assert gap.max() <= r
    # the YAML lines paste into the barrier node's parameters
    assert main(['footprint', '--length', '0.55', '--width', '0.3', '--rear-overhang',
                 '0.1']) == 0
    text = capsys.readouterr().out
    assert f'robot_radius: {r}' in text and 'body_offsets: [0.0375, 0.3125]' in text


def test_footprint_refuses_an_impossible_car(capsys):
    assert main(['footprint', '--length', '0.5', '--width', '0.3',
                 '--rear-overhang', '0.6']) == 2
    assert 'rear-overhang' in capsys.readouterr().err
