"""`semsafe experiment active-perception`: the partly known scene, the trials, the table."""
import json
import math

import numpy as np
import pytest

from semsafe_ros.control.risk_grid import uncertainty_clearance
from semsafe_ros.experiments import active_perception as ap
from semsafe_ros.experiments import load


@pytest.fixture(scope='module')
def room():
    from semsafe_ros.sim.scenes import make_scene
    return make_scene('room', 0)


def test_registered():
    assert load('active-perception') is ap


def test_partial_prior_is_sparse_uninformed_and_misses_objects(room):
    from semsafe_ros.experiments.closed_loop import controller_map
    full = controller_map(room, semantic=False)
    prior, dropped = ap.partial_prior(room, 0.2, 0.5, seed=0)
    assert 0.1 * len(full) < len(prior) < 0.2 * len(full)   # 20% of what the dropped left
    assert prior.info is not None and not prior.info.any()
    assert np.all(prior.kappa_or_ones() == 1.0)
    floor = (np.abs(prior.means[:, 2]) < 1e-3) & (prior.normals[:, 2] > 0.9)
    assert not floor.any()
    assert dropped, 'seed 0 leaves some objects out'
    gone = [o for o in room.objects if o.label in dropped]
    hit = np.zeros(len(prior), bool)
    for o in gone:
        hit |= (o.footprint_contains(prior.means[:, :2], margin=-0.01)
                & (prior.means[:, 2] < o.center[2] + 0.5 * o.size[2] - 0.01))
    assert not hit.any()
    # deterministic in the seed, different across seeds
    again, _ = ap.partial_prior(room, 0.2, 0.5, seed=0)
    assert np.array_equal(again.means, prior.means)
    other, _ = ap.partial_prior(room, 0.2, 0.5, seed=1)
    assert len(other) != len(prior) or not np.array_equal(other.means, prior.means)
    # nothing unknown: every object kept
    _, none = ap.partial_prior(room, 0.2, 0.0, seed=0)
    assert none == []


def test_prior_uncertainty_reaches_the_barrier(room):
    """An uninformed prior Gaussian is c_eps * prior_std less clear than an observed one."""
    from semsafe_ros.map import GaussianMap
    from semsafe_ros.safety.avar import c_epsilon
    s = ap.Settings()
    maps = ap._Maps(s, (room.bounds[0], room.bounds[1]))
    g = GaussianMap.from_covariances(np.array([[2.0, 2.0, 0.25]]), 1e-6 * np.eye(3)[None],
                                     opacity=np.array([0.9]))
    g.info = np.zeros((1, 3, 3))
    maps.update(g)
    h_prior = maps.barrier.evaluate([3.0, 2.0, 0.25]).min_rho
    g.info = 1e9 * np.eye(3)[None]
    g.invalidate()
    maps.update(g)
    h_seen = maps.barrier.evaluate([3.0, 2.0, 0.25]).min_rho
    assert h_seen - h_prior == pytest.approx(c_epsilon(s.epsilon) * s.prior_std, rel=0.02)
    # the grid holds the one obstacle (re-added, not doubled)
    assert maps.grid.occ.sum() == 1


def test_risk_inflation_follows_the_uncertainty(room):
    """The A* grid inflates an uninformed Gaussian by the barrier's c_eps * prior_std more
    than an observed one, and shrinks it back when the map's information grows."""
    from semsafe_ros.map import GaussianMap
    from semsafe_ros.safety.avar import c_epsilon
    s = ap.Settings()
    assert s.risk_inflation
    maps = ap._Maps(s, (room.bounds[0], room.bounds[1]))
    g = GaussianMap.from_covariances(np.array([[2.05, 2.05, 0.25]]), 1e-6 * np.eye(3)[None],
                                     opacity=np.array([0.9]))
    g.info = np.zeros((1, 3, 3))
    assert uncertainty_clearance(g, maps.bp)[0] == pytest.approx(
        c_epsilon(s.epsilon) * s.prior_std, rel=1e-6)
    maps.update(g)
    wide = maps.grid.blocked.sum()
    r = maps.grid.inflation_radius(c_epsilon(s.epsilon) * s.prior_std)
    assert r == pytest.approx(s.robot_radius + s.inflation_margin + 0.5)
    assert not maps.grid.is_free(np.array([2.05 + r - 0.06, 2.05]))
    g.info = 1e9 * np.eye(3)[None]
    g.invalidate()
    maps.update(g)
    narrow = maps.grid.blocked.sum()
    assert narrow < wide and maps.grid.is_free(np.array([2.05 + r - 0.06, 2.05]))
    off = ap._Maps(ap.Settings(risk_inflation=False), (room.bounds[0], room.bounds[1]))
    off.update(g)
    plain = off.grid.blocked.copy()
    assert not (plain & ~maps.grid.blocked).any()    # the risk grid contains the plain one
    g.info = np.zeros((1, 3, 3))
    g.invalidate()
    off.update(g)
    assert np.array_equal(off.grid.blocked, plain)   # off: uncertainty does not widen it


