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
import os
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


MAP_EVERY_S = 10.0  # sim bag: one labelled map per this many seconds (and the last one)


def thin_maps(src: pathlib.Path, out: pathlib.Path, every_s: float) -> pathlib.Path:
    """Copy a bag keeping one /map/labelled message per ``every_s`` (plus the last): the
    maps are most of a run's bytes; everything else is kept as recorded."""
    from semsafe_ros.ros.bag import bag_info, iter_bag, write_bag
    info = bag_info(src)
    maps = [m.log_time_ns for m in iter_bag(src, ['/map/labelled'])]
    keep, last = set(), -float('inf')
    for t in maps:
        if t - last >= every_s * 1e9:
            keep.add(t)
            last = t
    if maps:
        keep.add(maps[-1])
    msgs = (m for m in iter_bag(src) if m.topic != '/map/labelled' or m.log_time_ns in keep)
    if out.exists():
        out.unlink()
    return write_bag(out, msgs, latched=[t for t, i in info.topics.items() if i.latched])


def make_sim(out: pathlib.Path, seconds: float, kind: str, seed: int) -> pathlib.Path:
    """Closed loop through ROS: the demo (semsafe_ros/ros/demo.py, scripts/demo.sh) with
    sim_robot in lockstep as the car and the whole graph, recorded until the goal or
    ``seconds`` of simulated time. Recorded: odometry, commands, barrier and QP states,
    plan, goal, ground-truth clearance and collision flags, diagnostics, the labelled map,
    the markers and /clock; no camera images (size)."""
    import tempfile
    sys.path.insert(0, str(REPO))
    from semsafe_ros.ros.demo import format_demo, run_demo
    os.environ.setdefault('ROS_DOMAIN_ID', str(101 + os.getpid() % 100))
    run = pathlib.Path(tempfile.mkdtemp(prefix='make-sim-bag-'))
    s = run_demo(run, kind, seed, perception='on', sim_seconds=seconds)
    print(format_demo(s))
    if s['collision_steps']:
        raise RuntimeError(f'the run had {s["collision_steps"]} ground-truth collision steps; '
                           f'not writing {out} (see {run})')
    out.parent.mkdir(parents=True, exist_ok=True)
    thin_maps(run / 'run.mcap', out, MAP_EVERY_S)
    print(f'run folder (summary, plot, logs): {run}')
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    ap.add_argument('which', choices=['icl', 'sim'], help='which bag to make')
    ap.add_argument('--seconds', type=float, default=40.0, help='sim: simulated time limit')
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
