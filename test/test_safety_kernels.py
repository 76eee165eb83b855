"""The compiled single-query barrier (safety/kernels.py) against the numpy path it replaces."""
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from semsafe_ros.map import GaussianMap
from semsafe_ros.safety import BarrierParams, SafetyBarrier

pytest.importorskip('numba')

from test_safety_barrier import plant_queries, random_map  # noqa: E402


def assert_same_query(a, b, h_tol=1e-12):
    """Two BarrierValues of the same query: the same rows, values to rounding."""
    assert a.evaluated == b.evaluated
    assert a.min_rho == b.min_rho
    assert a.h_s == pytest.approx(b.h_s, abs=h_tol)
    assert a.bound_low == pytest.approx(b.bound_low, abs=h_tol)
    assert a.bound_high == pytest.approx(b.bound_high, abs=h_tol)
    scale = max(1.0, np.abs(b.grad).max())
    np.testing.assert_allclose(a.grad, b.grad, rtol=0, atol=1e-11 * scale)
    # the Hessian holds beta g g^T terms that cancel: compare relative to its largest entry
    for x, y in ((a.hessian, b.hessian), (a.hessian_mean, b.hessian_mean)):
        np.testing.assert_allclose(x, y, rtol=0, atol=1e-9 * max(1.0, np.abs(y).max()))


def pair(gmap, **kw):
    return (SafetyBarrier(gmap, BarrierParams(backend='numba', **kw)),
            SafetyBarrier(gmap, BarrierParams(backend='numpy', **kw)))


def test_backends_named_and_checked(plant_map):
    fast, ref = pair(plant_map.subset(np.arange(500)))
    assert (fast.backend, ref.backend) == ('numba', 'numpy')
    assert SafetyBarrier(plant_map.subset(np.arange(10))).backend == 'numba'   # 'auto'
    with pytest.raises(ValueError, match='backend'):
        BarrierParams(backend='cuda')


def test_compiled_query_matches_numpy_on_plant(plant_map):
    fast, ref = pair(plant_map)
    for p in plant_queries(plant_map, 15, seed=11):
        assert_same_query(fast.evaluate(p), ref.evaluate(p))
        ex = ref.evaluate(p, exact=True)
        cu = fast.evaluate(p)
        assert cu.bound_low <= ex.h_s + 1e-12 <= cu.bound_high + 2e-12
        assert cu.evaluated < ex.total


def test_compiled_query_after_updates(plant_map):
    """Dead rows (logw = -inf), non-uniform kappa, delta segments and loose cells."""
    n = len(plant_map)
    rng = np.random.default_rng(3)
    part = plant_map.subset(rng.choice(n, 10_000, replace=False))
    part.means = part.means + np.array([0.9, 0.0, 0.0])
    part.invalidate()
    grown = plant_map.concatenate(part)
    edited = grown.copy()
    ch = rng.choice(n, 3000, replace=False)
    edited.kappa = np.ones(len(grown))
    edited.kappa[ch[:1000]] = 0.3
    edited.kappa[ch[1000:1500]] = 2.0
    edited.opacity_logits[ch[1500:2500]] = -10.0
    edited.means[ch[2500:]] += rng.normal(size=(500, 3)) * 0.02
    edited.invalidate()
    fast, ref = pair(plant_map.subset(np.arange(int(n * 0.97))))
    for bar in (fast, ref):
        bar.update(grown)
        bar.update(edited, changed=ch)
    idx = fast.index
    assert len(idx.loose) > 0 and idx.n_alive < idx.store.n and not idx.uniform_kappa
    exact = SafetyBarrier(edited)
    P = np.vstack([plant_queries(edited, 8, seed=12), part.means[:4] + [0.05, 0.0, 0.0]])
    for p in P:
        a, b = fast.evaluate(p), ref.evaluate(p)
        assert_same_query(a, b)
        e = exact.evaluate(p, exact=True)
        assert a.bound_low <= e.h_s + 1e-12 <= a.bound_high + 2e-12
        assert a.min_rho == pytest.approx(e.min_rho, abs=1e-12)


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 10_000), n=st.integers(1, 300),
       beta=st.one_of(st.none(), st.floats(5.0, 2000.0)))
def test_compiled_query_matches_numpy_on_random_maps(seed, n, beta):
    rng = np.random.default_rng(seed)
    gmap = random_map(rng, n, kappa=bool(seed % 3))
    fast, ref = pair(gmap, beta=beta, cell_size=0.15 if seed % 2 else None)
    for p in np.vstack([rng.uniform(-1.5, 1.5, (3, 3)), gmap.means[:1]]):
        assert_same_query(fast.evaluate(p), ref.evaluate(p), h_tol=1e-11)


def test_compiled_query_on_an_empty_map_and_a_dead_one():
    for bar in pair(GaussianMap.empty()):
        v = bar.evaluate([0.0, 0.0, 0.0])
        assert v.h_s == v.bound_low == np.inf and not v.grad.any()
    rng = np.random.default_rng(5)
    gmap = random_map(rng, 50)
    for bar in pair(gmap):
        dead = gmap.copy()
        dead.opacity_logits[:] = -10.0
        dead.invalidate()
        bar.update(dead, changed=np.arange(50))
        assert bar.total == 0
        assert bar.evaluate([0.1, 0.0, 0.0]).h_s == np.inf


def test_nothing_left_to_compile_after_the_warm_up(plant_map):
    """compile_kernels (scripts/setup.sh, the barrier node at start-up) compiles the one
    signature that real maps use, before and after updates (float32 maps included)."""
    from semsafe_ros.safety import kernels
    kernels.compile_kernels()
    before = set(kernels.query_one.signatures)
    assert before
    gmap = plant_map.copy()
    for f in ('means', 'quats', 'log_scales', 'opacity_logits', 'f_dc'):
        setattr(gmap, f, getattr(gmap, f).astype('float32'))
    gmap.invalidate()
    bar = SafetyBarrier(gmap.subset(np.arange(len(gmap) - 5000)))
    bar.evaluate(np.array([0.1, 0.0, 0.0], np.float32))
    bar.update(gmap)
    bar.evaluate([0.1, 0.2, 0.0])
    assert set(kernels.query_one.signatures) == before


def test_a_compiled_barrier_copies_and_pickles(plant_map):
    """Nodes deep-copy and pickle barriers (worker snapshots): the backend is a flag."""
    import copy
    import pickle
    bar = SafetyBarrier(plant_map.subset(np.arange(2000)))
    p = plant_map.means[0] + [0.05, 0.0, 0.0]
    for other in (copy.deepcopy(bar), pickle.loads(pickle.dumps(bar))):
        assert other.backend == 'numba'
        assert other.evaluate(p).h_s == bar.evaluate(p).h_s
