#!/usr/bin/env python3
"""Regenerate the committed bags in bags/ (see bags/README.md).

    .venv/bin/python scripts/make_bags.py icl       # bags/icl_livingroom1.mcap

icl: the real ICL-NUIM living-room RGB-D frames of ../shared/data/icl_livingroom1
as a robot would record them. The sequence is a hand-held camera at 30 Hz;
the bag carries
  /camera/color/image_raw   sensor_msgs/Image rgb8, 320x240 (2x2 area average)
  /camera/depth/image_raw   sensor_msgs/Image 16UC1 mm, 320x240 (every 2nd pixel:
                            no averaging across depth edges)
  /camera/camera_info       sensor_msgs/CameraInfo (PrimeSense intrinsics, scaled)
                            -- every ``--stride``-th frame (default 3: 10 Hz)
  /odom                     nav_msgs/Odometry at 30 Hz from every pose
  /goal_pose                geometry_msgs/PoseStamped, latched: the trajectory's end
The poses are camera-to-world in the optical frame; the bag's odometry is the
pose of ``base_link`` (x forward, z up) with the camera at the base origin,
the optical rotation being the mapper's default ``camera_extrinsic``. The
world is rotated so that the mean camera "down" axis is -z (the ICL world is
the first camera's optical frame, y down), which makes yaw meaningful.
"""
from __future__ import annotations

import argparse
import pathlib
import sys

import numpy as np

REPO = pathlib.Path(__file__).resolve().parents[1]
ICL = REPO.parent / 'shared' / 'data' / 'icl_livingroom1'

# base_link -> camera optical frame: optical x = -base y, y = -base z, z = base x.
R_BASE_OPTICAL = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
T0_NS = 1_700_000_000 * 10**9  # bag start time (any fixed epoch; stamps are relative to it)


