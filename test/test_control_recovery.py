"""BackUpRecovery: a car held against the barrier backs up with the opposite lock, and the
CBF-QP keeps the back-up safe (closed loop on analytic walls, the car's body balls)."""
import math

import numpy as np
import pytest

from semsafe_ros.control.analytic import SoftMin, Wall
from semsafe_ros.control.body import CarFootprint, body_point
from semsafe_ros.control.cbf_qp import CbfQpController, QpParams
from semsafe_ros.control.dynamics import Ackermann, Unicycle
from semsafe_ros.control.nominal import PurePursuit
from semsafe_ros.control.recovery import BackUpRecovery, RecoveryParams

CAR = Ackermann()
BODY = CarFootprint.of(CAR.wheelbase, 0.2)
DT = 0.05
# the path leaves the start at a right angle to the car's heading: turning at full lock swings
# the car's front into the wall ahead
PATH = np.stack([np.zeros(41), np.linspace(0.0, 4.0, 41)], axis=1)


def wall_at(x_face, normal):
    """The barrier of a ball of the body's radius against a wall face at x = x_face."""
    return Wall(point=(x_face - math.copysign(BODY.ball_radius, -normal), 0.0, 0.0),
                normal=(normal, 0.0, 0.0))


def drive(barrier, hold, seconds=30.0, **params):
    """(states, h of the lowest body ball per step, the recovery) of the closed loop."""
    pp = PurePursuit(lookahead=1.5, v_des=0.5)
    ctrl = CbfQpController(CAR, QpParams(dt=DT))
    rec = BackUpRecovery(CAR, RecoveryParams(hold_time=hold, **params))
    x = np.zeros(4)
    X, H = [x], []
    for k in range(int(seconds / DT)):
        (h, g, hess), d = min(((barrier.evaluate(body_point(x, d, 0.0)), d)
                               for d in BODY.offsets), key=lambda v: v[0][0])
        H.append(h)
        u_ref = rec.update(k * DT, x, pp(CAR, x, PATH), h, g, d)
        r = ctrl.step(x, u_ref, (h, g, hess), safety_offset=d)
        assert r.ok, r.status
        x = CAR.step(x, r.u, DT)
        X.append(x)
        if x[1] > 2.5:
            break
    return np.array(X), np.array(H), rec


def test_without_backing_up_the_car_stands_off_at_the_wall():
    X, H, rec = drive(wall_at(1.0, -1.0), hold=0.0)
    assert X[-1, 1] < 0.5 and abs(X[-1, 3]) < 1e-3 and rec.backups == 0
    assert H.min() >= -1e-6


def test_backing_up_frees_the_car_and_stays_safe():
    X, H, rec = drive(wall_at(1.0, -1.0), hold=2.0)
    assert X[-1, 1] > 2.5                      # round the turn and up the path
    assert rec.backups >= 1 and (X[:, 3] < -0.05).any()
    assert H.min() >= -1e-6


def test_a_wall_behind_stops_the_back_up():
    # a back-up of 1 m with a wall 0.03 m behind the rear ball at the start: the rear ball
    # becomes the lowest and its row stops the reverse short of the wall
    rear = BODY.offsets[0] - BODY.ball_radius - 0.03
    walls = SoftMin([wall_at(1.0, -1.0), wall_at(rear, 1.0)], beta=50.0)
    X, H, rec = drive(walls, hold=2.0, seconds=30.0, back_distance=1.0, max_time=6.0)
    assert rec.backups >= 1 and (X[:, 3] < -0.05).any()
    assert H.min() >= -1e-6
    tail = X[:, 0] + BODY.offsets[0] * np.cos(X[:, 2]) - BODY.ball_radius   # rear ball edge
    assert tail.min() >= rear - 1e-6
    assert X[-1, 1] > 2.5          # the back-up ends at max_time, and the car gets out


def held_state():
    return np.array([0.0, 0.0, 0.0, 0.0])


