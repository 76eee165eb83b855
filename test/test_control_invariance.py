"""Forward invariance of {h_s >= 0} in closed loop, progress, and the Ackermann braking limit."""
import math

import numpy as np
import pytest

from semsafe_ros.control.analytic import SoftMin, Sphere, Wall
from semsafe_ros.control.cbf_qp import INFEASIBLE, CbfQpController, QpParams
from semsafe_ros.control.closed_loop import GoalNominal, run_closed_loop
from semsafe_ros.control.dynamics import Ackermann, DoubleIntegrator, Unicycle
from semsafe_ros.control.nominal import PDGoal, PurePursuit
from semsafe_ros.control.planner import GridParams, OccupancyGrid, ReplanningPlanner
from semsafe_ros.control.rows import RowGains

DT = 0.02
SPHERES = [([0.0, 0.0, 0.0], 0.35), ([0.6, 0.7, 0.0], 0.25), ([-0.5, -0.8, 0.1], 0.3)]


def scene(beta=25.0):
    parts = [Sphere(c, r) for c, r in SPHERES] + [Wall([0, -1.6, 0], [0, 1, 0]), Wall([0, 1.6, 0], [0, -1, 0])]
    return SoftMin(parts, beta=beta)


def true_clearance(bar, P):
    return np.array([bar.min_part(p) for p in P])


def random_endpoints(rng, bar, z=0.0, min_h=0.1):
    while True:
        s = np.r_[rng.uniform(-1.8, -1.2), rng.uniform(-1.2, 1.2), z]
        g = np.r_[rng.uniform(1.2, 1.8), rng.uniform(-1.2, 1.2), z]
        if bar.evaluate(s)[0] > min_h and bar.evaluate(g)[0] > min_h:
            return s, g


def model(name):
    return {'double-integrator': DoubleIntegrator(a_max=2.0), 'unicycle': Unicycle(v_max=0.6),
            'ackermann': Ackermann(v_max=0.6, a_max=1.0, a_brake=2.0)}[name]


@pytest.mark.parametrize('name', ['double-integrator', 'unicycle', 'ackermann'])
def test_invariance_with_a_nominal_that_drives_through_obstacles(name):
    """Nominal aims straight at the goal through the obstacles: only the filter keeps h_s >= 0."""
    rng = np.random.default_rng({'double-integrator': 1, 'unicycle': 2, 'ackermann': 3}[name])
    bar = scene()
    for trial in range(5):
        dyn = model(name)
        s, g = random_endpoints(rng, bar)
        ctl = CbfQpController(dyn, QpParams(gains=RowGains(gamma_s=2.0, k1=2.0, k2=3.0), dt=DT))
        if isinstance(dyn, DoubleIntegrator):
            x0 = np.r_[s, rng.uniform(-0.3, 0.3, 3)]
            pd = PDGoal(v_max=0.8)
            nominal = lambda x: pd(dyn, x, g)  # noqa: E731
        else:
            x0 = np.r_[s[:2], math.atan2(g[1] - s[1], g[0] - s[0])] if isinstance(dyn, Unicycle) else \
                np.r_[s[:2], math.atan2(g[1] - s[1], g[0] - s[0]), 0.0]
            path = np.linspace(s[:2], g[:2], 40)
            pp = PurePursuit(v_des=0.6)
            nominal = lambda x: pp(dyn, x, path)  # noqa: E731
        log = run_closed_loop(dyn, ctl, bar.evaluate, nominal, x0, g, 500, DT)
        assert log.h_s.min() >= -2e-3, (trial, log.h_s.min())
        assert true_clearance(bar, log.positions).min() >= -2e-3   # soft-min <= true min distance
        assert np.all(np.isfinite(log.u))
        lo_hi = [dyn.input_bounds(x) for x in log.states[:-1]]
        assert all(np.all(u >= lo - 1e-9) and np.all(u <= hi + 1e-9) for u, (lo, hi) in zip(log.u, lo_hi))


