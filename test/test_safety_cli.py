"""`semsafe barrier` and `semsafe bench barrier`: the JSON contracts."""
import json
import numpy as np
import pytest

from semsafe_ros.cli import main

BARRIER_KEYS = {'h_s', 'grad', 'hessian', 'min_rho', 'bound_low', 'bound_high', 'evaluated',
                'total', 'time_ms'}
BENCH_KEYS = {'size', 'exact_numpy_ms', 'exact_torch_ms', 'culled_ms', 'culled_p95_ms',
              'baseline_ms', 'baseline_full_ms', 'index_build_ms', 'index_update_ms', 'cores'}


def run_cli(args, capsys):
    rc = main(args)
    out = capsys.readouterr()
    return rc, out.out, out.err


def test_barrier_json_contract_and_exact_agreement(plant_ply, capsys):
    rc, out, _ = run_cli(['barrier', '--map', str(plant_ply), '--at', '0.5,0.1,0.0', '--json'],
                         capsys)
    assert rc == 0
    d = json.loads(out)
    assert BARRIER_KEYS <= set(d)
    assert len(d['grad']) == 3 and np.array(d['hessian']).shape == (3, 3)
    assert d['bound_low'] <= d['h_s'] <= d['bound_high'] <= d['min_rho']
    assert d['total'] == 86952 and 0 < d['evaluated'] < d['total'] and d['time_ms'] > 0
    rc, out, _ = run_cli(['barrier', '--map', str(plant_ply), '--at', '0.5,0.1,0.0', '--json',
                          '--exact', '--epsilon', '0.25', '--robot-radius', '0.1'], capsys)
    e = json.loads(out)
    assert e['evaluated'] == e['total'] and e['min_rho'] > d['min_rho'] - 0.05 - 1e-9
    rc, out, _ = run_cli(['barrier', '--map', str(plant_ply), '--at', '0.5,0.1,0.0', '--json',
                          '--exact'], capsys)
    e = json.loads(out)
    assert d['bound_low'] <= e['h_s'] + 1e-12 and e['h_s'] <= d['bound_high'] + 1e-12


def test_barrier_kappa_from_map(tmp_path, capsys):
    from semsafe_ros.map import GaussianMap, write_ply
    g = GaussianMap.from_covariances([[0.0, 0.0, 0.0]], [np.eye(3) * 1e-6],
                                     kappa=np.array([0.5]))
    path = tmp_path / 'one.ply'
    write_ply(path, g)
    rc, out, _ = run_cli(['barrier', '--map', str(path), '--at', '1,0,0', '--json'], capsys)
    d = json.loads(out)
    from semsafe_ros.safety import c_epsilon
    assert d['h_s'] == pytest.approx(0.5 * (1.0 - c_epsilon(0.1) * 1e-3 - 0.05), abs=1e-6)


@pytest.mark.parametrize('args', [['--at', '1,2'], ['--at', 'a,b,c'], ['--at', 'nan,0,0'],
                                  ['--at', '0,0,0', '--epsilon', '1.5']])
def test_barrier_bad_input_is_one_line_error(plant_ply, args, capsys):
    rc, out, err = run_cli(['barrier', '--map', str(plant_ply)] + args, capsys)
    assert rc == 1 and 'error' in err and err.count('\n') == 1


def test_barrier_missing_map(capsys):
    rc, _, err = run_cli(['barrier', '--map', '/nonexistent.ply', '--at', '0,0,0'], capsys)
    assert rc == 1 and 'not found' in err


@pytest.mark.slow
def test_bench_barrier_json_contract(plant_ply, capsys):
    rc, out, _ = run_cli(['bench', 'barrier', '--sizes', '20000,130000', '--queries', '10',
                          '--exact-queries', '2', '--baseline-queries', '1', '--json'], capsys)
    assert rc == 0
    rows = json.loads(out)
    assert [r['size'] for r in rows] == [20000, 130000]   # 130000: a tiled map
    for r in rows:
        assert BENCH_KEYS <= set(r)
        assert all(r[k] > 0 for k in BENCH_KEYS)
        assert r['baseline_ms'] > r['culled_ms']
        assert r['speedup_vs_full_baseline'] == pytest.approx(r['baseline_full_ms'] / r['culled_ms'])


def test_bench_table_and_bad_sizes(plant_ply, capsys):
    rc, out, _ = run_cli(['bench', 'barrier', '--sizes', '5000', '--queries', '3',
                          '--exact-queries', '1', '--baseline-queries', '1'], capsys)
    assert rc == 0 and 'cores' in out and 'speedup' in out
    rc, _, err = run_cli(['bench', 'barrier', '--sizes', 'x'], capsys)
    assert rc == 1 and 'sizes' in err


def test_tiled_map_keeps_real_statistics(plant_map):
    from semsafe_ros.bench.barrier import tile_map
    big = tile_map(plant_map, 250_000, seed=3)
    assert len(big) == 250_000
    big.validate()
    np.testing.assert_allclose(np.median(big.scales), np.median(plant_map.scales), rtol=0.05)
    np.testing.assert_allclose(np.median(big.opacity), np.median(plant_map.opacity), rtol=0.05)
    np.testing.assert_allclose(np.linalg.norm(big.quats, axis=1), 1.0, atol=1e-9)


def test_avar_linearisation_table_converges_for_large_m_over_s():
    from semsafe_ros.bench.barrier import avar_table
    rows = {r['m_over_s']: r for r in avar_table(ratios=(0.5, 20), samples=200_000)}
    far = rows[20]
    assert far['mc_disc'] == pytest.approx(far['linearised'], abs=0.05)
    assert far['mc_isotropic'] == pytest.approx(far['linearised'], abs=0.2)
    near = rows[0.5]
    assert near['linearised'] < 0 < near['mc_isotropic']   # the linearisation is conservative
