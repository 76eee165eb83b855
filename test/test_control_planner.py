"""Occupancy grid projection (incremental == full), A* (optimal vs scipy Dijkstra), smoothing, replanning."""
import math

import numpy as np
import pytest
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import dijkstra

from semsafe_ros.control.planner import (AStarPlanner, GridParams, OccupancyGrid,
                                         ReplanningPlanner, path_length, remaining_length)
from semsafe_ros.map.gaussians import GaussianMap


def wall(x, y0, y1, z=0.0, n=200):
    ys = np.linspace(y0, y1, n)
    return np.stack([np.full(n, x), ys, np.full(n, z)], axis=1)


def test_projection_band_opacity_inflation():
    params = GridParams(resolution=0.1, z_min=-0.5, z_max=0.5, robot_radius=0.2, opacity_min=0.3)
    grid = OccupancyGrid((-2, -2), (40, 40), params)
    means = np.array([[0.05, 0.05, 0.0],    # counts
                      [1.05, 1.05, 2.0],    # above the band
                      [-1.05, 1.05, 0.0]])  # too transparent
    grid.add(means, np.array([0.9, 0.9, 0.1]))
    assert grid.occ.sum() == 1
    b = grid.blocked
    i, j = grid.cell_of(np.array([0.05, 0.05]))
    assert b[i, j] and b[i + 2, j] and b[i, j - 2] and not b[i + 3, j] and not b[i + 2, j + 2]
    assert grid.is_free(np.array([[1.05, 1.05], [-1.05, 1.05]])).all()
    assert not grid.is_free(np.array([5.0, 5.0]))       # outside the grid


def test_incremental_updates_match_full_build_and_remove_undoes(plant_map):
    params = GridParams(resolution=0.03, z_min=-0.15, z_max=0.15, robot_radius=0.06, known_radius=0.2)
    full = OccupancyGrid.from_map(plant_map, params, bounds=(-1.5, -1.5, 1.5, 1.5))
    inc = OccupancyGrid(full.origin, (full.nx, full.ny), params)
    rng = np.random.default_rng(0)
    parts = np.array_split(rng.permutation(len(plant_map)), 9)
    for part in parts:
        v = inc.version
        inc.add(plant_map.means[part], plant_map.opacity[part])
        assert inc.version == v + 1
    assert np.array_equal(inc.occ, full.occ) and np.array_equal(inc.infl, full.infl)
    assert np.array_equal(inc.seen, full.seen) and full.blocked.sum() > 100
    inc.remove(plant_map.means[parts[0]], plant_map.opacity[parts[0]])
    rest = np.concatenate(parts[1:])
    ref = OccupancyGrid(full.origin, (full.nx, full.ny), params)
    ref.add(plant_map.means[rest], plant_map.opacity[rest])
    assert np.array_equal(inc.infl, ref.infl) and np.array_equal(inc.seen, ref.seen)
    with pytest.raises(ValueError):
        OccupancyGrid(full.origin, (full.nx, full.ny), params).remove(plant_map.means[:10], plant_map.opacity[:10])


def grid_dijkstra_cost(blocked, s, g):
    """8-connected no-corner-cutting shortest path cost with scipy (independent of the planner)."""
    nx, ny = blocked.shape
    idx = np.arange(nx * ny).reshape(nx, ny)
    rows, cols, w = [], [], []
    free = ~blocked
    for di, dj in [(1, 0), (-1, 0), (0, 1), (0, -1), (1, 1), (1, -1), (-1, 1), (-1, -1)]:
        for i in range(nx):
            ii = i + di
            if not 0 <= ii < nx:
                continue
            for j in range(ny):
                jj = j + dj
                if not 0 <= jj < ny or not (free[i, j] and free[ii, jj]):
                    continue
                if di and dj and not (free[i + di, j] and free[i, j + dj]):
                    continue
                rows.append(idx[i, j])
                cols.append(idx[ii, jj])
                w.append(math.sqrt(2) if di and dj else 1.0)
    G = coo_matrix((w, (rows, cols)), shape=(nx * ny, nx * ny)).tocsr()
    return dijkstra(G, indices=s)[g]


