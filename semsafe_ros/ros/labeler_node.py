"""`semantic_labeler`: the Gaussian map -> the labelled map (class_id, confidence, kappa).

A thin adapter over :mod:`semsafe_ros.mapping.semantics` (the class table of
``config/semantics.yaml`` and the labelling from a 3D annotation file). With
no annotation file the map passes through geometry-only: every Gaussian gets
``kappa = 1`` (DESIGN.md section 1) and keeps its class (-1 when unlabelled),
so the barrier sees the same clearances as without semantics, and the
labelled topic always carries the three fields.

In: ``map/gaussians`` (transient-local). Out: ``map/labelled`` (transient-local),
re-published whenever a new map arrives.
"""
from __future__ import annotations

import os
import time

import numpy as np
from rclpy.node import Node

from sensor_msgs.msg import PointCloud2

from . import convert as cv
from .common import MAP_QOS, Diagnostics, Throttle, declare
from .node_main import run_node


class SemanticLabelerNode(Node):
    node_name = 'semantic_labeler'

    def __init__(self, **node_kwargs):
        # node_kwargs (context, parameter_overrides, ...) let tests run the node in-process.
        super().__init__(self.node_name, **node_kwargs)
        P = self._p = {}
        P['annotation_file'] = declare(self, 'annotation_file', '', '3D annotation file '
                                       '(labelled boxes); "" = geometry-only (kappa = 1)')
        P['class_table'] = declare(self, 'class_table', '', 'class table YAML; "" = the '
                                   "package's config/semantics.yaml")
        P['default_kappa'] = declare(self, 'default_kappa', 1.0, 'kappa of Gaussians no '
                                     'label source covers (geometry-only)', 1e-3, 100.0)
        self.labeller = None
        if P['annotation_file']:
            if not os.path.isfile(P['annotation_file']):
                raise FileNotFoundError(f'annotation_file {P["annotation_file"]!r} not found')
            self.labeller = _make_labeller(P['annotation_file'], P['class_table'])
        self.log = Throttle(self.get_logger())
        self.diag = Diagnostics(self)
        self.pub = self.create_publisher(PointCloud2, 'map/labelled', MAP_QOS)
        self.create_subscription(PointCloud2, 'map/gaussians', self.on_map, MAP_QOS)
        self.diag.status(Diagnostics.WARN, 'waiting for the map')
        self.get_logger().info('semantic_labeler up (' + (
            f'annotations {P["annotation_file"]}' if self.labeller else 'geometry-only') + ')')

    def on_map(self, msg: PointCloud2):
        t0 = time.perf_counter()
        try:
            gmap = cv.cloud_to_map(msg)
        except ValueError as e:
            self.diag.count('maps_rejected')
            self.log('error', 'map', f'map rejected: {e}')
            return
        n = len(gmap)
        if self.labeller is not None:
            try:
                gmap = self.labeller(gmap)
            except ValueError as e:
                self.diag.count('label_failures')
                self.log('error', 'label', f'labelling failed, publishing geometry-only: {e}')
        if gmap.class_id is None:
            gmap.class_id = np.full(n, -1, np.int32)
        if gmap.confidence is None:
            gmap.confidence = np.zeros(n)
        if gmap.kappa is None:
            gmap.kappa = np.full(n, self._p['default_kappa'])
        gmap.invalidate()
        self.pub.publish(cv.map_to_cloud(gmap, msg.header.stamp, msg.header.frame_id))
        labelled = int((gmap.class_id >= 0).sum())
        self.diag.count('maps_labelled')
        self.diag.set('map_gaussians', n)
        self.diag.set('labelled_gaussians', labelled)
        self.diag.set('label_ms', 1e3 * (time.perf_counter() - t0))
        self.diag.status(Diagnostics.OK, 'ok')


def _make_labeller(annotation_file: str, class_table: str):
    """The semantics library's labelling as a function GaussianMap -> GaussianMap."""
    from ..mapping import semantics
    return semantics.annotation_labeller(annotation_file, class_table or None)


def main(args=None):
    return run_node(SemanticLabelerNode, args)
