"""`semantic_labeler`: the Gaussian map -> the labelled map (class_id, confidence, kappa).

A thin adapter over :mod:`semsafe_ros.mapping.semantics` (the class table of
``config/semantics.yaml``, :class:`SemanticLabeler`). Label sources:

- ``annotation_file``: 3D boxes (JSON, ``semantics.load_boxes``); every map is
  labelled with :meth:`SemanticLabeler.label_boxes`.
- ``class_images: true``: class-id images (mono8/mono16) on
  ``camera/class/image_raw`` aligned with the depth image, posed by odometry x
  ``camera_extrinsic`` (matched by stamp). The last ``max_views`` views are
  kept; each new map is labelled from all of them (the library's Dirichlet
  votes need a fixed map), and each new view relabels the current map at most
  at ``label_rate_hz``.
- neither: geometry-only, every Gaussian gets ``kappa = default_kappa`` (1;
  DESIGN.md section 1) and keeps its class (-1 when unlabelled).

In: ``map/gaussians`` (transient-local). Out: ``map/labelled`` (transient-local),
always with the three fields.
"""
from __future__ import annotations

import collections
import os
import time

import numpy as np
from rclpy.node import Node
from rclpy.qos import QoSProfile, ReliabilityPolicy

from nav_msgs.msg import Odometry
from sensor_msgs.msg import CameraInfo, Image, PointCloud2

from . import convert as cv
from .common import (MAP_QOS, OPTICAL_EXTRINSIC, SENSOR_QOS, Diagnostics, Throttle, declare,
                     OdomHistory, extrinsic_matrix)
from .node_main import run_node


