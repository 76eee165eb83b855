"""`semantic_labeler` node (placeholder until the node-graph issue lands: comes up, logs, shuts down)."""
from rclpy.node import Node

from .node_main import run_node


class SemanticLabelerNode(Node):
    def __init__(self):
        super().__init__('semantic_labeler')
        self.get_logger().info('semantic_labeler up')


def main(args=None):
    return run_node(SemanticLabelerNode, args)
