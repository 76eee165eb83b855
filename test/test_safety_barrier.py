"""Composite soft-min barrier: eq. 9 bounds, derivatives, certified culling, edge cases."""
import math

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from semsafe_ros.map import GaussianMap
from semsafe_ros.safety import BarrierParams, SafetyBarrier, c_epsilon
from semsafe_ros.safety.avar import clearance_terms, sym6


def random_map(rng, n, extent=1.0, scale=0.02, kappa=True):
    means = rng.uniform(-extent, extent, (n, 3))
    A = rng.normal(size=(n, 3, 3)) * scale
    cov = np.einsum('nij,nkj->nik', A, A) + 1e-8 * np.eye(3)
    extra = {'kappa': rng.uniform(0.3, 1.5, n)} if kappa else {}
    return GaussianMap.from_covariances(means, cov, opacity=rng.uniform(0.2, 1.0, n), **extra)


def brute_rho(gmap, p, params):
    """rho_i of every Gaussian passing the filter, straight from the map (reference)."""
    keep = gmap.opacity_mask(params.opacity_min)
    sub = gmap.subset(keep)
    cov = sub.geometric_covariance() + sub.position_covariance(params.uncertainty)
    return clearance_terms((np.asarray(p)[None] - sub.means).T, sym6(cov).T, sub.kappa_or_ones(),
                           c_epsilon(params.epsilon), params.robot_radius, order=0)


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 10_000), n=st.integers(1, 400),
       beta=st.one_of(st.none(), st.floats(5.0, 500.0)))
def test_eq9_bounds_and_certified_interval_on_random_maps(seed, n, beta):
    rng = np.random.default_rng(seed)
    gmap = random_map(rng, n)
    params = BarrierParams(beta=beta, cell_size=0.2 if seed % 2 else None)
    bar = SafetyBarrier(gmap, params)
    P = rng.uniform(-1.3, 1.3, (4, 3))
    for p in P:
        ex = bar.evaluate(p, exact=True)
        cu = bar.evaluate(p)
        rho = brute_rho(gmap, p, params)
        M = len(rho)
        assert ex.min_rho == pytest.approx(rho.min(), abs=1e-12)
        assert cu.min_rho == pytest.approx(rho.min(), abs=1e-12)
        slack = 1e-9 * max(1.0, abs(ex.h_s))
        assert rho.min() - math.log(M) / ex.beta - slack <= ex.h_s <= rho.min() + slack
        assert cu.bound_low - slack <= ex.h_s <= cu.bound_high + slack
        assert cu.bound_high - cu.bound_low <= params.tolerance * (1 + 1e-9)
        assert abs(cu.h_s - ex.h_s) <= params.tolerance * (1 + 1e-9)
        assert ex.total == M


def fd_check(bar, p, exact):
    v = bar.evaluate(p, exact=exact)
    h = 1e-6
    for k in range(3):
        dp = np.zeros(3)
        dp[k] = h
        vp, vm = bar.evaluate(p + dp, exact=exact), bar.evaluate(p - dp, exact=exact)
        assert v.grad[k] == pytest.approx((vp.h_s - vm.h_s) / (2 * h), rel=1e-4, abs=1e-6)
        np.testing.assert_allclose(v.hessian[:, k], (vp.grad - vm.grad) / (2 * h),
                                   rtol=2e-3, atol=2e-3 * max(1.0, np.abs(v.hessian).max()))
    np.testing.assert_allclose(v.hessian, v.hessian.T)


def test_gradient_and_hessian_against_finite_differences():
    rng = np.random.default_rng(3)
    bar = SafetyBarrier(random_map(rng, 300), BarrierParams(beta=30.0))
    for p in rng.uniform(-1.2, 1.2, (5, 3)):
        fd_check(bar, p, exact=True)


