"""In-process harness for the node tests: one rclpy context, the nodes under test and a
probe node that publishes inputs and collects outputs, spun by a background executor."""
from __future__ import annotations

import threading
import time
from collections import defaultdict

import numpy as np


class Graph:
    def __init__(self, namespace: str):
        import rclpy
        from rclpy.executors import SingleThreadedExecutor
        self.rclpy = rclpy
        self.ns = namespace
        self.ctx = rclpy.Context()
        rclpy.init(context=self.ctx)
        self.ex = SingleThreadedExecutor(context=self.ctx)
        self.probe = rclpy.create_node('probe', namespace=namespace, context=self.ctx)
        self.ex.add_node(self.probe)
        self.nodes = []
        self.got = defaultdict(list)   # topic -> [(monotonic time, msg)]
        self.pubs = {}
        self._stop = False
        self.thread = threading.Thread(target=self._spin, daemon=True)
        self.thread.start()

    def _spin(self):
        while not self._stop and self.ctx.ok():
            try:
                self.ex.spin_once(timeout_sec=0.05)
            except Exception:  # shutdown races
                if self._stop:
                    return
                raise

    def add(self, cls, **params):
        from rclpy.parameter import Parameter
        overrides = [Parameter(k, value=v) for k, v in params.items()]
        node = cls(namespace=self.ns, context=self.ctx, parameter_overrides=overrides)
        self.nodes.append(node)
        self.ex.add_node(node)
        return node

    def remove(self, node):
        self.ex.remove_node(node)
        self.nodes.remove(node)
        node.destroy_node()

    def listen(self, topic, cls, qos=10):
        self.probe.create_subscription(cls, topic, lambda m, t=topic: self.got[t].append(
            (time.monotonic(), m)), qos)

    def publisher(self, topic, cls, qos=10):
        if topic not in self.pubs:
            self.pubs[topic] = self.probe.create_publisher(cls, topic, qos)
        return self.pubs[topic]

    def publish(self, topic, msg, cls=None, qos=10):
        self.publisher(topic, cls or type(msg), qos).publish(msg)

    def wait_for(self, pred, timeout=10.0, step=0.02):
        t0 = time.monotonic()
        while time.monotonic() - t0 < timeout:
            if pred():
                return True
            time.sleep(step)
        return pred()

    def close(self):
        self._stop = True
        self.thread.join(timeout=5)
        self.ex.shutdown(timeout_sec=5)  # in-flight callbacks first, then the nodes
        for n in list(self.nodes):
            n.destroy_node()
        self.probe.destroy_node()
        self.rclpy.try_shutdown(context=self.ctx)


def odom_msg(x, y, z, yaw, v, stamp):
    from semsafe_ros.ros import convert as cv
    T = np.eye(4)
    c, s = np.cos(yaw), np.sin(yaw)
    T[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
    T[:3, 3] = [x, y, z]
    return cv.make_odometry(T, v, 0.0, stamp)


def icl_bag_frames(until_ns=1_700_000_002 * 10**9):
    """The recorded ICL bag's first seconds as messages: ({log time: {topic: msg}} of the
    camera topics, [Odometry]) for feeding a mapper node by hand."""
    from nav_msgs.msg import Odometry
    from rclpy.serialization import deserialize_message
    from sensor_msgs.msg import CameraInfo, Image

    from semsafe_ros.ros.bag import iter_bag
    from test_ros_bag import ICL_BAG
    cls = {'/odom': Odometry, '/camera/color/image_raw': Image,
           '/camera/depth/image_raw': Image, '/camera/camera_info': CameraInfo}
    frames, odoms = {}, []
    for m in iter_bag(ICL_BAG, list(cls)):
        if m.log_time_ns > until_ns:
            break
        msg = deserialize_message(m.data, cls[m.topic])
        if m.topic == '/odom':
            odoms.append(msg)
        else:
            frames.setdefault(m.log_time_ns, {})[m.topic] = msg
    return frames, odoms