def test_held_needs_rest_low_h_a_forward_nominal_and_forward_lowering_h():
    rec = BackUpRecovery(CAR)
    ahead = np.array([-1.0, 0.0, 0.0])           # h falls going forward (+x)
    x, u = held_state(), np.array([1.0, 0.3])
    assert rec.held(x, u, 0.0, ahead, 0.4)
    assert not rec.held(np.array([0, 0, 0, 0.3]), u, 0.0, ahead, 0.4)     # moving
    assert not rec.held(x, np.array([-1.0, 0.3]), 0.0, ahead, 0.4)        # nominal brakes
    assert not rec.held(x, u, 0.5, ahead, 0.4)                            # h not low
    assert not rec.held(x, u, 0.0, -ahead, 0.4)                           # forward frees it
    assert not rec.held(x, u, math.nan, ahead, 0.4)
    # at the front ball the steering turns the point: sideways h falls only with that turn
    left = np.array([0.0, -1.0, 0.0])            # h falls toward +y
    assert rec.held(x, np.array([1.0, CAR.tan_max]), 0.0, left, 0.4)
    assert not rec.held(x, np.array([1.0, -CAR.tan_max]), 0.0, left, 0.4)


def test_backs_up_after_the_hold_with_the_opposite_lock_for_its_distance():
    p = RecoveryParams(hold_time=1.0, back_distance=0.3, back_speed=0.2)
    rec = BackUpRecovery(CAR, p)
    x, u, g = held_state(), np.array([1.0, 0.4]), np.array([-1.0, 0.0, 0.0])
    assert np.array_equal(rec.update(0.0, x, u, 0.0, g), u)
    assert np.array_equal(rec.update(0.9, x, u, 0.0, g), u)
    out = rec.update(1.0, x, u, 0.0, g)
    assert rec.backing and rec.backups == 1
    assert out[0] < 0 and out[1] == pytest.approx(-CAR.tan_max)
    mid = np.array([-0.2, 0.0, 0.1, -0.2])       # reversing, 0.2 m gone
    assert rec.update(2.0, mid, u, 0.3, -g)[0] == pytest.approx(0.0, abs=1e-9)  # at speed
    done = np.array([-0.31, 0.0, 0.1, -0.2])
    assert np.array_equal(rec.update(2.5, done, u, 0.3, -g), u) and not rec.backing
    # straight back when the nominal steers straight
    rec = BackUpRecovery(CAR, p)
    rec.update(0.0, x, np.array([1.0, 0.0]), 0.0, g)
    assert rec.update(1.0, x, np.array([1.0, 0.0]), 0.0, g)[1] == 0.0


def test_a_back_up_ends_after_max_time():
    rec = BackUpRecovery(CAR, RecoveryParams(hold_time=0.5, max_time=2.0))
    x, u, g = held_state(), np.array([1.0, 0.4]), np.array([-1.0, 0.0, 0.0])
    rec.update(0.0, x, u, 0.0, g)
    rec.update(0.5, x, u, 0.0, g)
    assert rec.backing
    assert rec.update(2.4, x, np.array([-0.5, 0.0]), 0.0, g)[0] < 0       # still backing
    assert np.array_equal(rec.update(2.6, x, np.array([-0.5, 0.0]), 0.0, g), [-0.5, 0.0])


def test_off_models_and_parameters():
    x, u, g = held_state(), np.array([1.0, 0.4]), np.array([-1.0, 0.0, 0.0])
    for rec in (BackUpRecovery(CAR, RecoveryParams(hold_time=0.0)),
                BackUpRecovery(Ackermann(v_min=0.0), RecoveryParams(hold_time=0.1))):
        assert not rec.enabled
        assert all(np.array_equal(rec.update(t, x, u, 0.0, g), u) for t in (0.0, 1.0, 5.0))
    with pytest.raises(TypeError, match='Ackermann'):
        BackUpRecovery(Unicycle())
    for bad in (dict(back_distance=0.0), dict(back_speed=-1.0), dict(hold_time=math.nan),
                dict(min_speed=0.0), dict(max_time=0.0)):
        with pytest.raises(ValueError, match='recovery'):
            RecoveryParams(**bad)
