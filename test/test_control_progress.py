"""ProgressGuard: the perception row yields after a stall, for the hold, and only then."""
import math

import numpy as np
import pytest

from semsafe_ros.control.progress import ProgressGuard, ProgressParams


def run(guard, positions, dt=0.1):
    return [guard.update(k * dt, p) for k, p in enumerate(positions)]


def test_moving_robot_keeps_its_row():
    g = ProgressGuard(ProgressParams(window=2.0, min_progress=0.1, hold=1.0))
    out = run(g, [(0.05 * k, 0.0) for k in range(100)])     # 0.5 m/s
    assert all(out) and g.stalls == 0


def test_stall_leaves_the_row_out_for_the_hold_then_measures_afresh():
    g = ProgressGuard(ProgressParams(window=2.0, min_progress=0.1, hold=1.0))
    out = run(g, [(1.0, 2.0)] * 60)                          # standing still for 6 s
    first_off = out.index(False)
    assert first_off == 20                                   # after 2 s without progress
    assert not any(out[20:30]) and all(out[30:40])           # 1 s out, then back
    assert out[40] is False and g.stalls == 2                # still stuck: 2 s later again


def test_turning_in_place_then_driving_ends_the_stall():
    g = ProgressGuard(ProgressParams(window=2.0, min_progress=0.1, hold=1.0))
    still = [(0.0, 0.0)] * 25
    drive = [(0.05 * k, 0.0) for k in range(1, 60)]
    out = run(g, still + drive)
    assert g.stalls == 1 and all(out[35:])


def test_off_and_time_going_back():
    g = ProgressGuard(ProgressParams(window=0.0))
    assert all(run(g, [(0.0, 0.0)] * 100))
    g = ProgressGuard(ProgressParams(window=1.0, hold=1.0))
    assert all(g.update(t, (0.0, 0.0)) for t in np.arange(0.0, 0.95, 0.1))
    assert g.update(0.0, (0.0, 0.0))                         # a replayed clock restarts
    with pytest.raises(ValueError):
        ProgressParams(window=math.nan)
    with pytest.raises(ValueError):
        ProgressParams(min_progress=-1.0)
