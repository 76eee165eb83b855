"""run_node: a stop that races start-up or a callback is a clean exit, a real error is not."""
import subprocess
import sys
import textwrap

import pytest

pytestmark = pytest.mark.ros

SCRIPT = textwrap.dedent('''
    import sys
    import rclpy
    from rclpy.node import Node
    from std_msgs.msg import String
    from semsafe_ros.ros.node_main import run_node

    class Racing(Node):
        """Stands for a constructor that SIGTERM/Ctrl-C catches half-way."""
        def __init__(self):
            super().__init__('racing')
            if sys.argv[1] == 'stop':
                rclpy.try_shutdown()          # what the SIGTERM handler does
            self.pub = self.create_publisher(String, 'x', 1)
            self.pub.publish(String(data='hi'))
            raise RuntimeError('constructor failed')

    run_node(Racing, args=[])
''')


def _run(mode):
    return subprocess.run([sys.executable, '-c', SCRIPT, mode], capture_output=True, text=True,
                          timeout=60)


def test_error_after_shutdown_request_is_a_clean_stop():
    out = _run('stop')
    assert out.returncode == 0, out.stderr
    assert 'Racing: stopped during start-up' in out.stderr


def test_error_with_live_context_still_fails():
    out = _run('live')
    assert out.returncode == 1, out.stderr
    assert 'constructor failed' in out.stderr
