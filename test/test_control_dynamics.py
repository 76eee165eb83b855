"""Dynamics models and CBF rows: integration, bounds, braking, Lie derivatives vs finite differences."""
import math

import numpy as np
import pytest

from semsafe_ros.control.analytic import Sphere, SoftMin, Wall
from semsafe_ros.control.dynamics import Ackermann, DoubleIntegrator, Unicycle, make_dynamics
from semsafe_ros.control.rows import RowGains, barrier_rates, perception_row, safety_row

MODELS = [
    (DoubleIntegrator(a_max=2.0), np.array([0.1, -0.2, 0.3, 0.4, -0.1, 0.2]), np.array([0.5, -1.0, 0.3])),
    (Unicycle(v_max=1.0, z=0.3), np.array([0.2, -0.1, 0.7]), np.array([0.6, -0.9])),
    (Ackermann(z=0.3), np.array([0.2, -0.1, 0.7, 0.6]), np.array([0.5, 0.3])),
    (Ackermann(z=0.3), np.array([-0.3, 0.4, 2.5, -0.25]), np.array([0.4, -0.35])),   # reversing
]


@pytest.mark.parametrize('dyn,x,u', MODELS, ids=lambda v: getattr(v, 'name', ''))
def test_step_matches_vector_field(dyn, x, u):
    dt = 1e-6
    fd = (dyn.step(x, u, dt) - x) / dt
    assert np.allclose(fd, dyn.xdot(x, u), atol=1e-4)


@pytest.mark.parametrize('dyn,x,u', MODELS, ids=lambda v: getattr(v, 'name', ''))
def test_exact_or_rk4_step_matches_fine_euler(dyn, x, u):
    # One 0.2 s step against 20000 explicit Euler substeps of the vector field.
    xe = x.copy()
    for _ in range(20000):
        xe = xe + 1e-5 * dyn.xdot(xe, u)
    xs = dyn.step(x, u, 0.2)
    d = xs - xe
    if dyn.n in (3, 4):
        d[2] = (d[2] + math.pi) % (2 * math.pi) - math.pi
    assert np.abs(d).max() < 1e-3


def test_ackermann_speed_limits_and_braking_stops_without_reversing():
    car = Ackermann(v_min=-0.3, v_max=1.0, a_max=1.0, a_brake=2.0)
    x = np.array([0.0, 0.0, 0.0, 0.0])
    for _ in range(500):  # full throttle within the bounds for 5 s
        lo, hi = car.input_bounds(x)
        x = car.step(x, np.array([hi[0], 0.0]), 0.01)
        assert car.v_min - 1e-9 <= x[3] <= car.v_max + 1e-9
    assert x[3] > 0.95
    lo, hi = car.input_bounds(x)
    assert lo[0] == pytest.approx(-2.0) and hi[1] == pytest.approx(math.tan(car.steer_max))
    for _ in range(200):
        u = car.brake_input(x, dt=0.01)
        lo, hi = car.input_bounds(x)
        assert np.all(u >= lo - 1e-12) and np.all(u <= hi + 1e-12)
        x = car.step(x, u, 0.01)
        assert x[3] >= 0.0
    assert x[3] == pytest.approx(0.0, abs=1e-9)
    # Reverse: braking is a positive acceleration, the speed-increasing limit is a_max.
    lo, hi = car.input_bounds(np.array([0, 0, 0, -0.2]))
    assert lo[0] == pytest.approx(-0.5) and hi[0] == pytest.approx(2.0)   # k_v (v_min - v) = -0.5
    lo, hi = car.input_bounds(np.zeros(4))
    assert lo[0] == pytest.approx(-1.0) and hi[0] == pytest.approx(1.0)