def test_plain_path_goes_where_only_uncertainty_blocks(room):
    """Uninformed Gaussians narrowing a gap close it on the risk-aware grid, not on the plain
    inflation: the plan detours, plain_path takes the gap, and the risk grid is left as it was."""
    from semsafe_ros.control.planner import ReplanningPlanner, path_length
    from semsafe_ros.map import GaussianMap
    s = ap.Settings()
    maps = ap._Maps(s, (room.bounds[0], room.bounds[1]))
    ys = np.r_[np.arange(0.6, 2.01, 0.05), np.arange(3.2, 4.6, 0.05)]    # a 1.2 m gap at y 2.6
    mu = np.column_stack([np.full(len(ys), 3.0), ys, np.full(len(ys), 0.5)])
    g = GaussianMap.from_covariances(mu, np.broadcast_to(1e-6 * np.eye(3), (len(ys), 3, 3)),
                                     opacity=np.full(len(ys), 0.9))
    g.info = np.zeros((len(ys), 3, 3))
    maps.update(g)
    planner = ReplanningPlanner(maps.grid)
    start, goal = np.array([1.5, 2.6]), np.array([4.5, 2.6])
    plan = planner.update(start, goal)
    blocked_before = maps.grid.blocked.copy()
    plain = ap.plain_path(planner, start, goal)
    assert np.array_equal(maps.grid.blocked, blocked_before) and not maps.grid.relaxed
    assert plain is not None and path_length(plain) < 3.2
    assert plan is None or path_length(plan) > path_length(plain) + 0.5


def test_path_ahead_is_cut_at_the_horizon():
    path = np.column_stack([np.linspace(0, 10, 101), np.zeros(101), np.zeros(101)])
    ahead = ap._path_ahead(path, np.array([2.02, 0.1]), 3.0, 0.25)
    assert ahead.shape[1] == 3 and np.all(ahead[:, 2] == 0.25)
    assert ahead[0, 0] == pytest.approx(2.02) and ahead[-1, 0] <= 2.0 + 3.0 + 1e-9
    assert ahead[-1, 0] > 4.8
    assert ap._path_ahead(None, np.zeros(2), 3.0, 0.25) is None


def _trial(kind, seed, method, goal_time, h_p=0.1):
    n = 10
    t = np.arange(n + 1) * 0.1
    pose = np.column_stack([t, np.zeros(n + 1), np.full(n + 1, 0.25), np.zeros(n + 1)])
    tr = ap.Trial(kind, seed, method, t, pose, np.full(n, 0.3),
                  np.full(n, math.nan if method == 'safety-only' else h_p), np.zeros(n),
                  np.zeros(n, bool), np.zeros((n, 2)), np.zeros((n, 2)), np.full(n, 0.5),
                  np.full(n, 0.5), math.isfinite(goal_time), goal_time, False, 0, 0,
                  np.zeros(0), np.zeros(0), 1.0, 100)
    tr.summary = ap.summarise_trial(tr)
    return tr


