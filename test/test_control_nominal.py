"""Nominal controllers: PD to goal and pure pursuit (curvature and speed limits)."""
import math

import numpy as np
import pytest

from semsafe_ros.control.dynamics import Ackermann, DoubleIntegrator, Unicycle
from semsafe_ros.control.nominal import PDGoal, PurePursuit


def test_pd_reaches_goal_within_limits():
    dyn = DoubleIntegrator(a_max=1.0)
    pd = PDGoal(v_max=0.5)
    x = np.zeros(6)
    goal = np.array([1.0, -0.5, 0.3])
    for _ in range(1500):
        u = pd(dyn, x, goal)
        assert np.abs(u).max() <= 1.0 + 1e-12
        x = dyn.step(x, u, 0.01)
        assert np.linalg.norm(x[3:]) <= 0.5 + 0.05
    assert np.linalg.norm(x[:3] - goal) < 0.02


@pytest.mark.parametrize('dyn', [Unicycle(v_max=0.5, omega_max=1.0), Ackermann(v_max=0.5)], ids=lambda d: d.name)
def test_pure_pursuit_follows_a_curved_path_within_limits(dyn):
    s = np.linspace(0, 1.5 * math.pi, 200)
    path = np.c_[2 * np.sin(s / 1.5), 2 - 2 * np.cos(s / 1.5)]     # a 2-radius arc
    pp = PurePursuit(lookahead=0.3, v_des=0.5)
    x = np.array([0.0, 0.0, 0.0]) if isinstance(dyn, Unicycle) else np.array([0.0, 0, 0, 0])
    dist = []
    for _ in range(2500):
        u = pp(dyn, x, path)
        lo, hi = dyn.input_bounds(x)
        assert np.all(u >= lo - 1e-9) and np.all(u <= hi + 1e-9)
        x = dyn.step(x, u, 0.01)
        dist.append(np.min(np.linalg.norm(path - x[:2], axis=1)))
    assert max(dist) < 0.1                                  # stays on the path
    assert np.linalg.norm(x[:2] - path[-1]) < 0.1          # and ends at its end
    speed = u[0] if isinstance(dyn, Unicycle) else x[3]
    assert abs(speed) < 0.05


def test_pure_pursuit_turns_in_place_or_at_full_lock_for_targets_behind():
    path = np.array([[0.0, 0.0], [-1.0, 0.0]])
    u = PurePursuit()(Unicycle(omega_max=1.2), np.array([0.0, 0.0, 0.1]), path)
    assert u[0] == 0.0 and abs(u[1]) == pytest.approx(1.2)
    car = Ackermann()
    u = PurePursuit()(car, np.array([0.0, 0.0, 0.1, 0.0]), path)
    assert abs(u[1]) == pytest.approx(car.tan_max)
    with pytest.raises(TypeError):
        PurePursuit()(DoubleIntegrator(), np.zeros(6), path)


def test_ackermann_reaches_a_goal_inside_its_turning_circle_by_reversing():
    car = Ackermann(v_min=-0.3, v_max=0.5)            # min turning radius L / tan(0.45) = 0.68
    goal = np.array([0.2, 0.35])
    path = np.linspace([0.0, 0.0], goal, 10)
    pp = PurePursuit(lookahead=0.3, v_des=0.4)
    x = np.array([0.0, 0.0, 0.0, 0.0])
    reversed_ = False
    for _ in range(3000):
        u = pp(car, x, path)
        x = car.step(x, u, 0.01)
        reversed_ |= x[3] < -0.05
        if np.linalg.norm(x[:2] - goal) < pp.goal_tolerance:
            break
    assert reversed_ and np.linalg.norm(x[:2] - goal) < pp.goal_tolerance
    # Without reverse the same car can only circle.
    forward_only = Ackermann(v_min=0.0, v_max=0.5)
    x = np.array([0.0, 0.0, 0.0, 0.0])
    pp.reset()
    best = np.inf
    for _ in range(3000):
        x = forward_only.step(x, pp(forward_only, x, path), 0.01)
        best = min(best, np.linalg.norm(x[:2] - goal))
    assert best > pp.goal_tolerance
