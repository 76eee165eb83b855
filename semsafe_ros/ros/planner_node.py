"""`astar_planner`: labelled map + Odometry + goal -> nav_msgs/Path, replanned as the map grows.

A thin adapter over :class:`semsafe_ros.control.planner.ReplanningPlanner` on
an :class:`~semsafe_ros.control.planner.OccupancyGrid` projected from the map
(opacity threshold, height band, inflation by the robot radius). The grid is
rebuilt when a new map arrives; the planner replans on a new goal, a blocked
path or when the robot left the path. The plan is transient-local so the
barrier node and the controller get it whenever they start.

With ``risk_inflation`` the grid also inflates each Gaussian by its AV@R
uncertainty term (:class:`~semsafe_ros.control.risk_grid.RiskGrid`; Sigma_pos
from the map's information and ``prior_position_var``, as barrier_node forms
it, so ``epsilon`` and ``prior_position_var`` should match that node's), and
with ``risk_check`` lets through the cells only those disks block where the
barrier's own clearance at the robot's height reaches ``inflation_margin``.
"""
from __future__ import annotations

import threading
import time

import numpy as np
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
from rclpy.node import Node

from geometry_msgs.msg import PoseStamped
from nav_msgs.msg import Odometry, Path
from sensor_msgs.msg import PointCloud2

# Imported at start-up, not at the first plan: the controller holds the car until that plan.
from ..control.planner import GridParams, OccupancyGrid, ReplanningPlanner
from ..control.risk_grid import RiskGrid
from ..map.gaussians import GaussianMap, PositionUncertainty
from ..safety.barrier import BarrierParams, SafetyBarrier
from . import convert as cv
from .common import LATEST_QOS, MAP_QOS, Diagnostics, Throttle, declare
from .node_main import run_node


