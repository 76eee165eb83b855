"""`gaussian_mapper`: RGB + depth + CameraInfo + Odometry -> the Gaussian map as PointCloud2.

A thin adapter over :class:`semsafe_ros.mapping.fusion.GaussianFusion`.
Frames are matched by header stamps: a depth image, the colour image within
``sync_tolerance`` of it and the odometry interpolated at its stamp (the two
odometry messages around it, both within ``sync_tolerance``); the camera pose
is odometry * ``camera_extrinsic``. A frame whose odometry has not arrived
yet waits up to ``odom_wait``; frames that arrive out of order are fused
all the same (matching is by stamp). Frames with a wrong encoding, a size
that does not match CameraInfo or too few valid depth pixels are skipped with
a log line and a diagnostic counter.

The map goes out on ``map/gaussians`` (transient-local) at ``publish_rate_hz``
when it changed. ``~/save_map`` (std_srvs/Trigger) writes it as PLY to
``save_path``; ``prior_map`` starts from a PLY.

``refine.*``: photometric + depth refinement (:mod:`semsafe_ros.mapping.refine`) of the
Gaussians in view of the last ``refine.window`` keyframes, every ``refine.every`` fused
frames, in the fusion callback; ``refine.mode`` auto turns it on only where CUDA exists
(a call takes seconds on a CPU); always / never force it (not on/off: YAML reads those
as booleans).
"""
from __future__ import annotations

import bisect
import collections
import math
import os
import time

import numpy as np
from rclpy.node import Node
from rclpy.qos import QoSProfile, ReliabilityPolicy

from nav_msgs.msg import Odometry
from sensor_msgs.msg import CameraInfo, Image, PointCloud2
from std_srvs.srv import Trigger

from . import convert as cv
from .common import (MAP_QOS, SENSOR_QOS, Diagnostics, LatencyStats, OPTICAL_EXTRINSIC,
                     OdomHistory, RateMeter, Throttle, declare, extrinsic_matrix)
from .node_main import run_node

# Odometry messages further apart than this are not interpolated between [s].
ODOM_MAX_GAP = 0.5


