"""`gaussian_mapper` node (placeholder until the node-graph issue lands: comes up, logs, shuts down)."""
from rclpy.node import Node

from .node_main import run_node


class GaussianMapperNode(Node):
    def __init__(self):
        super().__init__('gaussian_mapper')
        self.get_logger().info('gaussian_mapper up')


def main(args=None):
    return run_node(GaussianMapperNode, args)
