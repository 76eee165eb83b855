"""The perception row yields to the safety row (Settings.ours_yield_to_safety)."""
import math

import numpy as np
import pytest

from semsafe_ros.experiments import active_perception as ap


def _qp():
    from semsafe_ros.control.cbf_qp import CbfQpController, QpParams
    from semsafe_ros.control.dynamics import Unicycle
    return CbfQpController(Unicycle(v_max=0.5, omega_max=1.5), QpParams(dt=0.1))


# The room 2 stand-off in miniature: heading into an obstacle (d h_s / d forward = -0.3,
# h_s small), pure pursuit asks for v = 0.5 and a left turn of 0.37 rad/s, and the yaw-only
# perception row (h_p ~ 0, d h_p / d yaw = -7) holds omega at about 0.
X = np.array([3.66, 2.30, 0.0])
U_REF = np.array([0.5, 0.37])
ROW = (-0.01, np.array([0.0, 0.0, 0.0, -7.0]))


def _safety(h_s, forward):
    return (h_s, np.array([forward, 0.0, 0.0]), np.zeros((3, 3)))


def test_without_yield_the_row_holds_the_heading_against_the_turn():
    r, sent = ap.step_with_row(_qp(), X, U_REF, _safety(0.005, -0.3), ROW, False)
    assert sent is ROW and 'perception' in r.active and 'safety' in r.active
    assert abs(r.u[1]) < 0.05 and r.u[0] < 0.05      # no turn, no speed: the stand-off


def test_yield_sends_the_safety_answer_where_the_safety_row_binds():
    r, sent = ap.step_with_row(_qp(), X, U_REF, _safety(0.005, -0.3), ROW, True)
    assert sent is None and 'perception' not in r.active
    assert r.u[1] == pytest.approx(U_REF[1], abs=1e-4)   # the turn the task asks for
    assert r.u[0] == pytest.approx(0.005 / 0.3, rel=1e-3)   # the safety cap gamma h_s / |.|


def test_yield_keeps_the_row_where_the_barrier_leaves_the_nominal_free():
    free = _safety(0.8, 0.2)      # moving away from the obstacle: the safety row is slack
    r, sent = ap.step_with_row(_qp(), X, U_REF, free, ROW, True)
    plain, _ = ap.step_with_row(_qp(), X, U_REF, free, ROW, False)
    assert sent is ROW and 'perception' in r.active
    np.testing.assert_allclose(r.u, plain.u, atol=1e-9)
    assert r.u[1] < 0.05       # the row turns the camera as before


def test_no_row_is_no_row_either_way():
    for y in (False, True):
        r, sent = ap.step_with_row(_qp(), X, U_REF, _safety(0.8, 0.2), None, y)
        assert sent is None and r.u[1] == pytest.approx(U_REF[1], abs=1e-4)


def test_perception_min_h_s_reaches_the_qp_and_drops_the_row():
    """Settings.perception_min_h_s is QpParams.perception_min_h_s: below it no row is sent
    (and none is recorded)."""
    from semsafe_ros.control.cbf_qp import CbfQpController, QpParams
    from semsafe_ros.control.dynamics import Unicycle
    assert ap.Settings().perception_min_h_s == -math.inf
    ctrl = CbfQpController(Unicycle(), QpParams(dt=0.1, perception_min_h_s=0.15))
    r, sent = ap.step_with_row(ctrl, X, U_REF, _safety(0.05, -0.3), ROW, False)
    assert sent is None and 'perception' not in r.active


def test_the_trial_reports_the_yielded_fraction():
    s = ap.Settings.quick(steps=12, perception_every=3, ours_yield_to_safety=True)
    tr = ap.run_trial(s, 'room', 0, 'ours')
    assert 0.0 <= tr.summary['yielded_fraction'] <= 1.0
    off = ap.run_trial(ap.Settings.quick(steps=12, perception_every=3,
                                         ours_yield_to_safety=False), 'room', 0, 'ours')
    assert off.summary['yielded_fraction'] == 0.0


def test_defaults_are_the_yaw_only_row_that_yields_and_the_table_says_so():
    s = ap.Settings()
    assert s.ours_yield_to_safety and not s.ours_position_gradient
    _, _, notes = ap.tables(s, [])
    assert "ours' row with its yaw part alone, held back where the safety row binds" in notes
    _, _, old = ap.tables(ap.Settings(ours_position_gradient=True, ours_yield_to_safety=False),
                          [])
    assert "ours' row with its full pose gradient," in old


def test_keep_turn_sends_the_turn_the_task_asks_for():
    """ours_keep_turn: where the answer without the row turns and the row's answer turns
    less that way, the answer without the row is sent; a row that turns further is kept."""
    free = _safety(0.8, 0.2)                      # the safety row is slack
    assert not ap.Settings().ours_keep_turn
    held, _ = ap.step_with_row(_qp(), X, U_REF, free, ROW, True)
    assert held.u[1] < 0.05                      # the row holds the left turn back
    r, sent = ap.step_with_row(_qp(), X, U_REF, free, ROW, True, keep_turn=True)
    assert sent is None and r.u[1] == pytest.approx(U_REF[1], abs=1e-4)
    further = (-0.2, np.array([0.0, 0.0, 0.0, 1.0]))   # asks for omega >= 0.2 + more
    r, sent = ap.step_with_row(_qp(), X, np.array([0.5, 0.1]), free, further, True,
                               keep_turn=True)
    assert sent is further and r.u[1] > 0.1 + 1e-3