def test_table_medians_and_targets():
    s = ap.Settings(kinds=('room',), seeds=3)
    trials = []
    for seed, (o, c, n) in enumerate([(10, 12, 20), (11, 13, 16), (50, 14, math.inf)]):
        trials += [_trial('room', seed, 'ours', o), _trial('room', seed, 'caap', c, -0.2),
                   _trial('room', seed, 'safety-only', n)]
    table, results, notes = ap.tables(s, trials)
    assert len(results) == 9
    row = next(line for line in table.splitlines() if '| ours |' in line)
    assert '| 11 |' in row                               # median of 10, 11, 50
    srow = next(line for line in table.splitlines() if '| safety-only |' in line)
    assert '| 20 |' in srow                              # median of 16, 20, inf
    assert '45% shorter (11.0 s against 20.0 s; target 30% shorter: met)' in notes
    assert '15% shorter (11.0 s against 13.0 s; target 10% shorter: met)' in notes
    assert ap._target('x', 12.0, 10.0, 0.1).startswith('x: 20% longer')
    assert 'not met' in ap._target('x', 12.0, 10.0, 0.1)
    assert 'did not reach' in ap._target('x', 12.0, math.inf, 0.1)
    assert 'not comparable' in ap._target('x', math.inf, math.inf, 0.1)
    assert 'median mean h_p 0.1 (met)' in notes
    assert '30% target is out of reach' in ap._known_map_bound(18.0, 20.0)
    assert 'more than 50% faster' in ap._known_map_bound(10.0, 20.0)
    assert 'not comparable' in ap._known_map_bound(math.inf, 20.0)
    assert 'per run 0.90, 0.80-1.00 over 3' in ap._known_map_bound(18.0, 20.0, [0.8, 0.9, 1.0])
    km = [_trial('room', 0, 'known-map', 9.0), _trial('room', 1, 'known-map', 12.0)]
    assert ap._paired_ratios([t.summary for t in trials + km], 'known-map',
                             'safety-only') == [9.0 / 20, 12.0 / 16]


def test_known_map_starts_from_the_whole_splat_at_known_std(room):
    from semsafe_ros.map import PositionUncertainty
    from semsafe_ros.safety.avar import max_std, sym6
    s = ap.Settings()
    known, dropped = ap.start_map(room, s, ap.KNOWN_MAP, 0)
    partial, _ = ap.start_map(room, s, 'safety-only', 0)
    assert dropped == [] and len(known) > 3 * len(partial)
    std = max_std(sym6(known.position_covariance(PositionUncertainty(reg=s.reg))))
    assert np.allclose(std, s.known_std, rtol=1e-6)
    std_p = max_std(sym6(partial.position_covariance(PositionUncertainty(reg=s.reg))))
    assert np.allclose(std_p, s.prior_std, rtol=1e-6)
    with pytest.raises(ValueError):
        ap.Settings(known_std=0.3)        # not below the prior's std: no reference


def test_bad_settings():
    with pytest.raises(ValueError):
        ap.Settings(methods=('ours', 'magic'))
    with pytest.raises(ValueError):
        ap.Settings(prior_std=0.0)
    with pytest.raises(ValueError, match='scene kinds'):
        ap.Settings(kinds=('garage',))
    with pytest.raises(ValueError):
        ap.main(trials=0, quick=True, out_dir='/nonexistent-never-written')


@pytest.mark.slow
def test_quick_experiment_runs_all_methods(tmp_path):
    """The CI setting end to end: three methods in the room, online mapping, real QP."""
    out = tmp_path / 'active-perception'
    summary = ap.main(quick=True, out_dir=str(out), progress=lambda m: None, steps=45)
    res = json.loads((out / 'results.json').read_text())['results']
    assert {r['method'] for r in res} == set(ap.METHODS) | {ap.KNOWN_MAP}
    for r in res:
        assert not r['collided']
        assert r['qp_failures'] <= 0.05 * r['steps']    # braking fallbacks stay rare
        assert np.isfinite(r['mean_h_s']) and r['steps'] == 45
        assert r['path_length'] > 0.1                   # it moved
        assert r['map_size'] > 0
    by = {r['method']: r for r in res}
    assert by['safety-only']['path_length'] > 1.0      # nothing holds the baseline back
    assert by['safety-only']['perception_rows'] == 0
    assert by['ours']['perception_rows'] > 0            # the utility gave rows
    assert np.isfinite(by['ours']['mean_h_p'])
    assert by['ours']['perception_periods'] > 0 and 0 < by['ours']['row_share'] <= 1
    assert by['caap']['perception_rows'] > 0
    assert by['known-map']['perception_rows'] == 0 and by['known-map']['path_length'] > 1.0
    # the reference starts certain; safety-only's neighbourhood is the prior's std for a while
    assert by['known-map']['mean_sigma_near'] < 0.2 < by['safety-only']['mean_sigma_near']
    table = (out / 'table.md').read_text()
    assert 'goal time [s]' in table and 'caap' in table and 'Targets' in table
    for fig in summary['figures']:
        assert (out / fig).stat().st_size > 1000