def test_brake_inputs_steer_toward_ascent():
    uni = Unicycle()
    u = uni.brake_input(np.array([0, 0, 0.0]), ascent=np.array([0.0, 1.0, 0.0]), dt=0.1)
    assert u[0] == 0.0 and u[1] > 0
    car = Ackermann()
    u = car.brake_input(np.array([0, 0, 0.0, 0.5]), ascent=np.array([0.0, -1.0, 0.0]))
    assert u[0] < 0 and u[1] < 0
    di = DoubleIntegrator(a_max=2.0)
    u = di.brake_input(np.array([0, 0, 0, 1.0, 1.0, 0]), dt=0.01)
    assert np.allclose(u, [-2.0, -2.0, 0.0])


def test_make_dynamics_and_validation():
    assert make_dynamics('unicycle', v_max=2.0).v_max == 2.0
    with pytest.raises(ValueError):
        make_dynamics('hovercraft')
    with pytest.raises(ValueError):
        Ackermann(steer_max=2.0)
    with pytest.raises(ValueError):
        RowGains(k1=-1.0)


def _h_along(dyn, barrier, x, u, dt):
    """h at x(t) for t in (-dt, 0, dt), integrating the vector field (backward with -dt)."""
    return [barrier.evaluate(dyn.position(dyn.step(x, u, s)))[0] if s else barrier.evaluate(dyn.position(x))[0]
            for s in (-dt, 0.0, dt)]


@pytest.mark.parametrize('dyn,x,u', MODELS, ids=lambda v: getattr(v, 'name', ''))
def test_safety_row_is_the_barrier_condition(dyn, x, u):
    barrier = SoftMin([Sphere([1.0, 0.5, 0.3], 0.3), Sphere([-0.5, 1.0, 0.0], 0.2),
                       Wall([0, -1.0, 0], [0.2, 1.0, 0.1])], beta=8.0)
    h, g, H = barrier.evaluate(dyn.position(x))
    gains = RowGains(gamma_s=1.3, k1=1.7, k2=2.9)
    a, b = safety_row(dyn, x, h, g, H, gains)
    dt = 1e-4
    hm, h0, hp = _h_along(dyn, barrier, x, u, dt)
    hdot_fd = (hp - hm) / (2 * dt)
    hddot_fd = (hp - 2 * h0 + hm) / dt ** 2
    hdot, hddot = barrier_rates(dyn, x, u, g, H)
    assert hdot == pytest.approx(hdot_fd, rel=1e-4, abs=1e-6)
    if hddot is None:   # relative degree 1
        assert a @ u - b == pytest.approx(hdot + gains.gamma_s * h, rel=1e-9, abs=1e-12)
    else:
        assert hddot == pytest.approx(hddot_fd, rel=2e-3, abs=2e-3)
        lhs = hddot + (gains.k1 + gains.k2) * hdot + gains.k1 * gains.k2 * h
        assert a @ u - b == pytest.approx(lhs, rel=1e-9, abs=1e-12)


@pytest.mark.parametrize('dyn,x,u', MODELS[1:], ids=lambda v: getattr(v, 'name', ''))
def test_perception_row_uses_yaw_derivative(dyn, x, u):
    # h_p(pose) = w . pose + small curvature; the camera turns with the robot.
    w = np.array([0.3, -0.7, 0.2, 0.9])

    def h_p(pose):
        return float(w @ pose + 0.1 * math.sin(pose[3]))

    def grad(pose):
        return w + np.array([0, 0, 0, 0.1 * math.cos(pose[3])])

    pose = dyn.pose(x)
    a, b = perception_row(dyn, x, h_p(pose), grad(pose), RowGains(gamma_p=0.7))
    dt = 1e-6
    rate = (h_p(dyn.pose(dyn.step(x, u, dt))) - h_p(pose)) / dt
    assert a @ u - b == pytest.approx(rate + 0.7 * h_p(pose), rel=1e-4, abs=1e-5)
    assert abs(a[1]) > 0  # the turn input moves the camera


def test_perception_row_rejects_wrong_shape():
    with pytest.raises(ValueError):
        perception_row(Unicycle(), np.zeros(3), 0.0, np.zeros(3), RowGains())
