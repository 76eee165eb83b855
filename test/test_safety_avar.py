"""AV@R clearance: closed form, Monte Carlo, derivatives, degenerate inputs."""
import numpy as np
import pytest

from semsafe_ros.safety.avar import (SYM6, avar_distance, c_epsilon, clearance_terms, sym6,
                                     sym6_to_matrices)


def test_c_epsilon_values():
    assert c_epsilon(0.1) == pytest.approx(1.7550, abs=5e-5)
    assert c_epsilon(0.25) == pytest.approx(1.2711, abs=5e-5)
    for bad in (0.0, 1.0, -0.1, 1.5, float('nan')):
        with pytest.raises(ValueError):
            c_epsilon(bad)


@pytest.mark.parametrize('eps', [0.05, 0.1, 0.25])
def test_closed_form_matches_monte_carlo_of_the_normal_model(eps):
    rng = np.random.default_rng(1)
    m, s = 0.4, 0.05
    d = rng.normal(m, s, 2_000_000)
    var = np.quantile(d, eps)
    mc = d[d < var].mean()
    assert mc == pytest.approx(m - c_epsilon(eps) * s, abs=3e-4)


def random_spd(rng, n, scale=0.05):
    A = rng.normal(size=(n, 3, 3)) * scale
    return np.einsum('nij,nkj->nik', A, A) + 1e-6 * np.eye(3)


def test_sym6_roundtrip():
    rng = np.random.default_rng(0)
    C = random_spd(rng, 5)
    np.testing.assert_allclose(sym6_to_matrices(sym6(C)), C)
    assert SYM6[0] == (0, 0)


def test_clearance_matches_reference_and_finite_differences():
    rng = np.random.default_rng(2)
    n = 40
    r = rng.normal(size=(n, 3)) * 0.3
    s6 = sym6(random_spd(rng, n))
    kappa = rng.uniform(0.3, 2.0, n)
    c, rr = c_epsilon(0.1), 0.05
    rho, g, H6 = clearance_terms(r.T, s6.T, kappa, c, rr)
    g, H6 = g.T, H6.T
    np.testing.assert_allclose(clearance_terms(r.T, s6.T, kappa, c, rr, order=0), rho, rtol=1e-12)
    av, _, _ = avar_distance(r, np.zeros((n, 3)), s6, c)
    np.testing.assert_allclose(rho, kappa * (av - rr), rtol=1e-12, atol=1e-14)
    h = 1e-6
    for k in range(3):
        dr = np.zeros(3)
        dr[k] = h
        rp, gp, _ = clearance_terms((r + dr).T, s6.T, kappa, c, rr)
        gp = gp.T
        rm, gm, _ = clearance_terms((r - dr).T, s6.T, kappa, c, rr)
        gm = gm.T
        np.testing.assert_allclose(g[:, k], (rp - rm) / (2 * h), rtol=1e-5, atol=1e-6)
        H = sym6_to_matrices(H6)
        np.testing.assert_allclose(H[:, :, k], (gp - gm) / (2 * h), rtol=1e-4, atol=1e-4)


def test_degenerate_covariances_and_robot_at_mean():
    c, rr = c_epsilon(0.1), 0.0
    flat = sym6(np.diag([1e-2, 1e-2, 0.0])[None])      # a disc
    needle = sym6(np.diag([0.0, 0.0, 1e-2])[None])     # a needle
    zero = np.zeros((1, 6))
    for s6 in (flat, needle, zero):
        for r in (np.array([[0.0, 0.0, 0.3]]), np.array([[0.3, 0.0, 0.0]]), np.zeros((1, 3))):
            rho, g, H = clearance_terms(r.T, s6.T, np.ones(1), c, rr)
            assert rho[0] == pytest.approx(clearance_terms(r.T, s6.T, 1.0, c, rr, order=0)[0])
            assert np.isfinite(rho).all() and np.isfinite(g).all() and np.isfinite(H).all()
    # along the needle the spread is its length, across it zero
    rho_along = clearance_terms(np.array([[0, 0, 0.3]]).T, needle.T, np.ones(1), c, 0.0, order=0)
    rho_across = clearance_terms(np.array([[0.3, 0, 0]]).T, needle.T, np.ones(1), c, 0.0, order=0)
    assert rho_along[0] == pytest.approx(0.3 - c * 0.1, abs=1e-9)
    assert rho_across[0] == pytest.approx(0.3, abs=1e-9)
