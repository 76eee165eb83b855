"""A* on a 2D occupancy grid projected from the Gaussian map (DESIGN.md section 5).

:class:`OccupancyGrid` keeps per-cell counts so that it can be updated
incrementally as Gaussians are added (or removed):

- ``occ[c]``: Gaussians with opacity >= opacity_min whose mean lies in the
  height band [z_min, z_max] and in cell c;
- ``infl[c]``: occupied cells within the inflation radius (robot radius plus
  a margin) of c; a cell is blocked when ``infl > 0``;
- opt-in ``GridParams.risk_inflation``: every Gaussian has its own extra
  clearance (given to :meth:`OccupancyGrid.add` / ``remove``, e.g. the barrier's
  AV@R uncertainty term), rounded up to a multiple of ``risk_step`` (at most
  ``risk_max``); ``occ`` is then kept per radius class and each class stamps its
  own disk into ``infl``, so the counts stay exact under add/remove; ``infl_base``
  keeps the plain inflation (``relaxed = True`` makes it the blocked one, the
  fallback of :class:`ReplanningPlanner` when the risk grid has no path);
- ``seen[c]``: cells within ``known_radius`` of any Gaussian (any opacity or
  height): observed space. Unseen cells are free or blocked per
  ``unknown_free``.

Adding Gaussians stamps disks only around cells that became occupied or seen,
so an update costs O(new cells x disk), not a re-projection of the map.

:class:`AStarPlanner` plans 8-connected (octile heuristic, no corner cutting)
from the cell of the start to the cell of the goal; a blocked start (robot
inside the inflation) or goal is moved to the nearest free cell. The cell path
is shortened by line-of-sight shortcuts and resampled into (x, y, yaw) poses,
ready for ``nav_msgs/Path``. :class:`ReplanningPlanner` replans when the goal
changes, the grid changed and the current path became blocked, or the robot
left the path; with ``shorter_by`` > 0 also when the grid changed and a path
that much shorter than what is left of the current one has opened (a doorway
found free once its sides are observed).
"""
from __future__ import annotations

import heapq
import math
import time
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Optional

import numpy as np

SQRT2 = math.sqrt(2.0)


@dataclass
class GridParams:
    resolution: float = 0.05            # cell edge [scene units]
    z_min: float = -math.inf            # height band of obstacles (mean z)
    z_max: float = math.inf
    opacity_min: float = 0.1
    robot_radius: float = 0.1           # inflation = robot_radius + inflation_margin
    inflation_margin: float = 0.0
    unknown_free: bool = True           # unseen cells free (True) or blocked
    known_radius: float = 0.5           # a Gaussian marks cells within this radius as seen
    padding: float = 1.0                # grid extent beyond the map's bounds when not given
    # Risk-aware inflation (opt-in): add/remove take a per-Gaussian clearance [scene units];
    # a Gaussian's inflation radius is robot_radius + inflation_margin + that clearance
    # rounded up to a multiple of risk_step and capped at risk_max (a few radius classes,
    # each with its own count grid, so incremental updates stay exact). Off: unchanged.
    risk_inflation: bool = False
    risk_step: float = 0.1
    risk_max: float = 0.5
    # With risk_inflation: a risk path that ends at a moved goal (the goal inside an
    # uncertain Gaussian's inflation) gets the segment on to the goal where the plain
    # inflation leaves it free; with no risk path, ReplanningPlanner plans on the plain
    # inflation (and goes back to the risk grid once it has a path).
    risk_fallback: bool = True
    # A bound on the grid's size: a goal or map point far off (a typo, a wrong frame) would
    # otherwise ask for terabytes. 16M cells is 200 x 200 m at 5 cm, ~64 MB per count grid.
    max_cells: int = 16_000_000

    def __post_init__(self):
        if not (self.resolution > 0 and self.max_cells >= 1 and self.robot_radius >= 0 and self.inflation_margin >= 0
                and self.known_radius >= 0 and self.padding >= 0 and self.z_min <= self.z_max
                and self.risk_step > 0 and self.risk_max >= 0):
            raise ValueError(f'invalid GridParams {self}')


