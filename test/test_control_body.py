"""The car's body points: the footprint's balls, the row at a point ahead of the axle."""
import math

import numpy as np
import pytest

from semsafe_ros.control.body import CarFootprint, body_point, critical_point
from semsafe_ros.control.cbf_qp import CbfQpController, QpParams
from semsafe_ros.control.dynamics import Ackermann, Unicycle
from semsafe_ros.control.rows import RowGains, safety_row


def _quadratic():
    """A smooth barrier h(c) = h0 + q . c + c^T Q c / 2 with its gradient and Hessian."""
    Q = np.array([[-1.3, 0.4, 0.0], [0.4, -0.7, 0.0], [0.0, 0.0, 0.0]])
    q = np.array([0.3, -0.5, 0.0])

    def f(c):
        c = np.asarray(c, float)
        return 0.8 + q @ c + 0.5 * c @ Q @ c, q + Q @ c, Q
    return f


@pytest.mark.parametrize('offset', [0.0, 0.44])
def test_body_point_row_is_the_hocbf_when_the_steering_is_held(offset):
    """With u constant over time, a . u - b equals h_ddot + (k1 + k2) h_dot + k1 k2 h of the
    body point's barrier along the car's motion (finite differences of the integrated car)."""
    car = Ackermann(z=0.25)
    g = RowGains()
    f = _quadratic()
    x0 = np.array([0.2, -0.1, 0.7, 0.6])
    u = np.array([0.4, math.tan(0.3)])
    hs, dt = [], 1e-4
    x = x0.copy()
    for _ in range(3):
        hs.append(f(body_point(x, offset, car.z))[0])
        x = car.step(x, u, dt)
    h0, h1, h2 = hs
    h_dot = (-3 * h0 + 4 * h1 - h2) / (2 * dt)
    h_ddot = (h0 - 2 * h1 + h2) / dt ** 2
    h, grad, hess = f(body_point(x0, offset, car.z))
    a, b = safety_row(car, x0, h, grad, hess, g, offset=offset, curvature=u[1])
    lhs = h_ddot + (g.k1 + g.k2) * h_dot + g.k1 * g.k2 * h
    assert float(a @ u - b) == pytest.approx(lhs, abs=2e-3)


def test_offset_zero_is_the_axle_row_and_the_footprint_is_covered():
    car = Ackermann(z=0.25)
    f = _quadratic()
    x = np.array([0.2, -0.1, 0.7, 0.6])
    h, grad, hess = f(body_point(x, 0.0, car.z))
    a0, b0 = safety_row(car, x, h, grad, hess, RowGains())
    a1, b1 = safety_row(car, x, h, grad, hess, RowGains(), offset=0.0, curvature=0.4)
    assert np.allclose(a0, a1) and b0 == pytest.approx(b1)
    fp = CarFootprint.of(0.33, 0.2)
    # every point of the rectangle lies in some ball
    X, Y = np.meshgrid(np.linspace(-fp.rear_overhang, fp.length - fp.rear_overhang, 41),
                       np.linspace(-0.5 * fp.width, 0.5 * fp.width, 11))
    d = np.hypot(X.ravel()[:, None] - fp.offsets[None], Y.ravel()[:, None])
    assert (d.min(axis=1) <= fp.ball_radius + 1e-12).all()
    with pytest.raises(ValueError):
        CarFootprint(0.5, 0.3, rear_overhang=0.6)


def test_critical_point_is_the_lowest_ball_and_the_controller_brakes_for_it():
    """A wall 0.5 m ahead of the axle: the front ball is the critical point, and the row
    built there holds a car that the axle's row alone lets drive on."""
    from semsafe_ros.safety.barrier import BarrierValue

    def wall(p):   # h = distance to the plane x = 1 minus the ball radius
        h = 1.0 - p[0] - 0.265
        return BarrierValue(h, np.array([-1.0, 0, 0]), np.zeros((3, 3)), h, h, h, 1, 1,
                            np.asarray(p, float), 10.0)
    car = Ackermann(z=0.25)
    fp = CarFootprint.of(car.wheelbase, 0.2)
    x = np.array([0.2, 0.0, 0.0, 0.3])
    val, d = critical_point(wall, x, fp.offsets, car.z)
    assert d == pytest.approx(fp.offsets.max()) and val.bound_low < 0.1
    ctrl = CbfQpController(car, QpParams(dt=0.05))
    u_ref = np.array([1.0, 0.0])
    axle = ctrl.step(x, u_ref, wall(body_point(x, 0.0, car.z)))
    body = ctrl.step(x, u_ref, val, safety_offset=d)
    assert axle.ok and body.ok
    assert axle.u[0] > 0.5 and body.u[0] < -0.5     # it brakes for the front of the car
    with pytest.raises(ValueError, match='safety_offset'):
        CbfQpController(Unicycle(), QpParams(dt=0.05)).step(
            np.zeros(3), np.zeros(2), wall(np.zeros(3)), safety_offset=0.3)