def test_gradient_and_hessian_against_torch_autograd():
    torch = pytest.importorskip('torch')
    from semsafe_ros.safety.barrier_torch import TorchBarrier, softmin_barrier
    rng = np.random.default_rng(4)
    gmap = random_map(rng, 200)
    bar = SafetyBarrier(gmap, BarrierParams(beta=40.0))
    st_ = bar.index.store
    T = lambda a: torch.as_tensor(a, dtype=torch.float64)  # noqa: E731
    means, s6, kap = T(st_.means.T), T(st_.s6.T), T(st_.kappa)
    tb = TorchBarrier(bar, device='cpu')
    for p in rng.uniform(-1.2, 1.2, (4, 3)):
        f = lambda x: softmin_barrier(x, means, s6, kap, bar.c_eps, 0.05, 40.0)  # noqa: E731
        pt = T(p)
        g = torch.autograd.functional.jacobian(f, pt).numpy()
        H = torch.autograd.functional.hessian(f, pt).numpy()
        v = bar.evaluate(p, exact=True)
        assert v.h_s == pytest.approx(float(f(pt)), abs=1e-12)
        np.testing.assert_allclose(v.grad, g, rtol=1e-9, atol=1e-10)
        np.testing.assert_allclose(v.hessian, H, rtol=1e-7, atol=1e-8)
        tv = tb.evaluate(p)
        assert tv['h_s'] == pytest.approx(v.h_s, abs=1e-12)
        np.testing.assert_allclose(tv['grad'], v.grad, rtol=1e-9, atol=1e-10)
        np.testing.assert_allclose(tv['hessian'], v.hessian, rtol=1e-8, atol=1e-8)


@pytest.fixture(scope='module')
def plant_barrier(plant_map):
    return SafetyBarrier(plant_map)


def plant_queries(plant_map, n, seed=0):
    """Points in free space around and inside the plant, and points just off its surface."""
    rng = np.random.default_rng(seed)
    lo, hi = plant_map.bounds()
    box = rng.uniform(lo - 0.3, hi + 0.3, (n, 3))
    near = plant_map.means[rng.choice(len(plant_map), n)] + rng.normal(size=(n, 3)) * 0.08
    return np.vstack([box, near])


def test_culled_equals_exact_within_tolerance_on_plant(plant_map, plant_barrier):
    bar = plant_barrier
    P = plant_queries(plant_map, 12)
    batch = bar.evaluate_batch(P)
    for k, p in enumerate(P):
        ex = bar.evaluate(p, exact=True)
        cu = bar.evaluate(p)
        assert cu.bound_low <= ex.h_s + 1e-12 and ex.h_s <= cu.bound_high + 1e-12
        assert cu.bound_high - cu.bound_low <= 1e-4 * (1 + 1e-9)
        assert abs(cu.h_s - ex.h_s) <= 1e-4
        assert cu.min_rho == pytest.approx(ex.min_rho, abs=1e-12)
        assert cu.evaluated < ex.evaluated == ex.total
        np.testing.assert_allclose(cu.grad, ex.grad, atol=1e-3 * max(1, np.abs(ex.grad).max()))
        assert batch['h_s'][k] == pytest.approx(cu.h_s, abs=1e-12)
        assert batch['bound_low'][k] == pytest.approx(cu.bound_low, abs=1e-12)
    np.testing.assert_array_equal(bar.min_rho(P), batch['min_rho'])


def test_beta_rule_keeps_a_clear_point_safe_on_plant(plant_map, plant_barrier):
    bar = plant_barrier
    M = int(plant_map.opacity_mask(0.1).sum())
    assert bar.total == M
    assert bar.beta == pytest.approx(math.log(M) / bar.params.margin)
    lo, hi = plant_map.bounds()
    p = np.array([hi[0] + 0.4, 0.0, 0.0])     # well clear of the plant
    v = bar.evaluate(p)
    assert v.min_rho > 0.3
    assert v.min_rho - bar.params.margin <= v.bound_low <= v.h_s <= v.min_rho
    assert v.bound_low > 0.0                  # read as safe (with beta = 20 it would not be)
    assert SafetyBarrier(plant_map, BarrierParams(beta=20.0)).evaluate(p).h_s < v.min_rho - 0.3


def test_attention_weights(plant_map, plant_barrier):
    p = plant_map.means[100] + np.array([0.05, 0.0, 0.0])
    idx, w = plant_barrier.attention(p, top_k=50)
    assert len(idx) == 50 and np.all(np.diff(w) <= 0) and 0 < w.sum() <= 1 + 1e-12
    rho = brute_rho(plant_map, p, plant_barrier.params)
    keep = np.nonzero(plant_map.opacity_mask(0.1))[0]
    assert idx[0] == keep[np.argmin(rho)]