def test_the_car_runs_the_same_loop_through_its_drive_encoding():
    """dynamics='ackermann': the kinematic bicycle, its inputs sent as AckermannDrive through
    the simulator's servo, ours' perception row in its QP (the steering carries the yaw)."""
    from semsafe_ros.control.dynamics import Ackermann
    s = ap.Settings(dynamics='ackermann', dt=0.05, steps=40, camera_every=6,
                    perception_every=6, actuator_delay=0.05, kinds=('room',))
    offered = []
    with ap.recorded_steps(lambda x, u_ref, bv, row, r, sent: offered.append(
            (np.asarray(x).copy(), row is not None, sent is not None))):
        tr = ap.run_trial(s, 'room', 1, 'ours', keep_barrier=True)
    assert len(tr.h_s) == 40 and not tr.collided
    assert all(len(x) == 4 for x, _, _ in offered)             # (x, y, theta, v)
    assert max(x[3] for x, _, _ in offered) > 0.1               # it drove off
    assert np.all(np.abs(tr.u[:, 1]) <= Ackermann().tan_max + 1e-9)
    assert any(sent for _, _, sent in offered)                  # a perception row reached the QP
    assert tr.summary['perception_rows'] > 0 and math.isnan(tr.summary['slowed_fraction'])
    hs = tr.barrier.evaluate_batch(tr.pose[-1:, :3] * [1, 1, 0] + [0, 0, s.height])
    assert np.isfinite(hs['bound_low']).all()
    with pytest.raises(ValueError, match='dynamics'):
        ap.Settings(dynamics='hovercraft')
    with pytest.raises(ValueError):
        ap.Settings(actuator_delay=-0.1)


def test_a_failing_perception_evaluation_is_no_row_not_a_crash(monkeypatch):
    from semsafe_ros.perception import utility

    def broken(self, *a, **k):
        raise ValueError('nominal path has non-finite waypoints')
    monkeypatch.setattr(utility.PerceptionUtility, 'evaluate', broken)
    s = ap.Settings.quick(steps=9)
    tr = ap.run_trial(s, 'room', 0, 'ours')
    assert tr.summary['perception_errors'] >= 1
    assert tr.summary['perception_rows'] == 0 and len(tr.h_s) == 9
    assert not tr.collided


def test_camera_fov_setting():
    """hfov_deg 0 keeps the original focal length; otherwise fx gives that horizontal FOV."""
    assert ap.camera_intrinsics(ap.Settings()).fx == pytest.approx(131.25)
    for fov in (30.0, 45.0, 90.0):
        c = ap.camera_intrinsics(ap.Settings(hfov_deg=fov))
        assert math.degrees(2 * math.atan2(c.width / 2, c.fx)) == pytest.approx(fov)
        assert c.fx == c.fy
    with pytest.raises(ValueError):
        ap.Settings(hfov_deg=180.0)
    with pytest.raises(ValueError):
        ap.Settings(info_noise_scale=0.0)


def test_information_noise_scales_a_views_information():
    """Every sigma times k: one view's H_i (mapper and utility alike) is 1/k^2 of the default."""
    import torch
    from semsafe_ros.map import GaussianMap
    from semsafe_ros.render.camera import PinholeCamera
    from semsafe_ros.render.information import SensorNoise, position_information
    assert ap.information_noise(1.0) is None
    n = ap.information_noise(10.0)
    d = SensorNoise()
    assert n.depth_sigma0 == pytest.approx(10 * d.depth_sigma0)
    assert n.depth_sigma_quad == pytest.approx(10 * d.depth_sigma_quad)
    assert n.color_sigma == pytest.approx(10 * d.color_sigma)
    rng = np.random.default_rng(0)
    means = np.column_stack([rng.uniform(-0.5, 0.5, 30), rng.uniform(-0.3, 0.3, 30),
                             rng.uniform(1.5, 2.5, 30)])
    g = GaussianMap.from_covariances(means, np.repeat(0.003 * np.eye(3)[None], 30, 0),
                                     opacity=np.full(30, 0.9))
    g.colors = rng.uniform(0, 1, (30, 3))
    cam = PinholeCamera(40.0, 40.0, 19.5, 14.5, 40, 30)
    torch.set_num_threads(1)
    H1 = np.asarray(position_information(g, cam, np.eye(4), SensorNoise()))
    H10 = np.asarray(position_information(g, cam, np.eye(4), n))
    seen = np.trace(H1, axis1=1, axis2=2) > 0
    assert seen.sum() > 10
    np.testing.assert_allclose(H10[seen], H1[seen] / 100.0, rtol=1e-3, atol=1e-9)


