"""`semsafe sim`: one in-process closed-loop run from the command line."""
import csv
import json

import pytest

from semsafe_ros.cli import main as cli_main


def test_sim_cli_json_and_csv(tmp_path, capsys):
    csv_path = tmp_path / 'traj.csv'
    rc = cli_main(['sim', '--kind', 'room', '--seed', '0', '--steps', '40', '--json',
                   '--trajectory-out', str(csv_path), '--plot', str(tmp_path / 'p.png')])
    assert rc == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    for k in ('reached', 'path_length', 'mean_h_s', 'min_h_s', 'min_clearance', 'collided',
              'min_distance_by_class', 'steps'):
        assert k in out
    assert out['steps'] == 40 and not out['collided'] and out['path_length'] > 0.5
    rows = list(csv.reader(open(csv_path)))
    assert rows[0] == ['t', 'x', 'y', 'z', 'yaw', 'h_s', 'clearance'] and len(rows) == 42
    assert (tmp_path / 'p.png').stat().st_size > 0


def test_sim_cli_bad_input(tmp_path):
    assert cli_main(['sim', '--steps', '0']) == 1
    assert cli_main(['sim', '--scene', str(tmp_path / 'missing')]) == 1
    with pytest.raises(SystemExit):
        cli_main(['sim', '--dynamics', 'double-integrator'])