def test_edge_cases():
    empty = SafetyBarrier(GaussianMap.empty())
    v = empty.evaluate([0.0, 0.0, 0.0])
    assert v.h_s == math.inf and v.bound_low == math.inf and v.total == 0 and v.evaluated == 0
    assert np.all(v.grad == 0) and np.all(v.hessian == 0)
    assert np.all(empty.min_rho(np.zeros((3, 3))) == math.inf)
    rng = np.random.default_rng(5)
    faint = random_map(rng, 20)
    faint.opacity_logits[:] = -10.0
    faint.invalidate()
    fb = SafetyBarrier(faint)
    assert fb.total == 0 and fb.evaluate([0, 0, 0]).h_s == math.inf
    one = GaussianMap.from_covariances([[0.0, 0.0, 0.0]], [np.diag([1e-4, 1e-4, 1e-4])])
    ob = SafetyBarrier(one)
    v = ob.evaluate([0.5, 0.0, 0.0])
    assert v.h_s == pytest.approx(0.5 - c_epsilon(0.1) * 0.01 - 0.05, abs=1e-12)
    assert v.h_s == v.bound_low == v.bound_high == v.min_rho
    at_mean = ob.evaluate([0.0, 0.0, 0.0])
    assert np.isfinite(at_mean.h_s) and at_mean.h_s < 0 and np.isfinite(at_mean.hessian).all()
    needle = GaussianMap.from_covariances([[0, 0, 0], [0.3, 0, 0]],
                                          [np.diag([0, 0, 1e-2]), np.diag([1e-2, 1e-2, 0])])
    nv = SafetyBarrier(needle).evaluate([0.1, 0.05, 0.2])
    assert np.isfinite(nv.h_s) and np.isfinite(nv.grad).all() and np.isfinite(nv.hessian).all()
    for bad in ([np.nan, 0, 0], [0, np.inf, 0], [0, 0]):
        with pytest.raises(ValueError):
            ob.evaluate(bad)
    with pytest.raises(ValueError):
        ob.evaluate_batch(np.array([[0, 0, 0], [np.nan, 0, 0]]))
    with pytest.raises(ValueError):
        BarrierParams(epsilon=0.0)
    with pytest.raises(ValueError):
        BarrierParams(beta=-1.0)


def test_numerically_stable_for_large_beta_and_far_queries():
    rng = np.random.default_rng(6)
    bar = SafetyBarrier(random_map(rng, 1000), BarrierParams(beta=1e5))
    v = bar.evaluate([50.0, 50.0, 50.0])   # exp(-beta rho) underflows without the shift
    assert np.isfinite(v.h_s) and v.h_s == pytest.approx(v.min_rho, abs=math.log(1000) / 1e5)
    assert np.isfinite(v.grad).all() and np.isfinite(v.hessian).all()


def test_incremental_update_matches_a_rebuild(plant_map):
    n = len(plant_map)
    base = plant_map.subset(np.arange(int(n * 0.95)))
    bar = SafetyBarrier(base)
    bar.update(plant_map)
    ref = SafetyBarrier(plant_map)
    assert bar.total == ref.total
    P = plant_queries(plant_map, 6, seed=1)
    for p in P:
        a, e = bar.evaluate(p), ref.evaluate(p, exact=True)
        assert a.bound_low <= e.h_s + 1e-12 <= a.bound_high + 2e-12
        assert a.min_rho == pytest.approx(e.min_rho, abs=1e-12)
    # changed labels, uncertainty and opacity on existing rows
    edited = plant_map.copy()
    rng = np.random.default_rng(2)
    ch = rng.choice(n, 3000, replace=False)
    edited.kappa = np.ones(n)
    edited.kappa[ch[:1000]] = 0.3
    edited.opacity_logits[ch[1000:2000]] = -10.0           # drop out of the filter
    edited.means[ch[2000:]] += rng.normal(size=(1000, 3)) * 0.02   # moved
    edited.invalidate()
    bar.update(edited, changed=ch)
    ref = SafetyBarrier(edited)
    assert bar.total == ref.total
    for p in P:
        a, e = bar.evaluate(p), ref.evaluate(p, exact=True)
        assert a.bound_low <= e.h_s + 1e-12 <= a.bound_high + 2e-12
        assert a.min_rho == pytest.approx(e.min_rho, abs=1e-12)
        np.testing.assert_allclose(bar.evaluate(p, exact=True).grad, e.grad, atol=1e-9)
    with pytest.raises(ValueError):
        bar.update(edited, changed=np.array([n + 5]))


