"""`semsafe simulate` contract and forward invariance on the real splat plant.ply."""
import csv
import json

import numpy as np
import pytest

from semsafe_ros.cli import build_parser, main
from semsafe_ros.cli.simulate import build
from semsafe_ros.control.closed_loop import run_closed_loop
from semsafe_ros.control.dynamics import DoubleIntegrator

KEYS = ['min_h_s', 'min_rho', 'goal_progress', 'control_deviation', 'qp_failures', 'solve_ms_median', 'steps']


def test_simulate_cli_json_and_csv(plant_ply, tmp_path, capsys):
    out = tmp_path / 'traj.csv'
    rc = main(['simulate', '--dynamics', 'unicycle', '--map', str(plant_ply), '--start', '-1.0,0.1,0',
               '--goal', '1.0,0,0', '--steps', '150', '--dt', '0.02', '--epsilon', '0.1',
               '--robot-radius', '0.05', '--opacity-min', '0.1', '--trajectory-out', str(out), '--json'])
    assert rc == 0
    res = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    for k in KEYS:
        assert k in res
    assert res['steps'] == 150 and res['qp_failures'] >= 0
    assert res['min_rho'] >= res['min_h_s'] - 1e-9            # soft-min <= min
    assert 0.0 < res['goal_progress'] <= 1.0 and res['control_deviation'] >= 0
    with open(out) as f:
        rows = list(csv.reader(f))
    assert rows[0][:4] == ['t', 'x', 'y', 'z'] and len(rows) == 152
    assert float(rows[1][0]) == 0.0 and float(rows[1][1]) == pytest.approx(-1.0)
    zs = {float(r[3]) for r in rows[1:]}
    assert zs == {0.0}                                          # ground robot at the start's height


def test_simulate_cli_bad_input(plant_ply, tmp_path, capsys):
    assert main(['simulate', '--dynamics', 'unicycle', '--map', str(tmp_path / 'none.ply'),
                 '--start', '0,0,0', '--goal', '1,0,0']) == 1
    assert main(['simulate', '--dynamics', 'ackermann', '--map', str(plant_ply),
                 '--start', '0,0', '--goal', '1,0,0']) == 1
    assert main(['simulate', '--dynamics', 'ackermann', '--map', str(plant_ply),
                 '--start', '0,nan,0', '--goal', '1,0,0']) == 1
    err = capsys.readouterr().err
    assert 'map not found' in err and '--start' in err


def plant_endpoints(rng):
    a = rng.uniform(0, 2 * np.pi)
    z = rng.uniform(-0.2, 0.2)
    r = rng.uniform(0.8, 1.1)
    s = [r * np.cos(a), r * np.sin(a), z]
    g = [-r * np.cos(a) + rng.uniform(-0.2, 0.2), -r * np.sin(a) + rng.uniform(-0.2, 0.2), z]
    return s, g


@pytest.mark.slow
@pytest.mark.parametrize('name', ['double-integrator', 'unicycle', 'ackermann'])
def test_forward_invariance_on_plant(plant_ply, name):
    """Random starts and goals on opposite sides of the real plant: h_s (certified lower bound)
    stays >= 0 along the executed trajectory, and the robot gets most of the way."""
    rng = np.random.default_rng({'double-integrator': 5, 'unicycle': 6, 'ackermann': 7}[name])
    progress = []
    for trial in range(2):
        s, g = plant_endpoints(rng)
        args = build_parser().parse_args(['simulate', '--dynamics', name, '--map', str(plant_ply),
                                          '--start=' + ','.join(map(str, s)),
                                          '--goal=' + ','.join(map(str, g)), '--steps', '800'])
        gmap, barrier, dyn, ctl, nominal, x0, goal = build(args)
        log = run_closed_loop(dyn, ctl, barrier.evaluate, nominal, x0, goal, args.steps, args.dt)
        m = log.metrics(planar=not isinstance(dyn, DoubleIntegrator))
        assert m['min_h_s'] >= -1e-3, (s, g, m)
        rho = barrier.min_rho(log.positions)
        assert rho.min() >= m['min_h_s'] - 1e-9
        progress.append(m['goal_progress'])
    assert np.mean(progress) > 0.9, progress


def test_simulate_on_an_empty_map_drives_to_the_goal(tmp_path, capsys):
    from semsafe_ros.map import GaussianMap, write_ply
    path = tmp_path / 'empty.ply'
    write_ply(path, GaussianMap.empty())
    rc = main(['simulate', '--dynamics', 'ackermann', '--map', str(path), '--start', '0,0,0,0',
               '--goal', '1,0,0', '--steps', '400', '--json'])
    assert rc == 0
    res = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert res['min_h_s'] is None and res['min_rho'] is None      # no obstacle: +inf -> null
    assert res['qp_failures'] == 0 and res['goal_progress'] > 0.95


def test_bench_qp_runs_and_reports(plant_ply, capsys):
    rc = main(['bench', 'qp', '--samples', '30', '--plans', '3', '--map', str(plant_ply), '--json'])
    assert rc == 0
    res = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    rows = [r for r in res['qp'] if 'dynamics' in r]
    assert len(rows) == 6 and all(r['step']['median_ms'] > 0 for r in rows)
    assert res['astar']['grid'] == [200, 200] and res['astar']['weight_1.5']['found'] == 3
    assert res['machine']['cores'] >= 1
