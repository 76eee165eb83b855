"""The CBF-QP: piqp's answer against an exact active-set enumeration, fallback, NaN, slack behaviour."""
import itertools
from types import SimpleNamespace

import numpy as np
import pytest

from semsafe_ros.control.analytic import Sphere, SoftMin
from semsafe_ros.control.cbf_qp import (CHECK_FAILED, INFEASIBLE, NAN_INPUT, SOLVED, CbfQpController,
                                        QpParams)
from semsafe_ros.control.dynamics import Ackermann, DoubleIntegrator, Unicycle
from semsafe_ros.control.rows import RowGains, perception_row, safety_row


def exact_qp(u_ref, lam, rows, lo, hi):
    """Enumerate active sets of min 1/2|u-u_ref|^2 + lam/2 d^2, rows (a, coef_d, b): a.u + coef_d d >= b."""
    m = len(u_ref)
    n = m + 1
    P = np.diag(np.r_[np.ones(m), lam])
    c = np.r_[-u_ref, 0.0]
    lo_z, hi_z = np.r_[lo, 0.0], np.r_[hi, np.inf]
    cons = [(np.r_[a, cd], b) for a, cd, b in rows]
    best, best_z = np.inf, None
    for bound_choice in itertools.product(*[(None, 'lo', 'hi') if j < m else (None, 'lo') for j in range(n)]):
        for row_set in itertools.product((False, True), repeat=len(cons)):
            E, e = [], []
            for j, bc in enumerate(bound_choice):
                if bc:
                    E.append(np.eye(n)[j])
                    e.append(lo_z[j] if bc == 'lo' else hi_z[j])
            for (g, b), on in zip(cons, row_set):
                if on:
                    E.append(g)
                    e.append(b)
            if E:
                E, e = np.array(E), np.array(e)
                K = np.block([[P, E.T], [E, np.zeros((len(e), len(e)))]])
                try:
                    sol = np.linalg.solve(K, np.r_[-c, e])
                except np.linalg.LinAlgError:
                    continue
                z = sol[:n]
            else:
                z = np.linalg.solve(P, -c)
            if np.any(z < lo_z - 1e-9) or np.any(z > hi_z + 1e-9):
                continue
            if any(g @ z < b - 1e-9 for g, b in cons):
                continue
            cost = 0.5 * z @ P @ z + c @ z
            if cost < best - 1e-12:
                best, best_z = cost, z
    return best_z


def random_case(rng, dyn):
    if isinstance(dyn, DoubleIntegrator):
        x = np.r_[rng.uniform(-1, 1, 3), rng.uniform(-1, 1, 3)]
        u_ref = rng.uniform(-3, 3, 3)
    elif isinstance(dyn, Unicycle):
        x = np.r_[rng.uniform(-1, 1, 2), rng.uniform(-np.pi, np.pi)]
        u_ref = np.r_[rng.uniform(-0.2, 1.0), rng.uniform(-2, 2)]
    else:
        x = np.r_[rng.uniform(-1, 1, 2), rng.uniform(-np.pi, np.pi), rng.uniform(-0.3, 1.0)]
        u_ref = np.r_[rng.uniform(-3, 2), rng.uniform(-1, 1)]
    bar = SoftMin([Sphere(rng.uniform(-1.5, 1.5, 3), rng.uniform(0.1, 0.5)) for _ in range(3)], beta=10.0)
    safety = bar.evaluate(dyn.position(x))
    perception = (rng.uniform(-0.5, 0.5), rng.normal(size=4)) if rng.random() < 0.7 else None
    return x, u_ref, safety, perception


@pytest.mark.parametrize('dyn', [DoubleIntegrator(), Unicycle(v_min=-0.2), Ackermann()], ids=lambda d: d.name)
def test_piqp_matches_exact_active_set_solution(dyn):
    rng = np.random.default_rng(7)
    params = QpParams(gains=RowGains(gamma_s=1.5, k1=1.5, k2=2.5), lambda_delta=4.0)
    ctl = CbfQpController(dyn, params)
    counts = {SOLVED: 0, INFEASIBLE: 0}
    for _ in range(60):
        x, u_ref, safety, perception = random_case(rng, dyn)
        r = ctl.step(x, u_ref, safety, perception)
        lo, hi = dyn.input_bounds(x)
        a_s, b_s = safety_row(dyn, x, *safety, params.gains)
        rows = [(a_s, 0.0, b_s)]
        if perception is not None:
            a_p, b_p = perception_row(dyn, x, perception[0], perception[1], params.gains)
            rows.append((a_p, 1.0, b_p))
        z = exact_qp(u_ref, params.lambda_delta, rows, lo, hi)
        counts[r.status] = counts.get(r.status, 0) + 1
        if z is None:
            assert r.status == INFEASIBLE and not r.ok and r.fallback_used
        else:
            assert r.status == SOLVED and r.ok, r.status
            # Interior point: ~1e-5 where a constraint is active with a zero multiplier.
            assert np.allclose(r.u, z[:-1], atol=1e-4), (r.u, z)
            assert r.delta == pytest.approx(z[-1], abs=1e-4)
            assert r.safety_margin >= -1e-6
        assert np.all(r.u >= lo - 1e-9) and np.all(r.u <= hi + 1e-9)
    assert counts[SOLVED] >= 30