def gravity_alignment(cam_to_world: np.ndarray) -> np.ndarray:
    """Rotation A (world -> aligned) with the mean camera y axis (down) mapped to -z
    and the first camera's viewing direction projected to +x."""
    down = cam_to_world[:, :3, 1].mean(axis=0)
    z = -down / np.linalg.norm(down)
    fwd = cam_to_world[0, :3, 2]
    x = fwd - z * (fwd @ z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return np.stack([x, y, z])  # rows: aligned axes expressed in the world


def base_poses(cam_to_world: np.ndarray) -> np.ndarray:
    A = gravity_alignment(cam_to_world)
    T_base_cam = np.eye(4)
    T_base_cam[:3, :3] = R_BASE_OPTICAL
    W = np.eye(4)
    W[:3, :3] = A
    return np.einsum('ij,njk,kl->nil', W, cam_to_world, np.linalg.inv(T_base_cam))


def make_icl(out: pathlib.Path, stride: int, scale: int, frames: int) -> pathlib.Path:
    sys.path.insert(0, str(REPO))
    from rclpy.serialization import serialize_message

    from semsafe_ros.mapping.frames import load_image, load_rgb, read_open3d_log
    from semsafe_ros.render.camera import PinholeCamera
    from semsafe_ros.ros import convert as cv
    from semsafe_ros.ros.bag import BagMessage, write_bag

    poses_cam = read_open3d_log(str(ICL / 'trajectory.log'))
    n = len(poses_cam) if frames <= 0 else min(frames, len(poses_cam))
    # Alignment and velocities from the whole trajectory, so --frames N gives a prefix.
    T = base_poses(poses_cam)
    dt = 1.0 / 30.0
    pos = T[:, :3, 3]
    yaw = np.unwrap(np.arctan2(T[:, 1, 0], T[:, 0, 0]))
    vel = np.gradient(pos, dt, axis=0)
    speed = np.einsum('ni,ni->n', vel, T[:, :3, 0])   # forward component
    omega = np.gradient(yaw, dt)
    end = T[-1]

    cam = PinholeCamera.primesense().scaled(640 // scale, 480 // scale)
    model = cv.CameraModel(cam.width, cam.height, cam.fx, cam.fy, cam.cx, cam.cy)
    msgs = []

    def add(topic, typename, t_ns, msg):
        msgs.append(BagMessage(topic, typename, t_ns, bytes(serialize_message(msg))))

    for i in range(n):
        t_ns = T0_NS + int(round(i * dt * 1e9))
        stamp = cv.ns_to_stamp(t_ns)
        add('/odom', 'nav_msgs/msg/Odometry', t_ns,
            cv.make_odometry(T[i], speed[i], omega[i], stamp, 'map', 'base_link'))
        if i % stride:
            continue
        rgb = load_rgb(str(ICL / 'image' / f'{i:05d}.jpg'))
        depth = load_image(str(ICL / 'depth' / f'{i:05d}.png'))
        if depth.dtype != np.uint16:
            raise ValueError(f'depth frame {i} is {depth.dtype}, expected uint16 millimetres')
        h, w = rgb.shape[0] // scale, rgb.shape[1] // scale
        rgb_s = rgb[:h * scale, :w * scale].reshape(h, scale, w, scale, 3).mean(axis=(1, 3))
        rgb_s = np.clip(np.round(rgb_s), 0, 255).astype(np.uint8)
        depth_s = np.ascontiguousarray(depth[::scale, ::scale][:h, :w])
        add('/camera/color/image_raw', 'sensor_msgs/msg/Image', t_ns,
            cv.array_to_image(rgb_s, 'rgb8', stamp, 'camera_optical'))
        add('/camera/depth/image_raw', 'sensor_msgs/msg/Image', t_ns,
            cv.array_to_image(depth_s, '16UC1', stamp, 'camera_optical'))
        add('/camera/camera_info', 'sensor_msgs/msg/CameraInfo', t_ns,
            cv.make_camera_info(model, stamp, 'camera_optical'))
    # The scenario's goal: where the recorded trajectory ends (latched, like RViz's goal tool).
    add('/goal_pose', 'geometry_msgs/msg/PoseStamped', T0_NS,
        cv.make_pose_stamped(end[0, 3], end[1, 3], end[2, 3], float(yaw[-1]),
                             cv.ns_to_stamp(T0_NS), 'map'))
    msgs.sort(key=lambda m: m.log_time_ns)
    if out.exists():
        out.unlink()
    write_bag(out, msgs, latched=['/goal_pose'])
    return out


SIM_TOPICS = ['/odom', '/drive', '/barrier_state', '/cbf_qp/state', '/plan', '/goal_pose',
              '/sim/clearance', '/sim/collision', '/diagnostics', '/map/labelled',
              '/barrier_markers']


def make_sim(out: pathlib.Path, seconds: float, kind: str, seed: int) -> pathlib.Path:
    """Closed loop through ROS: sim_robot (the simulator as the car) + the whole graph.

    The car starts at the scene's start, the goal is the scene's goal; the mapper
    maps the simulated RGB-D, the labeller labels it from the simulated class-id
    images, and the controller's drive commands move the car.
    Recorded: odometry, commands, barrier and QP states, plan, ground-truth
    clearance and collision flags, diagnostics, the labelled map and the markers.
    No camera images (size).
    """
    import os
    import signal
    import subprocess
    import tempfile
    import time
    sys.path.insert(0, str(REPO))
    from semsafe_ros.sim.scenes import make_scene
    scene = make_scene(kind, seed)
    gx, gy = float(scene.goal[0]), float(scene.goal[1])
    exe = pathlib.Path(sys.executable).parent
    params = str(REPO / 'config' / 'semsafe.yaml')
    env = dict(os.environ, PYTHONUNBUFFERED='1')
    env.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    radius = 0.2  # the simulated body (sim_robot's robot_radius default)
    # Camera 0.3 above the base, pitched down 0.35 rad so the near field is in view.
    from semsafe_ros.ros.convert import matrix_to_quat
    from semsafe_ros.sim.sensors import CameraMount
    pitch = 0.35
    q = matrix_to_quat(CameraMount((0.1, 0.0, 0.3), pitch).T_base_camera()[:3, :3])
    extrinsic = '[0.1,0.0,0.3,' + ','.join(f'{v:.9f}' for v in q) + ']'
    overrides = {
        'gaussian_mapper': [f'camera_extrinsic:={extrinsic}', 'publish_rate_hz:=1.0',
                            'pixel_stride:=1'],
        'barrier_node': [f'robot_radius:={radius}'],
        'astar_planner': [f'robot_radius:={radius}', 'z_min:=-0.15', 'z_max:=1.0'],
        # room scale (metres): a longer lookahead so the car follows the plan forward
        # no reversing: the camera looks forward, the space behind is unmapped
        'cbf_controller': ['lookahead:=0.8', 'v_des:=0.4', 'odom_timeout:=0.5',
                           'barrier_timeout:=0.5', 'v_min:=0.0'],
        'semantic_labeler': ['class_images:=true', 'sync_tolerance:=0.03',
                             f'camera_extrinsic:={extrinsic}'],
        'sim_robot': [f'scene_kind:={kind}', f'scene_seed:={seed}', 'real_time_factor:=0.5',
                      f'camera_pitch:={pitch}', 'width:=160', 'height_px:=120', 'fx:=131.25'],
    }
    logdir = pathlib.Path(tempfile.mkdtemp(prefix='make-sim-bag-'))
    procs = []
    try:
        for name, ov in overrides.items():
            cmd = [str(exe / name), '--ros-args', '--params-file', params]
            for o in ov:
                cmd += ['-p', o]
            procs.append(subprocess.Popen(cmd, env=env, stdout=open(logdir / f'{name}.log', 'w'),
                                          stderr=subprocess.STDOUT))
        time.sleep(4)
        rec = subprocess.Popen([str(exe / 'semsafe'), 'bag', 'record', '--out', str(out),
                                '--topics', *SIM_TOPICS], env=env,
                               stdout=open(logdir / 'recorder.log', 'w'), stderr=subprocess.STDOUT)
        time.sleep(2)
        _publish_goal(gx, gy, env)
        time.sleep(seconds)
        rec.send_signal(signal.SIGINT)
        rec.wait(30)
    finally:
        for p in procs:
            p.send_signal(signal.SIGINT)
        for p in procs:
            try:
                p.wait(20)
            except subprocess.TimeoutExpired:
                p.kill()
    print(f'logs in {logdir}')
    return out


def _publish_goal(x: float, y: float, env) -> None:
    """A latched goal from a short-lived process (transient-local keeps it for late joiners)."""
    import subprocess
    code = (
        'import rclpy, time\n'
        'from semsafe_ros.ros.convert import make_pose_stamped\n'
        'from semsafe_ros.ros.common import MAP_QOS\n'
        'from geometry_msgs.msg import PoseStamped\n'
        'rclpy.init(); n = rclpy.create_node("goal_setter")\n'
        'p = n.create_publisher(PoseStamped, "goal_pose", MAP_QOS)\n'
        f'p.publish(make_pose_stamped({x}, {y}))\n'
        'time.sleep(3.0)\n')
    subprocess.Popen([sys.executable, '-c', code], env=env)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    ap.add_argument('which', choices=['icl', 'sim'], help='which bag to make')
    ap.add_argument('--seconds', type=float, default=25.0, help='sim: recording length')
    ap.add_argument('--scene', default='room', help='sim: scene kind')
    ap.add_argument('--seed', type=int, default=0, help='sim: scene seed')
    ap.add_argument('--out', default=None, help='output .mcap (default bags/<name>.mcap)')
    ap.add_argument('--stride', type=int, default=3, help='keep every k-th image frame')
    ap.add_argument('--scale', type=int, default=2, help='image downscale factor')
    ap.add_argument('--frames', type=int, default=0, help='first N poses only (0 = all)')
    a = ap.parse_args(argv)
    if a.which == 'sim':
        out = pathlib.Path(a.out) if a.out else REPO / 'bags' / f'sim_{a.scene}{a.seed}.mcap'
        if out.exists():
            out.unlink()
        make_sim(out, a.seconds, a.scene, a.seed)
        print(f'wrote {out} ({out.stat().st_size / 1e6:.1f} MB)')
        return 0
    if not ICL.exists():
        print(f'make_bags: {ICL} not found', file=sys.stderr)
        return 1
    out = pathlib.Path(a.out) if a.out else REPO / 'bags' / 'icl_livingroom1.mcap'
    out.parent.mkdir(parents=True, exist_ok=True)
    make_icl(out, a.stride, a.scale, a.frames)
    print(f'wrote {out} ({out.stat().st_size / 1e6:.1f} MB)')
    return 0


if __name__ == '__main__':
    sys.exit(main())