def test_trigger_needs_an_uncertain_gaussian_near_the_path_ahead():
    from semsafe_ros.map import GaussianMap
    means = np.array([[2.0, 0.5, 0.25], [2.0, 2.0, 0.25], [-1.0, 0.0, 0.25]])
    g = GaussianMap.from_covariances(means, np.repeat(1e-4 * np.eye(3)[None], 3, 0),
                                     opacity=np.full(3, 0.9))
    path = np.column_stack([np.linspace(0, 10, 101), np.zeros(101), np.zeros(101)])
    x = np.array([0.0, 0.0, 0.0])
    s = ap.Settings(trigger_sigma=0.5, trigger_radius=0.8, horizon=3.0)
    # near the path ahead and uncertain: a row
    assert ap.uncertain_ahead(x, path, g, np.array([0.9, 0.0, 0.0]), s)
    # near but observed; uncertain but 2 m off the path; uncertain but behind beyond 0.8 m
    assert not ap.uncertain_ahead(x, path, g, np.array([0.3, 0.0, 0.0]), s)
    assert not ap.uncertain_ahead(x, path, g, np.array([0.0, 1.0, 0.0]), s)
    assert not ap.uncertain_ahead(x, path, g, np.array([0.0, 0.0, 1.0]), s)
    # beyond the horizon: the robot at x = -2 sees the path only to x = 1
    assert not ap.uncertain_ahead(np.array([-2.0, 0.0, 0.0]), path, g,
                                  np.array([0.9, 0.0, 0.0]), s)
    # off: always a row; no path: none
    assert ap.uncertain_ahead(x, path, g, np.zeros(3), ap.Settings())
    assert not ap.uncertain_ahead(x, None, g, np.ones(3), s)


def test_facing_trigger_ignores_surfaces_turned_away_from_the_path():
    """trigger_facing: an uncertain Gaussian near the path counts only if its normal faces
    the path (a wall's back face, normal away from the path, cannot be observed from it)."""
    from semsafe_ros.map import GaussianMap
    g = GaussianMap.from_covariances(np.array([[2.0, 0.5, 0.25]]), 1e-4 * np.eye(3)[None],
                                     opacity=np.array([0.9]))
    path = np.column_stack([np.linspace(0, 10, 101), np.zeros(101), np.zeros(101)])
    x = np.array([0.0, 0.0, 0.0])
    s = ap.Settings(trigger_sigma=0.5, trigger_radius=0.8, horizon=3.0, trigger_facing=True)
    sig = np.array([0.9])
    g.normals = np.array([[0.0, -1.0, 0.0]])      # faces the path (at y = 0)
    assert ap.uncertain_ahead(x, path, g, sig, s)
    g.normals = np.array([[0.0, 1.0, 0.0]])       # turned away from it
    assert not ap.uncertain_ahead(x, path, g, sig, s)
    assert ap.uncertain_ahead(x, path, g, sig, ap.Settings(trigger_sigma=0.5))   # not asked
    g.normals = None                              # no normals: counts as facing
    assert ap.uncertain_ahead(x, path, g, sig, s)


def test_slowed_fraction_counts_steps_below_the_nominal_speed():
    tr = _trial('room', 0, 'safety-only', 1.0)
    assert tr.summary['slowed_fraction'] == 0.0
    tr.u_ref[:, 0] = 0.5
    tr.u[:, 0] = 0.5
    tr.u[:4, 0] = 0.3        # 4 of 10 steps 0.2 m/s below the nominal
    tr.u[4, 0] = 0.47        # within 0.05: not counted
    assert ap.summarise_trial(tr)['slowed_fraction'] == pytest.approx(0.4)


def test_paired_report_compares_runs_both_reached():
    trials = []
    for seed, (o, n) in enumerate([(10, 20), (30, 20), (40, math.inf), (math.inf, 15)]):
        trials += [_trial('room', seed, 'ours', o), _trial('room', seed, 'safety-only', n)]
    rep = ap.paired_report([t.summary for t in trials]).splitlines()
    ours = next(line for line in rep if line.startswith('ours'))
    assert 'reached 3/4' in ours
    assert 'the 2 runs both reached: median 1.00 (range 0.50-1.50)' in ours
    assert 'reached where safety-only did not: 1, the reverse: 1' in ours
    assert any(line.startswith('safety-only: reached 3/4') for line in rep)
    _, _, notes = ap.tables(ap.Settings(kinds=('room',), seeds=4, methods=('ours', 'safety-only')),
                            trials)
    assert 'Per run' in notes and 'runs both reached' in notes


