"""barrier_node's map handling: incremental index updates for a map that extends the
previous one, rebuilds otherwise, and indexing off the odometry path (states keep
flowing with the old map while a new one is indexed)."""
import numpy as np
import pytest

pytestmark = pytest.mark.ros

rclpy = pytest.importorskip('rclpy')

from ros_harness import Graph, odom_msg  # noqa: E402
from semsafe_ros.ros import convert as cv  # noqa: E402


def _grown(gmap, rng, n_new=2000, n_moved=300):
    """The map a mapper would publish next: some rows moved/reweighted, rows appended."""
    new = gmap.copy()
    moved = rng.choice(len(gmap), n_moved, replace=False)
    new.means[moved] += rng.normal(0, 0.01, (n_moved, 3))
    if new.kappa is None:
        new.kappa = np.ones(len(new))
    extra = gmap.subset(rng.choice(len(gmap), n_new, replace=False)).copy()
    extra.means += np.array([0.0, 0.0, 0.5])
    if extra.kappa is None:
        extra.kappa = np.ones(len(extra))
    extra.kappa[:] = 0.5
    new.invalidate()
    return new.concatenate(extra), moved


def test_changed_rows(plant_map):
    from semsafe_ros.safety.barrier import changed_rows
    rng = np.random.default_rng(0)
    base = plant_map.copy()
    base.kappa = np.ones(len(base))
    assert len(changed_rows(base, base.copy())) == 0
    new, moved = _grown(base, rng)
    np.testing.assert_array_equal(changed_rows(base, new), np.sort(moved))
    k = base.copy()
    k.kappa[[3, 7]] = 0.2  # a relabel is a change the barrier must see
    np.testing.assert_array_equal(changed_rows(base, k), [3, 7])
    assert changed_rows(base, base.subset(np.arange(len(base) - 1))) is None  # shrunk
    nok = base.copy()
    nok.kappa = None
    assert changed_rows(base, nok) is None  # a field appeared or vanished
    assert changed_rows(base.subset(np.arange(0)), base) is None  # from an empty map: build


def test_update_matches_rebuild_and_shrink_rebuilds(plant_map):
    from semsafe_ros.ros.barrier_node import BarrierNode
    from semsafe_ros.safety.barrier import SafetyBarrier
    rng = np.random.default_rng(1)
    base = plant_map.copy()
    base.kappa = np.ones(len(base))
    new, _ = _grown(base, rng)
    g = Graph('barrier_update')
    try:
        node = g.add(BarrierNode, markers_rate_hz=0.0, rebuild_fraction=0.5)
        node.process_map(cv.map_to_cloud(base, 0.0, 'map'))
        old = node.barrier
        assert node.diag.counters['maps_rebuilt'] == 1
        node.process_map(cv.map_to_cloud(new, 1.0, 'map'))
        assert node.diag.counters['maps_updated'] == 1
        assert node.barrier is not old
        assert old.total == int((base.opacity >= node.params.opacity_min).sum())  # untouched
        fresh = SafetyBarrier(cv.cloud_to_map(cv.map_to_cloud(new, 1.0, 'map')), node.params)
        assert node.barrier.total == fresh.total
        c = new.means.mean(axis=0)
        for p in c + rng.normal(0, 0.4, (25, 3)):
            a, b = node.barrier.evaluate(p), fresh.evaluate(p)
            ex = fresh.evaluate(p, exact=True).h_s
            # both certified intervals contain the exact soft-min of the same map
            assert a.bound_low <= ex + 1e-9 and ex <= a.bound_high + 1e-9
            assert b.bound_low <= ex + 1e-9 and ex <= b.bound_high + 1e-9
            np.testing.assert_allclose(a.h_s, b.h_s, atol=1e-3)
        # a shrunk map is rebuilt
        node.process_map(cv.map_to_cloud(base.subset(np.arange(len(base) // 2)), 2.0, 'map'))
        assert node.diag.counters['maps_rebuilt'] == 2
        assert node.barrier.total == SafetyBarrier(base.subset(np.arange(len(base) // 2)),
                                                   node.params).total
        # a malformed map keeps the previous barrier
        kept = node.barrier
        bad = cv.map_to_cloud(base, 3.0, 'odom')
        node.process_map(bad)
        assert node.barrier is kept and node.diag.counters['maps_rejected'] == 1
    finally:
        g.close()


def test_states_flow_while_a_map_is_indexed(plant_map):
    """A large map is handed to the worker: on_map returns at once and odometry is answered
    with the previous barrier until the new one is swapped in."""
    from semsafe_ros.map.gaussians import GaussianMap
    from semsafe_ros.ros.barrier_node import BarrierNode
    small = plant_map.subset(np.arange(5000))
    tiles = []
    for dx in (0.0, 2.0, 4.0, 6.0):
        t = plant_map.copy()
        t.means = t.means + np.array([dx, 0.0, 0.0])
        t.invalidate()
        tiles.append(t)
    big = tiles[0]
    for t in tiles[1:]:
        big = big.concatenate(t)
    big_cloud = cv.map_to_cloud(big, 1.0, 'map')
    g = Graph('barrier_worker')
    try:
        node = g.add(BarrierNode, markers_rate_hz=0.0, rebuild_every=1)
        sent = []
        node.pub_state.publish = sent.append  # every state, no DDS queue in between
        node.process_map(cv.map_to_cloud(small, 0.0, 'map'))
        n_small = node.barrier.total
        node.on_map(big_cloud)  # returns after the hand-over
        k = 0
        while node.barrier.total == n_small and k < 5000:
            node.on_odom(odom_msg(-1.0, 0.0, 0.0, 0.0, 0.0, 10.0 + 0.01 * k))
            k += 1
        assert g.wait_for(lambda: node.barrier.total > n_small, timeout=60)
        node.on_odom(odom_msg(-1.0, 0.0, 0.0, 0.0, 0.0, 100.0))
        totals = [cv.msg_to_barrier_state(m).total for m in sent]
        assert len(totals) == k + 1
        assert k >= 1 and totals[:k].count(n_small) >= 1, \
            'no state was answered with the old map while the big one was indexed'
        assert totals[-1] == node.barrier.total > n_small
        assert isinstance(node.gmap, GaussianMap) and len(node.gmap) == len(big)
    finally:
        g.close()
