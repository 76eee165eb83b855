"""`barrier_node`: labelled map + Odometry (+ plan) -> stamped barrier state at every odometry.

A thin adapter over :class:`semsafe_ros.safety.barrier.SafetyBarrier` and, when
``perception.enabled``, :class:`semsafe_ros.perception.utility.PerceptionUtility`.
Maps are decoded and indexed on a worker thread (newest map wins; maps that
arrive during a build are coalesced), and the new barrier replaces the old one
in one assignment, so odometry keeps being answered with the previous map
while a new one is built. A map that extends the previous one (same or more
rows) updates a copy of the old index incrementally (``SafetyBarrier.update``
with the rows that changed); a shrunk map, one whose fields differ, or every
``rebuild_every``-th update rebuilds it from scratch (tightening the bounds
that updates loosen). h_p is evaluated on a second worker thread (rendering is
slower than the odometry rate): a timer at ``perception.rate_hz`` only posts a
request (the newest odometry pose and plan; a request that waits while an
evaluation runs is replaced by the newer one, one evaluation in flight), and the
worker hands the result back through one attribute that ``on_odom`` reads and
attaches, corrected to first order for the motion since its pose, to every
barrier state. A result whose pose was received more than
``perception.max_pose_age`` before it was ready is dropped (counted, warned,
throttled). A third worker draws the markers. The executor thread only answers
odometry, so the node runs on a SingleThreadedExecutor (the multi-threaded one
polled a CPU core of the 2 on the robot under load).
"""
from __future__ import annotations

import copy
import math
import threading
import time
from typing import NamedTuple

import numpy as np
from rclpy.node import Node

from nav_msgs.msg import Odometry, Path
from sensor_msgs.msg import JointState, PointCloud2
from visualization_msgs.msg import Marker, MarkerArray

from ..control.body import critical_point
from . import convert as cv
from .common import (LATEST_QOS, MAP_QOS, STATE_QOS, Diagnostics, LatencyStats, RateMeter,
                     Throttle, declare, extrinsic_matrix, OPTICAL_EXTRINSIC)
from .node_main import run_node