def test_safety_row_never_relaxed_for_perception():
    dyn = Unicycle()
    ctl = CbfQpController(dyn)
    x = np.array([0.0, 0.0, 0.0])
    # Obstacle ahead (wall at x = 0.1), perception wants to drive forward fast.
    safety = (0.1, np.array([-1.0, 0, 0]), np.zeros((3, 3)))
    perception = (-1.0, np.array([5.0, 0, 0, 0]))
    r = ctl.step(x, np.array([0.5, 0.0]), safety, perception)
    assert r.ok and r.u[0] == pytest.approx(0.1, abs=1e-6)   # v <= gamma h = 0.1
    assert r.delta > 0 and 'safety' in r.active and 'perception' in r.active
    # Without the conflict the slack is zero and u follows the reference.
    r = ctl.step(x, np.array([0.05, 0.3]), safety, (1.0, np.array([0.0, 0, 0, 0.1])))
    assert r.ok and r.delta == pytest.approx(0.0, abs=1e-6) and np.allclose(r.u, [0.05, 0.3], atol=1e-5)
    assert r.active == ()


def test_perception_row_dropped_close_to_obstacles():
    # perception wants to turn hard; with perception_min_h_s = 0.15 it may only while
    # h_s >= 0.15: closer, the reference passes unchanged (the safety row is slack here)
    dyn = Unicycle()
    ctl = CbfQpController(dyn, QpParams(perception_min_h_s=0.15))
    x = np.zeros(3)
    perception = (-1.0, np.array([0.0, 0, 0, 5.0]))
    u_ref = np.array([0.05, 0.0])
    grad = np.array([-1.0, 0, 0])
    far = ctl.step(x, u_ref, (0.5, grad, np.zeros((3, 3))), perception)
    assert far.ok and 'perception' in far.active and far.u[1] > 0.1
    near = ctl.step(x, u_ref, (0.1, grad, np.zeros((3, 3))), perception)
    assert near.ok and near.h_p is None and near.delta == 0.0 and np.allclose(near.u, u_ref, atol=1e-5)
    # the default keeps the row at any h_s
    r = CbfQpController(dyn).step(x, u_ref, (0.1, grad, np.zeros((3, 3))), perception)
    assert 'perception' in r.active


def test_infeasible_brakes_and_flags():
    car = Ackermann(a_brake=1.0)
    ctl = CbfQpController(car)
    x = np.array([0.0, 0.0, 0.0, 1.0])
    # Wall 0.05 ahead at 1 m/s: no admissible deceleration keeps the HOCBF row.
    safety = (0.05, np.array([-1.0, 0.2, 0]), np.zeros((3, 3)))
    r = ctl.step(x, np.array([1.0, 0.0]), safety)
    assert r.status == INFEASIBLE and not r.ok and r.fallback_used and not r.stop
    assert r.u[0] == pytest.approx(-1.0)              # hardest braking
    assert r.u[1] == pytest.approx(np.tan(car.steer_max))  # toward the ascent direction (+y)
    assert not np.allclose(r.u, r.u_ref)


def ridge(h, spike=-100.0):
    """A soft-min ridge across the car's heading h from anything: the switching term makes
    e^T H e very negative; the Gaussians' own Hessians (hessian_mean) are flat."""
    hess = np.diag([spike, 0.0, 0.0])
    return SimpleNamespace(h_s=h, bound_low=h, bound_high=h, grad=np.array([0.0, 1.0, 0.0]),
                           hessian=hess, hessian_mean=np.zeros((3, 3)))


def test_a_ridge_far_from_anything_is_retried_with_the_mean_hessian():
    car = Ackermann()
    x, u_ref = np.array([0.0, 0.0, 0.0, 0.5]), np.array([0.0, 0.01])
    never = CbfQpController(car, QpParams(mean_hessian_retry_h=np.inf))
    r = never.step(x, u_ref, ridge(0.5))
    assert r.status == INFEASIBLE and r.fallback_used           # full brake, full lock
    assert abs(r.u[1]) == pytest.approx(car.tan_max)
    r = CbfQpController(car).step(x, u_ref, ridge(0.5))
    assert r.ok and r.status == SOLVED and 'safety_mean_hessian' in r.active
    assert r.u == pytest.approx(u_ref, abs=1e-6)                 # the flat row lets it through
    # near an obstacle, or without the mean Hessian, the exact row's fallback stays
    assert CbfQpController(car).step(x, u_ref, ridge(0.05)).status == INFEASIBLE
    bv = ridge(0.5)
    assert CbfQpController(car).step(x, u_ref, (bv.h_s, bv.grad, bv.hessian)).status == INFEASIBLE
    # and a row the mean Hessian cannot meet either still falls back
    bad = ridge(0.5)
    bad.hessian_mean = bad.hessian
    assert CbfQpController(car).step(x, u_ref, bad).status == INFEASIBLE
    with pytest.raises(ValueError, match='mean_hessian_retry_h'):
        QpParams(mean_hessian_retry_h=float('nan'))