class SemanticLabelerNode(Node):
    node_name = 'semantic_labeler'

    def __init__(self, **node_kwargs):
        # node_kwargs (context, parameter_overrides, ...) let tests run the node in-process.
        super().__init__(self.node_name, **node_kwargs)
        P = self._p = {}
        P['annotation_file'] = declare(self, 'annotation_file', '', '3D annotation file '
                                       '(JSON boxes); "" = none')
        P['class_images'] = declare(self, 'class_images', False, 'label from class-id images '
                                    'on camera/class/image_raw')
        P['class_table'] = declare(self, 'class_table', '', 'class table YAML; "" = the '
                                   "package's config/semantics.yaml")
        P['default_kappa'] = declare(self, 'default_kappa', 1.0, 'kappa when no label source '
                                     'is configured (geometry-only)', 1e-3, 100.0)
        P['camera_extrinsic'] = declare(self, 'camera_extrinsic', OPTICAL_EXTRINSIC,
                                        'base_T_camera(optical) [tx,ty,tz,qw,qx,qy,qz]')
        P['sync_tolerance'] = declare(self, 'sync_tolerance', 0.02, 'largest stamp '
                                      'difference between a class image and its pose/depth '
                                      '[s]', 0.0, 1.0)
        P['max_views'] = declare(self, 'max_views', 10, 'class-image views kept for '
                                 'relabelling a new map', 1, 1000)
        P['label_rate_hz'] = declare(self, 'label_rate_hz', 1.0, 'largest relabelling rate '
                                     'from new views', 0.01, 30.0)
        self.table = self.labeller = self.boxes = None
        if P['annotation_file'] or P['class_images']:
            from ..mapping.semantics import ClassTable, SemanticLabeler, load_boxes
            self.table = (ClassTable.from_yaml(P['class_table']) if P['class_table']
                          else ClassTable.default())
            self.labeller = SemanticLabeler(self.table)
            if P['annotation_file']:
                if not os.path.isfile(P['annotation_file']):
                    raise FileNotFoundError(f'annotation_file {P["annotation_file"]!r} not '
                                            'found')
                self.boxes = load_boxes(P['annotation_file'], self.table)
        self.base_T_cam = extrinsic_matrix(P['camera_extrinsic'])
        self.gmap = None
        self.header = None
        self.views = collections.deque(maxlen=P['max_views'])  # (class img, depth, cam, T)
        self.camera = None
        self.odom = OdomHistory(keep=600)
        self.depth = collections.deque(maxlen=30)   # (stamp, metres)
        self.last_label = -1e9
        self.log = Throttle(self.get_logger())
        self.diag = Diagnostics(self)
        self.pub = self.create_publisher(PointCloud2, 'map/labelled', MAP_QOS)
        self.create_subscription(PointCloud2, 'map/gaussians', self.on_map, MAP_QOS)
        if P['class_images']:
            self.create_subscription(Image, 'camera/class/image_raw', self.on_class, SENSOR_QOS)
            self.create_subscription(Image, 'camera/depth/image_raw', self.on_depth, SENSOR_QOS)
            self.create_subscription(CameraInfo, 'camera/camera_info', self.on_info, SENSOR_QOS)
            self.create_subscription(Odometry, 'odom', self.on_odom, QoSProfile(
                depth=300, reliability=ReliabilityPolicy.BEST_EFFORT))
        self.diag.status(Diagnostics.WARN, 'waiting for the map')
        sources = [s for s, on in (('boxes ' + P['annotation_file'], self.boxes is not None),
                                   ('class images', P['class_images'])) if on]
        self.get_logger().info('semantic_labeler up (' + (' + '.join(sources) or
                                                          'geometry-only') + ')')

    # ------------------------------------------------------------------ inputs
    def on_info(self, msg: CameraInfo):
        try:
            self.camera = cv.to_pinhole(cv.camera_info_to_model(msg))
        except ValueError as e:
            self.log('error', 'info', f'CameraInfo rejected: {e}')

    def on_odom(self, msg: Odometry):
        try:
            s = cv.odometry_to_state(msg)
        except ValueError as e:
            self.log('warn', 'odom', f'odometry rejected: {e}')
            return
        if self.odom.add(s.stamp, s.pose):
            self.log('warn', 'clock', f'odometry at {s.stamp:.3f} s is older than the history: '
                     'the clock went back; odometry history cleared')

    def on_depth(self, msg: Image):
        try:
            d, _ = cv.image_to_depth_m(msg)
        except ValueError as e:
            self.log('warn', 'depth', f'depth rejected: {e}')
            return
        self.depth.append((cv.stamp_to_sec(msg.header.stamp), d))

    def on_class(self, msg: Image):
        t = cv.stamp_to_sec(msg.header.stamp)
        tol = self._p['sync_tolerance']
        try:
            lab = cv.image_to_array(msg, ('mono8', 'mono16', '8UC1', '16UC1'))
        except ValueError as e:
            self.diag.count('class_images_rejected')
            self.log('error', 'class', f'class image rejected: {e}')
            return
        if self.camera is None or not len(self.odom):
            self.log('warn', 'classwait', 'class image before CameraInfo/odometry; skipped')
            return
        k = self.odom.nearest(t)
        if abs(self.odom.t[k] - t) > tol:
            self.diag.count('class_images_no_odometry')
            self.log('warn', 'classodom', f'class image at {t:.3f} s: no odometry within '
                     f'{tol} s; skipped')
            return
        depth = min(self.depth, key=lambda sd: abs(sd[0] - t), default=None)
        depth = depth[1] if depth is not None and abs(depth[0] - t) <= tol else None
        if lab.shape != (self.camera.height, self.camera.width):
            self.diag.count('class_images_rejected')
            self.log('error', 'classsize', f'class image {lab.shape} does not match CameraInfo')
            return
        self.views.append((lab, depth, self.camera, self.odom.T[k] @ self.base_T_cam))
        self.diag.count('class_views')
        if self.gmap is not None and time.monotonic() - self.last_label >= \
                1.0 / self._p['label_rate_hz']:
            self.relabel()

    def on_map(self, msg: PointCloud2):
        try:
            self.gmap = cv.cloud_to_map(msg)
        except ValueError as e:
            self.diag.count('maps_rejected')
            self.log('error', 'map', f'map rejected: {e}')
            return
        self.header = msg.header
        self.relabel()

    # ------------------------------------------------------------------ labelling
    def relabel(self):
        t0 = time.perf_counter()
        gmap = self.gmap
        n = len(gmap)
        out = None
        try:
            if self.views:
                self.labeller.reset(n)
                for lab, depth, cam, T in self.views:
                    self.labeller.integrate_label_image(gmap, lab, depth, cam, T)
                out = self.labeller.result(gmap)
            if self.boxes is not None:
                boxed = self.labeller.label_boxes(gmap, self.boxes)
                if out is None:
                    out = boxed
                else:  # boxes win where they say something, images elsewhere
                    inside = boxed.class_id != self.table.unknown_id
                    out.class_id[inside] = boxed.class_id[inside]
                    out.confidence[inside] = boxed.confidence[inside]
                    out.kappa[inside] = boxed.kappa[inside]
                    out.invalidate()
        except ValueError as e:
            self.diag.count('label_failures')
            self.log('error', 'label', f'labelling failed, publishing geometry-only: {e}')
            out = None
        if out is None:
            out = gmap.copy()
            if out.class_id is None:
                out.class_id = np.full(n, -1, np.int32)
            if out.confidence is None:
                out.confidence = np.zeros(n)
            if out.kappa is None:
                out.kappa = np.full(n, self._p['default_kappa'])
            out.invalidate()
        self.pub.publish(cv.map_to_cloud(out, self.header.stamp, self.header.frame_id))
        self.last_label = time.monotonic()
        self.diag.count('maps_labelled')
        self.diag.set('map_gaussians', n)
        self.diag.set('labelled_gaussians', int((out.class_id >= 0).sum()))
        self.diag.set('label_ms', 1e3 * (time.perf_counter() - t0))
        self.diag.status(Diagnostics.OK, 'ok')


def main(args=None):
    return run_node(SemanticLabelerNode, args)
