"""semantic experiment and the in-process closed loop it runs on."""
import json

import numpy as np
import pytest

from semsafe_ros.experiments import semantic
from semsafe_ros.experiments.closed_loop import LoopParams, controller_map, run_loop
from semsafe_ros.sim.scenes import make_scene


def test_controller_map_drops_the_floor_and_geometric_has_unit_kappa():
    s = make_scene('room', 0, splat_density=40)
    g = controller_map(s, semantic=True)
    assert not ((np.abs(g.means[:, 2]) < 1e-3) & (np.abs(g.normals[:, 2]) > 0.9)).any()
    assert len(g) > 100 and len(g) < len(s.splat)
    assert g.kappa.min() < 1.0
    g1 = controller_map(s, semantic=False)
    np.testing.assert_array_equal(g1.kappa, 1.0)
    np.testing.assert_array_equal(g1.means, g.means)


@pytest.mark.slow
def test_closed_loop_reaches_the_goal_without_collision():
    s = make_scene('room', 0, splat_density=60)
    r = run_loop(s, LoopParams(steps=700))
    assert r.reached and not r.collided
    assert r.summary['min_h_s'] >= -1e-3            # the barrier held (up to integration error)
    assert r.summary['min_clearance'] > 0.0         # and the ground truth agrees
    assert r.summary['path_length'] > 0.9 * np.linalg.norm(s.goal[:2] - s.start[:2])
    assert set(r.summary['min_distance_by_class']) >= {'wall', 'furniture'}


@pytest.mark.slow
def test_semantic_experiment_quick(tmp_path):
    out = tmp_path / 'semantic'
    semantic.main(out_dir=str(out), quick=True, progress=lambda m: None)
    res = json.loads((out / 'results.json').read_text())['results']
    assert [r['method'] for r in res] == ['geometric', 'semantic']
    assert all(np.isfinite(r['path_length']) and r['steps'] > 0 for r in res)
    assert (out / 'semantic_trajectories.png').stat().st_size > 0
    assert '| scene | safety |' in (out / 'table.md').read_text()


@pytest.mark.slow
def test_ackermann_experiment_quick(tmp_path):
    """The car on the online map with ours' perception row and without, and on the known map."""
    from semsafe_ros.experiments import ackermann
    out = tmp_path / 'ackermann'
    ackermann.main(out_dir=str(out), quick=True, steps=200, contour_resolution=0.4,
                   progress=lambda m: None)
    res = json.loads((out / 'results.json').read_text())['results']
    by = {r['run']: r for r in res}
    assert set(by) == {'ours', 'safety-only', ackermann.KNOWN}
    for r in res:
        assert r['steps'] > 0 and np.isfinite(r['min_h_s']) and not r['collided']
        assert r['path_length'] > 1.0
        assert r['qp_failures'] <= 0.05 * r['steps']
    assert by['ours']['perception_rows'] > 0 and np.isfinite(by['ours']['mean_h_p'])
    assert by['safety-only']['perception_rows'] == 0
    table = (out / 'table.md').read_text()
    assert '| scene | run |' in table and 'mean h_p' in table
    for f in ('ackermann_trajectories.png', 'ackermann_signals.png'):
        assert (out / f).stat().st_size > 0


def test_ackermann_settings_are_checked():
    from semsafe_ros.experiments import ackermann
    with pytest.raises(ValueError, match='online methods'):
        ackermann.Settings(online=('magic',))
    with pytest.raises(ValueError, match='nothing to run'):
        ackermann.Settings(online=(), known_map=False)
    with pytest.raises(ValueError):
        ackermann.Settings(sensing_period=0.01)       # shorter than a step
    with pytest.raises(ValueError):
        ackermann.main(quick=True, dt=float('nan'), out_dir='/nonexistent-never-written')
    s = ackermann.Settings(dt=0.05, sensing_period=0.3).online_settings()
    assert s.dynamics == 'ackermann' and s.camera_every == s.perception_every == 6