def test_nan_inputs_stop_safely():
    for dyn, x in [(DoubleIntegrator(), np.r_[0, 0, 0, 0.5, 0, 0]), (Unicycle(), np.zeros(3)),
                   (Ackermann(), np.r_[0, 0, 0, 0.5])]:
        ctl = CbfQpController(dyn)
        good = (1.0, np.array([1.0, 0, 0]), np.zeros((3, 3)))
        u_ref = np.ones(dyn.m)
        for args in [(x, u_ref * np.nan, good, None),
                     (x, u_ref, (np.nan, good[1], good[2]), None),
                     (x, u_ref, (1.0, np.array([np.inf, 0, 0]), good[2]), None),
                     (x, u_ref, good, (0.1, np.array([0, 0, np.nan, 0]))),
                     (x * np.nan, u_ref, good, None),
                     (x, u_ref, (1.0, good[1], np.diag([np.inf, -np.inf, 0.0])), None),
                     (x, u_ref, good, (0.1, np.array([-np.inf, 0, 0, 0])))]:
            r = ctl.step(*args)
            assert r.status == NAN_INPUT and r.stop and not r.ok and np.all(np.isfinite(r.u))
        # And the controller still works afterwards.
        assert ctl.step(x, u_ref * 0.1, good).status == SOLVED


def test_barrier_value_uses_certified_lower_bound():
    dyn = Unicycle()
    ctl = CbfQpController(dyn)
    bv = SimpleNamespace(h_s=0.5, bound_low=0.1, bound_high=0.5, grad=np.array([-1.0, 0, 0]),
                         hessian=np.zeros((3, 3)))
    r = ctl.step(np.zeros(3), np.array([1.0, 0.0]), bv)
    assert r.h_s == pytest.approx(0.1) and r.u[0] == pytest.approx(0.1, abs=1e-6)


def test_workspace_reuse_matches_fresh_solver():
    rng = np.random.default_rng(3)
    dyn = Ackermann()
    ctl = CbfQpController(dyn)
    for _ in range(20):
        x, u_ref, safety, perception = random_case(rng, dyn)
        r1 = ctl.step(x, u_ref, safety, perception)
        r2 = CbfQpController(dyn).step(x, u_ref, safety, perception)
        assert r1.status == r2.status and np.allclose(r1.u, r2.u, atol=1e-7)


def test_check_failure_is_caught(monkeypatch):
    dyn = Unicycle()
    ctl = CbfQpController(dyn)
    safety = (0.1, np.array([-1.0, 0, 0]), np.zeros((3, 3)))
    # A solver that "solves" but returns u_ref: the post-solve check must refuse it.
    real = ctl._solver

    class Liar:
        settings = real.settings

        def update(self, **kw):
            real.update(**kw)

        def solve(self):
            return real.solve()

        @property
        def result(self):
            return SimpleNamespace(x=np.array([0.5, 0.0, 0.0]), info=real.result.info)

    ctl._solver = Liar()
    r = ctl.step(np.zeros(3), np.array([0.5, 0.0]), safety)
    assert r.status == CHECK_FAILED and r.fallback_used and r.u[0] == 0.0


def test_map_without_obstacles_passes_the_reference_through_the_box():
    # SafetyBarrier on an empty map: h = +inf, zero gradient and Hessian.
    for dyn, x in [(DoubleIntegrator(), np.zeros(6)), (Unicycle(), np.zeros(3)), (Ackermann(), np.r_[0, 0, 0, 0.5])]:
        ctl = CbfQpController(dyn)
        u_ref = np.full(dyn.m, 0.3)
        r = ctl.step(x, u_ref, (np.inf, np.zeros(3), np.zeros((3, 3))))
        assert r.status == SOLVED and r.ok and np.allclose(r.u, u_ref, atol=1e-5) and 'safety' not in r.active
        # -inf (or +inf with a gradient) is not a valid barrier: safe stop.
        assert ctl.step(x, u_ref, (-np.inf, np.zeros(3), np.zeros((3, 3)))).status == NAN_INPUT
        assert ctl.step(x, u_ref, (np.inf, np.ones(3), np.zeros((3, 3)))).status == NAN_INPUT


def test_result_diagnostics_are_plain_json():
    import json
    ctl = CbfQpController(Unicycle())
    r = ctl.step(np.zeros(3), np.array([0.5, 0.0]), (0.1, np.array([-1.0, 0, 0]), np.zeros((3, 3))),
                 (0.2, np.array([0.0, 0, 0, 1.0])))
    d = json.loads(json.dumps(r.to_dict()))
    assert d['status'] == 'solved' and d['active'] == ['safety'] and d['h_p'] == pytest.approx(0.2)
    nan = ctl.step(np.zeros(3), np.array([np.nan, 0.0]), (0.1, np.zeros(3), np.zeros((3, 3))))
    assert json.loads(json.dumps(nan.to_dict()))['safety_margin'] is None