def _value(info, grad, masked=5):
    from semsafe_ros.perception.utility import PerceptionValue
    return PerceptionValue(info=info, h_p=info - 0.2, grad_pose=np.asarray(grad, float),
                           masked=masked, visible=masked, rendered=masked, time_ms=0.0)


def test_an_evaluation_without_information_gives_no_row():
    """skip_empty_rows (default): no masked Gaussian, or I = 0 with a zero gradient, is no
    row; I > 0 or a non-zero gradient is; skip_empty_rows=False sends every row as before."""
    s, old = ap.Settings(), ap.Settings(skip_empty_rows=False)
    assert s.skip_empty_rows
    assert ap.ours_row(_value(0.0, np.zeros(4)), s) is None
    assert ap.ours_row(_value(0.0, np.zeros(4), masked=0), s) is None
    h_p, grad = ap.ours_row(_value(0.0, [0, 0, 0, 0.3]), s)   # on the edge of the view
    assert h_p == pytest.approx(-0.2) and grad[3] == 0.3
    h_p, _ = ap.ours_row(_value(0.5, np.zeros(4)), s)
    assert h_p == pytest.approx(0.3)
    h_p, grad = ap.ours_row(_value(0.0, np.zeros(4)), old)     # the old behaviour
    assert h_p == pytest.approx(-0.2) and not grad.any()


def test_yaw_only_row_keeps_the_heading_part_of_the_gradient_alone():
    """ours_position_gradient=False: the row steers the camera only (d h_p / d yaw), as
    CAAP's default, so driving past what the camera looks at cannot brake the robot."""
    v = _value(0.4, [-2.4, 0.7, 0.1, 0.9])
    h_full, g_full = ap.ours_row(v, ap.Settings(ours_position_gradient=True))
    h_yaw, g_yaw = ap.ours_row(v, ap.Settings(ours_position_gradient=False))
    assert h_full == h_yaw == pytest.approx(0.2)
    np.testing.assert_array_equal(g_full, [-2.4, 0.7, 0.1, 0.9])
    np.testing.assert_array_equal(g_yaw, [0.0, 0.0, 0.0, 0.9])
    assert ap.ours_row(_value(0.0, np.zeros(4)), ap.Settings(ours_position_gradient=False)) \
        is None


def test_utility_looking_away_from_the_mask_gives_no_row():
    """The real utility: a wall on the path behind the camera (I = 0, zero gradient) and a
    path far from every Gaussian (no masked one) give no row; facing the wall gives one."""
    from semsafe_ros.perception.utility import PerceptionParams, PerceptionUtility
    from semsafe_ros.render.synthetic import plane_map
    torch = pytest.importorskip('torch')
    torch.set_num_threads(1)
    g = plane_map((2.0, 0.0, 0.0), (0, 1, 0), (0, 0, 1), 1.0, 1.0, 0.08, thickness=0.005,
                  rng=np.random.default_rng(0))
    g.info = np.zeros((len(g), 3, 3))
    s = ap.Settings()
    u = PerceptionUtility(g, params=PerceptionParams(resolution=(40, 30), reg=s.reg,
                                                     info_threshold=s.info_threshold))
    along = np.array([[1.7, -0.5, 0.0], [1.7, 0.5, 0.0]])
    facing = u.evaluate([0, 0, 0, 0.0], path=along)
    away = u.evaluate([0, 0, 0, np.pi], path=along)
    far = u.evaluate([0, 0, 0, 0.0], path=np.array([[-5.0, 5.0, 0.0], [-6.0, 5.0, 0.0]]))
    assert facing.info > 0 and ap.ours_row(facing, s) is not None
    assert away.masked > 0 and away.info == 0.0 and ap.ours_row(away, s) is None
    assert far.masked == 0 and ap.ours_row(far, s) is None
    assert ap.ours_row(away, ap.Settings(skip_empty_rows=False))[0] == pytest.approx(
        -s.info_threshold)