def test_astar_is_optimal_with_unit_weight():
    rng = np.random.default_rng(4)
    nx = ny = 30
    for trial in range(4):
        params = GridParams(resolution=1.0, robot_radius=0.0, known_radius=0.0)
        grid = OccupancyGrid((0, 0), (nx, ny), params)
        pts = np.c_[rng.uniform(0, nx, (250, 2)), np.zeros(250)]
        grid.add(pts, np.ones(250))
        blocked = grid.blocked
        free_cells = np.argwhere(~blocked)
        a, b = free_cells[rng.choice(len(free_cells), 2, replace=False)]
        planner = AStarPlanner(grid, heuristic_weight=1.0)
        cells, _ = planner._astar(int(a[0] * ny + a[1]), int(b[0] * ny + b[1]), blocked)
        ref = grid_dijkstra_cost(blocked, int(a[0] * ny + a[1]), int(b[0] * ny + b[1]))
        if cells is None:
            assert np.isinf(ref)
            continue
        ij = np.stack([np.array(cells) // ny, np.array(cells) % ny], axis=1)
        steps = np.abs(np.diff(ij, axis=0))
        assert steps.max() <= 1 and not blocked[ij[:, 0], ij[:, 1]].any()
        cost = np.sum(np.where(steps.sum(axis=1) == 2, math.sqrt(2), 1.0))
        assert cost == pytest.approx(ref, rel=1e-9)
        # Weighted A* stays within its bound.
        cw, _ = AStarPlanner(grid, heuristic_weight=1.5)._astar(int(a[0] * ny + a[1]), int(b[0] * ny + b[1]), blocked)
        ijw = np.stack([np.array(cw) // ny, np.array(cw) % ny], axis=1)
        sw = np.abs(np.diff(ijw, axis=0))
        assert np.sum(np.where(sw.sum(axis=1) == 2, math.sqrt(2), 1.0)) <= 1.5 * ref + 1e-9


def test_smoothed_path_is_free_and_short():
    params = GridParams(resolution=0.05, robot_radius=0.15)
    grid = OccupancyGrid((-2, -2), (80, 80), params)
    grid.add(wall(0.0, -1.0, 1.5), np.ones(200))
    res = AStarPlanner(grid).plan((-1.0, 0.0), (1.0, 0.0))
    assert res.ok and res.reason == ''
    P = res.poses
    assert P.shape[1] == 3 and np.allclose(P[0, :2], [-1, 0]) and np.allclose(P[-1, :2], [1, 0])
    assert all(grid.segment_free(P[k, :2], P[k + 1, :2]) for k in range(len(P) - 1))
    assert P[:, 1].min() < -1.0       # goes around the bottom end of the wall
    length = np.linalg.norm(np.diff(P[:, :2], axis=0), axis=1).sum()
    # Lower bound: around the wall end at (0, -1) with the inflation.
    lb = 2 * math.hypot(1.0, 1.15)
    assert lb - 1e-6 <= length < 1.1 * lb
    d = np.diff(P[:, :2], axis=0)
    assert np.allclose(P[:-1, 2], np.arctan2(d[:, 1], d[:, 0]), atol=1e-9)   # yaw along the path


def test_no_path_blocked_start_and_unknown_space():
    params = GridParams(resolution=0.1, robot_radius=0.1)
    grid = OccupancyGrid((-2, -2), (40, 40), params)
    ring = np.array([[math.cos(a), math.sin(a), 0] for a in np.linspace(0, 2 * math.pi, 400)])
    grid.add(ring, np.ones(400))
    res = AStarPlanner(grid).plan((0.0, 0.0), (1.8, 1.8))
    assert not res.ok and res.reason == "no path" and len(res.poses) == 0
    assert AStarPlanner(grid).plan((np.nan, 0.0), (1.8, 1.8)).reason == "start or goal not finite"
    # Start inside the inflation: the path leaves toward the nearest free cell.
    res = AStarPlanner(grid).plan((1.0, 0.02), (1.8, 1.8))
    assert res.ok and res.start_moved and np.allclose(res.poses[0, :2], [1.0, 0.02])
    # Unknown space blocked: only cells near Gaussians are seen; the far corner is not.
    closed = OccupancyGrid((-2, -2), (40, 40), GridParams(resolution=0.1, robot_radius=0.1,
                                                          unknown_free=False, known_radius=0.5))
    closed.add(ring, np.ones(400))
    assert not closed.is_free(np.array([1.9, -1.9])) and closed.is_free(np.array([1.3, 0.0]))
    res = AStarPlanner(closed).plan((1.3, 0.0), (1.9, -1.9))
    assert res.ok and res.goal_moved and closed.is_free(res.poses[-1, :2])


def test_replanning_when_the_map_blocks_the_path():
    params = GridParams(resolution=0.05, robot_radius=0.1)
    grid = OccupancyGrid((-2, -2), (80, 80), params)
    rp = ReplanningPlanner(grid)
    p1 = rp.update((-1.5, 0.0), (1.5, 0.0))
    assert p1 is not None and rp.replans == 1
    assert rp.update((-1.4, 0.0), (1.5, 0.0)) is p1 and rp.replans == 1    # nothing changed
    grid.add(wall(0.0, 0.5, 1.0), np.ones(200))                                # off the path
    assert rp.update((-1.4, 0.0), (1.5, 0.0)) is p1 and rp.replans == 1
    grid.add(wall(0.0, -0.6, 0.6), np.ones(200))                               # across it
    p2 = rp.update((-1.4, 0.0), (1.5, 0.0))
    assert rp.replans == 2 and p2 is not p1 and not rp.path_blocked(p2)
    assert rp.update((-1.4, -1.5), (1.5, 0.0)) is not p2 and rp.replans == 3   # robot left the path


def test_shorter_path_taken_once_the_map_opens_it_and_only_with_shorter_by():
    params = GridParams(resolution=0.05, robot_radius=0.1)
    door = wall(0.0, -0.5, 0.5)          # a wall with a doorway at y in (-0.5, 0.5), closed
    side = np.vstack([wall(0.0, -2.0, -0.5), wall(0.0, 0.5, 1.2)])
    plans = {}
    for shorter_by in (0.0, 1.0, 50.0):
        grid = OccupancyGrid((-2, -2), (80, 80), params)
        grid.add(side, np.ones(len(side)))
        grid.add(door, np.ones(len(door)))
        rp = ReplanningPlanner(grid, shorter_by=shorter_by)
        p1 = rp.update((-1.5, 0.0), (1.5, 0.0))
        assert p1 is not None and p1[:, 1].max() > 1.2            # round the wall's end
        grid.remove(door, np.ones(len(door)))                      # the doorway is seen free
        p2 = rp.update(p1[1, :2], (1.5, 0.0))
        plans[shorter_by] = (p1, p2, rp)
    p1, p2, rp = plans[0.0]
    assert p2 is p1 and rp.replans == 1                           # off: the long way stays
    p1, p2, rp = plans[1.0]
    assert p2 is not p1 and rp.reason == 'shorter' and rp.replans == 2
    assert np.abs(p2[:, 1]).max() < 0.5                           # through the doorway
    p1, p2, rp = plans[50.0]
    assert p2 is p1                                                # not that much shorter
    assert remaining_length(p1, p1[0, :2]) == pytest.approx(path_length(p1))


def test_failed_plan_is_retried_only_when_something_changed():
    grid = OccupancyGrid((-2, -2), (40, 40), GridParams(resolution=0.1, robot_radius=0.1))
    ring = np.array([[math.cos(a), math.sin(a), 0] for a in np.linspace(0, 2 * math.pi, 400)])
    grid.add(ring, np.ones(400))
    rp = ReplanningPlanner(grid)
    assert rp.update((0.0, 0.0), (1.8, 1.8)) is None and rp.replans == 1
    assert rp.update((0.01, 0.01), (1.8, 1.8)) is None and rp.replans == 1    # same cell, same map
    assert rp.update((0.35, 0.0), (1.8, 1.8)) is None and rp.replans == 2     # moved: retried
    grid.remove(ring[:60], np.ones(60))                                        # a gap opens
    assert rp.update((0.35, 0.0), (1.8, 1.8)) is not None and rp.reason == 'retry'


def test_risk_inflation_wider_for_uncertain_and_round_trip_exact(plant_map):
    base = dict(resolution=0.1, z_min=-0.5, z_max=0.5, robot_radius=0.2, inflation_margin=0.1)
    params = GridParams(**base, risk_inflation=True, risk_step=0.1, risk_max=0.5)
    p = np.array([[0.05, 0.05, 0.0]])
    certain = OccupancyGrid((-2, -2), (40, 40), params)
    certain.add(p, [0.9], clearance=[0.0])
    uncertain = OccupancyGrid((-2, -2), (40, 40), params)
    uncertain.add(p, [0.9], clearance=[0.44])    # c_eps * prior std 0.25: class 0.5 m
    plain = OccupancyGrid((-2, -2), (40, 40), GridParams(**base))
    plain.add(p, [0.9])
    assert np.array_equal(certain.blocked, plain.blocked)      # clearance 0 = the plain disk
    i, j = certain.cell_of(p[0, :2])
    assert certain.blocked[i + 3, j] and not certain.blocked[i + 4, j]     # 0.3 m
    assert uncertain.blocked[i + 8, j] and not uncertain.blocked[i + 9, j]  # 0.8 m
    assert uncertain.blocked.sum() > certain.blocked.sum()
    assert certain.inflation_radius(0.44) == pytest.approx(0.8)
    assert certain.inflation_radius(9.0) == pytest.approx(0.8)             # capped at risk_max
    # A whole map in pieces (stamping) and at once (FFT) agree; add/remove round trip -> empty.
    rng = np.random.default_rng(1)
    n = len(plant_map)
    clr = rng.uniform(0.0, 0.6, n)
    params = GridParams(resolution=0.03, z_min=-0.15, z_max=0.15, robot_radius=0.06,
                        known_radius=0.2, risk_inflation=True, risk_step=0.05, risk_max=0.2)
    full = OccupancyGrid((-1.5, -1.5), (100, 100), params)
    full.add(plant_map.means, plant_map.opacity, clearance=clr)
    inc = OccupancyGrid(full.origin, (full.nx, full.ny), params)
    parts = np.array_split(rng.permutation(n), 20)
    for part in parts:
        inc.add(plant_map.means[part], plant_map.opacity[part], clearance=clr[part])
    assert full.blocked.sum() > 100
    assert np.array_equal(inc.infl, full.infl) and np.array_equal(inc.occ, full.occ)
    for part in parts[::-1]:
        inc.remove(plant_map.means[part], plant_map.opacity[part], clearance=clr[part])
    full.remove(plant_map.means, plant_map.opacity, clearance=clr)
    for g in (inc, full):
        assert not g.infl.any() and not g.occ.any() and not g.occ_cls.any() and not g.seen.any()
    with pytest.raises(ValueError):   # a clearance without the option
        OccupancyGrid((-2, -2), (40, 40), GridParams(**base)).add(p, [0.9], clearance=[0.1])


def test_clear_risk_opens_only_the_risk_band_until_the_grid_changes():
    base = dict(resolution=0.1, z_min=-0.5, z_max=0.5, robot_radius=0.2, inflation_margin=0.1)
    g = OccupancyGrid((-2, -2), (40, 40), GridParams(**base, risk_inflation=True))
    p = np.array([[0.05, 0.05, 0.0]])
    g.add(p, [0.9], clearance=[0.44])
    band = g.risk_band()
    assert band.any() and not (band & (g.infl_base > 0)).any()
    assert np.array_equal(g.blocked, (g.infl > 0))
    v = g.version
    g.clear_risk(np.ones((g.nx, g.ny), bool))          # everything "checked free"
    assert g.version > v
    assert np.array_equal(g.blocked, g.infl_base > 0)   # the plain inflation still blocks
    with g.plain_inflation():
        assert np.array_equal(g.blocked, g.infl_base > 0)
    g.add(np.array([[1.05, 1.05, 0.0]]), [0.9], clearance=[0.44])   # a change: checked again
    assert g.risk_cleared is None and g.blocked.sum() > (g.infl_base > 0).sum()
    g.clear_risk(None)
    assert np.array_equal(g.blocked, g.infl > 0)
    assert not OccupancyGrid((-2, -2), (40, 40), GridParams(**base)).risk_band().any()


def test_risk_inflation_off_is_the_default_grid(plant_map):
    """risk_inflation=False (the default) builds the same grid as before, bit for bit."""
    assert GridParams().risk_inflation is False
    params = GridParams(resolution=0.03, z_min=-0.15, z_max=0.15, robot_radius=0.06,
                        known_radius=0.2)
    g = OccupancyGrid.from_map(plant_map, params, bounds=(-1.5, -1.5, 1.5, 1.5))
    assert not hasattr(g, 'occ_cls')
    # The reference: the plain disk-count correlation of the occupied cells.
    from semsafe_ros.control.planner import _disk, _disk_counts
    assert np.array_equal(g.infl, _disk_counts(g.occ > 0, _disk(0.06 / 0.03)))
    # With the option on and every clearance 0 the blocked cells are the same.
    r = OccupancyGrid.from_map(plant_map, GridParams(**{**params.__dict__, 'risk_inflation': True}),
                               bounds=(-1.5, -1.5, 1.5, 1.5))
    assert np.array_equal(r.infl, g.infl) and np.array_equal(r.occ, g.occ)


def test_risk_fallback_plans_on_the_plain_inflation():
    """A gap open at the plain inflation but closed by the risk inflation: the replanner
    falls back to the plain grid (risk_fallback), and with the option off gives no path."""
    base = dict(resolution=0.1, robot_radius=0.2, inflation_margin=0.0, known_radius=0.0)
    w = np.vstack([wall(0.0, -2.0, -0.5), wall(0.0, 0.5, 2.0)])   # a 1 m gap at y = 0
    for fallback in (True, False):
        grid = OccupancyGrid((-2, -2), (40, 40), GridParams(**base, risk_inflation=True,
                                                            risk_fallback=fallback))
        grid.add(w, np.full(len(w), 0.9), clearance=0.4)
        rp = ReplanningPlanner(grid)
        path = rp.update(np.array([-1.5, 0.0]), np.array([1.5, 0.0]))
        assert (path is not None) == fallback and rp.fallbacks == int(fallback)
        assert not grid.relaxed
        if fallback:
            assert rp.last.relaxed and not grid.is_free(np.array([0.0, 0.0]))
    # A goal inside the risk inflation only: the plain grid's path ends at the goal itself.
    grid = OccupancyGrid((-2, -2), (40, 40), GridParams(**base, risk_inflation=True))
    grid.add(np.array([[1.0, 1.0, 0.0]]), [0.9], clearance=0.4)
    rp = ReplanningPlanner(grid)
    path = rp.update(np.array([-1.5, -1.5]), np.array([1.0, 1.5]))
    assert rp.last.relaxed and not rp.last.goal_moved and np.allclose(path[-1, :2], [1.0, 1.5])
    plain = OccupancyGrid((-2, -2), (40, 40), GridParams(**base))
    plain.add(w, np.full(len(w), 0.9))
    rp = ReplanningPlanner(plain)
    assert rp.update(np.array([-1.5, 0.0]), np.array([1.5, 0.0])) is not None
    assert rp.fallbacks == 0 and not rp.last.relaxed


def test_grid_larger_than_max_cells_is_refused_before_allocating():
    with pytest.raises(ValueError, match='exceeds max_cells'):
        OccupancyGrid.from_map(GaussianMap.empty(), GridParams(resolution=0.1),
                               bounds=(0.0, 0.0, 1e5, 1e5))   # 1e12 cells, 4 TB per count grid
    g = OccupancyGrid.from_map(GaussianMap.empty(), GridParams(resolution=0.1, max_cells=10_000),
                               bounds=(0.0, 0.0, 10.0, 10.0))
    assert (g.nx, g.ny) == (100, 100)