class GaussianMapperNode(Node):
    node_name = 'gaussian_mapper'

    def __init__(self, **node_kwargs):
        # node_kwargs (context, parameter_overrides, ...) let tests run the node in-process.
        super().__init__(self.node_name, **node_kwargs)
        P = self._p = {}
        P['frame_id'] = declare(self, 'frame_id', 'map', 'world frame (the odometry frame)')
        P['camera_extrinsic'] = declare(self, 'camera_extrinsic', OPTICAL_EXTRINSIC,
                                        'base_T_camera(optical) [tx,ty,tz,qw,qx,qy,qz]')
        P['sync_tolerance'] = declare(self, 'sync_tolerance', 0.02, 'largest stamp '
                                      'difference between matched messages [s]', 0.0, 1.0)
        P['odom_wait'] = declare(self, 'odom_wait', 0.5, 'how long a frame waits for its '
                                 'odometry [s]', 0.0, 10.0)
        P['max_pending'] = declare(self, 'max_pending', 10, 'frames kept waiting; the oldest '
                                   'is dropped beyond this', 1, 1000)
        P['depth_scale'] = declare(self, 'depth_scale', 1000.0, '16UC1 depth units per metre',
                                   1e-3, 1e6)
        P['min_valid_fraction'] = declare(self, 'min_valid_fraction', 0.02, 'skip frames '
                                          'with fewer valid depth pixels', 0.0, 1.0)
        P['publish_rate_hz'] = declare(self, 'publish_rate_hz', 1.0, 'map publication rate',
                                       0.01, 30.0)
        P['voxel_size'] = declare(self, 'voxel_size', 0.03, 'fusion voxel (map resolution) '
                                  '[m]', 1e-3, 1.0)
        P['pixel_stride'] = declare(self, 'pixel_stride', 2, 'use every k-th pixel', 1, 64)
        P['min_depth'] = declare(self, 'min_depth', 0.1, 'valid depth from [m]', 0.0, 100.0)
        P['max_depth'] = declare(self, 'max_depth', 6.0, 'valid depth up to [m]', 0.01, 100.0)
        P['max_gaussians'] = declare(self, 'max_gaussians', 500000, 'map budget', 1,
                                     100_000_000)
        P['information'] = declare(self, 'information', True, 'accumulate the position '
                                   'information H_i of every Gaussian')
        P['tangent_position_std'] = declare(self, 'tangent_position_std', 0.0, 'bound on a '
                                            'fused Gaussian\'s in-plane position std [m] '
                                            '(0: the views\' information alone)', 0.0, 1.0)
        P['information_every'] = declare(self, 'information_every', 10, 'accumulate H_i on '
                                         'every k-th fused frame (a view costs about one fusion '
                                         'step on 2 CPU cores, docs/BENCHMARKS.md)', 1, 10000)
        P['fusion_backend'] = declare(self, 'fusion_backend', 'auto', 'per-frame fusion '
                                      'passes: auto (compiled where numba imports), numba, numpy')
        P['info_backend'] = declare(self, 'info_backend', 'auto', 'information model: auto '
                                    '(compiled where numba imports), numba, torch')
        P['prior_map'] = declare(self, 'prior_map', '', 'PLY to start from ("" = empty)')
        P['save_path'] = declare(self, 'save_path', 'gaussian_map.ply', 'where ~/save_map '
                                 'writes the PLY')
        P['refine.mode'] = declare(self, 'refine.mode', 'auto', 'photometric refinement: '
                                   'auto (on where CUDA exists), always or never')
        P['refine.iterations'] = declare(self, 'refine.iterations', 10, 'Adam iterations '
                                         'per refinement call', 1, 10000)
        P['refine.every'] = declare(self, 'refine.every', 10, 'every k-th fused frame is a '
                                    'keyframe and triggers a refinement call', 1, 100000)
        P['refine.window'] = declare(self, 'refine.window', 4, 'keyframes refined against '
                                     '(the most recent)', 1, 1000)
        P['refine.width'] = declare(self, 'refine.width', 160, 'refinement render width '
                                    '[px]', 8, 4096)
        P['refine.height'] = declare(self, 'refine.height', 120, 'refinement render height '
                                     '[px]', 8, 4096)
        from ..mapping.fusion import FusionParams, GaussianFusion
        self.fusion = GaussianFusion(FusionParams(
            voxel_size=P['voxel_size'], pixel_stride=P['pixel_stride'],
            min_depth=P['min_depth'], max_depth=P['max_depth'],
            depth_scale=P['depth_scale'], max_gaussians=P['max_gaussians'],
            information=P['information'], tangent_position_std=P['tangent_position_std'],
            fusion_backend=P['fusion_backend'], info_backend=P['info_backend']))
        if P['prior_map']:
            from ..map.ply import read_ply
            if not os.path.isfile(P['prior_map']):
                raise FileNotFoundError(f'prior_map {P["prior_map"]!r} not found')
            self.fusion.load_prior(read_ply(P['prior_map']))
        self.base_T_cam = extrinsic_matrix(P['camera_extrinsic'])
        # The compiled fusion passes and information model: loaded (or compiled) now, not in
        # the first frame (numba holds the GIL while it compiles).
        try:
            from ..mapping.fusion_kernels import compile_kernels as fusion_kernels
            from ..render.information_kernels import compile_kernels as info_kernels
        except ImportError:
            if 'numba' in (P['fusion_backend'], P['info_backend']):
                raise   # asked for by name: say so now, not at the first frame
        else:
            seconds = ((fusion_kernels() if P['fusion_backend'] != 'numpy' else 0.0)
                       + (info_kernels() if P['information'] and P['info_backend'] != 'torch'
                          else 0.0))
            self.get_logger().info(f'compiled kernels ready in {seconds:.1f} s')
        # Checked now; the refiner (and torch, to resolve auto) starts with the first frame,
        # so that start-up stays as fast as without refinement.
        self.refine_params = _refine_params(P)
        self.refiner = None

        self.camera = None          # PinholeCamera from CameraInfo
        self.rgb = collections.deque(maxlen=30)    # (stamp, msg)
        self.depth = collections.deque()           # (stamp, msg, monotonic arrival)
        self.odom = OdomHistory(keep=600)           # 20 s at 30 Hz
        self.dirty = bool(P['prior_map'])
        self.last_fused_stamp = -math.inf
        self.fused = 0
        self.log = Throttle(self.get_logger())
        self.diag = Diagnostics(self)
        self.rate = RateMeter()
        self.lat = LatencyStats(200)

        self.pub_map = self.create_publisher(PointCloud2, 'map/gaussians', MAP_QOS)
        self.create_subscription(Image, 'camera/color/image_raw', self.on_rgb, SENSOR_QOS)
        self.create_subscription(Image, 'camera/depth/image_raw', self.on_depth, SENSOR_QOS)
        self.create_subscription(CameraInfo, 'camera/camera_info', self.on_info, SENSOR_QOS)
        # Deep best-effort queue: odometry must survive a long fusion step for the matching.
        self.create_subscription(Odometry, 'odom', self.on_odom,
                                 QoSProfile(depth=300, reliability=ReliabilityPolicy.BEST_EFFORT))
        self.create_service(Trigger, '~/save_map', self.on_save)
        self.create_timer(1.0 / P['publish_rate_hz'], self.publish_map)
        self.create_timer(0.1, self.process)  # frames waiting for odometry
        self.diag.status(Diagnostics.WARN, 'waiting for frames')
        self.get_logger().info('gaussian_mapper up' + (f' (prior {P["prior_map"]}, '
                                                      f'{len(self.fusion)} Gaussians)'
                                                      if P['prior_map'] else ''))
        if self.dirty:
            self.publish_map()

    # ------------------------------------------------------------------ inputs
    def on_info(self, msg: CameraInfo):
        try:
            self.camera = cv.to_pinhole(cv.camera_info_to_model(msg))
        except ValueError as e:
            self.diag.count('camera_info_rejected')
            self.log('error', 'info', f'CameraInfo rejected: {e}')

    def on_rgb(self, msg: Image):
        self.rgb.append((cv.stamp_to_sec(msg.header.stamp), msg))

    def on_depth(self, msg: Image):
        self.depth.append((cv.stamp_to_sec(msg.header.stamp), msg, time.monotonic()))
        while len(self.depth) > self._p['max_pending']:
            self.depth.popleft()
            self.diag.count('frames_dropped_backlog')
            self.log('warn', 'backlog', 'mapper behind: oldest waiting frame dropped')
        self.process()

    def on_odom(self, msg: Odometry):
        try:
            s = cv.odometry_to_state(msg)
        except ValueError as e:
            self.diag.count('odom_rejected')
            self.log('warn', 'odom', f'odometry rejected: {e}')
            return
        if self.odom.add(s.stamp, s.pose):
            self.log('warn', 'clock', f'odometry at {s.stamp:.3f} s is older than the history: '
                     'the clock went back; odometry history cleared')
        if self.depth:
            self.process()

    # ------------------------------------------------------------------ fusion
    def _pose_at(self, t: float):
        """Odometry interpolated at t: 'ok' + 4x4, 'wait' or 'none'."""
        ts, Ts, tol = self.odom.t, self.odom.T, self._p['sync_tolerance']
        k = bisect.bisect_left(ts, t)
        if k < len(ts) and ts[k] == t:
            return 'ok', Ts[k]
        if 0 < k < len(ts):
            t0, t1 = ts[k - 1], ts[k]
            if t1 - t0 <= ODOM_MAX_GAP:
                return 'ok', _interpolate(Ts[k - 1], Ts[k], (t - t0) / (t1 - t0))
            j = k - 1 if t - t0 < t1 - t else k
            return ('ok', Ts[j]) if abs(ts[j] - t) <= tol else ('none', None)
        if k == len(ts):  # newer than all odometry: it may still come
            return ('ok', Ts[-1]) if ts and t - ts[-1] <= tol else ('wait', None)
        return ('ok', Ts[0]) if ts[0] - t <= tol else ('none', None)

    def _rgb_at(self, t: float):
        best = min(self.rgb, key=lambda sm: abs(sm[0] - t), default=None)
        if best is None or abs(best[0] - t) > self._p['sync_tolerance']:
            return None
        return best[1]

    def process(self):
        """Fuse every waiting frame that can be matched; keep those whose odometry (or the
        first CameraInfo) may still come; skip the rest with a reason."""
        pending, self.depth = self.depth, collections.deque()
        for item in pending:
            t, dmsg, arrived = item
            status, T = self._pose_at(t)
            waited = time.monotonic() - arrived
            if (status == 'wait' or self.camera is None) and waited < self._p['odom_wait']:
                self.depth.append(item)
                continue
            if status != 'ok':
                self.diag.count('frames_no_odometry')
                self.log('warn', 'sync_odom', f'frame at {t:.3f} s: no odometry within '
                         f'{self._p["sync_tolerance"]} s; skipped')
                continue
            rmsg = self._rgb_at(t)
            if rmsg is None:
                self.diag.count('frames_no_rgb')
                self.log('warn', 'sync_rgb', f'frame at {t:.3f} s: no colour image within '
                         f'{self._p["sync_tolerance"]} s; skipped')
                continue
            self._integrate(t, rmsg, dmsg, T)

    def _integrate(self, t, rmsg, dmsg, T_base):
        if self.camera is None:
            self.diag.count('frames_no_camera_info')
            self.log('warn', 'noinfo', 'frame before any CameraInfo; skipped')
            return
        try:
            rgb = cv.image_to_rgb(rmsg)
            depth, bad = cv.image_to_depth_m(dmsg, self._p['depth_scale'])
            cam = self.camera
            if depth.shape != (cam.height, cam.width) or rgb.shape[:2] != depth.shape:
                raise ValueError(f'image sizes rgb {rgb.shape[1]}x{rgb.shape[0]}, depth '
                                 f'{depth.shape[1]}x{depth.shape[0]} do not match CameraInfo '
                                 f'{cam.width}x{cam.height}')
        except ValueError as e:
            self.diag.count('frames_rejected')
            self.log('error', 'frame', f'frame at {t:.3f} s rejected: {e}')
            return
        if 1.0 - bad < self._p['min_valid_fraction']:
            self.diag.count('frames_no_valid_depth')
            self.log('warn', 'depth', f'frame at {t:.3f} s: only {100 * (1 - bad):.1f}% valid '
                     f'depth (NaN/zero); skipped')
            return
        if t < self.last_fused_stamp:
            self.diag.count('frames_out_of_order')
            self.log('info', 'order', f'frame at {t:.3f} s arrived after a newer one; fused '
                     'by its own stamp')
        t0 = time.perf_counter()
        self.fusion.params.information = self._p['information'] and \
            (self.fused + 1) % self._p['information_every'] == 0
        try:
            st = self.fusion.integrate(rgb, depth, self.camera, T_base @ self.base_T_cam)
        except ValueError as e:
            self.diag.count('frames_rejected')
            self.log('error', 'fusion', f'frame at {t:.3f} s not fused: {e}')
            return
        self.last_fused_stamp = max(self.last_fused_stamp, t)
        self.fused += 1
        self.dirty = True
        ms = 1e3 * (time.perf_counter() - t0)
        self.lat.add(ms)
        self.rate.tick()
        self.diag.count('frames_fused')
        self.diag.set('fuse_ms_median', self.lat.summary()['median'])
        self.diag.set('fuse_rate_hz', self.rate.rate())
        self.diag.set('map_gaussians', st.gaussians)
        self.diag.set('invalid_depth_fraction', bad)
        self.diag.status(Diagnostics.OK, 'mapping')
        if self.refine_params is not None and self.refiner is None:
            self._start_refiner()
        if self.refiner is not None and self.refiner.add_frame(
                rgb, depth, self.camera, T_base @ self.base_T_cam, self._p['min_depth'],
                self._p['max_depth']):
            self._refine()
        if self.diag.counters.get('maps_published', 0) == 0:
            self.publish_map()  # the first map goes out at once: everyone downstream waits for it

    def _start_refiner(self):
        """Resolve refine.mode auto (CUDA present?) and create the refiner, or turn it off."""
        from ..mapping.refine import MapRefiner, cuda_available
        params, self.refine_params = self.refine_params, None
        if not params.enabled:  # refine.mode auto (always is enabled, never has no params)
            params.enabled = cuda_available()
        if params.enabled:
            self.refiner = MapRefiner(params)
            self.get_logger().info(f'photometric refinement on ({self.refiner.device}), every '
                                   f'{params.every} frames')

    def _refine(self):
        try:
            res = self.refiner.refine_fusion(self.fusion)
        except (ValueError, RuntimeError) as e:  # bad map or frame; torch out of memory
            self.diag.count('refine_failed')
            self.log('error', 'refine', f'refinement failed: {e}')
            return
        st = res.stats
        self.diag.count('refine_calls')
        self.diag.set('refine_ms', 1e3 * st.seconds)
        if st.accepted:
            self.diag.count('refine_accepted')
            self.diag.set('refine_loss_before', st.loss_before)
            self.diag.set('refine_loss_after', st.loss_after)
            self.diag.set('map_gaussians', len(self.fusion))
            self.dirty = True
        else:
            self.log('info', 'refine', f'refinement left the map unchanged: {st.reason}')

    # ------------------------------------------------------------------ output
    def publish_map(self):
        if not self.dirty:
            return
        try:
            gmap = self.fusion.map
        except ValueError as e:   # numerically broken fusion state: say so, keep running
            self.diag.count('map_export_failed')
            self.log('error', 'export', f'map not published: {e}')
            return
        if len(gmap) == 0:
            return
        self.pub_map.publish(cv.map_to_cloud(gmap, self.get_clock().now().to_msg(),
                                             self._p['frame_id']))
        self.dirty = False
        self.diag.count('maps_published')

    def on_save(self, request, response):
        from ..map.ply import write_ply
        path = self._p['save_path']
        try:
            gmap = self.fusion.map
            write_ply(path, gmap)
            response.success, response.message = True, f'wrote {len(gmap)} Gaussians to {path}'
        except (OSError, ValueError) as e:
            response.success, response.message = False, f'could not save to {path}: {e}'
        self.get_logger().info(response.message)
        return response


