"""ROS 2 foundation: Ackermann messages over rclpy, node executables, install layout."""
import json
import os
import pathlib
import shutil
import subprocess
import sys
import time

import pytest

REPO = pathlib.Path(__file__).resolve().parents[1]
BIN = pathlib.Path(sys.executable).parent


@pytest.mark.ros
def test_ackermann_drive_stamped_pub_sub():
    rclpy = pytest.importorskip('rclpy')
    from ackermann_msgs.msg import AckermannDriveStamped
    from rclpy.qos import QoSProfile, ReliabilityPolicy

    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    try:
        node = rclpy.create_node('ackermann_probe', context=ctx)
        qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
        got = []
        node.create_subscription(AckermannDriveStamped, 'drive', got.append, qos)
        pub = node.create_publisher(AckermannDriveStamped, 'drive', qos)
        executor = rclpy.executors.SingleThreadedExecutor(context=ctx)
        executor.add_node(node)
        msg = AckermannDriveStamped()
        msg.header.frame_id = 'base_link'
        msg.drive.speed = 0.75
        msg.drive.steering_angle = -0.2
        deadline = time.monotonic() + 10.0
        while not got and time.monotonic() < deadline:
            pub.publish(msg)
            executor.spin_once(timeout_sec=0.1)
        assert got, 'no AckermannDriveStamped received within 10 s'
        assert got[0].drive.speed == pytest.approx(0.75)
        assert got[0].drive.steering_angle == pytest.approx(-0.2)
        assert got[0].header.frame_id == 'base_link'
        node.destroy_node()
    finally:
        rclpy.shutdown(context=ctx)


@pytest.mark.ros
def test_smoke_every_node_comes_up_and_shuts_down_cleanly():
    out = subprocess.run([str(BIN / 'semsafe'), 'smoke', '--json', '--timeout', '60'],
                         capture_output=True, text=True, timeout=180)
    assert out.returncode == 0, out.stdout + out.stderr
    report = json.loads(out.stdout.strip().splitlines()[-1])
    assert report['ok']
    for name, r in report['nodes'].items():
        assert r['came_up'] and r['returncode'] == 0, (name, r)


def test_colcon_style_install_puts_executables_in_lib_pkg(tmp_path):
    """setup.cfg's install_scripts puts node executables where `ros2 run` looks."""
    src = tmp_path / 'src'
    shutil.copytree(REPO, src, ignore=shutil.ignore_patterns(
        '.venv', '.git', 'build', '*.egg-info', 'bags', '__pycache__', 'runs'))
    prefix = tmp_path / 'install'
    # The same steps colcon's ament_python build runs.
    cmd = [sys.executable, 'setup.py', '-q', 'egg_info', '--egg-base', str(tmp_path),
           'build', '--build-base', str(tmp_path / 'build'),
           'install', '--prefix', str(prefix), '--single-version-externally-managed',
           '--record', str(tmp_path / 'record.txt')]
    out = subprocess.run(cmd, cwd=src, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stdout + out.stderr
    import configparser
    eps = configparser.ConfigParser()
    eps.read(tmp_path / 'semsafe_ros.egg-info' / 'entry_points.txt')
    scripts = set(eps['console_scripts'])
    assert {'gaussian_mapper', 'semantic_labeler', 'barrier_node', 'cbf_controller',
            'semsafe'} <= scripts
    for exe in scripts:
        path = prefix / 'lib' / 'semsafe_ros' / exe
        assert path.is_file() and os.access(path, os.X_OK), f'{exe} not under lib/semsafe_ros'
    share = prefix / 'share'
    assert (share / 'ament_index' / 'resource_index' / 'packages' / 'semsafe_ros').is_file()
    assert (share / 'semsafe_ros' / 'package.xml').is_file()
    assert list((share / 'semsafe_ros' / 'config').glob('*.yaml'))