class BarrierNode(Node):
    node_name = 'barrier_node'
    # the default SingleThreadedExecutor (node_main.run_node): the callbacks are short; maps
    # and h_p / markers are handled on the node's own worker threads
    executor_threads = 1

    def __init__(self, **node_kwargs):
        # node_kwargs (context, parameter_overrides, ...) let tests run the node in-process.
        super().__init__(self.node_name, **node_kwargs)
        P = self._p = {}
        P['frame_id'] = declare(self, 'frame_id', 'map', 'world frame of the map and odometry')
        P['epsilon'] = declare(self, 'epsilon', 0.1, 'AV@R level eps (confidence 1 - eps)',
                               1e-4, 0.5)
        P['beta'] = declare(self, 'beta', 0.0, 'soft-min sharpness; 0 = the rule '
                            'log(M)/margin, recomputed as the map grows', 0.0, 1e6)
        P['margin'] = declare(self, 'margin', 0.02, 'tolerated soft-min conservatism [m] '
                              '(beta rule)', 1e-4, 1.0)
        P['robot_radius'] = declare(self, 'robot_radius', 0.05, 'robot radius r_rob [m]',
                                    0.0, 5.0)
        P['body_offsets'] = declare(self, 'body_offsets', [0.0], 'points ahead of the '
                                    'odometry position along its yaw [m] where the barrier is '
                                    'evaluated, for a body of robot_radius balls centred there '
                                    '(the car: its footprint balls, control.body.CarFootprint); '
                                    'the state is for the lowest')
        P['opacity_min'] = declare(self, 'opacity_min', 0.1, 'Gaussians below this opacity '
                                   'are not obstacles', 0.0, 1.0)
        P['tolerance'] = declare(self, 'tolerance', 1e-4, 'certified interval width [m]',
                                 1e-8, 1.0)
        P['backend'] = declare(self, 'backend', 'auto', 'single-query barrier path: auto '
                               '(compiled where numba imports), numba, or numpy')
        P['prior_position_var'] = declare(self, 'prior_position_var', 0.0,
                                          'Sigma_pos of Gaussians without information [m^2]',
                                          0.0, 1.0)
        P['h_cap'] = declare(self, 'h_cap', 100.0, 'h_s reported when no obstacle counts '
                             '(empty or fully transparent map) [m]', 1.0, 1e6)
        P['ground_z'] = declare(self, 'ground_z', -1000.0, 'Gaussians whose mean is below '
                                'this height (map frame) are ground, not obstacles: a car '
                                'drives on the floor it maps [m]', -1e6, 1e6)
        P['rebuild_every'] = declare(self, 'rebuild_every', 20, 'full index rebuild after this '
                                     'many incremental map updates (1 = always rebuild)', 1,
                                     100000)
        P['rebuild_fraction'] = declare(self, 'rebuild_fraction', 0.3, 'rebuild instead of '
                                        'updating when more than this fraction of the old '
                                        'rows changed', 0.0, 1.0)
        P['markers_rate_hz'] = declare(self, 'markers_rate_hz', 2.0, 'MarkerArray rate; 0 = '
                                       'off', 0.0, 30.0)
        P['attention_top_k'] = declare(self, 'attention_top_k', 50, 'Gaussians drawn with '
                                       'their soft-min weight', 1, 10000)
        P['slice_half_width'] = declare(self, 'slice_half_width', 1.5, 'half width of the '
                                        'h_s = 0 slice around the robot [m]', 0.1, 50.0)
        P['slice_cells'] = declare(self, 'slice_cells', 30, 'slice grid cells per side', 4,
                                   200)
        P['perception.enabled'] = declare(self, 'perception.enabled', False,
                                          'evaluate h_p (the perception row) and send it')
        P['perception.rate_hz'] = declare(self, 'perception.rate_hz', 2.0,
                                          'h_p evaluation rate', 0.1, 50.0)
        P['perception.info_threshold'] = declare(self, 'perception.info_threshold', 0.05,
                                                 'I_c: h_p = I - I_c', -1e6, 1e6)
        from ..perception.utility import PerceptionParams
        P['perception.model'] = declare(self, 'perception.model', PerceptionParams().model,
                                        'information model of I: footprint (closed form, '
                                        'fast) or exact (the pair renderer)')
        P['perception.torch_threads'] = declare(self, 'perception.torch_threads', 1,
                                                'torch threads of the h_p evaluation (more '
                                                'than 1 competes with the barrier thread on '
                                                'a small CPU; 0 = torch default)', 0, 256)
        P['perception.max_age'] = declare(self, 'perception.max_age', 2.0, 'h_p older than '
                                          'this is not sent (perception_active = 0) [s]',
                                          0.05, 60.0)
        P['perception.max_pose_age'] = declare(
            self, 'perception.max_pose_age', 1.0, 'an h_p result whose pose (odometry, by '
            'receipt time) is older than this when the evaluation ends is dropped: the '
            'first-order correction would extrapolate too far [s]', 0.05, 60.0)
        P['camera_extrinsic'] = declare(self, 'camera_extrinsic', OPTICAL_EXTRINSIC,
                                        'base_T_camera(optical) [tx,ty,tz,qw,qx,qy,qz]')
        from ..map.gaussians import PositionUncertainty
        from ..safety.barrier import BarrierParams
        self.params = BarrierParams(
            epsilon=P['epsilon'], beta=P['beta'] or None, robot_radius=P['robot_radius'],
            opacity_min=P['opacity_min'], tolerance=P['tolerance'], margin=P['margin'],
            backend=P['backend'], uncertainty=PositionUncertainty(prior_var=P['prior_position_var']))
        self.mount_T = extrinsic_matrix(P['camera_extrinsic'])
        self._body_offsets = [float(d) for d in P['body_offsets']]
        if not self._body_offsets or not all(math.isfinite(d) and abs(d) <= 10.0
                                             for d in self._body_offsets):
            raise ValueError(f'body_offsets must be 1 or more finite offsets within 10 m, '
                             f'got {P["body_offsets"]}')
        # The compiled single-query barrier: load (or compile) it now, not at the first map,
        # for the same reason as the perception kernels below.
        from ..safety.barrier import warm_up
        took = warm_up(self.params.backend)
        if took is not None:
            self.get_logger().info(f'barrier kernel ready in {took:.1f} s')

        # (map, SafetyBarrier, PerceptionUtility) of the current map, swapped in one
        # assignment: readers take one snapshot, so the three always belong together
        self.current = _Current(None, None, None)
        self.plan = None        # (K, 3)
        self.last_state = None  # cv.OdomState
        self._odom = None       # (cv.OdomState, monotonic receipt time), one assignment
        self.h_p = None         # (h_p, grad (4,), pose (4,), monotonic time), one assignment
        self.log = Throttle(self.get_logger())
        self.diag = Diagnostics(self)
        # every counter the worker threads touch exists before they start: the diagnostics
        # timer iterates the counters while a worker may count
        for key in ('maps_coalesced', 'maps_rejected', 'maps_rebuilt', 'maps_updated',
                    'maps_received', 'perception_failures', 'perception_stale',
                    'perception_coalesced', 'perception_not_finite', 'marker_failures'):
            self.diag.count(key, 0)
        self.rate = RateMeter()
        self.lat = LatencyStats()
        self._updates_since_build = 0
        self._destroyed = False

        # worker threads, each serving a one-request slot (newest request wins): map
        # indexing, h_p evaluation, markers (the h_s slice takes seconds on a loaded
        # machine: it must not hold up h_p)
        self._map_worker = LatestWorker('barrier-map', {'map': self.process_map},
                                        on_error=self._worker_error)
        self._perception_worker = LatestWorker('barrier-perception',
                                               {'perception': self.evaluate_perception},
                                               on_error=self._worker_error)
        self._markers_worker = LatestWorker('barrier-markers',
                                            {'markers': self._publish_markers},
                                            on_error=self._worker_error)
        self.pub_state = self.create_publisher(JointState, 'barrier_state', STATE_QOS)
        self.pub_markers = self.create_publisher(MarkerArray, 'barrier_markers', 2)
        self.create_subscription(PointCloud2, 'map/labelled', self.on_map, MAP_QOS)
        self.create_subscription(Odometry, 'odom', self.on_odom, LATEST_QOS)
        self.create_subscription(Path, 'plan', self.on_plan, MAP_QOS)
        if P['markers_rate_hz'] > 0:
            self.create_timer(1.0 / P['markers_rate_hz'], self.publish_markers)
        if P['perception.enabled']:
            # Compile (or load from numba's cache) the perception kernels now, not at the first
            # evaluation: numba holds the GIL while it compiles (~20 s without the cache), which
            # would stall the odometry callback and so every barrier state mid-run.
            import torch

            from ..perception.utility import compile_kernels
            threads = P['perception.torch_threads'] or torch.get_num_threads()
            took = compile_kernels(threads=(threads,))
            self.get_logger().info(f'perception kernels ready in {took:.1f} s')
            self.create_timer(1.0 / P['perception.rate_hz'], self.update_perception)
        self.diag.status(Diagnostics.WARN, 'waiting for the labelled map')
        self.get_logger().info(f'barrier_node up (perception '
                               f'{"on" if P["perception.enabled"] else "off"})')

    # the current map's objects, read through one snapshot (tests read them too)
    barrier = property(lambda self: self.current.barrier)
    gmap = property(lambda self: self.current.gmap)
    perception = property(lambda self: self.current.perception)

    # ------------------------------------------------------------------ inputs
    def on_map(self, msg: PointCloud2):
        # only hand over: decoding and indexing run on the map worker
        if self._map_worker.submit('map', msg):
            self.diag.count('maps_coalesced')

    def _worker_error(self, key, e):
        if not self.context.ok():  # shutting down: a publisher or the context went away
            return
        counter = {'map': 'maps_rejected', 'perception': 'perception_failures',
                   'markers': 'marker_failures'}[key]
        self.diag.count(counter)
        self.log('error', f'{key}_worker', f'{key} work failed (the node keeps the previous '
                 f'result): {e!r}')

    def destroy_node(self):
        self.stop_workers()
        return super().destroy_node()

    def stop_workers(self):
        """Stop and join the workers (idempotent). run_node calls it before the executor is
        shut down: a worker still inside a job while the executor and then the node were torn
        down crashed the process now and then (SIGSEGV in a non-Python thread on Ctrl-C).
        A worker inside a long job (a big map, a cold h_p render) gets a few seconds."""
        if not self._destroyed:
            self._destroyed = True
            workers = (self._perception_worker, self._markers_worker, self._map_worker)
            for w in workers:  # no new jobs anywhere, then wait for the ones in flight
                w.stop(timeout=0.0)
            end = time.monotonic() + 5.0
            busy = [w.name for w in workers
                    if not w.stop(timeout=max(end - time.monotonic(), 0.0))]
            if busy:  # daemon threads: the process can still exit
                print(f'[{self.get_name()}] worker(s) still busy at shutdown: '
                      f'{", ".join(busy)}', flush=True)

    def process_map(self, msg: PointCloud2):
        """Decode, (re)index, swap in. Called on the worker thread (tests call it directly)."""
        from ..safety.barrier import SafetyBarrier, changed_rows
        t0 = time.perf_counter()
        old_map, old_barrier, _ = self.current
        try:
            gmap = cv.cloud_to_map(msg)
            cv.check_frame('map', msg, self._p['frame_id'])
            gmap.validate()
            if self._p['ground_z'] > -1000.0:
                gmap = gmap.subset(np.nonzero(gmap.means[:, 2] >= self._p['ground_z'])[0])
        except ValueError as e:
            self.diag.count('maps_rejected')
            self.log('error', 'map', f'labelled map rejected, keeping the previous one: {e}')
            return
        barrier, how = None, 'rebuilt'
        changed = None
        if (old_barrier is not None and old_map is not None
                and self._updates_since_build + 1 < self._p['rebuild_every']):
            changed = changed_rows(old_map, gmap)
        if changed is not None and len(changed) <= self._p['rebuild_fraction'] * len(old_map):
            try:
                barrier = copy.deepcopy(old_barrier)  # the old one keeps answering meanwhile
                barrier.update(gmap, changed=changed)
                how = f'updated (+{len(gmap) - len(old_map)} new, {len(changed)} changed)'
                self._updates_since_build += 1
            except ValueError as e:
                self.log('warn', 'map_update', f'incremental update failed ({e}); rebuilding')
                barrier = None
        if barrier is None:
            try:
                barrier = SafetyBarrier(gmap, self.params)
            except ValueError as e:
                self.diag.count('maps_rejected')
                self.log('error', 'map', f'labelled map rejected, keeping the previous one: {e}')
                return
            self._updates_since_build = 0
            self.diag.count('maps_rebuilt')
        else:
            self.diag.count('maps_updated')
        perception = None
        if self._p['perception.enabled'] and len(gmap):
            perception = self._make_perception(gmap, barrier)
        self.current = _Current(gmap, barrier, perception)
        ms = 1e3 * (time.perf_counter() - t0)
        self.diag.set('map_gaussians', len(gmap))
        self.diag.set('map_obstacles', barrier.total)
        self.diag.set('map_build_ms', ms)
        self.diag.count('maps_received')
        self.get_logger().info(f'map: {len(gmap)} Gaussians ({barrier.total} obstacles), '
                               f'{how} in {ms:.0f} ms')

    def _make_perception(self, gmap, barrier):
        from ..perception.pose import CameraMount
        from ..perception.utility import PerceptionParams, PerceptionUtility
        if self._p['perception.torch_threads'] > 0:
            import torch
            torch.set_num_threads(int(self._p['perception.torch_threads']))
        try:
            return PerceptionUtility(
                gmap, mount=CameraMount(matrix=self.mount_T),
                params=PerceptionParams(info_threshold=self._p['perception.info_threshold'],
                                        opacity_min=self._p['opacity_min'],
                                        model=self._p['perception.model']),
                min_rho_fn=barrier.min_rho)
        except ValueError as e:
            self.log('error', 'perception', f'perception off for this map: {e}')
            return None

    def on_plan(self, msg: Path):
        try:
            cv.check_frame('plan', msg, self._p['frame_id'])
            pts = cv.path_to_array(msg)
        except ValueError as e:
            self.log('warn', 'plan', f'plan rejected: {e}')
            return
        self.plan = pts if len(pts) >= 2 else None

    def on_odom(self, msg: Odometry):
        t0 = time.perf_counter()
        try:
            s = cv.odometry_to_state(msg)
        except ValueError as e:
            self.diag.count('odom_rejected')
            self.log('warn', 'odom', f'odometry rejected: {e}')
            return
        self.last_state = s
        self._odom = (s, time.monotonic())
        barrier = self.current.barrier
        if barrier is None:
            self.log('warn', 'nomap', 'odometry but no labelled map yet: no barrier state sent '
                     '(the controller holds the robot)')
            return
        try:   # the body point with the lowest certified bound
            v, offset = critical_point(barrier.evaluate, (s.x, s.y, s.yaw), self._body_offsets,
                                       s.z)
        except ValueError as e:   # no state sent: the controller's watchdog stops the robot
            self.diag.count('evaluations_failed')
            self.log('error', 'evaluate', f'barrier not evaluated at this odometry: {e}')
            return
        cap = self._p['h_cap']
        bl, bh = min(v.bound_low, cap), min(v.bound_high, cap)
        h_s = bl  # the certified lower bound is what the controller must respect
        ha, gp, pa = False, np.zeros(4), 0.0
        hp = self.h_p
        if hp is not None and time.monotonic() - hp[3] <= self._p['perception.max_age']:
            dpose = np.array([s.x, s.y, s.z, s.yaw]) - hp[2]
            dpose[3] = math.remainder(dpose[3], 2 * math.pi)
            ha, gp = True, hp[1]
            pa = hp[0] + float(gp @ dpose)  # first order to the pose of this odometry
        state = cv.BarrierState(
            stamp=cv.stamp_to_sec(msg.header.stamp), frame_id=self._p['frame_id'], h_s=h_s,
            h_s_softmin=min(v.h_s, cap), bound_low=bl, bound_high=bh,
            min_rho=min(v.min_rho, cap), grad=v.grad, hessian=v.hessian,
            perception_active=ha, h_p=pa, grad_p=gp,
            eval_state=np.array([s.x, s.y, s.z, s.yaw, s.v]), beta=v.beta,
            evaluated=v.evaluated, total=v.total,
            eval_ms=1e3 * (time.perf_counter() - t0), body_offset=offset,
            hessian_mean=v.hessian_mean)
        try:
            out = cv.barrier_state_to_msg(state)
        except ValueError as e:
            self.diag.count('states_not_finite')
            self.log('error', 'nan', f'{e} at p={p.round(3).tolist()}')
            return
        out.header.stamp = msg.header.stamp
        self.pub_state.publish(out)
        ms = 1e3 * (time.perf_counter() - t0)
        self.lat.add(ms)
        self.rate.tick()
        lat = self.lat.summary()
        self.diag.set('rate_hz', self.rate.rate())
        self.diag.set('eval_ms_median', lat['median'])
        self.diag.set('eval_ms_p99', lat['p99'])
        self.diag.set('h_s', h_s)
        self.diag.set('evaluated', v.evaluated)
        self.diag.status(Diagnostics.OK if h_s > 0 else Diagnostics.WARN,
                         'ok' if h_s > 0 else 'h_s <= 0: inside the safety margin')

    # ------------------------------------------------------------------ perception
    def update_perception(self):
        """Timer (executor thread): post the newest pose for an h_p evaluation. Cheap: the
        evaluation runs on the perception worker; a request still waiting is replaced."""
        pu, odom = self.current.perception, self._odom
        if pu is None or odom is None:
            return
        req = _PerceptionRequest(pu, odom[0], odom[1], self.plan)
        if self._perception_worker.submit('perception', req):
            self.diag.count('perception_coalesced')

    def evaluate_perception(self, req: '_PerceptionRequest'):
        """Evaluate h_p for one request and hand the result to ``on_odom`` (worker thread;
        tests call it directly). Returns the stored tuple, or None when dropped."""
        s = req.state
        pose = np.array([s.x, s.y, s.z, s.yaw])
        path = req.plan
        try:
            if path is not None:
                # the part of the plan ahead of the robot
                k = int(np.argmin(np.linalg.norm(path[:, :2] - pose[:2], axis=1)))
                path = path[k:] if len(path) - k >= 2 else None
            val = req.perception.evaluate(pose, path=path)
        except Exception as e:  # any library failure: no h_p (the row is dropped), no crash
            if self.context.ok():
                self.diag.count('perception_failures')
                self.log('error', 'perception_eval', f'h_p evaluation failed: {e!r}')
            return None
        if not (math.isfinite(val.h_p) and np.all(np.isfinite(val.grad_pose))):
            self.diag.count('perception_not_finite')
            self.log('error', 'perception_nan', 'h_p not finite; not sent')
            return None
        now = time.monotonic()
        age = now - req.received
        self.diag.set('perception_pose_age_ms', 1e3 * age)
        if age > self._p['perception.max_pose_age']:
            self.diag.count('perception_stale')
            self.log('warn', 'perception_stale', f'h_p dropped: its pose is {age:.2f} s old '
                     f'(> perception.max_pose_age {self._p["perception.max_pose_age"]:g} s; '
                     f'the evaluation took {val.time_ms:.0f} ms)')
            return None
        self.h_p = hp = (val.h_p, val.grad_pose.copy(), pose, now)
        self.diag.set('h_p', val.h_p)
        self.diag.set('perception_ms', val.time_ms)
        self.diag.set('perception_masked', val.masked)
        return hp

    # ------------------------------------------------------------------ markers
    def publish_markers(self):
        """Timer (executor thread): the markers are drawn on their own worker."""
        self._markers_worker.submit('markers', None)

    def _publish_markers(self, _req=None):
        if not self.context.ok():
            return
        t0 = time.perf_counter()
        gmap, barrier, pu = self.current
        s = self.last_state
        if barrier is None or s is None or gmap is None or not len(gmap):
            return
        stamp = self.get_clock().now().to_msg()
        frame = self._p['frame_id']
        arr = MarkerArray()
        # attention: the Gaussians that carry the soft-min, sized by weight
        idx, w = barrier.attention(s.position, self._p['attention_top_k'])
        m = Marker(ns='attention', id=0, type=Marker.SPHERE_LIST, action=Marker.ADD)
        m.header.frame_id, m.header.stamp = frame, stamp
        m.scale.x = m.scale.y = m.scale.z = 0.04
        m.pose.orientation.w = 1.0
        wmax = float(w.max()) if len(w) else 1.0
        for i, wi in zip(idx, w):
            m.points.append(_point(gmap.means[i]))
            m.colors.append(_rgba(1.0, 1.0 - wi / wmax, 0.0, 0.9))
        arr.markers.append(m)
        # the h_s = 0 boundary slice at the robot's height: cells with h_s <= 0 in red
        hw, n = self._p['slice_half_width'], self._p['slice_cells']
        g = np.linspace(-hw, hw, n)
        X, Y = np.meshgrid(s.x + g, s.y + g)
        P = np.stack([X.ravel(), Y.ravel(), np.full(X.size, s.z)], axis=1)
        h = barrier.evaluate_batch(P)['bound_low']
        m = Marker(ns='h_s_slice', id=1, type=Marker.CUBE_LIST, action=Marker.ADD)
        m.header.frame_id, m.header.stamp = frame, stamp
        m.scale.x = m.scale.y = 2 * hw / n
        m.scale.z = 0.01
        m.pose.orientation.w = 1.0
        for p, hv in zip(P, h):
            if hv <= 0:
                m.points.append(_point(p))
                m.colors.append(_rgba(1.0, 0.0, 0.0, 0.35))
        arr.markers.append(m)
        # the perception mask G_Omega
        m = Marker(ns='perception_mask', id=2, type=Marker.POINTS, action=Marker.ADD)
        m.header.frame_id, m.header.stamp = frame, stamp
        m.scale.x = m.scale.y = 0.02
        m.pose.orientation.w = 1.0
        m.color = _rgba(0.1, 0.6, 1.0, 0.8)
        if pu is not None:
            path = self.plan if self.plan is not None else pu.nominal_path(
                [s.x, s.y, s.z, s.yaw])
            ids = pu.masked(path)
            for i in ids[:5000]:
                m.points.append(_point(gmap.means[i]))
        arr.markers.append(m)
        self.pub_markers.publish(arr)
        self.diag.set('markers_ms', 1e3 * (time.perf_counter() - t0))