def test_empty_evaluations_leave_the_qp_without_a_perception_row(monkeypatch):
    """In the loop: an evaluation without information is no row (h_p nan, not binding, row
    share 0); with skip_empty_rows=False the same evaluation is a slack-only row, h_p = -I_c."""
    from semsafe_ros.perception import utility

    def empty(self, pose, path=None, ids=None, gradient=True):
        return utility.PerceptionValue(info=0.0, h_p=-self.params.info_threshold,
                                       grad_pose=np.zeros(4), masked=0, visible=0, rendered=0,
                                       time_ms=0.0)
    monkeypatch.setattr(utility.PerceptionUtility, 'evaluate', empty)
    s = ap.Settings.quick(steps=12, perception_every=3)
    tr = ap.run_trial(s, 'room', 0, 'ours')
    sm = tr.summary
    assert sm['perception_periods'] == 4 and sm['empty_rows_skipped'] == 4
    assert sm['row_share'] == 0.0 and sm['perception_rows'] == 0
    assert np.isnan(tr.h_p).all() and not tr.binding.any() and math.isnan(sm['mean_h_p'])
    old = ap.run_trial(ap.Settings.quick(steps=12, perception_every=3, skip_empty_rows=False,
                                         ours_yield_to_safety=False), 'room', 0, 'ours')
    assert old.summary['row_share'] == 1.0 and old.summary['empty_rows_skipped'] == 0
    assert old.summary['perception_rows'] == 12
    assert old.summary['mean_h_p'] == pytest.approx(-s.info_threshold)


def test_row_share_in_the_summary_and_table():
    tr = _trial('room', 0, 'ours', 10.0)
    assert math.isnan(tr.summary['row_share'])          # no periods recorded
    tr.period_rows = np.array([True, False, True, True])
    assert ap.summarise_trial(tr)['row_share'] == pytest.approx(0.75)
    tr.summary = ap.summarise_trial(tr)
    table, _, notes = ap.tables(ap.Settings(kinds=('room',), seeds=1, methods=('ours',)), [tr])
    assert 'row share' in table.splitlines()[0]
    assert '| 0.75 |' in next(line for line in table.splitlines() if '| ours |' in line)
    assert 'row share: fraction of the perception periods' in notes


def test_runs_without_any_row_are_left_out_of_the_mean_h_p_median():
    trials = [_trial('room', 0, 'ours', 10.0, h_p=0.3), _trial('room', 1, 'ours', 10.0,
                                                               h_p=math.nan),
              _trial('room', 2, 'ours', 10.0, h_p=0.1)]
    assert math.isnan(trials[1].summary['mean_h_p'])
    _, _, notes = ap.tables(ap.Settings(kinds=('room',), seeds=3, methods=('ours',)), trials)
    assert 'median mean h_p 0.2 (met, 1 of 3 runs without any row left out)' in notes


def test_recorded_steps_sees_every_step_and_restores_the_step():
    # the trace scripts' hook: one record per control step of run_trial, the step restored
    # afterwards (also when the trial raises)
    a = ap.trial_parser('t').parse_args(['room', '0', 'ours', '--set', 'steps=6'])
    s = ap.trial_settings(a)
    assert s.steps == 6 and (a.kind, a.seed, a.method) == ('room', 0, 'ours')
    step, rec = ap.step_with_row, []
    with ap.recorded_steps(lambda x, u_ref, bv, row, r, sent: rec.append((np.array(x), r.u))):
        tr = ap.run_trial(s, a.kind, a.seed, a.method)
    assert ap.step_with_row is step
    assert len(rec) == len(tr.h_s) == 6
    np.testing.assert_allclose([u for _, u in rec], tr.u)
    with pytest.raises(RuntimeError):
        with ap.recorded_steps(lambda *args: None):
            raise RuntimeError('trial failed')
    assert ap.step_with_row is step
    with pytest.raises(SystemExit):
        ap.trial_parser('t').parse_args(['room', '0', 'nobody'])



def test_risk_std_normal_takes_the_informed_direction_of_a_surface(room):
    """A view informs a wall Gaussian along its normal only: 'max' keeps the prior's in-plane
    std, 'normal' the informed one; a Gaussian without a normal gets the largest either way."""
    from semsafe_ros.map import GaussianMap
    from semsafe_ros.safety.avar import c_epsilon
    s = ap.Settings()
    maps = ap._Maps(s, (room.bounds[0], room.bounds[1]))
    g = GaussianMap.from_covariances(np.array([[2.0, 2.0, 0.5], [3.0, 2.0, 0.5]]),
                                     np.broadcast_to(1e-6 * np.eye(3), (2, 3, 3)),
                                     opacity=np.full(2, 0.9))
    g.info = np.zeros((2, 3, 3))
    g.info[:, 0, 0] = 1.0 / 0.01 ** 2 - s.reg       # std 1 cm along x, the prior's in y, z
    g.normals = np.array([[-1.0, 0.0, 0.0], [0.0, 0.0, 0.0]])   # the second: no normal
    g.invalidate()
    c = c_epsilon(s.epsilon)
    assert uncertainty_clearance(g, maps.bp, 'max') == pytest.approx([c * s.prior_std] * 2,
                                                                       rel=1e-6)
    normal = uncertainty_clearance(g, maps.bp, 'normal')
    assert normal[0] == pytest.approx(c * 0.01, rel=1e-3)
    assert normal[1] == pytest.approx(c * s.prior_std, rel=1e-6)
    with pytest.raises(ValueError):
        ap.Settings(risk_std='min')

