"""run_node: a stop that races start-up or a callback is a clean exit, a real error is not."""
import signal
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
                rclpy.try_shutdown()          # an external shutdown racing start-up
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


TICKER = textwrap.dedent('''
    import sys
    import time
    from rclpy.node import Node
    from std_msgs.msg import String
    from semsafe_ros.ros.node_main import run_node

    class Ticker(Node):
        """Publishes and logs fast, so a signal lands while rcl is busy."""
        def __init__(self):
            super().__init__('ticker')
            self.pub = self.create_publisher(String, 'tick', 10)
            self.create_timer(0.002, lambda: self.pub.publish(String(data='t')))
            print('ticker up', flush=True)

        def stop_workers(self):
            if sys.argv[1] == 'hang':   # a teardown that never ends
                time.sleep(600)

    run_node(Ticker, args=[])
''')


def _start_ticker(mode):
    p = subprocess.Popen([sys.executable, '-c', TICKER, mode], stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True)
    assert p.stdout.readline().strip() == 'ticker up'
    return p


@pytest.mark.parametrize('sig', [signal.SIGINT, signal.SIGTERM], ids=['sigint', 'sigterm'])
def test_signal_is_a_clean_ordered_shutdown(sig):
    p = _start_ticker('plain')
    p.send_signal(sig)
    _, err = p.communicate(timeout=60)
    assert p.returncode == 0, err
    assert 'shutting down' in err            # logged by the node itself, context still alive
    assert 'Fatal Python error' not in err


def test_second_signal_leaves_a_hung_teardown():
    p = _start_ticker('hang')
    p.send_signal(signal.SIGINT)
    with pytest.raises(subprocess.TimeoutExpired):   # the teardown is stuck in stop_workers
        p.wait(timeout=2)
    p.send_signal(signal.SIGTERM)
    p.communicate(timeout=60)
    assert p.returncode == 128 + signal.SIGTERM


def test_missing_params_file_is_one_line():
    script = textwrap.dedent('''
        from rclpy.node import Node
        from semsafe_ros.ros.node_main import run_node

        class Plain(Node):
            def __init__(self):
                super().__init__('plain')

        raise SystemExit(run_node(Plain, args=['x', '--ros-args', '--params-file',
                                               '/nonexistent/semsafe.yaml']))
    ''')
    out = subprocess.run([sys.executable, '-c', script], capture_output=True, text=True,
                         timeout=60)
    assert out.returncode == 1, out.stderr
    assert 'Plain: error:' in out.stderr and 'Traceback' not in out.stderr, out.stderr


@pytest.mark.parametrize('exe', ['gaussian_mapper', 'semantic_labeler', 'barrier_node',
                                 'astar_planner', 'cbf_controller', 'sim_robot'])
def test_node_help_lists_its_parameters_and_exits(exe):
    import pathlib
    out = subprocess.run([str(pathlib.Path(sys.executable).parent / exe), '--help'],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.startswith(f'usage: {exe} [--ros-args')
    assert 'camera_extrinsic' in out.stdout or 'frame_id' in out.stdout
    assert 'use_sim_time' not in out.stdout


@pytest.mark.parametrize('exe, param, message', [
    ('barrier_node', 'backend', "backend must be one of ('auto', 'numba', 'numpy')"),
    ('gaussian_mapper', 'fusion_backend', "fusion_backend must be one of ('auto', 'numba', 'numpy')"),
    ('gaussian_mapper', 'info_backend', "info_backend must be 'auto', 'numba' or 'torch'"),
    ('sim_robot', 'camera_model', "camera_model must be auto, mesh or splat")])
def test_nodes_refuse_an_unknown_backend_in_one_line(exe, param, message):
    import pathlib
    out = subprocess.run([str(pathlib.Path(sys.executable).parent / exe),
                          '--ros-args', '-p', f'{param}:=cuda'],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 1, out.stderr
    assert message in out.stderr
    assert 'Traceback' not in out.stderr, out.stderr