def _disk(radius_cells: float) -> tuple[np.ndarray, np.ndarray]:
    r = int(math.ceil(radius_cells))
    di, dj = np.mgrid[-r:r + 1, -r:r + 1]
    keep = di * di + dj * dj <= radius_cells * radius_cells + 1e-9
    return di[keep], dj[keep]


def _disk_counts(mask: np.ndarray, disk) -> np.ndarray:
    """For every cell, how many True cells of ``mask`` lie within the disk around it (FFT)."""
    di, dj = disk
    r = int(max(np.abs(di).max(), np.abs(dj).max()))
    nx, ny = mask.shape
    shape = (nx + 2 * r, ny + 2 * r)
    k = np.zeros(shape)
    k[di % shape[0], dj % shape[1]] = 1.0      # kernel centred at the origin (circular)
    out = np.fft.irfft2(np.fft.rfft2(mask.astype(float), shape) * np.fft.rfft2(k), shape)
    return np.rint(out[:nx, :ny]).astype(np.int32)


class OccupancyGrid:
    """Counted occupancy over a fixed window [x0, x0 + nx res) x [y0, y0 + ny res)."""

    def __init__(self, origin, shape, params: GridParams = GridParams()):
        self.params = params
        self.res = float(params.resolution)
        self.origin = np.asarray(origin, float)[:2]
        self.nx, self.ny = int(shape[0]), int(shape[1])
        if self.nx < 1 or self.ny < 1:
            raise ValueError(f'grid shape must be positive, got {shape}')
        if self.nx * self.ny > params.max_cells:
            raise ValueError(f'a {self.nx} x {self.ny} grid ({self.nx * self.res:.0f} x '
                             f'{self.ny * self.res:.0f} m at {self.res} m) exceeds max_cells '
                             f'{params.max_cells}: is the goal or the map in the right frame?')
        self.occ = np.zeros((self.nx, self.ny), np.int32)
        self.infl = np.zeros((self.nx, self.ny), np.int32)
        self.seen_n = np.zeros((self.nx, self.ny), np.int32)   # Gaussians per cell (any)
        self.seen = np.zeros((self.nx, self.ny), np.int32)
        self._infl_disk = _disk((params.robot_radius + params.inflation_margin) / self.res)
        if params.risk_inflation:
            self.n_classes = self.risk_class(params.risk_max) + 1
            self.occ_cls = np.zeros((self.n_classes, self.nx, self.ny), np.int32)
            self._cls_disks = [_disk((params.robot_radius + params.inflation_margin
                                      + k * params.risk_step) / self.res)
                               for k in range(self.n_classes)]
            self.infl_base = np.zeros((self.nx, self.ny), np.int32)
        self.relaxed = False    # risk_inflation: blocked from the plain inflation (infl_base)
        self.risk_cleared = None   # risk_inflation: band cells a finer check let through
        self._seen_disk = _disk(params.known_radius / self.res)
        self.version = 0
        self._blocked = None

    # --- construction ------------------------------------------------------------------
    @classmethod
    def from_map(cls, gmap, params: GridParams = GridParams(), bounds=None) -> 'OccupancyGrid':
        """Grid over ``bounds`` (xmin, ymin, xmax, ymax) or the map's bounds plus padding."""
        if bounds is None:
            if len(gmap) == 0:
                raise ValueError('cannot size an occupancy grid from an empty map; give bounds')
            lo, hi = gmap.bounds()
            bounds = (lo[0] - params.padding, lo[1] - params.padding,
                      hi[0] + params.padding, hi[1] + params.padding)
        xmin, ymin, xmax, ymax = (float(b) for b in bounds)
        if not (xmax > xmin and ymax > ymin) or not all(map(math.isfinite, (xmin, ymin, xmax, ymax))):
            raise ValueError(f'invalid grid bounds {bounds}')
        shape = (max(1, int(math.ceil((xmax - xmin) / params.resolution))),
                 max(1, int(math.ceil((ymax - ymin) / params.resolution))))
        grid = cls((xmin, ymin), shape, params)
        grid.add(gmap.means, gmap.opacity)
        return grid

    # --- coordinates -------------------------------------------------------------------
    def cell_of(self, xy) -> np.ndarray:
        xy = np.asarray(xy, float)
        return np.floor((xy[..., :2] - self.origin) / self.res).astype(np.int64)

    def center_of(self, ij) -> np.ndarray:
        return self.origin + (np.asarray(ij, float) + 0.5) * self.res

    def inside(self, ij) -> np.ndarray:
        ij = np.asarray(ij)
        return (ij[..., 0] >= 0) & (ij[..., 0] < self.nx) & (ij[..., 1] >= 0) & (ij[..., 1] < self.ny)

    # --- incremental updates -----------------------------------------------------------
    def risk_class(self, clearance) -> np.ndarray:
        """Radius class of each clearance: ceil(clearance / risk_step), capped at risk_max's."""
        p = self.params
        top = int(math.ceil(p.risk_max / p.risk_step - 1e-9))
        c = np.ceil(np.maximum(np.asarray(clearance, float), 0.0) / p.risk_step - 1e-9)
        return np.minimum(c, top).astype(np.int64)

    def inflation_radius(self, clearance=0.0) -> np.ndarray:
        """The inflation radius a Gaussian with this clearance gets (risk_inflation: its class's)."""
        p = self.params
        base = p.robot_radius + p.inflation_margin
        if not p.risk_inflation:
            return np.full(np.shape(clearance), base)
        return base + self.risk_class(clearance) * p.risk_step

    def _recompute_infl(self):
        self.infl[:] = 0
        for k in range(self.n_classes):
            if self.occ_cls[k].any():
                self.infl += _disk_counts(self.occ_cls[k] > 0, self._cls_disks[k])

    def _stamp(self, target, cells, disk, sign):
        if len(cells) == 0:
            return
        di, dj = disk
        ii = (cells[:, 0:1] + di[None]).ravel()
        jj = (cells[:, 1:2] + dj[None]).ravel()
        ok = (ii >= 0) & (ii < self.nx) & (jj >= 0) & (jj < self.ny)
        np.add.at(target, (ii[ok], jj[ok]), sign)

    def _apply_classes(self, flat, cls, sign):
        """risk_inflation: update the per-class counts of obstacle cells ``flat``
        (class ``cls``), then infl: stamp each class's disk around the cells whose status in
        that class flipped, or recompute infl from all classes for a big batch."""
        flips, work = [], 0
        for k in range(self.n_classes):
            cells, n = np.unique(flat[cls == k], return_counts=True)
            cf = self.occ_cls[k].reshape(-1)
            prev = cf[cells] > 0
            cf[cells] += sign * n.astype(np.int32)
            if (cf[cells] < 0).any():
                raise ValueError('OccupancyGrid.remove: removing Gaussians that were never added '
                                 '(or with another clearance class)')
            flipped = cells[(cf[cells] > 0) != prev]
            flips.append(flipped)
            work += len(flipped) * len(self._cls_disks[k][0])
        if work > 2 * self.nx * self.ny:
            self._recompute_infl()
            return
        for k, flipped in enumerate(flips):
            self._stamp(self.infl, np.stack([flipped // self.ny, flipped % self.ny], axis=1),
                        self._cls_disks[k], sign)

    def _apply(self, means, opacity, sign, clearance=None):
        means = np.asarray(means, float).reshape(-1, 3)
        opacity = np.asarray(opacity, float).reshape(-1)
        if len(means) != len(opacity):
            raise ValueError('means and opacity must have the same length')
        p = self.params
        if clearance is not None and not p.risk_inflation:
            raise ValueError('OccupancyGrid: a per-Gaussian clearance needs '
                             'GridParams.risk_inflation')
        if p.risk_inflation:
            clearance = (np.zeros(len(means)) if clearance is None
                         else np.broadcast_to(np.asarray(clearance, float), (len(means),)))
        finite = np.isfinite(means).all(axis=1) & np.isfinite(opacity)
        if clearance is not None:
            finite &= np.isfinite(clearance)
            clearance = clearance[finite]
        means, opacity = means[finite], opacity[finite]
        ij = self.cell_of(means)
        ins = self.inside(ij)
        ij, means, opacity = ij[ins], means[ins], opacity[ins]
        obst = (opacity >= p.opacity_min) & (means[:, 2] >= p.z_min) & (means[:, 2] <= p.z_max)
        flat = ij[:, 0] * self.ny + ij[:, 1]
        if p.risk_inflation:
            self._apply_classes(flat[obst], self.risk_class(clearance[ins][obst]), sign)
        entries = [(self.occ, self.infl_base if p.risk_inflation else self.infl,
                    self._infl_disk, obst)]
        entries.append((self.seen_n, self.seen, self._seen_disk, slice(None)))
        for counts, derived, disk, sel in entries:
            cells, n = np.unique(flat[sel], return_counts=True)
            if len(cells) == 0:
                continue
            cf = counts.reshape(-1)
            prev = cf[cells] > 0
            cf[cells] += sign * n.astype(np.int32)
            if (cf[cells] < 0).any():
                raise ValueError('OccupancyGrid.remove: removing Gaussians that were never added')
            # Only cells whose occupied/seen status flipped change the derived disks.
            flipped = cells[(cf[cells] > 0) != prev]
            if len(flipped) * len(disk[0]) > 2 * self.nx * self.ny:
                # A big batch (a whole map): one FFT correlation beats stamping disks.
                derived[:] = _disk_counts(counts > 0, disk)
            else:
                self._stamp(derived, np.stack([flipped // self.ny, flipped % self.ny], axis=1), disk, sign)
        self.version += 1
        self._blocked = None
        self.risk_cleared = None    # checked against the grid before this change

    def add(self, means, opacity, clearance=None) -> None:
        """Account for newly added Gaussians (means (N,3), opacity (N,)); ``clearance`` (N,)
        or scalar: each one's extra inflation (only with ``risk_inflation``; None = 0)."""
        self._apply(means, opacity, +1, clearance)

    def remove(self, means, opacity, clearance=None) -> None:
        """Undo :meth:`add` for Gaussians that left the map (same means/opacity/clearance
        as added)."""
        self._apply(means, opacity, -1, clearance)

    @contextmanager
    def plain_inflation(self):
        """Within the block the grid blocks by the plain inflation alone (``relaxed``: the
        risk-aware radii off), restored after."""
        before, self.relaxed = self.relaxed, True
        try:
            yield self
        finally:
            self.relaxed = before

    def risk_band(self) -> np.ndarray:
        """(nx, ny) bool: the cells the risk radii block and the plain inflation leaves free
        (none without ``risk_inflation``)."""
        if not self.params.risk_inflation:
            return np.zeros((self.nx, self.ny), bool)
        return (self.infl > 0) & (self.infl_base == 0)

    def clear_risk(self, cleared: Optional[np.ndarray]) -> None:
        """Unblock the cells of the risk band that ``cleared`` ((nx, ny) bool) marks: a finer
        check than the direction-free radii (the barrier's own clearance there) found them
        passable. Cells outside the band are not touched: the plain inflation still blocks.
        Holds until the next call or the next add / remove (None: none cleared)."""
        if cleared is not None:
            cleared = np.asarray(cleared, bool) & self.risk_band()
        self.risk_cleared = cleared
        self._blocked = None
        self.version += 1

    # --- queries -------------------------------------------------------------------------
    @property
    def blocked(self) -> np.ndarray:
        """(nx, ny) bool: cells the robot's centre may not enter."""
        if self.relaxed:    # risk_inflation's fallback: the plain inflation
            b = self.infl_base > 0
            if not self.params.unknown_free:
                b |= self.seen == 0
            return b
        if self._blocked is None:
            b = self.infl > 0
            if self.risk_cleared is not None:
                b &= ~self.risk_cleared
            if not self.params.unknown_free:
                b |= self.seen == 0
            self._blocked = b
        return self._blocked

    def is_free(self, xy) -> np.ndarray:
        ij = self.cell_of(xy)
        ins = self.inside(ij)
        out = np.zeros(ij.shape[:-1], bool)
        out[ins] = ~self.blocked[ij[ins][..., 0], ij[ins][..., 1]]
        return out

    def segment_free(self, a, b) -> bool:
        """Whether the straight segment a -> b crosses only free cells (exact cell traversal:
        every cell the segment passes through, found from its grid-line crossings)."""
        ga = (np.asarray(a, float)[:2] - self.origin) / self.res
        gb = (np.asarray(b, float)[:2] - self.origin) / self.res
        d = gb - ga
        ts = [np.array([0.0, 1.0])]
        for k in range(2):
            if abs(d[k]) > 1e-12:
                lo, hi = (ga[k], gb[k]) if ga[k] < gb[k] else (gb[k], ga[k])
                ts.append((np.arange(math.floor(lo) + 1, math.ceil(hi)) - ga[k]) / d[k])
        t = np.sort(np.concatenate(ts))
        mid = np.concatenate([[0.0], 0.5 * (t[:-1] + t[1:]), [1.0]])
        ij = np.floor(ga + mid[:, None] * d).astype(np.int64)
        i, j = ij[:, 0], ij[:, 1]
        if i.min() < 0 or j.min() < 0 or i.max() >= self.nx or j.max() >= self.ny:
            return False
        return not self.blocked[i, j].any()


@dataclass
class PlanResult:
    ok: bool
    poses: np.ndarray            # (K, 3) x, y, yaw; empty when not ok
    cells: np.ndarray            # (C, 2) raw A* cells
    reason: str                  # '' when ok
    expanded: int
    plan_ms: float
    start_moved: bool = False
    goal_moved: bool = False
    relaxed: bool = False        # planned on the plain inflation (risk_fallback)


class AStarPlanner:
    """A* with octile heuristic; ``heuristic_weight`` > 1 gives weighted A* (cost <= weight x optimal)."""

    def __init__(self, grid: OccupancyGrid, pose_spacing: Optional[float] = None,
                 heuristic_weight: float = 1.5):
        if not heuristic_weight >= 1.0:
            raise ValueError(f'heuristic_weight must be >= 1, got {heuristic_weight}')
        self.heuristic_weight = float(heuristic_weight)
        self.grid = grid
        self.pose_spacing = pose_spacing or 2.0 * grid.res

    def _nearest_free(self, ij) -> Optional[int]:
        g = self.grid
        ny = g.ny
        if not g.inside(np.asarray(ij)):
            return None
        free = ~g.blocked
        if not free.any():
            return None
        ii, jj = np.nonzero(free)
        d2 = (ii - ij[0]) ** 2 + (jj - ij[1]) ** 2
        k = int(np.argmin(d2))
        return int(ii[k] * ny + jj[k])

    def plan(self, start_xy, goal_xy) -> PlanResult:
        t0 = time.perf_counter()
        g = self.grid
        ny = g.ny
        if not (np.all(np.isfinite(np.asarray(start_xy, float)[:2]))
                and np.all(np.isfinite(np.asarray(goal_xy, float)[:2]))):
            return PlanResult(False, np.zeros((0, 3)), np.zeros((0, 2), np.int64),
                              'start or goal not finite', 0, (time.perf_counter() - t0) * 1e3)
        s_ij, g_ij = g.cell_of(np.asarray(start_xy, float)[:2]), g.cell_of(np.asarray(goal_xy, float)[:2])
        if not (g.inside(s_ij) and g.inside(g_ij)):
            return PlanResult(False, np.zeros((0, 3)), np.zeros((0, 2), np.int64),
                              'start or goal outside the grid', 0, (time.perf_counter() - t0) * 1e3)
        blocked = g.blocked.ravel()
        s, goal = int(s_ij[0] * ny + s_ij[1]), int(g_ij[0] * ny + g_ij[1])
        start_moved = goal_moved = False
        if blocked[s]:   # robot inside the inflation: leave it toward the nearest free cell
            s2 = self._nearest_free(s_ij)
            if s2 is None:
                return PlanResult(False, np.zeros((0, 3)), np.zeros((0, 2), np.int64),
                                  'no free cell in the grid', 0, (time.perf_counter() - t0) * 1e3)
            s, start_moved = s2, True
        if blocked[goal]:
            g2 = self._nearest_free(g_ij)
            if g2 is None:
                return PlanResult(False, np.zeros((0, 3)), np.zeros((0, 2), np.int64),
                                  'no free cell for the goal', 0, (time.perf_counter() - t0) * 1e3)
            goal, goal_moved = g2, True
        cells, expanded = self._astar(s, goal, g.blocked)
        if cells is None:
            return PlanResult(False, np.zeros((0, 3)), np.zeros((0, 2), np.int64), 'no path', expanded,
                              (time.perf_counter() - t0) * 1e3, start_moved, goal_moved)
        ij = np.stack([np.asarray(cells) // ny, np.asarray(cells) % ny], axis=1)
        pts = g.center_of(ij)
        # The path starts at the robot (ahead of the free cell it was moved to) and ends at
        # the goal when the goal is free.
        if start_moved:
            pts = np.vstack([np.asarray(start_xy, float)[:2], pts])
        else:
            pts[0] = np.asarray(start_xy, float)[:2]
        if not goal_moved:
            pts[-1] = np.asarray(goal_xy, float)[:2]
        pts = self._shortcut(pts)
        poses = _resample(pts, self.pose_spacing)
        return PlanResult(True, poses, ij, '', expanded, (time.perf_counter() - t0) * 1e3,
                          start_moved, goal_moved)

    def _astar(self, s, goal, blocked_grid):
        """A* over the grid padded with a blocked border (no bounds checks in the loop).

        s, goal: flat indices into the unpadded (nx, ny) grid. Returns (cells, expanded).
        The heuristic is tabulated once per plan (numpy) so the loop only indexes lists.
        """
        nx, ny = blocked_grid.shape
        W = ny + 2
        pad = np.ones((nx + 2, W), np.uint8)
        pad[1:-1, 1:-1] = blocked_grid
        blocked = bytearray(pad.tobytes())
        skip = bytearray(blocked)            # blocked or closed
        to_pad = lambda c: (c // ny + 1) * W + (c % ny + 1)  # noqa: E731
        sp, gp = to_pad(s), to_pad(goal)
        gi, gj = divmod(gp, W)
        di = np.abs(np.arange(nx + 2) - gi)[:, None]
        dj = np.abs(np.arange(W) - gj)[None, :]
        H = (self.heuristic_weight * ((di + dj) + (SQRT2 - 2.0) * np.minimum(di, dj))).ravel().tolist()
        INF = math.inf
        gscore = [INF] * len(blocked)
        parent = [-1] * len(blocked)
        gscore[sp] = 0.0
        # (offset, cost, the two orthogonal cells a diagonal must not cut through)
        steps = ((1, 1.0, 0, 0), (-1, 1.0, 0, 0), (W, 1.0, 0, 0), (-W, 1.0, 0, 0),
                 (W + 1, SQRT2, W, 1), (W - 1, SQRT2, W, -1),
                 (-W + 1, SQRT2, -W, 1), (-W - 1, SQRT2, -W, -1))
        heap = [(H[sp], H[sp], sp)]
        push, pop = heapq.heappush, heapq.heappop
        expanded = 0
        while heap:
            c = pop(heap)[2]
            if skip[c]:
                continue
            skip[c] = 1
            expanded += 1
            if c == gp:
                path = [c]
                while c != sp:
                    c = parent[c]
                    path.append(c)
                path.reverse()
                return [(p // W - 1) * ny + (p % W - 1) for p in path], expanded
            gc = gscore[c]
            for o, w, a, b in steps:
                n = c + o
                if skip[n] or (a and (blocked[c + a] or blocked[c + b])):
                    continue
                ng = gc + w
                if ng < gscore[n]:
                    gscore[n] = ng
                    parent[n] = c
                    hn = H[n]
                    # Ties on f go to the deeper node (smaller h): fewer expansions in open space.
                    push(heap, (ng + hn, hn, n))
        return None, expanded

    def _shortcut(self, pts: np.ndarray) -> np.ndarray:
        """Line-of-sight shortening: from each kept vertex jump to a far visible vertex
        (exponential then binary search over the path, O(log K) segment checks per vertex)."""
        if len(pts) <= 2:
            return pts
        free = self.grid.segment_free
        out = [pts[0]]
        i, last = 0, len(pts) - 1
        while i < last:
            good, step = i + 1, 1
            while good + step <= last and free(pts[i], pts[good + step]):
                good += step
                step *= 2
            hi = min(good + step, last + 1)      # first index known (or assumed) not visible
            while hi - good > 1:
                mid = (good + hi) // 2
                if free(pts[i], pts[mid]):
                    good = mid
                else:
                    hi = mid
            out.append(pts[good])
            i = good
        return np.array(out)


def _resample(pts: np.ndarray, spacing: float) -> np.ndarray:
    """Polyline -> (K, 3) poses (x, y, yaw): its vertices plus points every <= spacing along
    each segment (so consecutive poses stay on the checked polyline), yaw along the segment."""
    keep = np.r_[True, np.linalg.norm(np.diff(pts, axis=0), axis=1) > 1e-12]
    pts = pts[keep]
    if len(pts) == 1:
        return np.array([[pts[0, 0], pts[0, 1], 0.0]])
    out = []
    for a, b in zip(pts[:-1], pts[1:]):
        n = max(1, int(math.ceil(np.linalg.norm(b - a) / spacing)))
        t = np.arange(n)[:, None] / n
        yaw = math.atan2(b[1] - a[1], b[0] - a[0])
        out.append(np.hstack([a + t * (b - a), np.full((n, 1), yaw)]))
    out.append(np.array([[pts[-1, 0], pts[-1, 1], out[-1][-1, 2]]]))
    return np.vstack(out)


def path_length(path: np.ndarray) -> float:
    """Length of a (K, >=2) path's polyline."""
    P = np.asarray(path, float)[:, :2]
    return float(np.linalg.norm(np.diff(P, axis=0), axis=1).sum()) if len(P) > 1 else 0.0


def remaining_length(path: np.ndarray, xy) -> float:
    """Length from xy to the path's point nearest it, then along the path to its end."""
    P = np.asarray(path, float)[:, :2]
    k = int(np.argmin(np.linalg.norm(P - np.asarray(xy, float)[:2], axis=1)))
    return float(np.linalg.norm(P[k] - np.asarray(xy, float)[:2])) + path_length(P[k:])


class ReplanningPlanner:
    """Keeps a path to the goal and replans when it has to (see module doc)."""

    def __init__(self, grid: OccupancyGrid, max_deviation: float = 0.5, pose_spacing=None,
                 shorter_by: float = 0.0):
        self.grid = grid
        self.astar = AStarPlanner(grid, pose_spacing)
        self.max_deviation = max_deviation
        # [scene units] on a grid change, take a new plan this much shorter than the rest of
        # the current path (0: off; the margin keeps near-equal plans from alternating)
        self.shorter_by = shorter_by
        self.path: Optional[np.ndarray] = None
        self.last: Optional[PlanResult] = None
        self._goal = None
        self._version = -1
        self._last_xy = None
        self.reason = ''                 # why the last replan happened
        self.replans = 0
        self.fallbacks = 0               # plans on the plain inflation (risk_fallback)

    def _fallback(self, xy, goal_xy) -> None:
        """risk_fallback, on the plain inflation: a risk path that ends at a moved goal gets
        the straight segment on to the goal when that is free there; no risk path at all (or
        no such segment): the plain grid's path, if it has one that does better (replanned
        on the risk grid at the next map change, since such a path is blocked there)."""
        r = self.last
        with self.grid.plain_inflation():
            if r.ok and self.grid.segment_free(r.poses[-1, :2], goal_xy):
                tail = _resample(np.array([r.poses[-1, :2], goal_xy]), self.astar.pose_spacing)
                r.poses = np.vstack([r.poses[:-1], tail])
                r.goal_moved, r.relaxed = False, True
                self.fallbacks += 1
                return
            plain = self.astar.plan(xy, goal_xy)
        if plain.ok and (not r.ok or not plain.goal_moved):
            plain.relaxed = True
            self.last = plain
            self.fallbacks += 1

    def _take_if_shorter(self, xy, goal_xy) -> np.ndarray:
        """The current path, or a new risk-grid plan when it is ``shorter_by`` shorter than
        the current path from its point nearest xy on (a plain-inflation fallback never
        replaces a path, since it is blocked on the risk grid)."""
        r = self.astar.plan(xy, goal_xy)
        if r.ok and not r.goal_moved and (path_length(r.poses) <
                                          remaining_length(self.path, xy) - self.shorter_by):
            self.reason = 'shorter'
            self.last, self.path = r, r.poses
            self.replans += 1
        return self.path

    def path_blocked(self, path: np.ndarray) -> bool:
        if len(path) < 2:
            return False
        # The first segment may start inside the inflation (robot close to an obstacle).
        return not all(self.grid.segment_free(path[k, :2], path[k + 1, :2]) for k in range(1, len(path) - 1))

    def update(self, xy, goal_xy) -> Optional[np.ndarray]:
        """The (K, 3) path to follow from xy, replanned if needed; None if there is no path."""
        xy = np.asarray(xy, float)[:2]
        goal_xy = np.asarray(goal_xy, float)[:2]
        reason = None
        same_goal = self._goal is not None and np.allclose(goal_xy, self._goal)
        if not same_goal:
            reason = 'new goal'
        elif self.path is None:
            # The last plan failed: try again only once the map changed (or the robot moved
            # to another cell, which changes where a start inside the inflation escapes to).
            if self.grid.version != self._version or not np.array_equal(
                    self.grid.cell_of(xy), self.grid.cell_of(self._last_xy)):
                reason = 'retry'
        elif self.grid.version != self._version and self.path_blocked(self.path):
            reason = 'path blocked'
        elif np.min(np.linalg.norm(self.path[:, :2] - xy, axis=1)) > self.max_deviation:
            reason = 'off path'
        changed = self.grid.version != self._version
        self._version = self.grid.version
        if reason is None and changed and self.shorter_by > 0:
            return self._take_if_shorter(xy, goal_xy)
        if reason is None:
            return self.path
        self.reason = reason
        self.last = self.astar.plan(xy, goal_xy)
        p = self.grid.params
        if (not self.last.ok or self.last.goal_moved) and p.risk_inflation and p.risk_fallback:
            self._fallback(xy, goal_xy)
        self._last_xy = xy
        self.replans += 1
        self._goal = goal_xy
        self.path = self.last.poses if self.last.ok else None
        return self.path