def analytic_grid(params):
    """Occupancy grid from points on the analytic spheres' equators and the walls (a stand-in map)."""
    pts = []
    for c, r in SPHERES:
        a = np.linspace(0, 2 * np.pi, 200, endpoint=False)
        pts.append(np.c_[c[0] + r * np.cos(a), c[1] + r * np.sin(a), np.zeros(200)])
    xs = np.linspace(-2.5, 2.5, 300)
    pts += [np.c_[xs, np.full(300, y), np.zeros(300)] for y in (-1.6, 1.6)]
    P = np.vstack(pts)
    grid = OccupancyGrid((-2.5, -2.5), (100, 100), params)
    grid.add(P, np.ones(len(P)))
    return grid


@pytest.mark.parametrize('name', ['unicycle', 'ackermann', 'double-integrator'])
def test_goal_progress_and_deviation_with_planned_nominal(name):
    rng = np.random.default_rng(11)
    bar = scene()
    progress, deviation = [], []
    for trial in range(3):
        dyn = model(name)
        s, g = random_endpoints(rng, bar, min_h=0.25)
        ctl = CbfQpController(dyn, QpParams(gains=RowGains(gamma_s=2.0, k1=2.0, k2=3.0), dt=DT))
        if isinstance(dyn, DoubleIntegrator):
            nominal = GoalNominal(dyn, g, pd=PDGoal(v_max=0.6))
            x0 = np.r_[s, 0, 0, 0]
        else:
            planner = ReplanningPlanner(analytic_grid(GridParams(resolution=0.05, robot_radius=0.1,
                                                                 inflation_margin=0.1)))
            nominal = GoalNominal(dyn, g, planner, pursuit=PurePursuit(v_des=0.6))
            yaw = math.atan2(g[1] - s[1], g[0] - s[0])
            x0 = np.r_[s[:2], yaw] if isinstance(dyn, Unicycle) else np.r_[s[:2], yaw, 0.0]
        log = run_closed_loop(dyn, ctl, bar.evaluate, nominal, x0, g, 700, DT)
        m = log.metrics(planar=not isinstance(dyn, DoubleIntegrator))
        assert m['min_h_s'] >= -2e-3
        progress.append(m['goal_progress'])
        deviation.append(m['control_deviation'])
    # A filter that never moves would be trivially safe: the planned runs must get there.
    if name == 'double-integrator':
        assert np.mean(progress) > 0.6   # PD straight at the goal can stall behind a sphere
    else:
        assert min(progress) > 0.9, progress
    assert all(np.isfinite(deviation))


def test_ackermann_inside_braking_distance_does_the_best_possible():
    """Started faster than the wall allows: the HOCBF is infeasible; the controller brakes at
    its limit and steers away, so the closest approach is no worse than straight braking."""
    car = Ackermann(v_max=1.0, a_brake=1.0)
    bar = Wall([1.0, 0, 0], [-1.0, 0.0, 0.0])          # wall x = 1 ahead
    v0, h0 = 1.0, 0.3                                   # braking distance v^2 / (2 a) = 0.5 > 0.3
    x0 = np.array([1.0 - h0, 0.0, 0.0, v0])
    ctl = CbfQpController(car, QpParams(dt=DT))
    log = run_closed_loop(car, ctl, bar.evaluate, lambda x: np.array([1.0, 0.0]), x0, [5, 0, 0], 200, DT,
                          stop_at_goal=False)
    assert log.status[0] == INFEASIBLE and log.u[0, 0] == pytest.approx(-1.0)
    straight_braking = h0 - v0 ** 2 / (2 * car.a_brake)   # -0.2: a collision no input can avoid
    assert straight_braking < 0
    assert log.h_s.min() >= straight_braking - 1e-3      # the best possible, reported honestly
    # It stops, then the filter (feasible again) backs away: h recovers instead of staying < 0.
    assert log.states[-1, 3] <= 1e-9 and log.h_s[-1] > log.h_s.min() + 1e-3
    assert log.ok[-50:].all()