def test_torch_exact_matches_numpy_on_plant(plant_map, plant_barrier):
    pytest.importorskip('torch')
    from semsafe_ros.safety.barrier_torch import TorchBarrier
    tb = TorchBarrier(plant_barrier)          # CUDA when present, else CPU
    for p in plant_queries(plant_map, 2, seed=4):
        ex = plant_barrier.evaluate(p, exact=True)
        tv = tb.evaluate(p)
        assert tv['h_s'] == pytest.approx(ex.h_s, abs=1e-10)
        assert tv['min_rho'] == pytest.approx(ex.min_rho, abs=1e-12)
        assert tv['bound_low'] <= tv['h_s']
        np.testing.assert_allclose(tv['grad'], ex.grad, rtol=1e-7, atol=1e-9)
        np.testing.assert_allclose(tv['hessian'], ex.hessian, rtol=1e-6,
                                   atol=1e-7 * max(1.0, np.abs(ex.hessian).max()))


def test_update_with_gaussians_in_new_space(plant_map):
    """Growth into empty space creates cells outside every block (scanned at cell level)."""
    rng = np.random.default_rng(7)
    part = plant_map.subset(rng.choice(len(plant_map), 20_000, replace=False))
    moved = part.copy()
    moved.means = moved.means + np.array([0.9, 0.0, 0.0])
    grown = plant_map.concatenate(moved)
    bar = SafetyBarrier(plant_map)
    bar.update(grown)
    assert len(bar.index.loose) > 0
    ref = SafetyBarrier(grown)
    P = np.vstack([plant_queries(grown, 4, seed=8),
                   moved.means[:3] + np.array([0.06, 0.0, 0.0]), [[0.45, 0.0, 0.0]]])
    batch = bar.evaluate_batch(P)
    for k, p in enumerate(P):
        a, e = bar.evaluate(p), ref.evaluate(p, exact=True)
        assert a.bound_low <= e.h_s + 1e-12 <= a.bound_high + 2e-12
        assert a.min_rho == pytest.approx(e.min_rho, abs=1e-12)
        assert batch['h_s'][k] == pytest.approx(a.h_s, abs=1e-12)
    np.testing.assert_allclose(bar.min_rho(P), batch['min_rho'], atol=1e-12)


def test_grow_from_empty_and_shrink():
    rng = np.random.default_rng(9)
    gmap = random_map(rng, 500)
    bar = SafetyBarrier(GaussianMap.empty())
    bar.update(gmap.subset(np.arange(300)))
    bar.update(gmap)                                 # delta > 25 %: rebuilt
    ref = SafetyBarrier(gmap)
    for p in rng.uniform(-1.2, 1.2, (5, 3)):
        a, e = bar.evaluate(p), ref.evaluate(p, exact=True)
        assert a.bound_low <= e.h_s + 1e-12 <= a.bound_high + 2e-12
    bar.update(gmap.subset(np.arange(100)))          # shrank: rebuilt
    assert bar.total == SafetyBarrier(gmap.subset(np.arange(100))).total


def test_geometric_covariance_rows_match_the_map(plant_map):
    from semsafe_ros.safety.avar import sym6_to_matrices
    from semsafe_ros.safety.barrier import geometric_sym6
    g = plant_map.subset(np.arange(2000))
    g.quats = g.quats / np.linalg.norm(g.quats, axis=1, keepdims=True)
    g.invalidate()
    np.testing.assert_allclose(sym6_to_matrices(geometric_sym6(g.quats, g.log_scales)),
                               g.geometric_covariance(), rtol=1e-9, atol=1e-15)