def _refine_params(P):
    """RefineParams from the refine.* parameters (checked, without importing torch), or None
    for refine.mode never. ``enabled`` is resolved for auto when the first frame comes."""
    mode = P['refine.mode'].strip().lower()
    if mode not in ('auto', 'always', 'never'):
        raise ValueError(f"refine.mode must be auto, always or never, got {P['refine.mode']!r}")
    if mode == 'never':
        return None
    from ..mapping.refine import RefineParams
    return RefineParams(enabled=mode == 'always', iterations=P['refine.iterations'],
                        every=P['refine.every'], window=P['refine.window'],
                        width=P['refine.width'], height=P['refine.height'])


def _interpolate(T0, T1, a: float):
    """Pose between T0 and T1: linear in position, normalised linear quaternion blend."""
    q0 = np.array(cv.matrix_to_quat(T0[:3, :3]))
    q1 = np.array(cv.matrix_to_quat(T1[:3, :3]))
    if q0 @ q1 < 0:
        q1 = -q1
    q = (1 - a) * q0 + a * q1
    T = np.eye(4)
    T[:3, :3] = cv.quat_to_matrix(*q)
    T[:3, 3] = (1 - a) * T0[:3, 3] + a * T1[:3, 3]
    return T


def main(args=None):
    return run_node(GaussianMapperNode, args)