class AStarPlannerNode(Node):
    node_name = 'astar_planner'
    executable = 'astar_planner'
    executor_threads = 2

    def __init__(self, **node_kwargs):
        # node_kwargs (context, parameter_overrides, ...) let tests run the node in-process.
        super().__init__(self.node_name, **node_kwargs)
        P = self._p = {}
        P['frame_id'] = declare(self, 'frame_id', 'map', 'world frame')
        P['rate_hz'] = declare(self, 'rate_hz', 2.0, 'replanning check rate', 0.1, 50.0)
        P['resolution'] = declare(self, 'resolution', 0.05, 'grid cell [m]', 0.005, 5.0)
        P['z_min'] = declare(self, 'z_min', -1.0, 'obstacle height band, relative to the '
                             'robot [m]', -100.0, 100.0)
        P['z_max'] = declare(self, 'z_max', 1.0, 'obstacle height band, relative to the '
                             'robot [m]', -100.0, 100.0)
        P['opacity_min'] = declare(self, 'opacity_min', 0.1, 'obstacle opacity threshold',
                                   0.0, 1.0)
        P['robot_radius'] = declare(self, 'robot_radius', 0.1, 'inflation radius [m]', 0.0,
                                    10.0)
        P['inflation_margin'] = declare(self, 'inflation_margin', 0.05, 'extra inflation [m]',
                                        0.0, 10.0)
        P['padding'] = declare(self, 'padding', 1.0, 'grid beyond the map bounds [m]', 0.0,
                               100.0)
        P['max_deviation'] = declare(self, 'max_deviation', 0.5, 'replan when the robot is '
                                     'this far off the path [m]', 0.01, 100.0)
        P['shorter_by'] = declare(self, 'shorter_by', 0.0, 'on a map change, take a new path '
                                  'this much shorter than the rest of the current one [m] '
                                  '(0: off)', 0.0, 100.0)
        P['max_cells'] = declare(self, 'max_cells', 16_000_000, 'largest grid (cells) the '
                                 'map, robot and goal may span; beyond it the goal is refused',
                                 1, 2_000_000_000)
        P['risk_inflation'] = declare(self, 'risk_inflation', False, 'inflate each Gaussian '
                                      'also by its AV@R uncertainty term c_eps s (Sigma_pos as '
                                      'barrier_node forms it)')
        P['epsilon'] = declare(self, 'epsilon', 0.1, 'AV@R level of the uncertainty term '
                               '(barrier_node\'s epsilon)', 1e-4, 0.5)
        P['prior_position_var'] = declare(self, 'prior_position_var', 0.0, 'Sigma_pos of '
                                          'Gaussians without information [m^2] (barrier_node\'s)',
                                          0.0, 1.0)
        P['risk_step'] = declare(self, 'risk_step', 0.05, 'uncertainty terms are rounded up to '
                                 'multiples of this [m]', 0.001, 1.0)
        P['risk_max'] = declare(self, 'risk_max', 0.5, 'largest uncertainty term [m]', 0.0, 5.0)
        P['risk_check'] = declare(self, 'risk_check', False, 'with risk_inflation: let cells '
                                  'through that only the uncertainty disks block where the '
                                  'barrier\'s clearance reaches inflation_margin')
        if P['z_max'] < P['z_min']:
            raise ValueError('z_max must be >= z_min')
        self.gmap = None
        self._new_map = None   # the latest decoded map, not yet planned on
        self._map_lock = threading.Lock()
        self.grid = None
        self.planner = None
        self.odom = None
        self.goal = None
        self.log = Throttle(self.get_logger())
        self.diag = Diagnostics(self)
        self.pub = self.create_publisher(Path, 'plan', MAP_QOS)
        self.create_subscription(PointCloud2, 'map/labelled', self.on_map, MAP_QOS,
                                 callback_group=MutuallyExclusiveCallbackGroup())
        self.create_subscription(Odometry, 'odom', self.on_odom, LATEST_QOS)
        self.create_subscription(PoseStamped, 'goal_pose', self.on_goal, MAP_QOS)
        self.create_timer(1.0 / P['rate_hz'], self.replan)
        self.diag.status(Diagnostics.WARN, 'waiting for map, odometry and goal')
        self.get_logger().info('astar_planner up')
        self._published = None

    def on_map(self, msg: PointCloud2):
        try:
            cv.check_frame('map', msg, self._p['frame_id'])
            gmap = cv.cloud_to_map(msg)
        except ValueError as e:
            self.log('error', 'map', f'map rejected: {e}')
            return
        # Handed over in one assignment; the replan timer (another thread: maps decode in
        # their own callback group) swaps it in and rebuilds the grid around the robot's
        # height. Touching the grid here raced a build in progress.
        with self._map_lock:
            self._new_map = gmap

    def on_odom(self, msg: Odometry):
        try:
            self.odom = cv.odometry_to_state(msg)
        except ValueError as e:
            self.log('warn', 'odom', f'odometry rejected: {e}')

    def on_goal(self, msg: PoseStamped):
        try:
            cv.check_frame('goal', msg, self._p['frame_id'])
            self.goal = cv.pose_to_xyz_yaw(msg)
        except ValueError as e:
            self.log('warn', 'goal', f'goal rejected: {e}')

    def _build_grid(self):
        P, z = self._p, self.odom.z
        params = GridParams(resolution=P['resolution'], z_min=z + P['z_min'],
                            z_max=z + P['z_max'], opacity_min=P['opacity_min'],
                            robot_radius=P['robot_radius'],
                            inflation_margin=P['inflation_margin'], padding=P['padding'],
                            risk_inflation=P['risk_inflation'], risk_step=P['risk_step'],
                            risk_max=P['risk_max'], max_cells=P['max_cells'])
        lo, hi = self.gmap.bounds()
        pts = np.array([[lo[0], lo[1]], [hi[0], hi[1]], [self.odom.x, self.odom.y],
                        self.goal[:2]])
        bounds = (*(pts.min(0) - P['padding']), *(pts.max(0) + P['padding']))
        self.grid = self.planner = None    # no half-built grid is planned on if this fails
        grid = OccupancyGrid.from_map(GaussianMap.empty(), params, bounds=bounds)
        bp = BarrierParams(epsilon=P['epsilon'], robot_radius=P['robot_radius'],
                           opacity_min=P['opacity_min'],
                           uncertainty=PositionUncertainty(prior_var=P['prior_position_var']))
        check = P['risk_inflation'] and P['risk_check']
        barrier = None
        if check:   # on the grid's obstacles: the height band
            m = self.gmap.means[:, 2]
            barrier = SafetyBarrier(self.gmap.subset((m >= params.z_min) & (m <= params.z_max)),
                                    bp)
        RiskGrid(grid, bp, check=check, height=z).update(self.gmap, barrier)
        if check:
            self.diag.set('risk_cleared_cells', int(grid.risk_cleared.sum()))
        self.planner = ReplanningPlanner(grid, P['max_deviation'], shorter_by=P['shorter_by'])
        self.grid = grid

    def replan(self):
        with self._map_lock:
            new, self._new_map = self._new_map, None
        if new is not None:
            self.gmap, self.grid = new, None
        if self.gmap is None or self.odom is None or self.goal is None or not len(self.gmap):
            return
        t0 = time.perf_counter()
        try:
            if self.grid is None or not self._goal_inside():
                self._build_grid()
            path = self.planner.update([self.odom.x, self.odom.y], self.goal[:2])
        except ValueError as e:
            self.log('error', 'plan', f'planning failed: {e}')
            return
        if path is None:
            reason = self.planner.last.reason if self.planner.last else 'no path'
            self.diag.status(Diagnostics.WARN, f'no path: {reason}')
            self.log('warn', 'nopath', f'no path to the goal: {reason}')
            return
        self.diag.set('plan_ms', 1e3 * (time.perf_counter() - t0))
        self.diag.set('replans', self.planner.replans)
        self.diag.set('plan_poses', len(path))
        self.diag.status(Diagnostics.OK, 'ok')
        if path is self._published:
            return
        pts = np.column_stack([path[:, 0], path[:, 1], np.full(len(path), self.odom.z)])
        self.pub.publish(cv.array_to_path(pts, self.get_clock().now().to_msg(),
                                          self._p['frame_id']))
        self._published = path

    def _goal_inside(self) -> bool:
        g = self.grid
        ij = g.cell_of(np.array([self.goal[:2], [self.odom.x, self.odom.y]]))
        return bool(np.all(g.inside(ij)))


def main(args=None):
    return run_node(AStarPlannerNode, args)