class LatestWorker:
    """One daemon thread serving named one-request slots, one job at a time.

    ``submit(key, req)`` puts ``req`` in slot ``key`` and wakes the thread, which runs
    ``handlers[key](req)``; a request still waiting in its slot is replaced (the newest
    wins: ``submit`` returns True then). Slots are served in the order of ``handlers``.
    A handler's exception goes to ``on_error(key, exc)``; the thread keeps serving.
    ``stop`` drops waiting requests and joins the thread.
    """

    def __init__(self, name: str, handlers: dict, on_error=None):
        self.name = name
        self._handlers = dict(handlers)
        self._on_error = on_error
        self._cv = threading.Condition()
        self._slots: dict = {}
        self._stop = False
        self.busy = None  # the key of the job in flight
        self._thread = threading.Thread(target=self._loop, name=name, daemon=True)
        self._thread.start()

    def submit(self, key, req) -> bool:
        if key not in self._handlers:
            raise KeyError(key)
        with self._cv:
            if self._stop:
                return False
            replaced = key in self._slots
            self._slots[key] = req
            self._cv.notify()
        return replaced

    def _loop(self):
        while True:
            with self._cv:
                while not self._slots and not self._stop:
                    self._cv.wait()
                if self._stop:
                    return
                key = next(k for k in self._handlers if k in self._slots)
                req = self._slots.pop(key)
                self.busy = key
            try:
                self._handlers[key](req)
            except Exception as e:  # never let the worker die
                if self._on_error is not None:
                    try:
                        self._on_error(key, e)
                    except Exception:  # noqa: BLE001 (reporting must not kill it either)
                        pass
            finally:
                self.busy = None

    def stop(self, timeout: float = 5.0) -> bool:
        """Stop after the job in flight; True when the thread has ended within timeout."""
        with self._cv:
            self._stop = True
            self._slots.clear()
            self._cv.notify_all()
        if threading.current_thread() is not self._thread:
            self._thread.join(timeout)
        return not self._thread.is_alive()


class _PerceptionRequest(NamedTuple):
    perception: object   # the PerceptionUtility of the map at request time
    state: object        # cv.OdomState: the pose h_p is evaluated at
    received: float      # monotonic receipt time of that odometry
    plan: object         # (K, 3) plan or None


class _Current(NamedTuple):
    gmap: object
    barrier: object
    perception: object


# the map fields the barrier reads: a row whose any of these differs has changed
def _point(p):
    from geometry_msgs.msg import Point
    return Point(x=float(p[0]), y=float(p[1]), z=float(p[2]))


def _rgba(r, g, b, a):
    from std_msgs.msg import ColorRGBA
    return ColorRGBA(r=float(r), g=float(g), b=float(b), a=float(a))


def main(args=None):
    return run_node(BarrierNode, args)
