"""Shared entry-point plumbing: init, spin, and a clean shutdown on Ctrl-C or SIGTERM."""
from __future__ import annotations

import signal
import sys

import rclpy
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor


def run_node(node_cls, args=None) -> int:
    """Create ``node_cls()``, spin until shutdown, and always destroy it cleanly."""
    rclpy.init(args=args if args is not None else sys.argv)
    # SIGTERM (kill, bringup scripts) shuts down like Ctrl-C instead of dying mid-callback.
    signal.signal(signal.SIGTERM, lambda *_: rclpy.try_shutdown())
    node = None
    try:
        node = node_cls()
        executor = SingleThreadedExecutor()
        executor.add_node(node)
        executor.spin()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if node is not None:
            node.get_logger().info('shutting down')
            node.destroy_node()
        rclpy.try_shutdown()
    return 0