@pytest.mark.slow
def test_two_million_gaussians_on_a_plane():
    """Large M with many near-equal clearances: the worst case for the soft-min."""
    n_side = 1414
    u = np.linspace(-1.0, 1.0, n_side)
    X, Y = np.meshgrid(u, u)
    n = X.size
    means = np.stack([X.ravel(), Y.ravel(), np.zeros(n)], axis=1)
    quats = np.tile([1.0, 0.0, 0.0, 0.0], (n, 1))
    log_scales = np.tile(np.log([1e-3, 1e-3, 1e-4]), (n, 1))
    gmap = GaussianMap(means, quats, log_scales, np.full(n, 3.0), np.zeros((n, 3)))
    bar = SafetyBarrier(gmap)
    assert bar.total == n
    for p in ([0.1, -0.2, 0.2], [0.0, 0.0, 0.052], [0.5, 0.5, -0.4], [3.0, 0.0, 0.1]):
        cu, ex = bar.evaluate(p), bar.evaluate(p, exact=True)
        assert np.isfinite(ex.h_s) and np.isfinite(ex.hessian).all()
        assert ex.min_rho - bar.params.margin - 1e-12 <= ex.h_s <= ex.min_rho + 1e-12
        assert cu.bound_low <= ex.h_s + 1e-12 <= cu.bound_high + 2e-12
        assert cu.min_rho == pytest.approx(ex.min_rho, abs=1e-12)
        assert cu.evaluated < n


def test_hessian_mean_is_the_weighted_gaussian_hessian():
    """hessian_mean = sum_i w_i hess rho_i, and hessian = hessian_mean minus the switching
    term beta (sum_i w_i g_i g_i^T - grad grad^T) (brute force over every Gaussian)."""
    rng = np.random.default_rng(5)
    gmap = random_map(rng, 200)
    params = BarrierParams(beta=40.0)
    bar = SafetyBarrier(gmap, params)
    keep = gmap.opacity_mask(params.opacity_min)
    sub = gmap.subset(keep)
    s6 = sym6(sub.geometric_covariance() + sub.position_covariance(params.uncertainty)).T
    P = rng.uniform(-1.2, 1.2, (6, 3))
    batch = bar.evaluate_batch(P)
    for k, p in enumerate(P):
        rho, g, H6 = clearance_terms((p[None] - sub.means).T, s6, sub.kappa_or_ones(),
                                     c_epsilon(params.epsilon), params.robot_radius, order=2)
        w = np.exp(-40.0 * (rho - rho.min()))
        w /= w.sum()
        Hm = np.empty((3, 3))
        for j, (a, b) in enumerate([(0, 0), (1, 1), (2, 2), (0, 1), (0, 2), (1, 2)]):
            Hm[a, b] = Hm[b, a] = H6[j] @ w
        gbar = g @ w
        switch = 40.0 * ((g * w) @ g.T - np.outer(gbar, gbar))
        for v in (bar.evaluate(p), bar.evaluate(p, exact=True)):
            np.testing.assert_allclose(v.hessian_mean, Hm, rtol=1e-6, atol=1e-6)
            np.testing.assert_allclose(v.hessian, Hm - switch, rtol=1e-6, atol=1e-6)
            assert np.linalg.eigvalsh(v.hessian - v.hessian_mean).max() <= 1e-9
        np.testing.assert_allclose(batch['hessian_mean'][k], Hm, rtol=1e-6, atol=1e-6)


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 10_000), n=st.integers(1, 300), threshold=st.floats(-0.2, 0.6))
def test_clear_at_is_min_rho_against_a_threshold(seed, n, threshold):
    rng = np.random.default_rng(seed)
    gmap = random_map(rng, n, scale=0.1)
    bar = SafetyBarrier(gmap, BarrierParams(robot_radius=0.2))
    P = np.vstack([rng.uniform(-1.5, 1.5, (200, 3)), gmap.means[:3]])   # and on a mean
    np.testing.assert_array_equal(bar.clear_at(P, threshold), bar.min_rho(P) >= threshold)
    # after an incremental update that drops rows (dead rows must not count)
    edited = gmap.copy()
    drop = rng.random(n) < 0.5
    edited.opacity_logits[drop] = -10.0
    edited.invalidate()
    bar.update(edited, changed=np.nonzero(drop)[0])
    np.testing.assert_array_equal(bar.clear_at(P, threshold), bar.min_rho(P) >= threshold)
    assert SafetyBarrier(GaussianMap.empty()).clear_at(P, threshold).all()
