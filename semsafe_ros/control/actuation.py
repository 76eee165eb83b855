"""From the QP's input to what the vehicle takes, as plain numbers (the ROS node fills messages).

- :func:`ackermann_drive`: ``ackermann_msgs/AckermannDrive`` fields. The QP
  input of the Ackermann model is (a, tan(steer)); the drive command is the
  speed set-point one period ahead, ``v + a dt`` (clamped to the model's speed
  limits), the magnitude of the acceleration (AckermannDrive's
  ``acceleration`` is the rate at which the speed set-point may be reached),
  the steering angle ``atan(u_2)`` and the steering-angle velocity limit.
  A ``stop`` (unusable state) commands speed 0 at the braking limit.
- :func:`twist`: ``geometry_msgs/TwistStamped`` fields (linear.x,
  angular.z) for ros2_controllers' ackermann steering controller (reference
  ``v`` and ``omega = v tan(steer) / L``) or for a unicycle base.

The steering angle is not rate limited here: changing the certified command
after the QP would void its guarantee; the servo's slew limit goes in
``steering_angle_velocity`` for the car's low-level controller to apply.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .dynamics import Ackermann, Unicycle


@dataclass
class DriveCommand:
    speed: float
    acceleration: float
    steering_angle: float
    steering_angle_velocity: float
    jerk: float = 0.0

    @property
    def finite(self) -> bool:
        return all(math.isfinite(v) for v in (self.speed, self.acceleration,
                                              self.steering_angle, self.steering_angle_velocity))


@dataclass
class TwistCommand:
    linear_x: float
    angular_z: float


def ackermann_drive(car: Ackermann, x, u, dt: float, steering_rate_max: float = 0.0,
                    stop: bool = False) -> DriveCommand:
    """AckermannDrive fields for input u = (a, tan(steer)) applied at state x for one period dt."""
    if not dt > 0:
        raise ValueError(f'dt must be > 0, got {dt}')
    x = np.asarray(x, float)
    u = np.asarray(u, float)
    if stop or not (np.all(np.isfinite(x)) and np.all(np.isfinite(u))):
        return DriveCommand(0.0, float(car.a_brake), 0.0, float(steering_rate_max))
    v = float(x[3])
    speed = float(np.clip(v + float(u[0]) * dt, car.v_min, car.v_max))
    if v > 0 > speed or v < 0 < speed:   # a brake ends at rest within the period
        speed = 0.0
    steer = math.atan(float(np.clip(u[1], -car.tan_max, car.tan_max)))
    return DriveCommand(speed, abs(float(u[0])), steer, float(steering_rate_max))


def twist(dyn, x, u, dt: float = 0.0, stop: bool = False) -> TwistCommand:
    """TwistStamped (linear.x, angular.z) for a unicycle input (v, omega) or an Ackermann input."""
    x = np.asarray(x, float)
    u = np.asarray(u, float)
    if stop or not (np.all(np.isfinite(x)) and np.all(np.isfinite(u))):
        return TwistCommand(0.0, 0.0)
    if isinstance(dyn, Unicycle):
        return TwistCommand(float(u[0]), float(u[1]))
    if isinstance(dyn, Ackermann):
        speed = ackermann_drive(dyn, x, u, dt if dt > 0 else 1e-3).speed
        return TwistCommand(speed, speed * float(np.clip(u[1], -dyn.tan_max, dyn.tan_max)) / dyn.wheelbase)
    raise TypeError(f'no twist command for {type(dyn).__name__}')


def ackermann_input_from_drive(car: Ackermann, x, cmd: DriveCommand, dt: float) -> np.ndarray:
    """Inverse of :func:`ackermann_drive` (for tests, logs and replay): (a, tan(steer))."""
    return np.array([(cmd.speed - float(x[3])) / dt, math.tan(cmd.steering_angle)])
