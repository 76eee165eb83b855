"""`barrier_node` node (placeholder until the node-graph issue lands: comes up, logs, shuts down)."""
from rclpy.node import Node

from .node_main import run_node


class BarrierNode(Node):
    def __init__(self):
        super().__init__('barrier_node')
        self.get_logger().info('barrier_node up')


def main(args=None):
    return run_node(BarrierNode, args)