@pytest.mark.parametrize('seed', [0, 3])
def test_hall_doorway_is_what_the_map_knows_of_it(seed):
    """The hall scene's design: its doorway is on the plain inflation's path and on the known
    map's risk-grid path, and off the risk-grid path of the partial prior (the way round the
    partition's end, 1.5-2x as long)."""
    from semsafe_ros.control.planner import ReplanningPlanner, path_length
    from semsafe_ros.sim.scenes import make_scene
    scene = make_scene('hall', seed)
    s = ap.Settings()
    direct = float(np.linalg.norm(scene.goal[:2] - scene.start[:2]))
    lengths = {}
    for method in ('safety-only', ap.KNOWN_MAP):
        maps = ap._Maps(s, (scene.bounds[0], scene.bounds[1]))
        maps.update(ap.start_map(scene, s, method, seed)[0])
        planner = ReplanningPlanner(maps.grid)
        plan = planner.update(scene.start[:2], scene.goal[:2])
        assert plan is not None and not planner.last.relaxed
        lengths[method] = path_length(plan)
        if method == 'safety-only':
            plain = ap.plain_path(planner, scene.start[:2], scene.goal[:2])
            assert path_length(plain) < 1.15 * direct
    assert lengths[ap.KNOWN_MAP] < 1.15 * direct
    assert lengths['safety-only'] > 1.4 * direct


def test_barrier_check_opens_risk_cells_the_barrier_clears():
    """risk_check='barrier': of the cells only the risk radii block, those where the barrier's
    min_i rho_i at robot height reaches the plain inflation's margin are let through, and
    nothing else changes."""
    from semsafe_ros.sim.scenes import make_scene
    scene = make_scene('office', 0)
    bounds = (scene.bounds[0], scene.bounds[1])
    blocked = {}
    for check in ('none', 'barrier'):
        s = ap.Settings(risk_check=check)
        maps = ap._Maps(s, bounds)
        maps.update(ap.start_map(scene, s, 'safety-only', 0)[0])
        blocked[check] = maps.grid.blocked.copy()
    g = maps.grid
    opened = blocked['none'] & ~blocked['barrier']
    assert opened.any() and not (blocked['barrier'] & ~blocked['none']).any()
    assert not (opened & (g.infl_base > 0)).any()
    ij = np.argwhere(g.risk_band())
    P = np.column_stack([g.center_of(ij), np.full(len(ij), s.height)])
    ok = maps.barrier.min_rho(P) >= s.inflation_margin
    assert np.array_equal(opened[ij[:, 0], ij[:, 1]], ok) and 0 < ok.sum() < len(ok)
    with pytest.raises(ValueError):
        ap.Settings(risk_check='nope')


def test_the_car_held_at_room_0s_start_backs_up_out_of_it():
    """Room 0's start leaves the car no room for the turn its path takes: the safety row holds
    it at h_s ~ 0 facing furniture. With backup_hold it reverses and turns out of there; with
    0 it stands (the runs before the back-up)."""
    kw = dict(dynamics='ackermann', dt=0.05, steps=200, camera_every=6, perception_every=6,
              actuator_delay=0.05, kinds=('room',))
    held = ap.run_trial(ap.Settings(backup_hold=0.0, **kw), 'room', 0, 'safety-only')
    freed = ap.run_trial(ap.Settings(**kw), 'room', 0, 'safety-only')
    for tr in (held, freed):
        assert not tr.collided and tr.clearance.min() > 0
    assert held.summary['backups'] == 0 and freed.summary['backups'] >= 1
    yaw = lambda tr: np.unwrap(tr.pose[:, 3])
    # held: it stays where the row stopped it, its heading barely turned; freed: the
    # multi-point turn swings the heading round and the car leaves the spot
    assert np.ptp(held.pose[40:, 0]) < 0.05 and np.ptp(yaw(held)[40:]) < 0.1
    assert np.ptp(yaw(freed)) > 0.5
    assert np.linalg.norm(freed.pose[-1, :2] - held.pose[-1, :2]) > 0.3
