"""`cbf_controller` node (placeholder until the node-graph issue lands: comes up, logs, shuts down)."""
from rclpy.node import Node

from .node_main import run_node


class CbfControllerNode(Node):
    def __init__(self):
        super().__init__('cbf_controller')
        self.get_logger().info('cbf_controller up')


def main(args=None):
    return run_node(CbfControllerNode, args)
