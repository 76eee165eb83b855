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
