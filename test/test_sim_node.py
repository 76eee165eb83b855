"""The sim_robot node: topics, and the same trajectory as the in-process world (lockstep)."""
import math
import os
import shutil
import subprocess
import sys
import time

import numpy as np
import pytest

pytestmark = [pytest.mark.ros, pytest.mark.slow]

STEPS = 25


def _policy(state):
    """A deterministic commander: speed and steering from the odometry pose alone."""
    speed = np.float32(0.6)
    steer = np.float32(0.35 * math.sin(1.3 * state.yaw + 0.7 * state.x))
    return float(speed), float(steer)


def _exe(name):
    here = os.path.join(os.path.dirname(sys.executable), name)
    return here if os.path.exists(here) else shutil.which(name)


def test_node_trajectory_equals_in_process(tmp_path):
    rclpy = pytest.importorskip('rclpy')
    pytest.importorskip('ackermann_msgs')
    from ackermann_msgs.msg import AckermannDriveStamped
    from nav_msgs.msg import Odometry
    from sensor_msgs.msg import Image

    from semsafe_ros.ros.common import SENSOR_QOS, STATE_QOS
    from semsafe_ros.ros.convert import make_odometry, odometry_to_state
    from semsafe_ros.sim.scenes import make_scene
    from semsafe_ros.sim.world import (ActuatorParams, DriveCommand, WorldConfig, build_world)

    exe = _exe('sim_robot')
    if exe is None:
        pytest.skip('sim_robot executable not installed (pip install -e .)')
    params = tmp_path / 'sim.yaml'
    params.write_text(
        'sim_robot:\n  ros__parameters:\n    scene_kind: room\n    scene_seed: 1\n'
        '    dynamics: ackermann\n    lockstep: true\n    dt: 0.05\n    actuator_delay: 0.1\n'
        f'    max_steps: {STEPS}\n    width: 64\n    height_px: 48\n    fx: 52.5\n'
        '    camera_every: 5\n    depth_dropout: 0.05\n    seed: 3\n')
    proc = subprocess.Popen([exe, '--ros-args', '--params-file', str(params)],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    rclpy.init()
    node = rclpy.create_node('sim_test_commander')
    got, depth = {}, {}
    pub = node.create_publisher(AckermannDriveStamped, 'drive', STATE_QOS)

    def on_odom(msg):
        s = odometry_to_state(msg)
        k = int(round(s.stamp / 0.05))
        if k in got:
            return
        got[k] = (s.x, s.y, s.yaw)
        if k < STEPS:
            speed, steer = _policy(s)
            cmd = AckermannDriveStamped()
            cmd.header.stamp = msg.header.stamp
            cmd.drive.speed, cmd.drive.steering_angle = speed, steer
            pub.publish(cmd)

    def on_depth(msg):
        depth[int(round((msg.header.stamp.sec + 1e-9 * msg.header.stamp.nanosec) / 0.05))] = \
            np.frombuffer(bytes(msg.data), '<f4').reshape(msg.height, msg.width).copy()

    node.create_subscription(Odometry, 'odom', on_odom, SENSOR_QOS)
    node.create_subscription(Image, 'camera/depth/image_raw', on_depth, SENSOR_QOS)
    try:
        t0 = time.monotonic()
        while time.monotonic() - t0 < 60 and len(got) < STEPS + 1:
            rclpy.spin_once(node, timeout_sec=0.1)
            if proc.poll() is not None:
                break
        t1 = time.monotonic()
        while time.monotonic() - t1 < 1.0:
            rclpy.spin_once(node, timeout_sec=0.05)
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
        proc.send_signal(2)
        try:
            out, _ = proc.communicate(timeout=15)
        except subprocess.TimeoutExpired:
            proc.kill()
            out, _ = proc.communicate()
    assert len(got) == STEPS + 1, f'node published {len(got)} states; log:\n{out}'
    assert proc.returncode == 0, out

    # The same world in-process, driven through the same message conversions.
    intr_kw = dict(width=64, height=48, fx=52.5, fy=52.5, cx=31.5, cy=23.5)
    from semsafe_ros.sim.sensors import CameraIntrinsics, DepthNoise
    cfg = WorldConfig(dt=0.05, actuator=ActuatorParams(0.1), camera=CameraIntrinsics(**intr_kw),
                      noise=DepthNoise(dropout=0.05), seed=3)
    w = build_world(make_scene('room', 1), 'ackermann', config=cfg)
    ref = {}
    for k in range(STEPS + 1):
        s = odometry_to_state(make_odometry(w.T_world_base(), 0.0, 0.0, k * 0.05))
        ref[k] = (s.x, s.y, s.yaw)
        if k % 5 == 0 and k in depth:
            np.testing.assert_array_equal(depth[k], w.observe().depth)
        if k < STEPS:
            speed, steer = _policy(s)
            w.step_drive(DriveCommand(speed=float(np.float32(speed)), acceleration=0.0,
                                      steering_angle=float(np.float32(steer)),
                                      steering_angle_velocity=0.0))
    traj_node = np.array([got[k] for k in range(STEPS + 1)])
    traj_ref = np.array([ref[k] for k in range(STEPS + 1)])
    np.testing.assert_array_equal(traj_node, traj_ref)
    assert np.linalg.norm(traj_ref[-1, :2] - traj_ref[0, :2]) > 0.3   # it did move
    assert len(depth) >= 3


def test_free_run_follows_cmd_vel_and_stops_on_stale_commands(tmp_path):
    rclpy = pytest.importorskip('rclpy')
    from geometry_msgs.msg import TwistStamped
    from nav_msgs.msg import Odometry
    from std_msgs.msg import Float64

    from semsafe_ros.ros.common import SENSOR_QOS, STATE_QOS
    from semsafe_ros.ros.convert import odometry_to_state

    exe = _exe('sim_robot')
    if exe is None:
        pytest.skip('sim_robot executable not installed (pip install -e .)')
    params = tmp_path / 'sim.yaml'
    params.write_text('sim_robot:\n  ros__parameters:\n    scene_kind: corridor\n'
                      '    dynamics: unicycle\n    lockstep: false\n    real_time_factor: 2.0\n'
                      '    command_timeout: 0.3\n    width: 32\n    height_px: 24\n'
                      '    fx: 26.0\n    camera_every: 10\n')
    proc = subprocess.Popen([exe, '--ros-args', '--params-file', str(params)],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    rclpy.init()
    node = rclpy.create_node('sim_test_freerun')
    odom, clear = [], []
    node.create_subscription(Odometry, 'odom', lambda m: odom.append(odometry_to_state(m)),
                             SENSOR_QOS)
    node.create_subscription(Float64, 'sim/clearance', lambda m: clear.append(m.data), STATE_QOS)
    pub = node.create_publisher(TwistStamped, 'cmd_vel', STATE_QOS)
    try:
        t0 = time.monotonic()
        while time.monotonic() - t0 < 30 and not odom:
            rclpy.spin_once(node, timeout_sec=0.1)
        assert odom, 'no odometry from sim_robot'
        x_start = odom[-1].x
        t1 = time.monotonic()
        while time.monotonic() - t1 < 2.0:          # drive forward at 0.4 m/s
            msg = TwistStamped()
            msg.twist.linear.x = 0.4
            pub.publish(msg)
            rclpy.spin_once(node, timeout_sec=0.05)
        moved = odom[-1].x - x_start
        t2 = time.monotonic()
        while time.monotonic() - t2 < 1.5:          # no more commands: it must stop
            rclpy.spin_once(node, timeout_sec=0.05)
        x_a = odom[-1].x
        t3 = time.monotonic()
        while time.monotonic() - t3 < 1.0:
            rclpy.spin_once(node, timeout_sec=0.05)
        x_b = odom[-1].x
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
        proc.send_signal(2)
        try:
            proc.communicate(timeout=15)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.communicate()
    assert moved > 0.3                       # ~0.4 m/s x 2 s x rtf 2, minus start-up
    assert abs(x_b - x_a) < 1e-9             # stale command: stopped
    assert clear and min(clear) > 0.0
