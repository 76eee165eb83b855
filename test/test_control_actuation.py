"""QP input -> AckermannDrive / TwistStamped numbers."""
import math

import numpy as np
import pytest

from semsafe_ros.control.actuation import ackermann_drive, ackermann_input_from_drive, twist
from semsafe_ros.control.dynamics import Ackermann, DoubleIntegrator, Unicycle


def test_ackermann_drive_fields_and_round_trip():
    car = Ackermann(wheelbase=0.3, v_max=1.0, steer_max=0.4)
    x = np.array([0, 0, 0, 0.5])
    cmd = ackermann_drive(car, x, np.array([0.8, math.tan(0.2)]), 0.1, steering_rate_max=2.0)
    assert cmd.speed == pytest.approx(0.58) and cmd.acceleration == pytest.approx(0.8)
    assert cmd.steering_angle == pytest.approx(0.2) and cmd.steering_angle_velocity == 2.0
    assert np.allclose(ackermann_input_from_drive(car, x, cmd, 0.1), [0.8, math.tan(0.2)])
    # Speed clamped to the limit; steering clamped to the lock.
    cmd = ackermann_drive(car, np.array([0, 0, 0, 0.99]), np.array([1.0, 5.0]), 0.1)
    assert cmd.speed == pytest.approx(1.0) and cmd.steering_angle == pytest.approx(0.4)
    # Braking through zero ends at rest, not in reverse.
    cmd = ackermann_drive(car, np.array([0, 0, 0, 0.1]), np.array([-2.0, 0.0]), 0.1)
    assert cmd.speed == 0.0 and cmd.acceleration == pytest.approx(2.0)


def test_stop_and_nan_give_zero_speed():
    car = Ackermann()
    for cmd in (ackermann_drive(car, np.array([0, 0, 0, 0.5]), np.zeros(2), 0.1, stop=True),
                ackermann_drive(car, np.array([0, 0, 0, np.nan]), np.zeros(2), 0.1)):
        assert cmd.speed == 0.0 and cmd.acceleration == car.a_brake and cmd.steering_angle == 0.0
    assert twist(Unicycle(), np.zeros(3), np.array([np.nan, 1.0])).linear_x == 0.0
    with pytest.raises(ValueError):
        ackermann_drive(car, np.zeros(4), np.zeros(2), 0.0)


def test_twist_for_unicycle_and_ackermann():
    t = twist(Unicycle(), np.zeros(3), np.array([0.4, -0.3]))
    assert (t.linear_x, t.angular_z) == (0.4, -0.3)
    car = Ackermann(wheelbase=0.5)
    t = twist(car, np.array([0, 0, 0, 0.6]), np.array([0.0, 0.25]), dt=0.05)
    assert t.linear_x == pytest.approx(0.6) and t.angular_z == pytest.approx(0.6 * 0.25 / 0.5)
    with pytest.raises(TypeError):
        twist(DoubleIntegrator(), np.zeros(6), np.zeros(3))
